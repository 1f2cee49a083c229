"""Reports over training runs: learning curves and the paper's Table II.

Runs are grouped by (task, hand) into panels and, inside a panel, by algorithm
(or by ``label`` for ablations); seeds of one group are averaged.

* ``curves.png`` -- per panel, normalized return (top) and success rate (bottom)
  against iterations, mean and a shaded +-1 std over seeds (the paper's Fig. 5
  layout). Normalized return: the panel's mean returns mapped to [0, 1] by the
  lowest and the highest value any of its curves reaches, so that RL and DAPG
  share one scale per task (the paper does not define its normalization).
* ``table.md`` / ``table.json`` -- Table II: rows tasks, for each hand the columns
  RL (TRPO; NPG if no TRPO run) and DAPG, success in % as mean +- std over seeds.
  A run's success is its ``eval.json`` (``manyhands eval``) when there is one,
  else the success rate of its last training iteration.
"""

from __future__ import annotations

import csv
import json
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.files import atomic_output, removed_if_left_empty
from manyhands.learn.config import load_config


@dataclass
class Run:
    """One training run as the report needs it."""

    path: Path
    task: str
    hand: str
    algo: str
    label: str
    seed: int
    iterations: np.ndarray
    returns: np.ndarray
    success: np.ndarray
    final_success: float


def load_run(run_dir: Path) -> Run:
    """Config, progress and (if any) evaluation of one run directory."""
    run_dir = Path(run_dir)
    config = load_config(run_dir)
    progress = run_dir / "progress.csv"
    if not progress.is_file():
        raise UserError(f"{run_dir}: no progress.csv (the run has not finished an iteration)")
    try:
        with progress.open(newline="") as f:
            rows = list(csv.DictReader(f))
        its = np.array([int(r["iteration"]) for r in rows])
        returns = np.array([float(r["mean_return"]) for r in rows])
        success = np.array([float(r["success_rate"]) for r in rows])
    except (KeyError, TypeError, ValueError, csv.Error) as exc:
        raise UserError(f"{progress}: not a progress log ({exc})") from None
    if not rows:
        raise UserError(f"{run_dir}: progress.csv has no iterations yet")
    final = float(success[-1])
    if (run_dir / "eval.json").exists():
        try:
            final = float(json.loads((run_dir / "eval.json").read_bytes())["success_rate"])
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"{run_dir / 'eval.json'}: no success_rate ({exc})") from None
    return Run(run_dir, config.task, config.hand, config.algo, config.label, config.seed, its, returns, success, final)


def _group_name(run: Run, by: str) -> str:
    """The curve a run belongs to in its panel."""
    return (run.label or run.algo) if by == "label" else run.algo


def _natural_key(name: str) -> tuple:
    """Sort key that orders ``num_demos=5`` before ``num_demos=10``."""
    head, _, tail = name.rpartition("=")
    try:
        return (head, float(tail), "")
    except ValueError:
        return (name, 0.0, name)


