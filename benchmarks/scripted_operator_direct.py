"""Success rates of the scripted operator in direct drive (no perception), per task.

For every seed a fresh operator shape (``HandShape.random(1000 + seed)``), its
customized hand, and a randomized scene (``reset(seed=seed)``); the script's
targets go through ``TeleopDriver.step`` with confidence 1 (the driver's 5 Hz
target filter still applies). ``--noise pipeline`` perturbs the targets as the
perception pipeline does (wrist bias 5 mm, jitter 3 mm / 0.07 rad, finger noise
0.1 rad, 2 steps of latency); ``--noise mild`` with 1 deg orientation jitter.
Prints one JSON object: success rate, stage rates and mean times per task.

Usage::

    python benchmarks/scripted_operator_direct.py --seeds 50
    python benchmarks/scripted_operator_direct.py --seeds 20 --tasks door flip --noise pipeline --filter-hz 2
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import numpy as np

from manyhands.hand.shape import HandShape
from manyhands.teleop.scripts import make_script
from manyhands.teleop.scripts.base import TargetNoise, make_task_env, run_direct

TASKS = {
    "relocate_tomato_soup_can": ("relocate", "tomato_soup_can"),
    "relocate_potted_meat_can": ("relocate", "potted_meat_can"),
    "relocate_mustard_bottle": ("relocate", "mustard_bottle"),
    "flip_mug": ("flip", None),
    "open_door": ("door", None),
}


def evaluate(name: str, seeds: range, noise: TargetNoise | None, filter_hz: float = 5.0) -> dict:
    """Run one task over ``seeds``; rates, failures and timing."""
    task, obj = TASKS[name]
    results, failed = [], []
    start = time.perf_counter()
    for seed in seeds:
        shape = HandShape.random(1000 + seed)
        env = make_task_env(task, shape, obj, teleop_filter_hz=filter_hz)
        result = run_direct(env, make_script(task, shape), seed, noise=noise)
        env.close()
        results.append(result)
        if not result["success"]:
            failed.append(seed)
    times = [r["success_time"] for r in results if r["success_time"] is not None]
    return {
        "success": float(np.mean([r["success"] for r in results])),
        "stage1": float(np.mean([r["stage1"] for r in results])),
        "stage2": float(np.mean([r["stage2"] for r in results])),
        "mean_success_time_s": float(np.mean(times)) if times else None,
        "failed_seeds": failed,
        "episodes": len(results),
        "wall_s": round(time.perf_counter() - start, 1),
    }


def main() -> None:
    """Parse arguments, evaluate, print JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=50)
    parser.add_argument("--first-seed", type=int, default=0)
    parser.add_argument(
        "--tasks", nargs="*", default=list(TASKS), help=f"any of {', '.join(TASKS)} (prefixes work)"
    )
    parser.add_argument(
        "--noise",
        choices=("none", "mild", "pipeline"),
        default="none",
        help="perturb the targets: mild (1 deg orientation jitter) or as the perception pipeline does",
    )
    parser.add_argument("--filter-hz", type=float, default=5.0, help="the env's teleop target filter cutoff")
    args = parser.parse_args()
    names = [n for n in TASKS if any(n.startswith(t) for t in args.tasks)]
    seeds = range(args.first_seed, args.first_seed + args.seeds)
    noise = {"none": None, "mild": TargetNoise.mild(), "pipeline": TargetNoise()}[args.noise]
    tasks = {n: evaluate(n, seeds, noise, args.filter_hz) for n in names}
    out = {"seeds": args.seeds, "noise": args.noise, "filter_hz": args.filter_hz, "tasks": tasks}
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
