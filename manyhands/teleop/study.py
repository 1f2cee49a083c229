"""Operator-study metrics (the paper's Tables III-IV): stage success and completion time, demos per hour."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from manyhands.data.recording import list_episodes, read_episode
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


def summarize(directory: str | Path, overhead_seconds: float = 0.0) -> dict:
    """Aggregate every finished episode in ``directory``.

    ``demos_per_hour`` counts successful episodes per hour of operator time: the
    episodes' durations plus ``overhead_seconds`` per episode (resets, calibration).
    Stage times are averaged over the episodes that reached the stage, as the paper does.
    """
    rows = [episode_metrics(p) for p in list_episodes(directory)]
    if not rows:
        raise UserError(f"{directory}: no finished episodes (*.h5) to summarize")

    def mean_time(key: str) -> float | None:
        times = [r[key] for r in rows if r[key] is not None]
        return float(np.mean(times)) if times else None

    hours = sum(r["duration"] + overhead_seconds for r in rows) / 3600.0
    successes = sum(r["success"] for r in rows)
    return {
        "episodes": len(rows),
        "successes": successes,
        "success_rate": successes / len(rows),
        "stage1_success_rate": float(np.mean([r["stage1"] for r in rows])),
        "stage2_success_rate": float(np.mean([r["stage2"] for r in rows])),
        "stage1_time_s": mean_time("stage1_time"),
        "stage2_time_s": mean_time("stage2_time"),
        "demos_per_hour": successes / hours if hours > 0 else 0.0,
        "per_episode": rows,
    }
