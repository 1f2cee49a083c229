"""``env.step`` of each manyhands task against only the MuJoCo substeps it runs, step by step.

For every task (Relocate, Flip mug, Open door) with one hand (Adroit by default) the
raw env (what the sampler steps: no Gymnasium wrappers) takes ``--steps`` actions,
Gaussian with std 0.3 (about a policy's exploration noise) from a fixed seed, resetting
every ``--episode`` steps. Each step is timed twice in the same process: the env's
``step`` (action decoding, ``mj_step(model, data, n_substeps)``, the kinematics
refresh, observation, reward, info), then, on a second ``MjData`` set to the state the
step started from and the controls the env applied, ``mj_step(model, data2, n_substeps)``
alone. The two results must agree exactly (checked: the replay's qpos); the figures
are medians over steps of wall-clock (``perf_counter``) and CPU (``process_time``)
time, their ratio and the median per-step difference (the env's own work).

``--batch N`` (default 10, ``TrainConfig.envs_per_worker``) times the same for N envs
stepped together as the sampler steps them (:func:`manyhands.sim.env.step_batch`), against
the N envs' substeps alone, back to back on N replay ``MjData``; figures per env step.

Usage::

    python benchmarks/env_step.py --json
    python benchmarks/env_step.py --hand allegro --steps 1000
"""

from __future__ import annotations

import os

# One BLAS thread (set before numpy loads), as in the rollout workers.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import statistics
import time

import gymnasium as gym
import mujoco
import numpy as np

import manyhands  # noqa: F401  (registers the ids)

TASKS = ("manyhands/Relocate-v0", "manyhands/FlipMug-v0", "manyhands/OpenDoor-v0")
_STATE = mujoco.mjtState.mjSTATE_INTEGRATION


def time_task(env_id: str, hand: str, steps: int, episode: int, seed: int) -> dict[str, float]:
    """Per-step medians of env.step and of its mj_step substeps alone, for one task."""
    env = gym.make(env_id, hand=hand).unwrapped
    m, d = env.model, env.data
    replay = mujoco.MjData(m)
    start = np.empty(mujoco.mj_stateSize(m, _STATE))
    rng = np.random.default_rng(seed)
    actions = np.clip(0.3 * rng.standard_normal((steps, env.action_space.shape[0])), -1.0, 1.0).astype(np.float32)
    wall_env, wall_phys, cpu_env, cpu_phys, mismatches = [], [], [], [], 0
    for k in range(steps):
        if k % episode == 0:
            env.reset(seed=seed + k)
        mujoco.mj_getState(m, d, start, _STATE)
        c0, t0 = time.process_time(), time.perf_counter()
        env.step(actions[k])
        t1, c1 = time.perf_counter(), time.process_time()
        mujoco.mj_setState(m, replay, start, _STATE)
        replay.ctrl[:] = d.ctrl
        c2, t2 = time.process_time(), time.perf_counter()
        mujoco.mj_step(m, replay, env.n_substeps)
        t3, c3 = time.perf_counter(), time.process_time()
        wall_env.append(t1 - t0)
        wall_phys.append(t3 - t2)
        cpu_env.append(c1 - c0)
        cpu_phys.append(c3 - c2)
        mismatches += not np.array_equal(replay.qpos, d.qpos)  # an unstable step resets the env: rare
    env.close()
    return _row(env_id, hand, steps, env.n_substeps, wall_env, wall_phys, cpu_env, cpu_phys, mismatches)


def time_batch(env_id: str, hand: str, steps: int, episode: int, seed: int, n: int) -> dict[str, float]:
    """Per-env-step medians of step_batch over ``n`` envs and of their mj_step substeps alone, for one task."""
    from manyhands.sim.env import step_batch

    envs = [gym.make(env_id, hand=hand).unwrapped for _ in range(n)]
    m = [e.model for e in envs]
    replays = [mujoco.MjData(model) for model in m]
    starts = [np.empty(mujoco.mj_stateSize(model, _STATE)) for model in m]
    rng = np.random.default_rng(seed)
    actions = np.clip(0.3 * rng.standard_normal((steps, n, envs[0].action_space.shape[0])), -1.0, 1.0)
    actions = actions.astype(np.float32)
    wall_env, wall_phys, cpu_env, cpu_phys, mismatches = [], [], [], [], 0
    for k in range(steps):
        if k % episode == 0:
            for j, e in enumerate(envs):
                e.reset(seed=seed + k + j)
        for e, model, start in zip(envs, m, starts):
            mujoco.mj_getState(model, e.data, start, _STATE)
        c0, t0 = time.process_time(), time.perf_counter()
        step_batch(envs, actions[k])
        t1, c1 = time.perf_counter(), time.process_time()
        for e, model, replay, start in zip(envs, m, replays, starts):
            mujoco.mj_setState(model, replay, start, _STATE)
            replay.ctrl[:] = e.data.ctrl
        c2, t2 = time.process_time(), time.perf_counter()
        for e, model, replay in zip(envs, m, replays):
            mujoco.mj_step(model, replay, e.n_substeps)
        t3, c3 = time.perf_counter(), time.process_time()
        wall_env.append((t1 - t0) / n)
        wall_phys.append((t3 - t2) / n)
        cpu_env.append((c1 - c0) / n)
        cpu_phys.append((c3 - c2) / n)
        mismatches += sum(not np.array_equal(r.qpos, e.data.qpos) for r, e in zip(replays, envs))
    for e in envs:
        e.close()
    return _row(env_id, hand, steps, envs[0].n_substeps, wall_env, wall_phys, cpu_env, cpu_phys, mismatches) | {
        "batch": n}


def _row(env_id, hand, steps, n_substeps, wall_env, wall_phys, cpu_env, cpu_phys, mismatches) -> dict[str, float]:
    def us(x: list[float]) -> float:
        return round(1e6 * statistics.median(x), 1)

    return {
        "env": env_id, "hand": hand, "steps": steps, "n_substeps": n_substeps,
        "env_step_us": us(wall_env), "mj_step_us": us(wall_phys),
        "env_own_work_us": us([a - b for a, b in zip(wall_env, wall_phys)]),
        "ratio": round(statistics.median(wall_env) / statistics.median(wall_phys), 3),
        "env_step_cpu_us": us(cpu_env), "mj_step_cpu_us": us(cpu_phys),
        "cpu_ratio": round(statistics.median(cpu_env) / statistics.median(cpu_phys), 3),
        "replay_mismatches": mismatches,
    }


def main() -> None:
    """Parse arguments, time every task, print."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--hand", default="adroit")
    parser.add_argument("--steps", type=int, default=2000, help="timed steps per task")
    parser.add_argument("--episode", type=int, default=250, help="steps between resets")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--batch", type=int, default=10, help="envs stepped together (0: skip this part)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if args.steps < 1 or args.episode < 1 or args.batch < 0:
        parser.error("--steps and --episode must be >= 1, --batch >= 0")
    rows = [time_task(env_id, args.hand, args.steps, args.episode, args.seed) for env_id in TASKS]
    if args.batch:
        rows += [time_batch(env_id, args.hand, max(args.steps // args.batch, 1), args.episode, args.seed, args.batch)
                 for env_id in TASKS]
    meta = {"mujoco": mujoco.__version__, "numpy": np.__version__, "python": platform.python_version(),
            "cpus": os.cpu_count(), "load_avg_1min": round(os.getloadavg()[0], 2)}
    if args.json:
        print(json.dumps({"meta": meta, "tasks": rows}))
        return
    print(meta)
    for r in rows:
        print("  ".join(f"{k}={v}" for k, v in r.items()))


if __name__ == "__main__":
    main()
