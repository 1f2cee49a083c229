"""The training loop shared by every algorithm: sample, update, log, checkpoint, resume.

A run directory holds

* ``config.json`` -- the :class:`TrainConfig` (enough to rebuild env, policy and algorithm);
* ``progress.csv`` -- one row per iteration (``ROW_KEYS``): return, success rate,
  seconds per phase (sampling, policy update, value fit), env steps per second;
* ``tb/`` -- the same numbers for TensorBoard (``charts/``, ``losses/``, ``timings/``);
* ``checkpoint/`` -- ``policy.pt``, ``value.pt``, ``value_optim.pt`` (torch
  ``state_dict`` files, loaded with ``weights_only=True``) and ``state.json``.

Checkpoints are written every ``checkpoint_every`` iterations and at the end, by
writing a new folder and renaming it over the old one, so a killed run always
finds a complete checkpoint. ``resume=True`` continues after it and drops the CSV
rows of iterations it will redo: at most ``checkpoint_every`` iterations are lost.
Since the rollouts of iteration k depend only on (seed, k) and the value fit's
minibatch order likewise, a resumed run computes the same numbers as one that
was never interrupted.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from manyhands.errors import UserError
from manyhands.learn.bc import BCArgs, behaviour_clone
from manyhands.learn.dapg import DAPG, DAPGArgs
from manyhands.learn.demos import Demos, check_spaces, load_demos
from manyhands.learn.envs import EnvSpec
from manyhands.learn.npg import NPG, NPGArgs
from manyhands.learn.policies import GaussianMLPPolicy, ValueMLP, policy_arrays
from manyhands.learn.sampler import Trajectory, make_sampler
from manyhands.learn.trpo import TRPO, TRPOArgs

ALGOS = ("dapg", "trpo", "npg", "bc")
_ARGS_CLASS = {"dapg": DAPGArgs, "trpo": TRPOArgs, "npg": NPGArgs, "bc": NPGArgs}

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


@dataclass
class TrainConfig:
    """One training run."""

    algo: str
    """dapg | trpo | npg | bc"""
    env: EnvSpec
    """the environment"""
    out: Path
    """run directory"""
    demos: str | None = None
    """demonstrations (Minari id, .npz or .h5); required by dapg and bc"""
    num_demos: int | None = None
    """use only the first N demo episodes (None: all)"""
    seed: int = 0
    """seed of the network initialisation, rollouts and value fit"""
    iterations: int = 100
    """policy updates"""
    trajectories_per_iter: int = 200
    """episodes sampled per update (mjrl: 200)"""
    workers: int | None = None
    """rollout workers (None: one per CPU core)"""
    backend: str = "local"
    """local (process pool) | ray"""
    address: str | None = None
    """Ray cluster address (ray backend only; None starts a local instance)"""
    checkpoint_every: int = 5
    """iterations between checkpoints"""
    bc: BCArgs = field(default_factory=BCArgs)
    """behaviour-cloning warm start (dapg, bc)"""
    algo_args: NPGArgs = field(default_factory=NPGArgs)
    """NPGArgs / TRPOArgs / DAPGArgs of the algorithm"""
    hidden: tuple[int, ...] = (32, 32)
    """hidden sizes of the policy and the value MLPs"""
    label: str = ""
    """free-form condition name for reports (ablations set it)"""

    def __post_init__(self) -> None:
        if self.algo not in ALGOS:
            raise UserError(f"unknown algorithm {self.algo!r}: choose from {', '.join(ALGOS)}")
        if self.algo in ("dapg", "bc") and not self.demos:
            raise UserError(f"{self.algo} needs demonstrations (--demos)")
        if self.iterations < 0 or self.trajectories_per_iter < 1 or self.checkpoint_every < 1:
            raise UserError("iterations >= 0, trajectories_per_iter >= 1 and checkpoint_every >= 1 are required")
        if not isinstance(self.algo_args, _ARGS_CLASS[self.algo]):
            raise UserError(
                f"{self.algo} takes {_ARGS_CLASS[self.algo].__name__}, got {type(self.algo_args).__name__}")
        self.out = Path(self.out)

    @property
    def task(self) -> str:
        """Task name for reports: the env's name, plus the object when there is one."""
        name = self.env.env_id.split("/")[-1].rsplit("-v", 1)[0]
        obj = self.env.kwargs.get("object")
        return f"{name}-{obj}" if obj else name

    @property
    def hand(self) -> str:
        """Hand name for reports (``-`` for envs without one)."""
        return str(self.env.kwargs.get("hand", "-"))

    @property
    def run_name(self) -> str:
        """CleanRL-style run name: env, algorithm, seed."""
        return f"{self.task}__{self.hand}__{self.algo}__{self.seed}"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {
            "algo": self.algo, "env": self.env.to_dict(), "out": str(self.out), "demos": self.demos,
            "num_demos": self.num_demos, "seed": self.seed, "iterations": self.iterations,
            "trajectories_per_iter": self.trajectories_per_iter, "workers": self.workers,
            "backend": self.backend, "address": self.address, "checkpoint_every": self.checkpoint_every,
            "bc": asdict(self.bc), "algo_args": asdict(self.algo_args), "hidden": list(self.hidden),
            "label": self.label, "task": self.task, "hand": self.hand, "run_name": self.run_name,
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`."""
        algo = data["algo"]
        return cls(
            algo=algo, env=EnvSpec.from_dict(data["env"]), out=Path(data["out"]), demos=data.get("demos"),
            num_demos=data.get("num_demos"), seed=int(data["seed"]), iterations=int(data["iterations"]),
            trajectories_per_iter=int(data["trajectories_per_iter"]), workers=data.get("workers"),
            backend=data.get("backend", "local"), address=data.get("address"),
            checkpoint_every=int(data.get("checkpoint_every", 5)), bc=BCArgs(**data.get("bc", {})),
            algo_args=_ARGS_CLASS[algo](**data.get("algo_args", {})), hidden=tuple(data.get("hidden", (32, 32))),
            label=data.get("label", ""),
        )


def load_config(run_dir: Path) -> TrainConfig:
    """The config of a run directory."""
    path = Path(run_dir) / "config.json"
    if not path.exists():
        raise FileNotFoundError(f"{run_dir}: no config.json (not a training run directory)")
    config = TrainConfig.from_dict(json.loads(path.read_text()))
    config.out = Path(run_dir)
    return config


def build_networks(config: TrainConfig, obs_dim: int, act_dim: int) -> tuple[GaussianMLPPolicy, ValueMLP]:
    """Fresh policy and value networks, initialised from the run's seed."""
    torch.manual_seed(config.seed)
    return GaussianMLPPolicy(obs_dim, act_dim, config.hidden), ValueMLP(obs_dim, config.hidden)


def load_policy(run_dir: Path) -> tuple[TrainConfig, GaussianMLPPolicy]:
    """The policy of a run's last checkpoint."""
    config = load_config(run_dir)
    ckpt = _checkpoint_dir(Path(run_dir))
    if ckpt is None:
        raise FileNotFoundError(f"{run_dir}: no checkpoint")
    state = torch.load(ckpt / "policy.pt", weights_only=True)
    obs_dim, act_dim = state["normalizer.mean"].shape[0], state["log_std"].shape[0]
    policy, _ = build_networks(config, obs_dim, act_dim)
    policy.load_state_dict(state)
    return config, policy


# ---- checkpoints ------------------------------------------------------------
def _checkpoint_dir(run_dir: Path) -> Path | None:
    """The complete checkpoint of a run (the previous one if a swap was interrupted)."""
    for name in ("checkpoint", "checkpoint.old"):
        if (run_dir / name / "state.json").exists():
            return run_dir / name
    return None


def save_checkpoint(run_dir: Path, algo: NPG, state: dict[str, Any]) -> None:
    """Write a checkpoint atomically: new folder, then swap (the old one survives a crash mid-write)."""
    tmp, final, old = run_dir / "checkpoint.tmp", run_dir / "checkpoint", run_dir / "checkpoint.old"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    torch.save(algo.policy.state_dict(), tmp / "policy.pt")
    torch.save(algo.value.state_dict(), tmp / "value.pt")
    torch.save(algo.value_optimizer.state_dict(), tmp / "value_optim.pt")
    (tmp / "state.json").write_text(json.dumps(state, indent=1))
    if final.exists():
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)


def load_checkpoint(run_dir: Path, algo: NPG) -> dict[str, Any]:
    """Restore networks and optimizer from the run's checkpoint; returns its state.json."""
    ckpt = _checkpoint_dir(run_dir)
    if ckpt is None:
        raise FileNotFoundError(f"{run_dir}: nothing to resume (no checkpoint)")
    algo.policy.load_state_dict(torch.load(ckpt / "policy.pt", weights_only=True))
    algo.value.load_state_dict(torch.load(ckpt / "value.pt", weights_only=True))
    algo.value_optimizer.load_state_dict(torch.load(ckpt / "value_optim.pt", weights_only=True))
    return json.loads((ckpt / "state.json").read_text())


# ---- logging ----------------------------------------------------------------
class _Logger:
    """CSV rows plus TensorBoard scalars (TensorBoard skipped with a note if it is not installed)."""

    def __init__(self, run_dir: Path, first_iteration: int) -> None:
        self.path = run_dir / "progress.csv"
        kept: list[dict[str, str]] = []
        if self.path.exists():
            # Drop rows of iterations that will be redone (logged after the checkpoint we resume from).
            with self.path.open() as f:
                kept = [row for row in csv.DictReader(f) if int(row["iteration"]) < first_iteration]
        with self.path.open("w", newline="") as f:
            writer = csv.DictWriter(f, ROW_KEYS)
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
               demos: Demos | None) -> NPG:
    """The algorithm object of the config."""
    if config.algo == "dapg":
        assert demos is not None
        return DAPG(policy, value, config.algo_args, horizon, demos.obs, demos.actions, config.seed)
    if config.algo == "trpo":
        return TRPO(policy, value, config.algo_args, horizon, config.seed)
    return NPG(policy, value, config.algo_args, horizon, config.seed)  # npg; bc only uses its value fit


def train(config: TrainConfig, resume: bool = False, progress: bool = True, torch_threads: int = 1) -> dict[str, Any]:
    """Run (or resume) training; returns the final state.json contents."""
    # One thread: 32x32 networks gain nothing from more, and on a busy machine torch's
    # spinning worker threads made an update 4-8x slower (measured on 2 shared cores).
    torch.set_num_threads(torch_threads)
    run_dir = config.out
    run_dir.mkdir(parents=True, exist_ok=True)
    if resume:
        saved = load_config(run_dir)
        if saved.algo != config.algo or saved.env != config.env or saved.seed != config.seed:
            raise UserError(f"{run_dir}: --resume with a different algorithm, env or seed than the run's")
        saved.iterations = config.iterations  # resuming may extend a run
        config = saved
    elif _checkpoint_dir(run_dir) is not None:
        raise UserError(f"{run_dir} already holds a run: pass --resume or choose another --out")
    (run_dir / "config.json").write_text(json.dumps(config.to_dict(), indent=1))

    env = config.env.make()
    obs_dim = int(np.prod(env.observation_space.shape))
    act_dim = int(np.prod(env.action_space.shape))
    horizon = config.env.horizon()
    demos = None
    if config.demos:
        demos = load_demos(config.demos, config.num_demos)
        check_spaces(demos, env.observation_space, env.action_space)
    env.close()

    policy, value = build_networks(config, obs_dim, act_dim)
    algo = _make_algo(config, policy, value, horizon, demos)
    state: dict[str, Any] = {"next_iteration": 0, "env_steps": 0, "wall_time": 0.0, "bc_losses": []}
    if resume and _checkpoint_dir(run_dir) is not None:
        state = load_checkpoint(run_dir, algo)
    elif demos is not None:
        # Normalize with the demos' statistics, then warm-start the mean by behaviour cloning.
        policy.normalizer.fit(demos.obs)
        value.normalizer.fit(demos.obs)
        state["bc_losses"] = behaviour_clone(policy, demos.obs, demos.actions, config.bc, config.seed)

    iterations = 1 if config.algo == "bc" else config.iterations
    logger = _Logger(run_dir, state["next_iteration"])
    sampler = make_sampler(config.env, config.backend, config.workers, config.address)
    start_wall = time.perf_counter() - state["wall_time"]
    bar = tqdm(range(state["next_iteration"], iterations), desc=config.run_name, disable=not progress,
               initial=state["next_iteration"], total=iterations)
    try:
        for it in bar:
            t0 = time.perf_counter()
            paths = sampler.sample(policy_arrays(policy), config.trajectories_per_iter, config.seed, it)
            t1 = time.perf_counter()
            if not bool(policy.normalizer.fitted):
                # RL without demos: normalize with the first batch (the policy is near zero-mean then anyway).
                batch_obs = np.concatenate([p.obs for p in paths])
                policy.normalizer.fit(batch_obs)
                value.normalizer.fit(batch_obs)
            stats: dict[str, float] = {}
            if config.algo != "bc":
                batch = algo.build_batch(paths, it)
                stats = algo.update_policy(batch)
                if batch.extra_weights is not None:
                    stats["demo_weight"] = float(batch.extra_weights[0]) if len(batch.extra_weights) else 0.0
            t2 = time.perf_counter()
            stats["value_mse"] = algo.fit_value(paths, it)
            t3 = time.perf_counter()
            steps = sum(p.length for p in paths)
            state["env_steps"] += steps
            row = {"iteration": it, "env_steps": state["env_steps"], **path_stats(paths),
                   "time_sampling": t1 - t0, "time_policy_update": t2 - t1, "time_value_fit": t3 - t2,
                   "time_iteration": t3 - t0, "steps_per_second": steps / max(t1 - t0, 1e-9),
                   "log_std_mean": float(policy.log_std.detach().mean()), "wall_time": t3 - start_wall, **stats}
            logger.log(row)
            bar.set_postfix(ret=f"{row['mean_return']:.1f}", success=f"{row['success_rate']:.2f}")
            state["next_iteration"], state["wall_time"] = it + 1, t3 - start_wall
            if (it + 1) % config.checkpoint_every == 0 or it + 1 == iterations:
                save_checkpoint(run_dir, algo, state)
        if _checkpoint_dir(run_dir) is None:  # zero iterations (e.g. BC warm start only)
            save_checkpoint(run_dir, algo, state)
    finally:
        sampler.close()
        logger.close()
    return state
