"""Sim-to-real: the pieces that run against a real camera and real robots (issue #16)."""
