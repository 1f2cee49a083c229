"""The training loop shared by every algorithm: sample, update, log, checkpoint, resume.

A run directory holds

* ``config.json`` -- the :class:`~manyhands.learn.config.TrainConfig` (enough to
  rebuild env, policy and algorithm; checked field by field when read);
* ``progress.csv`` -- one row per iteration (``ROW_KEYS``): return, success rate,
  seconds per phase (sampling, policy update, value fit), env steps per second;
  the value fit of iteration k runs on the main process while the workers sample
  iteration k+1 (it does not change the policy they sample with), so row k is
  written then, and ``time_sampling`` of k+1 includes whatever of that fit outlasted
  the sampling;
* ``tb/`` -- the same numbers for TensorBoard (``charts/``, ``losses/``, ``timings/``);
* ``checkpoint/`` and ``checkpoint.prev/`` -- the newest and the previous good
  checkpoint (networks, value optimizer, ``state.json``, ``manifest.json``); see
  :mod:`manyhands.learn.checkpoint` for how they are written and verified.

Checkpoints are written every ``checkpoint_every`` iterations and at the end, so a
killed run always finds a complete one. ``resume=True`` continues after the newest
that verifies (falling back to the previous one with a warning) and drops the CSV
rows of iterations it will redo. Since the rollouts of iteration k depend only on
(seed, k) and the value fit's minibatch order likewise, a resumed run computes the
same numbers as one that was never interrupted. Resuming with a config whose
fields outside :data:`~manyhands.learn.config.RESUMABLE` differ from the run's is
refused.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from manyhands.errors import UserError
from manyhands.files import atomic_output, output_dir
from manyhands.learn.bc import behaviour_clone
from manyhands.learn.checkpoint import (
    CheckpointError,
    check_fits,
    has_checkpoint,
    load_checkpoint,
    load_first_good,
    save_checkpoint,
)
from manyhands.learn.config import ALGOS, ARGS_CLASS, RESUMABLE, TrainConfig, load_config
from manyhands.learn.dapg import DAPG
from manyhands.learn.demos import Demos, check_spaces, load_demos
from manyhands.learn.npg import NPG
from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP, policy_arrays
from manyhands.learn.sampler import Trajectory, make_sampler
from manyhands.learn.trpo import TRPO
from manyhands.learn.value_fit import ValueFit

__all__ = ["ALGOS", "ARGS_CLASS", "ROW_KEYS", "TrainConfig", "build_networks", "load_config", "load_policy",
           "path_stats", "save_checkpoint", "train"]

ROW_KEYS = (
    "iteration", "env_steps", "mean_return", "std_return", "min_return", "max_return", "success_rate",
    "mean_length", "time_sampling", "time_policy_update", "time_value_fit", "time_iteration",
    "steps_per_second", "kl", "step_alpha", "surrogate_gain", "grad_norm", "line_search_steps", "accepted",
    "demo_weight", "value_mse", "log_std_mean", "wall_time",
)
# The TensorBoard namespace of each logged number (CleanRL's convention).
_TB_GROUP = {"mean_return": "charts", "success_rate": "charts", "std_return": "charts", "mean_length": "charts",
             "steps_per_second": "charts", "kl": "losses", "step_alpha": "losses", "surrogate_gain": "losses",
             "demo_weight": "losses", "value_mse": "losses", "log_std_mean": "losses", "grad_norm": "losses",
             "line_search_steps": "losses", "accepted": "losses"}


def build_networks(config: TrainConfig, obs_dim: int, act_dim: int) -> tuple[GaussianMLPPolicy, ValueMLP]:
    """Fresh policy and value networks, initialised from the run's seed."""
    torch.manual_seed(config.seed)
    value_hidden = config.hidden if config.value_hidden is None else config.value_hidden
    return (GaussianMLPPolicy(obs_dim, act_dim, config.hidden, config.init_log_std, config.bc.transforms),
            ValueMLP(obs_dim, value_hidden, config.algo_args.vf_features))


def load_policy(run_dir: Path) -> tuple[TrainConfig, GaussianMLPPolicy]:
    """The policy of a run's newest good checkpoint (the previous one, with a warning, if that is damaged)."""
    config = load_config(run_dir)
    loaded: list[GaussianMLPPolicy] = []

    def use(contents: dict[str, Any]) -> None:
        state = contents["policy.pt"]
        try:
            obs_dim, act_dim = int(state["normalizer.mean"].shape[0]), int(state["log_std"].shape[0])
        except (KeyError, AttributeError, IndexError, TypeError):
            raise CheckpointError("policy.pt is not a policy's state dict") from None
        policy, _ = build_networks(config, obs_dim, act_dim)
        check_fits(policy, state, "policy.pt")
        policy.load_state_dict(state)
        loaded.append(policy)

    load_first_good(Path(run_dir), ("policy.pt", "state.json"), use, "its policy after {iteration} iterations")
    return config, loaded[0]


