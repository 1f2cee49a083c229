"""A grid's results: Table II with the paper's numbers beside ours, and a grid of learning curves.

* ``table.json`` -- per cell (task, hand): its status; per algorithm our success
  (%, mean and std over the seeds evaluated, each seed's value), the paper's,
  and the reasons of runs that failed; the floor check;
* ``table.md`` -- the same as one markdown table, reasons as numbered notes;
* ``curves.png`` -- rows tasks, columns hands: DAPG and TRPO normalized return
  (mean +- std over seeds; per panel, the mean curves mapped to [0, 1] by their
  lowest and highest value, as ``manyhands report`` does) against iterations.

The floor of a cell is met when DAPG reaches the paper's DAPG (>=) and beats our
TRPO (>), missed when either fails (or DAPG failed), pending while one of its runs
is not evaluated, n/a when there is nothing to compare with.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.files import atomic_output
from manyhands.table.config import GRID_ALGOS
from manyhands.table.manifest import (
    DONE,
    FAILED,
    Manifest,
    demos_key,
    run_dir,
    run_name,
    translate_key,
)
from manyhands.table.paper import paper_value

ALGO_NAMES = {"dapg": "DAPG", "trpo": "TRPO"}
COLUMNS = ("trpo", "dapg")  # the paper's order: RL, then DAPG
COLORS = {"dapg": "tab:blue", "trpo": "tab:orange"}


def run_reason(m: Manifest, task: str, hand: str, algo: str, seed: int) -> str | None:
    """Why a run has no result: its own failed stage's reason, else a failed input's (None: no failure)."""
    name = run_name(task, hand, algo, seed)
    keys = [f"eval/{name}", f"train/{name}"] + ([translate_key(task), demos_key(task)] if algo == "dapg" else [])
    for key in keys:
        if m.status(key) == FAILED:
            return m.record(key)["reason"]
    return None


def _algo_result(m: Manifest, task: str, hand: str, algo: str) -> dict[str, Any]:
    """Our success over seeds for one cell and algorithm, with failures and pending seeds."""
    seeds, failed, pending, notes = {}, {}, [], []
    for seed in m.config.seeds:
        record = m.record(f"eval/{run_name(task, hand, algo, seed)}")
        reason = run_reason(m, task, hand, algo, seed)
        if record.get("status") == DONE:
            seeds[str(seed)] = 100 * float(record["success_rate"])
            if record.get("note"):
                notes.append(f"seed {seed}: {record['note']}")
        elif reason is not None:
            failed[str(seed)] = reason
        else:
            pending.append(seed)
    values = list(seeds.values())
    paper = paper_value(task, hand, algo)
    return {"mean": float(np.mean(values)) if values else None, "std": float(np.std(values)) if values else None,
            "n": len(values), "seeds": seeds, "failed": failed, "pending": pending, "notes": notes,
            "paper": None if paper is None else {"mean": paper[0], "std": paper[1]}}


def floor_check(algos: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """The cell's floor: DAPG >= the paper's DAPG and DAPG > TRPO (met / missed / pending / n/a, and why)."""
    dapg, trpo = algos.get("dapg"), algos.get("trpo")
    if dapg is None:
        return {"status": "n/a", "why": "no DAPG in the grid"}
    if any(a["pending"] for a in algos.values()):
        return {"status": "pending", "why": "runs not evaluated yet"}
    if dapg["mean"] is None:
        return {"status": "missed", "why": "DAPG failed"}
    problems, checked = [], 0
    if dapg["paper"] is not None:
        checked += 1
        if not dapg["mean"] >= dapg["paper"]["mean"]:
            problems.append(f"DAPG {dapg['mean']:.1f} < paper {dapg['paper']['mean']:.1f}")
    if trpo is not None and trpo["mean"] is not None:
        checked += 1
        if not dapg["mean"] > trpo["mean"]:
            problems.append(f"DAPG {dapg['mean']:.1f} <= TRPO {trpo['mean']:.1f}")
    if problems:
        return {"status": "missed", "why": "; ".join(problems)}
    if checked < 2:
        return {"status": "n/a", "why": "no paper number" if dapg["paper"] is None else "no TRPO result"}
    return {"status": "met", "why": ""}


def build_table(m: Manifest) -> dict[str, Any]:
    """Table II of the grid as JSON-ready data."""
    cells = []
    for task, hand in m.config.cells:
        algos = {algo: _algo_result(m, task, hand, algo) for algo in GRID_ALGOS if algo in m.config.algos}
        cells.append({"task": task, "hand": hand, **m.cell_status(task, hand), "algos": algos,
                      "floor": floor_check(algos)})
    c = m.config
    return {"config": c.to_dict(), "cells": cells,
            "columns": {"ours": "success %, mean and std over the seeds evaluated",
                        "paper": "Table II of the paper (mean and std over three seeds)"}}


def _value(mean: float | None, std: float | None) -> str:
    """``mean ± std`` or a dash."""
    return "–" if mean is None else f"{mean:.1f} ± {std:.1f}"


def table_markdown(table: dict[str, Any]) -> str:
    """Table II in markdown: one row per cell, ours beside the paper's, failures as numbered notes."""
    config = table["config"]
    algos = [a for a in COLUMNS if a in config["algos"]]
    notes: list[str] = []

    def note(text: str) -> str:
        if text not in notes:
            notes.append(text)
        return f"[{notes.index(text) + 1}]"

    header = ["Task", "Hand"] + [f"{ALGO_NAMES[a]} {w}" for a in algos for w in ("(ours)", "(paper)")]
    header += ["Floor", "Status"]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    for cell in table["cells"]:
        row = [cell["task"], cell["hand"]]
        for algo in algos:
            r = cell["algos"][algo]
            text = _value(r["mean"], r["std"])
            total = len(config["seeds"])
            if r["mean"] is not None and r["n"] < total:
                text += f" (n={r['n']} of {total})"
            if r["failed"]:
                reasons = sorted(set(r["failed"].values()))
                marks = " ".join(note(f"{ALGO_NAMES[algo]}, {cell['task']} / {cell['hand']}: {x}") for x in reasons)
                text = f"failed {marks}" if r["mean"] is None else f"{text}, failed {marks}"
            elif r["pending"] and r["mean"] is None:
                text = "pending"
            paper = r["paper"]
            row += [text, "–" if paper is None else _value(paper["mean"], paper["std"])]
        floor = cell["floor"]
        row += [floor["status"] + (f" ({floor['why']})" if floor["status"] == "missed" else ""), cell["status"]]
        lines.append("| " + " | ".join(row) + " |")
    intro = (f"Success rate (%) over {config['eval_episodes']} evaluation episodes, mean ± std over seeds "
             f"{', '.join(map(str, config['seeds']))}; {config['iterations']} iterations of "
             f"{config['trajectories_per_iter']} trajectories, {config['demo_episodes']} operator episodes per "
             "task. Paper: Table II of the paper. Floor: DAPG >= the paper's DAPG and DAPG > our TRPO.")
    text = "# Table II\n\n" + intro + "\n\n" + "\n".join(lines) + "\n"
    if notes:
        text += "\n" + "\n".join(f"{i}. {n}" for i, n in enumerate(notes, 1)) + "\n"
    return text


