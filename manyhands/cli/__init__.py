"""The ``manyhands`` command line: one module per command group."""