# ---- logging ----------------------------------------------------------------
class _Logger:
    """CSV rows plus TensorBoard scalars (TensorBoard skipped with a note if it is not installed)."""

    def __init__(self, run_dir: Path, first_iteration: int) -> None:
        self.path = run_dir / "progress.csv"
        kept: list[dict[str, str]] = []
        if self.path.exists():
            # Drop rows of iterations that will be redone (logged after the checkpoint we resume from).
            with self.path.open(newline="") as f:
                kept = [row for row in csv.DictReader(f)
                        if (row.get("iteration") or "").isdigit() and int(row["iteration"]) < first_iteration]
        # Rewritten under a temporary name: a kill now must not lose the rows kept.
        with atomic_output(self.path) as tmp, tmp.open("w", newline="") as f:
            writer = csv.DictWriter(f, ROW_KEYS, extrasaction="ignore")
            writer.writeheader()
            writer.writerows(kept)
        try:
            from torch.utils.tensorboard import SummaryWriter

            self.tb = SummaryWriter(str(run_dir / "tb"), purge_step=first_iteration)
        except ImportError:
            print("manyhands: tensorboard is not installed; logging to progress.csv only")
            self.tb = None

    def log(self, row: dict[str, float]) -> None:
        """Append a row (flushed at once: a killed run keeps every finished iteration)."""
        with self.path.open("a", newline="") as f:
            csv.DictWriter(f, ROW_KEYS).writerow({k: row.get(k, "") for k in ROW_KEYS})
        if self.tb is not None:
            step = int(row["iteration"])
            for key, value in row.items():
                if key in ("iteration", "wall_time"):
                    continue
                group = _TB_GROUP.get(key, "timings")
                self.tb.add_scalar(f"{group}/{key}", value, step)
            self.tb.flush()

    def close(self) -> None:
        """Flush and close TensorBoard."""
        if self.tb is not None:
            self.tb.close()


def path_stats(paths: list[Trajectory]) -> dict[str, float]:
    """Return and success statistics of a batch of trajectories."""
    returns = np.array([p.total_return for p in paths])
    return {"mean_return": float(returns.mean()), "std_return": float(returns.std()),
            "min_return": float(returns.min()), "max_return": float(returns.max()),
            "success_rate": float(np.mean([p.success for p in paths])),
            "mean_length": float(np.mean([p.length for p in paths]))}


# ---- the loop ---------------------------------------------------------------
def _make_algo(config: TrainConfig, policy: GaussianMLPPolicy, value: ValueMLP, horizon: int,
               demos: Demos | None) -> tuple[NPG | None, ValueFit]:
    """The policy update of the config (None for bc, which only clones) and the value fit."""
    args = config.algo_args
    if config.algo == "dapg":
        assert demos is not None
        algo: NPG | None = DAPG(policy, value, args, horizon, demos.obs, demos.actions, config.seed)
    elif config.algo == "trpo":
        algo = TRPO(policy, value, args, horizon, config.seed)
    elif config.algo == "npg":
        algo = NPG(policy, value, args, horizon, config.seed)
    else:
        return None, ValueFit(value, horizon, args.gamma, args.vf_epochs, args.vf_batch_size, args.vf_lr, config.seed,
                              args.vf_weight_decay)
    return algo, algo.value_fit


@dataclass
class _Pending:
    """An iteration sampled and updated whose value fit, row and checkpoint are still to come."""

    iteration: int
    paths: list[Trajectory]
    row: dict[str, float]


def _resumed_config(config: TrainConfig) -> TrainConfig:
    """The run's saved config, with the fields a resume may change taken from ``config``."""
    saved = load_config(config.out)
    differ = [f.name for f in fields(TrainConfig) if f.name not in (*RESUMABLE, "out")
              and getattr(saved, f.name) != getattr(config, f.name)]
    if differ:
        raise UserError(f"{config.out}: resuming with another {', '.join(differ)} than its config.json")
    return replace(saved, **{f: getattr(config, f) for f in RESUMABLE})


