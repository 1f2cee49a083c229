"""Rollout throughput of ``manyhands.learn.sampler`` with 1 and 2 workers, and the memory it takes.

For each worker count the sampler is started and warmed up (processes spawned,
envs built, one small batch), then ``--trajectories`` episodes of a random
Gaussian policy (the size DAPG trains) are timed: env steps per second over the
whole batch, policy evaluation and inter-process transfer included. The peak
resident memory of this process plus all its children is polled every 50 ms
(Linux ``/proc``). ``--train N`` instead runs N iterations of TRPO training with
2 workers (sampling + update + value fit) and reports its peak memory.

Usage::

    python benchmarks/sampler_throughput.py --json
    python benchmarks/sampler_throughput.py --workers 1 2 --trajectories 20 --hand adroit
    python benchmarks/sampler_throughput.py --train 2 --trajectories 20
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import tempfile
import threading
import time
from pathlib import Path
from typing import Self

import numpy as np

# Only torch-free modules at the top: spawned workers re-import this script.
from manyhands.learn.envs import EnvSpec
from manyhands.learn.sampler import LocalSampler


def _tree_rss_bytes(root: int) -> int:
    """Resident memory of ``root`` and all its descendants (Linux /proc)."""
    children: dict[int, list[int]] = {}
    rss: dict[int, int] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/statm") as f:
                rss[int(entry)] = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    total, stack = 0, [root]
    while stack:
        pid = stack.pop()
        total += rss.get(pid, 0)
        stack.extend(children.get(pid, []))
    return total


class PeakMemory:
    """Polls the process tree's resident memory in a background thread; ``peak`` in bytes."""

    def __init__(self, interval: float = 0.05) -> None:
        self.peak, self.interval = 0, interval
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            self.peak = max(self.peak, _tree_rss_bytes(os.getpid()))
            time.sleep(self.interval)

    def __enter__(self) -> Self:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


def bench_sampler(spec: EnvSpec, workers: int, trajectories: int) -> dict[str, float]:
    """Steps per second of one sampler (after a warm-up batch) and the peak memory meanwhile."""
    import torch

    from manyhands.learn.policies import GaussianMLPPolicy, policy_arrays

    env = spec.make()
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    env.close()
    torch.manual_seed(0)
    arrays = policy_arrays(GaussianMLPPolicy(obs_dim, act_dim))
    with PeakMemory() as mem:
        sampler = LocalSampler(spec, workers)
        try:
            sampler.sample(arrays, workers, seed=0, iteration=0)  # spawn + build the envs
            start = time.perf_counter()
            paths = sampler.sample(arrays, trajectories, seed=0, iteration=1)
            seconds = time.perf_counter() - start
        finally:
            sampler.close()
    steps = sum(p.length for p in paths)
    return {"workers": workers, "trajectories": trajectories, "env_steps": steps, "seconds": round(seconds, 3),
            "steps_per_second": round(steps / seconds, 1), "peak_rss_mb": round(mem.peak / 2**20, 1)}


def bench_training(spec: EnvSpec, iterations: int, trajectories: int) -> dict[str, float]:
    """Peak memory and time of a short 2-worker TRPO training run."""
    from manyhands.learn.runner import TrainConfig, train
    from manyhands.learn.trpo import TRPOArgs

    with tempfile.TemporaryDirectory() as tmp, PeakMemory() as mem:
        start = time.perf_counter()
        config = TrainConfig("trpo", spec, Path(tmp) / "run", iterations=iterations,
                             trajectories_per_iter=trajectories, workers=2, algo_args=TRPOArgs())
        state = train(config, progress=False)
        seconds = time.perf_counter() - start
        with open(Path(tmp) / "run" / "progress.csv") as f:
            rows = list(csv.DictReader(f))
    phases = {key: round(float(np.mean([float(r[key]) for r in rows])), 2)
              for key in ("time_sampling", "time_policy_update", "time_value_fit", "steps_per_second")}
    return {**{f"mean_{k}": v for k, v in phases.items()},"train_iterations": iterations, "trajectories_per_iter": trajectories, "workers": 2,
            "env_steps": state["env_steps"], "seconds": round(seconds, 2), "peak_rss_mb": round(mem.peak / 2**20, 1)}


def main() -> None:
    """Parse arguments, run, print."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="manyhands/Relocate-v0")
    parser.add_argument("--hand", default="adroit")
    parser.add_argument("--object", default="tomato_soup_can")
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--trajectories", type=int, default=16)
    parser.add_argument("--max-episode-steps", type=int, default=None)
    parser.add_argument("--train", type=int, default=0, help="instead: N iterations of 2-worker TRPO training")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    kwargs = {"hand": args.hand, "object": args.object} if args.env == "manyhands/Relocate-v0" else {}
    if args.env.startswith("manyhands/") and args.env != "manyhands/Relocate-v0":
        kwargs = {"hand": args.hand}
    spec = EnvSpec(args.env, kwargs, args.max_episode_steps)
    if args.train:
        results = [bench_training(spec, args.train, args.trajectories)]
    else:
        results = [bench_sampler(spec, w, args.trajectories) for w in args.workers]
    meta = {"env": args.env, **kwargs, "cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2)}
    if args.json:
        print(json.dumps({"meta": meta, "results": results}))
        return
    print(meta)
    for r in results:
        print("  ".join(f"{k}={v}" for k, v in r.items()))
    if len(results) > 1 and "steps_per_second" in results[0]:
        print(f"speed-up {results[-1]['workers']} vs {results[0]['workers']} workers: "
              f"{results[-1]['steps_per_second'] / results[0]['steps_per_second']:.2f}x")


if __name__ == "__main__":
    np.set_printoptions(precision=3)
    main()
