"""Operator-study metrics (the paper's Tables III-IV): stage success and completion time, demos per hour.

A folder may hold the episodes of several recording runs (each episode stores its
run id, see :mod:`manyhands.data.runs`): :func:`summarize` groups them by run, and
with ``run=`` reports one run's episodes apart from the ones that were there before.
Unfinished (``.partial.h5``) and unreadable files are listed as skipped, never
counted and never a reason to stop.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from manyhands.data.recording import list_episodes, read_episode, unfinished_episodes
from manyhands.data.runs import read_runs
from manyhands.errors import UserError


def episode_metrics(path: str | Path) -> dict:
    """Stage-1 / stage-2 success and completion times (s from the episode start) of one recording."""
    episode = read_episode(path)
    steps = episode.steps
    dt = episode.metadata.timestep
    if not dt and len(steps["time"]) > 1:
        dt = float(np.median(np.diff(steps["time"])))

    def first_time(flags: np.ndarray) -> float | None:
        hits = np.flatnonzero(flags)
        return None if hits.size == 0 else float((hits[0] + 1) * dt)

    return {
        "path": str(path),
        "file": Path(path).name,
        "run": episode.metadata.extra.get("run"),
        "task": episode.metadata.task,
        "seed": episode.metadata.seed,
        "success": bool(episode.success),
        "stage1": bool(steps["stage1"].any()),
        "stage2": bool(steps["stage2"].any()),
        "stage1_time": first_time(steps["stage1"]),
        "stage2_time": first_time(steps["stage2"]),
        "duration": float(len(steps["time"]) * dt),
        "mean_confidence": float(np.mean(steps["confidence"])),
    }


def summarize(directory: str | Path, overhead_seconds: float = 0.0, run: str | None = None) -> dict:
    """Aggregate the finished episodes in ``directory`` (with ``run``: that run's only).

    ``demos_per_hour`` counts successful episodes per hour of operator time: the
    episodes' durations plus ``overhead_seconds`` per episode (resets, calibration).
    Stage times are averaged over the episodes that reached the stage, as the paper does.
    ``skipped`` lists the partial and unreadable files left out, ``runs`` the episodes
    of each run (key ``"unknown"``: episodes recorded before run ids existed).
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise UserError(f"{directory} is not a folder of episodes")
    if not math.isfinite(overhead_seconds) or overhead_seconds < 0:
        raise UserError(f"--overhead must be a number of seconds >= 0, got {overhead_seconds}")
    rows, skipped = [], unfinished_episodes(directory)
    for path in list_episodes(directory):
        try:
            rows.append(episode_metrics(path))
        except UserError as exc:  # one bad file is reported, the folder goes on
            skipped.append({"path": str(path), "reason": str(exc), "steps": 0})
    skipped.sort(key=lambda s: s["path"])
    others = []
    if run is not None:
        others = [r["file"] for r in rows if r["run"] != run]
        rows = [r for r in rows if r["run"] == run]
    if not rows:
        what = f"no finished episodes of run {run}" if run is not None else "no finished episodes (*.h5)"
        detail = f"; skipped {len(skipped)}: " + ", ".join(Path(s["path"]).name for s in skipped[:5]) if skipped else ""
        raise UserError(f"{directory}: {what} to summarize{detail}")

    def mean_time(key: str) -> float | None:
        times = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(times)) if times else None

    hours = sum(r["duration"] + overhead_seconds for r in rows) / 3600.0
    successes = sum(r["success"] for r in rows)
    summary = {
        "episodes": len(rows),
        "successes": successes,
        "success_rate": successes / len(rows),
        "stage1_success_rate": float(np.mean([r["stage1"] for r in rows])),
        "stage2_success_rate": float(np.mean([r["stage2"] for r in rows])),
        "stage1_time_s": mean_time("stage1_time"),
        "stage2_time_s": mean_time("stage2_time"),
        "demos_per_hour": successes / hours if hours > 0 else 0.0,
    }
    if run is not None:
        summary.update(run=run, episodes_this_run=[r["file"] for r in rows], episodes_other_runs=others)
    else:
        summary["runs"] = _runs(directory, rows)
    summary.update(skipped=skipped, per_episode=rows)
    return summary


def _runs(directory: Path, rows: list[dict]) -> dict[str, dict]:
    """Episodes per run id, in the order the runs started (with the run file's command and start time)."""
    records = read_runs(directory)
    groups: dict[str, dict] = {}
    for r in rows:
        key = r["run"] or "unknown"
        record = records.get(key, {})
        group = groups.setdefault(key, {"started": record.get("started"), "command": record.get("command"),
                                        "episodes": 0, "successes": 0, "files": []})
        group["episodes"] += 1
        group["successes"] += int(r["success"])
        group["files"].append(r["file"])
    return dict(sorted(groups.items(), key=lambda kv: (kv[1]["started"] or "", kv[0])))
