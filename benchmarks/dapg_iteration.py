"""One DAPG iteration on Relocate-Adroit against only the MuJoCo stepping of the same env steps.

Each run times one full iteration as ``manyhands train`` runs it -- sampling
(``--trajectories`` episodes on ``--workers`` spawned processes, ``--envs-per-worker``
envs each), advantages, the policy update with its demo term, and the value fit,
which overlaps the next iteration's sampling as in the runner (so the iteration's
sampling carries the previous value fit) -- and then, on the same worker processes,
the physics-only time of the same env steps: each worker replays the episodes it was
given with ``mj_setState`` to their start and, per step, the recorded ``data.ctrl``
and ``mj_step(model, data, n_substeps)`` (no policy, no Python env, no observation
or reward). The control sequences are recorded first, untimed, by stepping the env
with the sampled actions; the replay's final states are checked against it. The
physics-only total is the largest per-worker replay time (the workers run at once).

Demos are synthetic (``--demos`` episodes x ``--demo-length`` steps of the env's
shapes): the demo term's cost depends only on their count. Runs are iterations 1, 2,
3 ... after a warm-up iteration 0 (spawn, env builds, first value fit).

Usage::

    python benchmarks/dapg_iteration.py --json
    python benchmarks/dapg_iteration.py --trajectories 40 --runs 3 --envs-per-worker 1
"""

from __future__ import annotations

import os

# One BLAS thread in this process and the spawned workers (set before numpy loads).
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import statistics
import time
from typing import Any

import mujoco
import numpy as np

# Only torch-free modules at the top: spawned workers re-import this script.
from manyhands.learn.envs import EnvSpec
from manyhands.learn.sampler import split, worker_envs

_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def worker_pid() -> int:
    """Worker task: its process id, after a pause that makes each idle worker take one such task."""
    time.sleep(0.3)
    return os.getpid()


