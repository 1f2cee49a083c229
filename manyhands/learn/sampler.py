"""Rollouts of a Gaussian policy, in parallel worker processes or on a Ray cluster.

Reproducibility: trajectory i of iteration k in a run with seed s draws its env
reset seed and its action noise from ``SeedSequence([s, stream, k, i])``, so the
rollouts do not depend on how the trajectories are split among workers (1 or 16
local processes, or Ray) -- only on (seed, iteration, index) and ``envs_per_worker``.

Speed: each worker steps ``envs_per_worker`` envs in lockstep (:func:`rollout_batch`)
with one policy evaluation and one array operation per step for all of them, steps a
Gymnasium env past wrappers that change no number (``TimeLimit``, ``OrderEnforcing``,
``PassiveEnvChecker``; the time limit is kept here), and steps manyhands task envs in
phases (:func:`manyhands.sim.env.step_batch`: the same numbers, a third less of the envs' own work). Episodes run in fixed groups of
``envs_per_worker`` consecutive indices and workers get whole groups, because a row
of a matrix product can depend on how many rows it has: so the numbers depend on
``envs_per_worker`` (it is part of a run's config) but not on ``workers``.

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
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import gymnasium
import numpy as np
from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

from manyhands.errors import UserError
from manyhands.learn.envs import EnvSpec
from manyhands.sim.env import ManyHandsEnv, step_batch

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
    return _MeanAction(arrays)(obs)


_MINUS_TEN, _TEN = np.array(-10.0), np.array(10.0)


class _MeanAction:
    """:func:`numpy_mean_action` with the arrays looked up once (a rollout evaluates it every step)."""

    def __init__(self, arrays: dict[str, np.ndarray]) -> None:
        self.obs_mean, self.obs_std = arrays["obs_mean"], arrays["obs_std"]
        n_layers = sum(1 for k in arrays if k.startswith("w"))
        self.layers = [(arrays[f"w{i}"].T, arrays[f"b{i}"]) for i in range(n_layers)]
        # mjrl's output transform (GaussianMLPPolicy.action_transform)
        self.transform = (arrays["act_scale"], arrays["act_shift"]) if "act_scale" in arrays else None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """mu(obs)."""
        # np.clip(., -10, 10) as two ufuncs on 0-d bounds (the same numbers, without np.clip's Python layer)
        x = np.minimum(np.maximum((obs - self.obs_mean) / self.obs_std, _MINUS_TEN), _TEN)
        last = len(self.layers) - 1
        for i, (w_t, b) in enumerate(self.layers):
            x = x @ w_t + b
            if i < last:
                x = np.tanh(x)
        if self.transform is not None:
            x = x * self.transform[0] + self.transform[1]
        return x


def trajectory_seed(seed: int, stream: int, iteration: int, index: int) -> np.random.SeedSequence:
    """The seed sequence of one trajectory (independent of the worker that runs it)."""
    return np.random.SeedSequence([seed, stream, iteration, index])


def _success(info: dict[str, Any]) -> bool:
    """Success flag of a step's info (manyhands and gymnasium-robotics: ``success``; old Adroit: ``goal_achieved``)."""
    return bool(info.get("success", info.get("goal_achieved", False)))


# Wrappers that change no number of a step: a chain of only these may be stepped past
# (the time limit kept by the sampler), saving their Python calls on every step.
_TRANSPARENT_WRAPPERS = (TimeLimit, OrderEnforcing, PassiveEnvChecker)


def _fast_target(env: Any) -> tuple[Any, int | None]:
    """The env to step and the time limit to apply: the raw env when every wrapper is transparent."""
    limit, inner = None, env
    while isinstance(inner, gymnasium.Wrapper):
        if not isinstance(inner, _TRANSPARENT_WRAPPERS):
            return env, None
        if isinstance(inner, TimeLimit):
            if inner.spec is None or inner.spec.max_episode_steps is None:
                return env, None
            steps = int(inner.spec.max_episode_steps)  # TimeLimit's spec carries its limit
            limit = steps if limit is None else min(limit, steps)
        inner = inner.env
    return (inner, limit) if limit is not None else (env, None)


def rollout(env: Any, arrays: dict[str, np.ndarray], seq: np.random.SeedSequence, deterministic: bool) -> Trajectory:
    """Run one episode of the policy in ``env`` (to its end or its time limit)."""
    return rollout_batch([env], arrays, [seq], deterministic)[0]


