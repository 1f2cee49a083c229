"""MuJoCo solver settings of the task scenes: sparse vs dense constraint Jacobians, warm start on or off.

Records one scripted Relocate episode (tomato soup can, the customized hand of
``HandShape.random(1000)``, seed 0) through the teleop driver, then re-steps
every recorded state under each setting and times the control step (all its
substeps). Three runs, each of ``--passes`` passes over the episode; prints one
JSON object with each setting's median and p95 per run and the median over runs,
and each setting's ratio to the default (``PhysicsOptions``, docs/tasks/README.md).

Usage::

    python benchmarks/solver_settings.py --json
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import time

import mujoco
import numpy as np

from manyhands.hand.shape import HandShape
from manyhands.sim.teleop_driver import TeleopDriver
from manyhands.teleop.scripts import make_script
from manyhands.teleop.scripts.base import make_task_env

SETTINGS = {
    "default (sparse, no warm start)": (mujoco.mjtJacobian.mjJAC_SPARSE, False),
    "sparse, warm start": (mujoco.mjtJacobian.mjJAC_SPARSE, True),
    "dense, no warm start": (mujoco.mjtJacobian.mjJAC_DENSE, False),
}


def record_episode(seed: int = 0):
    """The env and the (state, ctrl) of every control step of one scripted Relocate episode."""
    shape = HandShape.random(1000)
    env = make_task_env("relocate", shape, "tomato_soup_can")
    script = make_script("relocate", shape)
    driver = TeleopDriver(env)
    driver.reset(seed=seed)
    script.reset(env, np.random.default_rng(seed))
    steps = []
    for k in range(env.horizon):
        target = script(env, k * env.control_dt)
        driver.step(target.root_target(), target.pose.ravel(), 1.0)
        steps.append((env.get_state().copy(), env.data.ctrl.copy()))
    return env, steps


def time_setting(env, steps, jacobian, warmstart: bool, passes: int) -> np.ndarray:
    """Milliseconds per control step under one setting, every recorded state ``passes`` times."""
    model, data = env.model, env.data
    saved = (model.opt.jacobian, model.opt.disableflags)
    flag = int(mujoco.mjtDisableBit.mjDSBL_WARMSTART)
    model.opt.jacobian = jacobian
    model.opt.disableflags = (model.opt.disableflags & ~flag) | (0 if warmstart else flag)
    times = []
    try:
        for _ in range(passes):
            for state, ctrl in steps:
                env.set_state(state)
                data.ctrl[:] = ctrl
                start = time.perf_counter()
                mujoco.mj_step(model, data, env.n_substeps)
                times.append(time.perf_counter() - start)
    finally:
        model.opt.jacobian, model.opt.disableflags = saved
    return 1e3 * np.asarray(times)


def main() -> None:
    """Run the comparison and print JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--passes", type=int, default=2)
    parser.add_argument("--json", action="store_true", help="print JSON (the only output format)")
    args = parser.parse_args()
    env, steps = record_episode()
    runs: dict[str, list[dict[str, float]]] = {name: [] for name in SETTINGS}
    for _ in range(args.runs):
        for name, (jacobian, warmstart) in SETTINGS.items():  # interleaved: drift hits every setting alike
            ms = time_setting(env, steps, jacobian, warmstart, args.passes)
            runs[name].append({"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95))})
    default = next(iter(SETTINGS))
    summary = {}
    for name, rows in runs.items():
        median = float(np.median([r["median_ms"] for r in rows]))
        p95 = float(np.median([r["p95_ms"] for r in rows]))
        summary[name] = {"runs": rows, "median_ms": median, "p95_ms": p95}
    for name, row in summary.items():
        row["median_vs_default"] = row["median_ms"] / summary[default]["median_ms"]
        row["p95_vs_default"] = row["p95_ms"] / summary[default]["p95_ms"]
    print(json.dumps({"control_steps": len(steps), "substeps": env.n_substeps, "mujoco": mujoco.__version__,
                      "settings": summary}, indent=2))


if __name__ == "__main__":
    main()
