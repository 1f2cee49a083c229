"""Rollouts of a Gaussian policy, in parallel worker processes or on a Ray cluster.

Reproducibility: trajectory i of iteration k in a run with seed s draws its env
reset seed and its action noise from ``SeedSequence([s, stream, k, i])``, so the
rollouts do not depend on how the trajectories are split among workers (1 or 16
local processes, or Ray) -- only on (seed, iteration, index).

Workers never import torch: they get the policy as NumPy arrays
(:func:`manyhands.learn.policies.policy_arrays`) and evaluate its mean with
:func:`numpy_mean_action`. Local workers are *spawned* processes (safe with
threads, MuJoCo and macOS); each builds its env once and keeps it. The Ray
backend (``pip install ray``) runs the same :func:`rollout_chunk` as Ray tasks; on
a cluster every node needs manyhands installed (same version) in its Python.
"""

from __future__ import annotations

import concurrent.futures
import itertools
import multiprocessing
import os
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

from manyhands.errors import UserError
from manyhands.learn.envs import EnvSpec

# Seed streams: training rollouts and evaluation episodes never share noise.
TRAIN_STREAM = 0
EVAL_STREAM = 1


@dataclass
class Trajectory:
    """One episode."""

    obs: np.ndarray
    """(T, obs_dim) float32, the states the actions were taken in"""
    actions: np.ndarray
    """(T, act_dim) float32, the sampled actions (before clipping to the action space)"""
    rewards: np.ndarray
    """(T,) float64"""
    last_obs: np.ndarray
    """(obs_dim,) the state after the last step (for bootstrapping a time-limit cut)"""
    terminated: bool
    """the env ended the episode (not a time limit)"""
    success: bool
    """``info["success"]`` (or ``goal_achieved``) at the last step"""
    seed: int
    """the env reset seed"""

    @property
    def length(self) -> int:
        """Number of steps."""
        return len(self.rewards)

    @property
    def total_return(self) -> float:
        """Undiscounted return."""
        return float(self.rewards.sum())


def numpy_mean_action(arrays: dict[str, np.ndarray], obs: np.ndarray) -> np.ndarray:
    """mu(s) from ``policy_arrays`` (the same function as ``GaussianMLPPolicy.mean``)."""
    x = np.clip((obs - arrays["obs_mean"]) / arrays["obs_std"], -10.0, 10.0)
    n_layers = sum(1 for k in arrays if k.startswith("w"))
    for i in range(n_layers):
        x = x @ arrays[f"w{i}"].T + arrays[f"b{i}"]
        if i < n_layers - 1:
            x = np.tanh(x)
    return x


