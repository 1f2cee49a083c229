"""Env steps per second on one core: manyhands/Relocate-v0 (Adroit) against AdroitHandRelocate-v1.

Both envs are built with ``gymnasium.make`` (the same default wrappers), both step
5 physics substeps per control step (``n_substeps`` / ``frame_skip``), on the
same MuJoCo. Actions are uniform random in the action box from a fixed seed;
episodes end at each env's time limit, and resets are timed too.

The machine may be shared, so the two envs take turns in chunks of one episode
length (250 steps): chunk k of either env always replays the same episode
(reset with seed + k, the same actions), so the rounds differ only by the
machine's load, and a busy moment hits both envs alike. Each env's figure is
the median over rounds of its steps per second; the ratio is the median of the
per-round ratios. Time is the process's CPU time (``time.process_time``: what
one core spends on the env, not the moments another process had the core);
the wall-clock figures are reported beside it.

Usage::

    python benchmarks/env_throughput.py --json
    python benchmarks/env_throughput.py --rounds 10 --chunks 8 --hand adroit --object mustard_bottle
"""

from __future__ import annotations

import os

# One core: no BLAS threads, and the process pinned to a single CPU (set before numpy loads).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import statistics
import sys
import time
import warnings

import gymnasium as gym
import mujoco
import numpy as np

import manyhands  # noqa: F401  (registers the manyhands ids)

BASELINE_ID = "AdroitHandRelocate-v1"


def pin_to_one_core() -> int | None:
    """Pin this process to one CPU (the first it may use); returns that CPU, or None where unsupported."""
    if not hasattr(os, "sched_setaffinity"):
        return None
    cpu = min(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpu})
    return cpu


def make_baseline() -> gym.Env:
    """AdroitHandRelocate-v1 from gymnasium-robotics (its reward-version notice silenced)."""
    import gymnasium_robotics

    gym.register_envs(gymnasium_robotics)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return gym.make(BASELINE_ID)


def run_chunk(env: gym.Env, actions: np.ndarray, seed: int) -> tuple[float, float]:
    """Reset with ``seed``, step through ``actions`` (resetting at episode ends); CPU and wall seconds taken."""
    cpu, wall = time.process_time(), time.perf_counter()
    env.reset(seed=seed)
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return time.process_time() - cpu, time.perf_counter() - wall


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print the figures (a JSON object with ``--json``)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--hand", default="adroit", help="manyhands hand (default adroit, the baseline's hand)")
    parser.add_argument("--object", default="tomato_soup_can", help="relocated object")
    parser.add_argument("--steps", type=int, default=250, help="steps per chunk (one relocate episode)")
    parser.add_argument("--chunks", type=int, default=16, help="chunks (distinct episodes) per round")
    parser.add_argument("--rounds", type=int, default=5, help="rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args(argv)

    cpu = pin_to_one_core()
    ours = gym.make("manyhands/Relocate-v0", hand=args.hand, object=args.object)
    baseline = make_baseline()
    n_substeps = ours.unwrapped.n_substeps
    frame_skip = baseline.unwrapped.frame_skip
    if n_substeps != frame_skip:
        print(f"frame skips differ: manyhands {n_substeps}, baseline {frame_skip}", file=sys.stderr)
        return 1

    rng = np.random.default_rng(args.seed)
    envs = {"manyhands": ours, "gymnasium_robotics": baseline}
    actions = {
        name: rng.uniform(-1.0, 1.0, (args.chunks, args.steps) + env.action_space.shape).astype(np.float32)
        for name, env in envs.items()
    }
    for name, env in envs.items():
        run_chunk(env, actions[name][0], args.seed)  # warm-up
    rates: dict[str, list[float]] = {name: [] for name in envs}
    wall_rates: dict[str, list[float]] = {name: [] for name in envs}
    n = args.chunks * args.steps
    for _ in range(args.rounds):
        cpu_s = dict.fromkeys(envs, 0.0)
        wall_s = dict.fromkeys(envs, 0.0)
        for k in range(args.chunks):
            for name, env in envs.items():
                c, w = run_chunk(env, actions[name][k], args.seed + k)
                cpu_s[name] += c
                wall_s[name] += w
        for name in envs:
            rates[name].append(n / cpu_s[name])
            wall_rates[name].append(n / wall_s[name])

    ours_rate = statistics.median(rates["manyhands"])
    base_rate = statistics.median(rates["gymnasium_robotics"])
    ratio = statistics.median(o / b for o, b in zip(rates["manyhands"], rates["gymnasium_robotics"]))
    wall_ratio = statistics.median(o / b for o, b in zip(wall_rates["manyhands"], wall_rates["gymnasium_robotics"]))
    result = {
        "manyhands_steps_per_s": round(ours_rate, 1),
        "gymnasium_robotics_steps_per_s": round(base_rate, 1),
        "ratio_vs_gymnasium_robotics": round(ratio, 3),
        "clock": "process CPU time",
        "manyhands_wall_steps_per_s": round(statistics.median(wall_rates["manyhands"]), 1),
        "gymnasium_robotics_wall_steps_per_s": round(statistics.median(wall_rates["gymnasium_robotics"]), 1),
        "wall_ratio_vs_gymnasium_robotics": round(wall_ratio, 3),
        "manyhands_env": f"manyhands/Relocate-v0 (hand={args.hand}, object={args.object})",
        "gymnasium_robotics_env": BASELINE_ID,
        "frame_skip": frame_skip,
        "manyhands_timestep": ours.unwrapped.model.opt.timestep,
        "gymnasium_robotics_timestep": baseline.unwrapped.model.opt.timestep,
        "steps_per_round": args.chunks * args.steps,
        "rounds": args.rounds,
        "manyhands_rounds": [round(r, 1) for r in rates["manyhands"]],
        "gymnasium_robotics_rounds": [round(r, 1) for r in rates["gymnasium_robotics"]],
        "mujoco": mujoco.__version__,
        "gymnasium": gym.__version__,
        "cpu_pinned": cpu,
        "machine": platform.machine(),
        "processor": platform.processor() or platform.machine(),
    }
    ours.close()
    baseline.close()
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(
            f"manyhands {ours_rate:.0f} steps/s, {BASELINE_ID} {base_rate:.0f} steps/s, "
            f"ratio {ratio:.2f} (frame skip {frame_skip}, one core)"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