def rollout_batch(envs: Sequence[Any], arrays: dict[str, np.ndarray], seqs: Sequence[np.random.SeedSequence],
                  deterministic: bool) -> list[Trajectory]:
    """Run ``len(seqs)`` episodes in lockstep, one per env, with one policy evaluation per step for all.

    The policy's mean is computed for all ``len(seqs)`` rows at every step, finished
    episodes included (their last state): a matrix product's rows depend on the
    number of rows, so each episode's numbers depend only on its seed and on how
    many episodes share its group -- never on which finish first.
    """
    n = len(seqs)
    targets = [_fast_target(env) for env in envs[:n]]
    space = envs[0].action_space
    low, high, act_dtype = space.low, space.high, space.dtype
    std = np.exp(arrays["log_std"])
    mean_action = _MeanAction(arrays)
    limits = {limit for _, limit in targets}
    # manyhands task envs (their own step) are stepped in phases across the group: the same numbers, faster.
    batched = (len({id(t) for t, _ in targets}) == n
               and all(isinstance(t, ManyHandsEnv) and type(t).step is ManyHandsEnv.step for t, _ in targets))
    horizon = limits.pop() if len(limits) == 1 and None not in limits else None
    rngs, noise, seeds, obs_now = [], [], [], []
    for (target, _), seq in zip(targets, seqs):
        env_seed, noise_seed = (int(s) for s in seq.generate_state(2))
        rngs.append(np.random.default_rng(noise_seed))
        # One draw for the whole episode gives the numbers of one draw per step (NumPy fills in order).
        noise.append(None if deterministic or horizon is None else rngs[-1].standard_normal((horizon, std.shape[0])))
        obs, _ = target.reset(seed=env_seed)
        seeds.append(env_seed)
        obs_now.append(np.asarray(obs, dtype=np.float64).ravel())
    x = np.stack(obs_now)
    # The noise of step t for all episodes at once (n, act_dim): one array operation per step for all rows.
    noise_by_step = None if deterministic or horizon is None else np.stack(noise, axis=1)
    # Per step, all rows: the states the actions were taken in, and the actions (finished rows too: unused).
    observations: list[np.ndarray] = []
    actions: list[np.ndarray] = []
    rewards: list[list[float]] = [[] for _ in range(n)]
    done, terminated, info_last = [False] * n, [False] * n, [{} for _ in range(n)]
    t = 0
    while not all(done):
        mean = mean_action(x)
        if deterministic:
            action = mean
        elif noise_by_step is not None:
            action = mean + std * noise_by_step[t]
        else:  # per-step draws, only for the episodes still running (their order is the numbers')
            action = mean.copy()
            for k in range(n):
                if not done[k]:
                    action[k] = mean[k] + std * rngs[k].standard_normal(mean.shape[1])
        observations.append(x.copy())
        actions.append(action)
        clipped = np.minimum(np.maximum(action, low), high).astype(act_dtype)  # np.clip's numbers
        running = [k for k in range(n) if not done[k]]
        if batched:
            results = step_batch([targets[k][0] for k in running], [clipped[k] for k in running])
        else:
            results = [targets[k][0].step(clipped[k]) for k in running]
        for k, (obs, reward, term, trunc, info) in zip(running, results):
            limit = targets[k][1]
            rewards[k].append(float(reward))
            if type(obs) is np.ndarray and obs.ndim == 1:
                x[k] = obs  # cast to float64 by the assignment
            else:
                x[k] = np.asarray(obs, dtype=np.float64).ravel()
            if term or trunc or (limit is not None and t + 1 >= limit):
                done[k], terminated[k], info_last[k] = True, bool(term), info
        t += 1
    obs_all, act_all = np.stack(observations), np.stack(actions)  # (T, n, dim)
    return [Trajectory(
        obs=obs_all[:len(rewards[k]), k].astype(np.float32), actions=act_all[:len(rewards[k]), k].astype(np.float32),
        rewards=np.asarray(rewards[k], dtype=np.float64), last_obs=x[k].astype(np.float32),
        terminated=terminated[k], success=_success(info_last[k]), seed=seeds[k],
    ) for k in range(n)]


# The envs of each worker process, built on first use and kept (building a hand scene
# costs about as much as a few episodes). Keyed by the spec so one worker can serve
# several specs (the evaluation of an ablation, for instance).
_WORKER_ENVS: dict[str, list[Any]] = {}


def worker_envs(spec: EnvSpec, count: int) -> list[Any]:
    """``count`` envs of ``spec`` in this process (built once, kept for the next calls)."""
    envs = _WORKER_ENVS.setdefault(repr(spec), [])
    while len(envs) < count:
        envs.append(spec.make())
    return envs[:count]


def groups(n: int, size: int) -> list[range]:
    """``range(n)`` in consecutive groups of ``size`` (the last one shorter): the episodes run in lockstep."""
    return [range(a, min(a + size, n)) for a in range(0, n, size)]


def rollout_chunk(spec: EnvSpec, arrays: dict[str, np.ndarray], seed: int, stream: int, iteration: int,
                  indices: Sequence[int], deterministic: bool, envs_per_worker: int = 1) -> list[Trajectory]:
    """Worker entry point: the trajectories ``indices`` of one iteration, ``envs_per_worker`` at a time.

    ``indices`` must be whole groups of :func:`groups` (as :meth:`LocalSampler.sample` cuts them) for the
    numbers to be those of any other split.
    """
    envs = worker_envs(spec, min(envs_per_worker, max(len(indices), 1)))
    out: list[Trajectory] = []
    for start in range(0, len(indices), envs_per_worker):
        chunk = indices[start:start + envs_per_worker]
        out += rollout_batch(envs, arrays, [trajectory_seed(seed, stream, iteration, i) for i in chunk],
                             deterministic)
    return out