def plot_curve_grid(m: Manifest, path: Path) -> Path:
    """Learning curves, rows tasks and columns hands, DAPG and TRPO (normalized return, mean +- std)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from manyhands.errors import UserError
    from manyhands.learn.report import load_run

    c = m.config
    fig, axes = plt.subplots(len(c.tasks), len(c.hands), figsize=(3.4 * len(c.hands), 2.6 * len(c.tasks)),
                             squeeze=False)
    for row, task in enumerate(c.tasks):
        for col, hand in enumerate(c.hands):
            ax = axes[row, col]
            curves: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, int]] = {}
            for algo in (a for a in GRID_ALGOS if a in c.algos):
                returns = []
                for seed in c.seeds:
                    if m.status(f"train/{run_name(task, hand, algo, seed)}") is None:
                        continue
                    try:
                        returns.append(load_run(run_dir(m.out, task, hand, algo, seed)).returns)
                    except UserError:  # no finished iteration yet: nothing to draw
                        continue
                if returns:
                    n = min(len(r) for r in returns)
                    stack = np.stack([r[:n] for r in returns])
                    curves[algo] = (np.arange(n), stack.mean(0), stack.std(0), len(returns))
            if curves:
                lo = min(float(v[1].min()) for v in curves.values())
                hi = max(float(v[1].max()) for v in curves.values())
                span = hi - lo if hi > lo else 1.0
                for algo, (x, mean, std, n) in curves.items():
                    ax.plot(x, (mean - lo) / span, color=COLORS[algo], label=f"{ALGO_NAMES[algo]} (n={n})")
                    ax.fill_between(x, (mean - std - lo) / span, (mean + std - lo) / span, color=COLORS[algo],
                                    alpha=0.2)
                ax.legend(fontsize=7)
            status = m.cell_status(task, hand)
            missing = [ALGO_NAMES[a] for a in COLUMNS if a in c.algos and a not in curves]
            if status["status"] == FAILED and missing:
                ax.text(0.5, 0.5, f"{', '.join(missing)} failed: see table.md", ha="center", va="center",
                        transform=ax.transAxes, fontsize=8, color="tab:red")
            ax.set_title(f"{task} ({hand})", fontsize=9)
            if col == 0:
                ax.set_ylabel("normalized return")
            if row == len(c.tasks) - 1:
                ax.set_xlabel("iteration")
    fig.tight_layout()
    try:
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=100)
    finally:
        plt.close(fig)
    return path


def write_outputs(m: Manifest, curves: bool = True) -> dict[str, Path]:
    """Write table.md and table.json (and curves.png) into the grid folder, each atomically."""
    table = build_table(m)
    paths = {"table_md": m.out / "table.md", "table_json": m.out / "table.json", "curves": m.out / "curves.png"}
    with atomic_output(paths["table_json"]) as tmp:
        tmp.write_text(json.dumps(table, indent=1))
    with atomic_output(paths["table_md"]) as tmp:
        tmp.write_text(table_markdown(table))
    if curves:
        plot_curve_grid(m, paths["curves"])
    return paths
