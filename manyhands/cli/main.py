"""Entry point of the ``manyhands`` command: dispatches to the command groups."""

from __future__ import annotations

import argparse
import importlib
import sys

# Command groups, each a module with ``register(subparsers)``; a group whose
# optional dependencies are missing is left out rather than breaking the CLI.
GROUPS = (
    "manyhands.cli.hands",
    "manyhands.cli.envs",
    "manyhands.cli.models",
    "manyhands.cli.teleop",
    "manyhands.cli.perception",
    "manyhands.cli.demo",
    "manyhands.cli.translate",
    "manyhands.cli.serve",
    "manyhands.cli.retarget",
    "manyhands.cli.learn",
)


def build_parser() -> argparse.ArgumentParser:
    """The full argument parser with every command group registered."""
    parser = argparse.ArgumentParser(
        prog="manyhands", description="Teleoperate once with your own hand, train many robot hands."
    )
    subparsers = parser.add_subparsers(dest="command", required=True)
    for module_name in GROUPS:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and exc.name.startswith("manyhands"):
                continue
            raise
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        message = exc.args[0] if isinstance(exc, KeyError) and exc.args else exc
        print(f"manyhands: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
