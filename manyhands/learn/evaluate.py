"""Evaluate a trained policy: success rate and return over fresh episodes.

Episodes use the evaluation seed stream (never the training rollouts' seeds) and,
by default, the policy's mean action (``deterministic=True``), as mjrl reports.
Success is the env's ``info["success"]`` at the last step (manyhands tasks and
gymnasium-robotics alike; ``goal_achieved`` for older Adroit ports).
"""

from __future__ import annotations

import json
import numbers
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.files import atomic_output
from manyhands.learn.envs import EnvSpec
from manyhands.learn.policies import policy_arrays
from manyhands.learn.runner import load_policy
from manyhands.learn.sampler import EVAL_STREAM, make_sampler


def evaluate(run_dir: Path, episodes: int = 50, deterministic: bool = True, workers: int | None = 1,
             seed: int | None = None, env: EnvSpec | None = None) -> dict[str, Any]:
    """Run ``episodes`` episodes of the run's policy; returns success_rate, mean_return, episodes and more."""
    if isinstance(episodes, bool) or not isinstance(episodes, numbers.Integral) or episodes < 1:
        raise UserError(f"episodes must be an integer >= 1, got {episodes!r}")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, numbers.Integral)
                                or workers < 1):
        raise UserError(f"workers must be an integer >= 1, got {workers!r}")
    config, policy = load_policy(run_dir)
    spec = env or config.env
    seed = config.seed if seed is None else seed
    sampler = make_sampler(spec, "local", workers)
    try:
        paths = sampler.sample(policy_arrays(policy), episodes, seed, 0, EVAL_STREAM, deterministic)
    finally:
        sampler.close()
    returns = np.array([p.total_return for p in paths])
    result = {
        "run": str(run_dir), "env_id": spec.env_id, "task": config.task, "hand": config.hand,
        "algo": config.algo, "seed": config.seed, "label": config.label, "episodes": episodes,
        "deterministic": deterministic, "success_rate": float(np.mean([p.success for p in paths])),
        "mean_return": float(returns.mean()), "std_return": float(returns.std()),
        "mean_length": float(np.mean([p.length for p in paths])),
    }
    return result


def write_eval(run_dir: Path, result: dict[str, Any]) -> Path:
    """Store an evaluation as ``RUN_DIR/eval.json`` (read by the report), atomically."""
    path = Path(run_dir) / "eval.json"
    with atomic_output(path) as tmp:
        tmp.write_text(json.dumps(result, indent=1))
    return path