def split(n: int, parts: int, group: int = 1) -> list[range]:
    """``range(n)`` cut into ``parts`` contiguous, nearly equal chunks of whole groups (empty ones dropped)."""
    whole = groups(n, group)
    bounds = np.linspace(0, len(whole), parts + 1).round().astype(int)
    return [range(whole[a].start, whole[b - 1].stop) for a, b in itertools.pairwise(bounds) if b > a]


class Sampler(Protocol):
    """What the runner needs from a sampler."""

    workers: int

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False,
               while_waiting: Callable[[], object] | None = None) -> list[Trajectory]:
        """``n`` trajectories, in index order; ``while_waiting`` runs here while the workers sample."""
        ...

    def close(self) -> None:
        """Release the workers."""
        ...



def exit_with_parent(parent_pid: int, every: float = 0.5) -> None:
    """Pool initializer: end this worker once the training process is gone.

    A killed parent (SIGKILL, SIGTERM) runs no clean-up, and its pool's workers went on
    waiting for work: killed training runs on this project's machine left both workers
    idle, holding their memory, for over an hour.
    """
    def watch() -> None:
        while os.getppid() == parent_pid:
            time.sleep(every)
        os._exit(0)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


class LocalSampler:
    """Rollouts in ``workers`` spawned processes (1: in this process, no pool), ``envs_per_worker`` envs each."""

    def __init__(self, spec: EnvSpec, workers: int | None = None, envs_per_worker: int = 1) -> None:
        self.spec = spec
        self.workers = workers or os.cpu_count() or 1
        self.envs_per_worker = int(envs_per_worker)
        if self.envs_per_worker < 1:
            raise UserError(f"envs_per_worker must be >= 1, got {envs_per_worker!r}")
        self._pool: concurrent.futures.ProcessPoolExecutor | None = None
        if self.workers > 1:
            self._pool = concurrent.futures.ProcessPoolExecutor(
                self.workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=exit_with_parent, initargs=(os.getpid(),))

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False,
               while_waiting: Callable[[], object] | None = None) -> list[Trajectory]:
        """``n`` trajectories, in index order; ``while_waiting`` runs here while the workers sample."""
        if self._pool is None:
            if while_waiting is not None:
                while_waiting()
            return rollout_chunk(self.spec, arrays, seed, stream, iteration, range(n), deterministic,
                                 self.envs_per_worker)
        futures = [self._pool.submit(rollout_chunk, self.spec, arrays, seed, stream, iteration, chunk,
                                     deterministic, self.envs_per_worker)
                   for chunk in split(n, self.workers, self.envs_per_worker)]
        if while_waiting is not None:
            while_waiting()
        return [traj for f in futures for traj in f.result()]

    def run_on_workers(self, fn: Callable[..., Any], calls: Sequence[tuple[Any, ...]]) -> list[Any]:
        """``fn(*args)`` for each of ``calls`` in the worker processes (here with one worker); results in order."""
        if self._pool is None:
            return [fn(*args) for args in calls]
        return [f.result() for f in [self._pool.submit(fn, *args) for args in calls]]

    def close(self) -> None:
        """Shut the pool down."""
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


class RaySampler:
    """The same worker code as Ray tasks: local (``address=None``) or on a cluster (``ray://`` / ``host:port``)."""

    def __init__(self, spec: EnvSpec, workers: int | None = None, address: str | None = None,
                 envs_per_worker: int = 1) -> None:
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
        self.envs_per_worker = int(envs_per_worker)
        self._remote = ray.remote(num_cpus=1)(rollout_chunk)

    def sample(self, arrays: dict[str, np.ndarray], n: int, seed: int, iteration: int,
               stream: int = TRAIN_STREAM, deterministic: bool = False,
               while_waiting: Callable[[], object] | None = None) -> list[Trajectory]:
        """``n`` trajectories, in index order; ``while_waiting`` runs here while the tasks sample."""
        arrays_ref = self._ray.put(arrays)
        refs = [self._remote.remote(self.spec, arrays_ref, seed, stream, iteration, chunk, deterministic,
                                    self.envs_per_worker)
                for chunk in split(n, self.workers, self.envs_per_worker)]
        if while_waiting is not None:
            while_waiting()
        return [traj for chunk in self._ray.get(refs) for traj in chunk]

    def close(self) -> None:
        """Shut Ray down if this sampler started it (a caller's instance is left running)."""
        if self._owns_ray:
            self._ray.shutdown()


def make_sampler(spec: EnvSpec, backend: str = "local", workers: int | None = None,
                 address: str | None = None, envs_per_worker: int = 1) -> Sampler:
    """A sampler by name: ``local`` (process pool) or ``ray``."""
    if backend == "local":
        return LocalSampler(spec, workers, envs_per_worker)
    if backend == "ray":
        return RaySampler(spec, workers, address, envs_per_worker)
    raise UserError(f"unknown backend {backend!r}: choose local or ray")
