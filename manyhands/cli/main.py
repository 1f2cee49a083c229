"""Entry point of the ``manyhands`` command: dispatches to the command groups."""

from __future__ import annotations

import argparse
import importlib
import sys

from manyhands.errors import UserError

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
    parser.add_argument("--debug", action="store_true", help="show the traceback of an input error, too")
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


# Errors of the user's input: one line and exit status 2. Anything else is a bug and keeps its traceback.
# A missing or unreadable file the user named is their input, too.
INPUT_ERRORS = (UserError, FileNotFoundError, NotADirectoryError, IsADirectoryError, PermissionError,
                FileExistsError)


def main(argv: list[str] | None = None) -> int:
    """Run the CLI; returns the process exit code."""
    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except INPUT_ERRORS as exc:
        if args.debug:
            raise
        print(f"manyhands: error: {one_line(exc)}", file=sys.stderr)
        return 2


def one_line(exc: BaseException, limit: int = 500) -> str:
    """An exception's message on one line, cut to ``limit`` characters (a YAML bomb stays short)."""
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text if len(text) <= limit else text[: limit - 3] + "..."


if __name__ == "__main__":
    sys.exit(main())