def trajectory_seed(seed: int, stream: int, iteration: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of one trajectory (independent of the worker that runs it)."""
    return np.random.SeedSequence([seed, stream, iteration, index])


def _success(info: dict[str, Any]) -> bool:
    """Success flag of a step's info (manyhands and gymnasium-robotics: ``success``; old Adroit: ``goal_achieved``)."""
    return bool(info.get("success", info.get("goal_achieved", False)))


def rollout(env: Any, arrays: dict[str, np.ndarray], seq: np.random.SeedSequence, deterministic: bool) -> Trajectory:
    """Run one episode of the policy in ``env`` (to its end or its time limit)."""
    env_seed, noise_seed = (int(s) for s in seq.generate_state(2))
    rng = np.random.default_rng(noise_seed)
    std = np.exp(arrays["log_std"])
    low, high = env.action_space.low, env.action_space.high
    obs, info = env.reset(seed=env_seed)
    observations, actions, rewards = [], [], []
    terminated = truncated = False
    while not (terminated or truncated):
        obs = np.asarray(obs, dtype=np.float64).ravel()
        action = numpy_mean_action(arrays, obs)
        if not deterministic:
            action = action + std * rng.standard_normal(action.shape)
        observations.append(obs)
        actions.append(action)
        obs, reward, terminated, truncated, info = env.step(np.clip(action, low, high).astype(env.action_space.dtype))
        rewards.append(float(reward))
    return Trajectory(
        obs=np.asarray(observations, dtype=np.float32), actions=np.asarray(actions, dtype=np.float32),
        rewards=np.asarray(rewards, dtype=np.float64), last_obs=np.asarray(obs, dtype=np.float32).ravel(),
        terminated=bool(terminated), success=_success(info), seed=env_seed,
    )


# One env per worker process, built on first use and kept (building a hand scene
# costs about as much as a few episodes). Keyed by the spec so one worker can serve
# several specs (the evaluation of an ablation, for instance).
_WORKER_ENVS: dict[str, Any] = {}


def rollout_chunk(spec: EnvSpec, arrays: dict[str, np.ndarray], seed: int, stream: int, iteration: int,
                  indices: Sequence[int], deterministic: bool) -> list[Trajectory]:
    """Worker entry point: the trajectories ``indices`` of one iteration."""
    key = repr(spec)
    if key not in _WORKER_ENVS:
        _WORKER_ENVS[key] = spec.make()
    env = _WORKER_ENVS[key]
    return [rollout(env, arrays, trajectory_seed(seed, stream, iteration, i), deterministic) for i in indices]


def split(n: int, parts: int) -> list[range]:
    """``range(n)`` cut into ``parts`` contiguous, nearly equal chunks (empty ones dropped)."""
    bounds = np.linspace(0, n, parts + 1).round().astype(int)
    return [range(a, b) for a, b in itertools.pairwise(bounds) if b > a]


class Sampler(Protocol):
    """What the runner needs from a sampler."""

    workers: int

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False) -> list[Trajectory]:
        """``n`` trajectories, in index order."""
        ...

    def close(self) -> None:
        """Release the workers."""
        ...


class LocalSampler:
    """Rollouts in ``workers`` spawned processes (1: in this process, no pool)."""

    def __init__(self, spec: EnvSpec, workers: int | None = None) -> None:
        self.spec = spec
        self.workers = workers or os.cpu_count() or 1
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        if self.workers > 1:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"))

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False) -> list[Trajectory]:
        """``n`` trajectories, in index order."""
        if self._pool is None:
            return rollout_chunk(self.spec, arrays, seed, stream, iteration, range(n), deterministic)
        futures = [self._pool.submit(rollout_chunk, self.spec, arrays, seed, stream, iteration, chunk,
                                     deterministic) for chunk in split(n, self.workers)]
        return [traj for f in futures for traj in f.result()]

    def close(self) -> None:
        """Shut the pool down."""
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


class RaySampler:
    """The same worker code as Ray tasks: local (``address=None``) or on a cluster (``ray://`` / ``host:port``)."""

    def __init__(self, spec: EnvSpec, workers: int | None = None, address: str | None = None) -> None:
        import ray

        self._ray = ray
        self._owns_ray = not ray.is_initialized()
        if self._owns_ray:
            if address:
                ray.init(address=address, log_to_driver=False)
            else:
                ray.init(num_cpus=workers or os.cpu_count() or 1, log_to_driver=False, include_dashboard=False)
        self.spec = spec
        self.workers = workers or int(ray.cluster_resources().get("CPU", 1))
        self._remote = ray.remote(num_cpus=1)(rollout_chunk)

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False) -> list[Trajectory]:
        """``n`` trajectories, in index order."""
        arrays_ref = self._ray.put(arrays)
        refs = [self._remote.remote(self.spec, arrays_ref, seed, stream, iteration, chunk, deterministic)
                for chunk in split(n, self.workers)]
        return [traj for chunk in self._ray.get(refs) for traj in chunk]

    def close(self) -> None:
        """Shut Ray down if this sampler started it (a caller's instance is left running)."""
        if self._owns_ray:
            self._ray.shutdown()


def make_sampler(spec: EnvSpec, backend: str = "local", workers: int | None = None,
                 address: str | None = None) -> Sampler:
    """A sampler by name: ``local`` (process pool) or ``ray``."""
    if backend == "local":
        return LocalSampler(spec, workers)
    if backend == "ray":
        return RaySampler(spec, workers, address)
    raise UserError(f"unknown backend {backend!r}: choose local or ray")