def _mean_std(curves: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over seeds, on the iterations every seed has reached."""
    n = min(len(c) for c in curves)
    stack = np.stack([c[:n] for c in curves])
    return stack.mean(0), stack.std(0)


def plot_curves(runs: list[Run], path: Path, by: str = "algo", title: str = "") -> Path:
    """Learning curves (normalized return and success, mean +- std over seeds) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels: dict[tuple[str, str], dict[str, list[Run]]] = defaultdict(lambda: defaultdict(list))
    for run in runs:
        panels[(run.task, run.hand)][_group_name(run, by)].append(run)
    keys = sorted(panels)
    fig, axes = plt.subplots(2, len(keys), figsize=(4.2 * len(keys), 6.4), squeeze=False)
    for col, key in enumerate(keys):
        groups = panels[key]
        means = {name: _mean_std([r.returns for r in rs]) for name, rs in groups.items()}
        lo = min(float(m.min()) for m, _ in means.values())
        hi = max(float(m.max()) for m, _ in means.values())
        span = hi - lo if hi > lo else 1.0
        for name in sorted(groups, key=_natural_key):
            rs = groups[name]
            n = min(len(r.iterations) for r in rs)
            x = rs[0].iterations[:n]
            m, s = means[name]
            axes[0, col].plot(x, (m - lo) / span, label=f"{name} (n={len(rs)})")
            axes[0, col].fill_between(x, (m - s - lo) / span, (m + s - lo) / span, alpha=0.2)
            sm, ss = _mean_std([r.success for r in rs])
            axes[1, col].plot(x, 100 * sm, label=name)
            axes[1, col].fill_between(x, 100 * (sm - ss), 100 * (sm + ss), alpha=0.2)
        axes[0, col].set_title(f"{key[0]} ({key[1]})")
        axes[0, col].set_ylabel("normalized return")
        axes[1, col].set_ylabel("success (%)")
        axes[1, col].set_xlabel("iteration")
        axes[0, col].legend(fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:  # the temporary name keeps .png: savefig picks the format by suffix
            fig.savefig(tmp, dpi=110)
    finally:
        plt.close(fig)
    return path


def success_table(runs: list[Run]) -> dict[str, dict[str, dict[str, dict[str, float]]]]:
    """Table II as nested dicts: task -> hand -> RL / DAPG -> mean, std (in %) and n seeds."""
    cells: dict[tuple[str, str, str], list[float]] = defaultdict(list)
    for run in runs:
        cells[(run.task, run.hand, run.algo)].append(100 * run.final_success)
    table: dict[str, dict[str, dict[str, dict[str, float]]]] = defaultdict(dict)
    for task, hand in sorted({(t, h) for t, h, _ in cells}):
        row = {}
        rl = cells.get((task, hand, "trpo")) or cells.get((task, hand, "npg"))
        for column, values in (("RL", rl), ("DAPG", cells.get((task, hand, "dapg")))):
            if values:
                row[column] = {"mean": float(np.mean(values)), "std": float(np.std(values)), "n": len(values)}
        table[task][hand] = row
    return dict(table)


def table_markdown(table: dict[str, dict[str, dict[str, dict[str, float]]]]) -> str:
    """Table II in markdown: rows tasks; per hand an RL and a DAPG column (success %, mean +- std)."""
    hands = sorted({h for row in table.values() for h in row})
    header = "| Task | " + " | ".join(f"{h} RL | {h} DAPG" for h in hands) + " |"
    lines = [header, "|" + "---|" * (1 + 2 * len(hands))]
    for task in sorted(table):
        cells = []
        for hand in hands:
            for column in ("RL", "DAPG"):
                cell = table[task].get(hand, {}).get(column)
                cells.append(f"{cell['mean']:.1f} ± {cell['std']:.1f}" if cell else "–")
        lines.append(f"| {task} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def report(run_dirs: list[Path], out: Path, by: str = "algo", title: str = "") -> dict[str, Path]:
    """Write curves.png, table.md and table.json for ``run_dirs`` into ``out``."""
    if not run_dirs:
        raise UserError("no run directories given")
    runs = [load_run(Path(d)) for d in run_dirs]  # every run checked before anything is written
    table = success_table(runs)
    out = Path(out)
    with removed_if_left_empty(out):
        with atomic_output(out / "table.md") as tmp:
            tmp.write_text(table_markdown(table))
        with atomic_output(out / "table.json") as tmp:
            tmp.write_text(json.dumps(table, indent=1))
        plot_curves(runs, out / "curves.png", by, title)
    return {"curves": out / "curves.png", "table_md": out / "table.md", "table_json": out / "table.json"}


def summary(run_dirs: list[Path]) -> list[dict[str, Any]]:
    """One line per run (task, hand, algo, seed, last return and success) for the CLI."""
    return [{"run": str(r.path), "task": r.task, "hand": r.hand, "algo": r.algo, "label": r.label,
             "seed": r.seed, "iterations": len(r.iterations), "final_return": float(r.returns[-1]),
             "final_success": r.final_success} for r in (load_run(Path(d)) for d in run_dirs)]