def train(config: TrainConfig, resume: bool = False, progress: bool = True, torch_threads: int = 1) -> dict[str, Any]:
    """Run (or resume) training; returns the final state.json contents."""
    # One thread: 32x32 networks gain nothing from more, and on a busy machine torch's
    # spinning worker threads made updates several times slower (docs/learning/README.md#threads).
    torch.set_num_threads(torch_threads)
    run_dir = Path(config.out)
    if resume:
        config = _resumed_config(config)
    elif has_checkpoint(run_dir):
        raise UserError(f"{run_dir} already holds a run: pass --resume or choose another --out")

    # Env and demos first: bad input is refused before anything is written.
    env = config.env.make()
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    horizon = config.env.horizon()
    demos = None
    if config.demos:
        demos = load_demos(config.demos, config.num_demos)
        check_spaces(demos, env.observation_space, env.action_space)
        raw = env.unwrapped
        if getattr(raw, "fixed_object_pose", False):
            # Demos are recorded observing the object's live pose; this env observes the reset's
            # pose all episode (the real robot's one ICP estimate), so show the demos that too.
            layout = raw.observation_layout
            demos = demos.with_parts_held([layout["object_pos"], layout["object_quat"]])
    env.close()

    policy, value = build_networks(config, obs_dim, act_dim)
    algo, value_fit = _make_algo(config, policy, value, horizon, demos)
    state: dict[str, Any] = {"next_iteration": 0, "env_steps": 0, "wall_time": 0.0, "bc_losses": []}
    iterations = 1 if config.algo == "bc" else config.iterations
    if resume and has_checkpoint(run_dir):
        state = load_checkpoint(run_dir, policy, value_fit)
        if state["next_iteration"] > iterations:
            raise UserError(f"{run_dir}: --iterations {iterations} is fewer than the {state['next_iteration']} "
                            "the run has done")
    elif demos is not None:
        # Normalize with the demos' statistics, then warm-start the mean by behaviour cloning.
        policy.normalizer.fit(demos.obs)
        value.normalizer.fit(demos.obs)
        state["bc_losses"] = behaviour_clone(policy, demos.obs, demos.actions, config.bc, config.seed)
    output_dir(run_dir)
    with atomic_output(run_dir / "config.json") as tmp:
        tmp.write_text(json.dumps(config.to_dict(), indent=1))

    logger = _Logger(run_dir, state["next_iteration"])
    sampler = make_sampler(config.env, config.backend, config.workers, config.address, config.envs_per_worker)
    start_wall = time.perf_counter() - state["wall_time"]
    bar = tqdm(range(state["next_iteration"], iterations), desc=config.run_name, disable=not progress,
               initial=state["next_iteration"], total=iterations)
    pending: list[_Pending] = []  # the iteration whose value fit is still to do (at most one)

    def finish_pending() -> None:
        """Value fit, row and checkpoint of the pending iteration (run while the workers sample the next)."""
        if not pending:
            return
        done = pending.pop()
        t0 = time.perf_counter()
        done.row["value_mse"] = value_fit.fit(done.paths, done.iteration)
        t1 = time.perf_counter()
        it = done.iteration
        done.row.update(time_value_fit=t1 - t0, time_iteration=done.row["time_iteration"] + t1 - t0,
                        wall_time=t1 - start_wall)
        logger.log(done.row)
        bar.set_postfix(ret=f"{done.row['mean_return']:.1f}", success=f"{done.row['success_rate']:.2f}")
        state["next_iteration"], state["wall_time"] = it + 1, t1 - start_wall
        if (it + 1) % config.checkpoint_every == 0 or it + 1 == iterations:
            save_checkpoint(run_dir, policy, value_fit, state)

    try:
        for it in bar:
            t0 = time.perf_counter()
            # The value fit of iteration it-1 does not touch the policy that samples iteration it: it runs
            # meanwhile, on the main process, with the same numbers as if it had run first.
            paths = sampler.sample(policy_arrays(policy), config.trajectories_per_iter, config.seed, it,
                                   while_waiting=finish_pending)
            finish_pending()  # (a sampler that ran it already leaves nothing)
            t1 = time.perf_counter()
            if not bool(policy.normalizer.fitted):
                # RL without demos: normalize with the first batch (the policy is near zero-mean then anyway).
                batch_obs = np.concatenate([p.obs for p in paths])
                policy.normalizer.fit(batch_obs)
                value.normalizer.fit(batch_obs)
            stats: dict[str, float] = {}
            if algo is not None:
                batch = algo.build_batch(paths, it)
                stats = algo.update_policy(batch)
                if batch.extra_weights is not None:
                    stats["demo_weight"] = float(batch.extra_weights[0]) if len(batch.extra_weights) else 0.0
            t2 = time.perf_counter()
            steps = sum(p.length for p in paths)
            state["env_steps"] += steps
            row = {"iteration": it, "env_steps": state["env_steps"], **path_stats(paths),
                   "time_sampling": t1 - t0, "time_policy_update": t2 - t1, "time_iteration": t2 - t0,
                   "steps_per_second": steps / max(t1 - t0, 1e-9),
                   "log_std_mean": float(policy.log_std.detach().mean()), **stats}
            pending.append(_Pending(it, paths, row))
        finish_pending()  # the last iteration's: no sampling left to overlap it with
        if not has_checkpoint(run_dir):  # zero iterations (e.g. BC warm start only)
            save_checkpoint(run_dir, policy, value_fit, state)
    finally:
        sampler.close()
        logger.close()
    return state