def cpu_seconds(pids: list[int]) -> dict[int, float]:
    """User + system CPU seconds of each process so far (Linux ``/proc``)."""
    out = {}
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        out[pid] = (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    return out


def physics_chunk(spec: EnvSpec, episodes: list[tuple[int, np.ndarray]]) -> dict[str, Any]:
    """Worker task: record the ctrl of each (reset seed, actions) episode, then time only its MuJoCo stepping."""
    env = worker_envs(spec, 1)[0].unwrapped
    m, d, substeps = env.model, env.data, env.n_substeps
    low, high = env.action_space.low, env.action_space.high
    recorded = []
    for env_seed, actions in episodes:
        env.reset(seed=env_seed)
        start = env.get_state()
        ctrl = np.empty((len(actions), m.nu))
        for t, action in enumerate(actions):
            env.step(np.clip(action, low, high))
            ctrl[t] = d.ctrl
        recorded.append((start, ctrl, d.qpos.copy()))
    steps, worst = 0, 0.0
    begin, begin_cpu = time.perf_counter(), time.process_time()
    for start, ctrl, _ in recorded:
        mujoco.mj_setState(m, d, start, _STATE)
        for row in ctrl:
            d.ctrl[:] = row
            mujoco.mj_step(m, d, substeps)
        steps += len(ctrl)
    seconds, cpu = time.perf_counter() - begin, time.process_time() - begin_cpu
    # The replay must have stepped the same states (checked after the clock, on the last episode).
    worst = float(np.abs(d.qpos - recorded[-1][2]).max()) if recorded else 0.0
    return {"pid": os.getpid(), "seconds": seconds, "cpu_seconds": cpu, "steps": steps, "last_qpos_error": worst}


def synthetic_demos(spec: EnvSpec, episodes: int, length: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Demo arrays of the env's shapes: start observations with small noise, actions uniform in [-0.5, 0.5]."""
    env = spec.make()
    rng = np.random.default_rng(seed)
    starts = np.stack([env.reset(seed=seed + k)[0] for k in range(episodes)])
    env.close()
    obs = np.repeat(starts, length, 0) + 0.02 * rng.standard_normal((episodes * length, starts.shape[1]))
    act = rng.uniform(-0.5, 0.5, (episodes * length, env.action_space.shape[0]))
    return obs.astype(np.float32), act.astype(np.float32)


def median_row(rows: list[dict[str, float]]) -> dict[str, float]:
    """The median of each numeric field over runs."""
    return {k: round(statistics.median(r[k] for r in rows), 3) for k in rows[0] if k != "run"}


def main() -> None:
    """Parse arguments, run, print."""
    import torch

    from manyhands.learn.config import TrainConfig
    from manyhands.learn.dapg import DAPG, DAPGArgs
    from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP, policy_arrays
    from manyhands.learn.sampler import LocalSampler

    default_epw = TrainConfig.__dataclass_fields__["envs_per_worker"].default
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hand", default="adroit")
    parser.add_argument("--object", default="tomato_soup_can")
    parser.add_argument("--trajectories", type=int, default=200, help="per iteration (the 47.9-min run: 200)")
    parser.add_argument("--workers", type=int, default=2, help="rollout processes (the 47.9-min run: 2)")
    parser.add_argument("--envs-per-worker", type=int, default=default_epw)
    parser.add_argument("--fisher-subsample", type=int, default=DAPGArgs.fisher_subsample)
    parser.add_argument("--demos", type=int, default=50, help="synthetic demo episodes")
    parser.add_argument("--demo-length", type=int, default=250)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--no-overlap", action="store_true", help="fit the value function after the update instead")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)  # as train() does

    spec = EnvSpec("manyhands/Relocate-v0", {"hand": args.hand, "object": args.object})
    horizon = spec.horizon()
    demo_obs, demo_act = synthetic_demos(spec, args.demos, args.demo_length, seed=10_000)
    torch.manual_seed(0)
    policy = GaussianMLPPolicy(demo_obs.shape[1], demo_act.shape[1])
    value = ValueMLP(demo_obs.shape[1])
    policy.normalizer.fit(demo_obs)
    value.normalizer.fit(demo_obs)
    algo = DAPG(policy, value, DAPGArgs(fisher_subsample=args.fisher_subsample), horizon, demo_obs, demo_act)
    sampler = LocalSampler(spec, args.workers, args.envs_per_worker)
    pending: list[tuple[list[Any], int]] = []
    vf_seconds = [0.0]

    def fit_pending() -> None:
        if pending:
            paths, it = pending.pop()
            t = time.perf_counter()
            algo.value_fit.fit(paths, it)
            vf_seconds[0] = time.perf_counter() - t

    pids: list[int] = []

    def iteration(it: int) -> tuple[dict[str, float], list[Any]]:
        cpu0 = cpu_seconds(pids)
        t0 = time.perf_counter()
        paths = sampler.sample(policy_arrays(policy), args.trajectories, 0, it,
                               while_waiting=None if args.no_overlap else fit_pending)
        t1 = time.perf_counter()
        cpu1 = cpu_seconds(pids)
        c1 = time.process_time()
        batch = algo.build_batch(paths, it)
        t2 = time.perf_counter()
        algo.update_policy(batch)
        t3 = time.perf_counter()
        serial_cpu = time.process_time() - c1
        pending.append((paths, it))
        vf_overlapped = vf_seconds[0]
        if args.no_overlap:
            fit_pending()
        t4 = time.perf_counter()
        return {"sampling_ms": 1e3 * (t1 - t0), "advantages_ms": 1e3 * (t2 - t1),
                "policy_update_ms": 1e3 * (t3 - t2),
                "value_fit_ms": 1e3 * (vf_seconds[0] if args.no_overlap else vf_overlapped),
                "value_fit_serial_ms": 1e3 * (t4 - t3), "iteration_ms": 1e3 * (t4 - t0),
                "sampling_cpu_s": sum(cpu1[p] - cpu0[p] for p in pids), "update_cpu_s": serial_cpu}, paths

    def demo_term_ms() -> float:
        """What the demo term adds to an update: its log-likelihood forward (x2) and one backward."""
        obs, act = algo.demo_obs, algo.demo_actions
        t = time.perf_counter()
        with torch.no_grad():
            old = policy.log_prob(obs, act)
        (policy.log_prob(obs, act) - old).exp().sum().backward()
        with torch.no_grad():
            policy.log_prob(obs, act)
        policy.zero_grad()
        return 1e3 * (time.perf_counter() - t)

    try:
        iteration(0)  # warm-up: spawn, build envs, the first value fit is then pending
        pids[:] = sorted(set(sampler.run_on_workers(worker_pid, [()] * sampler.workers)))
        rows = []
        for run in range(1, args.runs + 1):
            row, paths = iteration(run)
            row["demo_term_ms"] = demo_term_ms()
            chunks = split(len(paths), sampler.workers, args.envs_per_worker)
            calls = [(spec, [(paths[i].seed, paths[i].actions) for i in chunk]) for chunk in chunks]
            results = sampler.run_on_workers(physics_chunk, calls)
            per_pid: dict[int, float] = {}
            for r in results:
                per_pid[r["pid"]] = per_pid.get(r["pid"], 0.0) + r["seconds"]
            steps = sum(p.length for p in paths)
            row["physics_only_ms"] = 1e3 * max(per_pid.values())
            row["ratio_to_physics"] = row["iteration_ms"] / row["physics_only_ms"]
            row["env_steps"] = steps
            row["env_steps_per_s"] = steps / (row["iteration_ms"] / 1e3)
            row["physics_steps_per_s"] = steps / (row["physics_only_ms"] / 1e3)
            row["replay_qpos_error"] = max(r["last_qpos_error"] for r in results)
            # Load-independent view: CPU seconds per worker, as if each worker had a core of its own
            # (the value fit, on the main process, shares them with the sampling it overlaps).
            physics_cpu = sum(r["cpu_seconds"] for r in results) / len(pids)
            row["physics_cpu_s_per_worker"] = physics_cpu
            row["cpu_ratio_to_physics"] = ((row["sampling_cpu_s"] + row["value_fit_ms"] / 1e3) / len(pids)
                                           + row["update_cpu_s"]) / physics_cpu
            rows.append({"run": run, **{k: round(v, 3) for k, v in row.items()}})
    finally:
        sampler.close()
    meta = {"env": spec.env_id, **spec.kwargs, "trajectories": args.trajectories, "horizon": horizon,
            "workers": args.workers, "envs_per_worker": args.envs_per_worker,
            "fisher_subsample": args.fisher_subsample, "demos": f"{args.demos} x {args.demo_length} synthetic",
            "value_fit": "serial" if args.no_overlap else "overlapped with the next sampling",
            "reduced_size": args.trajectories != 200, "cpus": os.cpu_count(),
            "load_avg_1min": round(os.getloadavg()[0], 2)}
    out = {"meta": meta, "runs": rows, "median": median_row(rows)}
    if args.json:
        print(json.dumps(out))
        return
    print(meta)
    for r in rows + [{"run": "median", **out["median"]}]:
        print("  ".join(f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
