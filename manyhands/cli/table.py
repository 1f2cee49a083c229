"""``manyhands table``: the paper's Table II grid in one command, resumable at any point.

Examples::

    manyhands table --tasks relocate-tomato_soup_can,flip,door --hands svh,adroit,allegro \\
        --algos dapg,trpo --seeds 0 1 2 --out runs/table
    manyhands table --out runs/table ...same flags...      # after a kill: skips done, resumes partial
    manyhands table --out runs/table ... --retry-failed    # runs failed stages again
    manyhands table --quick --out runs/table_quick         # every stage, smallest budgets
    manyhands table --out runs/table --tasks flip --hands allegro   # grows the grid by a cell

A folder's grid grows by the cells a later run names; the budget flags must match.
Exit status 1 when a cell of the run failed (table.md says why), 2 for bad input
(one line), 0 otherwise.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def _names(text: str) -> tuple[str, ...]:
    """A comma-separated list of names."""
    return tuple(name.strip() for name in text.split(",") if name.strip())


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``table`` command."""
    from manyhands.learn.options import field_docs
    from manyhands.table.config import QUICK, GridConfig, default_of

    docs = field_docs(GridConfig)

    def shown(value: object) -> str:
        return ",".join(map(str, value)) if isinstance(value, tuple) else "none" if value is None else str(value)

    def text(name: str) -> str:
        quick = f"; --quick {shown(QUICK[name])}" if name in QUICK else ""
        return f"{docs.get(name, '')} (default {shown(default_of(name))}{quick})"

    p = subparsers.add_parser("table", help="the Table II grid: demos, translation, training, evaluation, table")
    for name in ("tasks", "hands", "algos"):
        p.add_argument(f"--{name}", type=_names, metavar="A,B,...", help=text(name))
    p.add_argument("--seeds", type=int, nargs="+", metavar="SEED", help=text("seeds"))
    for name in ("demo_episodes", "demo_seed", "min_demos", "iterations", "trajectories_per_iter", "eval_episodes",
                 "workers", "checkpoint_every"):
        p.add_argument("--" + name.replace("_", "-"), type=int, dest=name, help=text(name))
    p.add_argument("--backend", help=text("backend"))
    p.add_argument("--address", help=text("address"))
    p.add_argument("--quick", action="store_true", help="the smallest budgets (flags given still apply)")
    p.add_argument("--retry-failed", action="store_true", help="run the stages that failed before again")
    p.add_argument("--out", type=Path, required=True, help="grid folder (grid.json, stages, table.md)")
    p.set_defaults(func=_table)


def _table(args: argparse.Namespace) -> int:
    """Run or continue the grid; exit 1 when a cell failed."""
    from dataclasses import fields

    from manyhands.table.config import QUICK, GridConfig
    from manyhands.table.grid import run_grid

    given = {f.name: getattr(args, f.name) for f in fields(GridConfig) if getattr(args, f.name, None) is not None}
    given = {k: tuple(v) if isinstance(v, list) else v for k, v in given.items()}
    config = GridConfig(**{**(QUICK if args.quick else {}), **given})
    cells = run_grid(config, args.out, retry_failed=args.retry_failed)
    return 1 if any(cell["status"] == "failed" for cell in cells.values()) else 0
