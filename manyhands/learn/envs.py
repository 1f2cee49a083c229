"""How the learners build environments: a picklable :class:`EnvSpec`, and the Adroit reward fix.

Any registered Gymnasium id works (``manyhands/Relocate-v0``, ``AdroitHandDoor-v1``,
``Pendulum-v1``...). The spec is plain data so that rollout worker processes (and
Ray workers on other machines) build their own copy of the env.

Only registered ids are accepted (:func:`manyhands.sim.registration.resolve_env_id`): ``gymnasium.make`` reads an
id of the form ``module:Env`` as "import ``module``", so an id from a run's
``config.json`` could otherwise run any installed module's code.

## gymnasium-robotics Adroit reward sign (``AdroitDAPGRewardSign``)
In gymnasium-robotics <= 1.4.2 the dense rewards of ``AdroitHandDoor-v1``,
``AdroitHandRelocate-v1`` and ``AdroitHandHammer-v1`` carry ``+0.1 |palm - x|``
(x = handle, object, hammer) where DAPG's original tasks had ``-0.1 |palm - x|``
(their PR #220; the fixed v2 is not on PyPI yet). A policy gradient then learns
to move the hand away. The wrapper subtracts ``0.2 |palm - x|`` from each dense
reward, which restores the original reward exactly, and echoes the correction in
``info["reward_sign_fix"]``. :meth:`EnvSpec.make` applies it on those ids unless
``fix_adroit_reward=False``; sparse variants are left alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import gymnasium
import numpy as np

import manyhands  # noqa: F401  (registers the manyhands ids in this process, worker processes included)
from manyhands.errors import UserError
from manyhands.learn.options import from_plain, to_plain
from manyhands.sim.registration import resolve_env_id

# Adroit v1 ids with the sign bug -> (site of the palm, how to find the other point).
_ADROIT_SIGN_BUG: dict[str, str] = {
    "AdroitHandDoor-v1": "door",
    "AdroitHandDoorDense-v1": "door",
    "AdroitHandRelocate-v1": "relocate",
    "AdroitHandRelocateDense-v1": "relocate",
    "AdroitHandHammer-v1": "hammer",
    "AdroitHandHammerDense-v1": "hammer",
}


class AdroitDAPGRewardSign(gymnasium.Wrapper):
    """Restore DAPG's ``-0.1 |palm - target|`` term in gymnasium-robotics' Adroit v1 dense rewards."""

    def __init__(self, env: gymnasium.Env, task: str) -> None:
        super().__init__(env)
        if task not in ("door", "relocate", "hammer"):
            raise UserError(f"unknown Adroit task {task!r}")
        self.task = task

    def _palm_distance(self) -> float:
        """|palm - handle / object / hammer| in the current state (the buggy term's distance)."""
        raw = self.env.unwrapped
        data = raw.data
        if self.task == "door":
            palm, other = data.site_xpos[raw.grasp_site_id], data.site_xpos[raw.handle_site_id]
        else:  # relocate and hammer both use the object body and the S_grasp site
            palm, other = data.site_xpos[raw.S_grasp_site_id], data.xpos[raw.obj_body_id]
        return float(np.linalg.norm(palm - other))

    def step(self, action):
        """Step, then replace +0.1 d by -0.1 d in the dense reward."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        if not getattr(self.env.unwrapped, "sparse_reward", False):
            fix = -0.2 * self._palm_distance()
            reward = float(reward) + fix
            info = {**info, "reward_sign_fix": fix}
        return obs, reward, terminated, truncated, info


@dataclass
class EnvSpec:
    """Everything needed to rebuild the training env in any process."""

    env_id: str
    """a Gymnasium id"""
    kwargs: dict[str, Any] = field(default_factory=dict)
    """keyword arguments of ``gymnasium.make`` (e.g. ``object``, ``hand``, dynamics scales)"""
    max_episode_steps: int | None = None
    """override of the registered horizon (None keeps it)"""
    fix_adroit_reward: bool = True
    """wrap the gymnasium-robotics Adroit v1 envs with :class:`AdroitDAPGRewardSign`"""
    domain_randomization: dict[str, Any] | None = None
    """a :class:`manyhands.sim.randomization.DomainRandomization` as its fields (``--dr``); None: none"""

    def __post_init__(self) -> None:
        resolve_env_id(self.env_id)
        if not isinstance(self.kwargs, dict) or not all(isinstance(k, str) for k in self.kwargs):
            raise UserError(f"env kwargs must be an object with string keys, got {self.kwargs!r}")
        if "id" in self.kwargs or "max_episode_steps" in self.kwargs:
            raise UserError("env kwargs may not hold id or max_episode_steps (give --max-episode-steps)")
        steps = self.max_episode_steps
        if steps is not None and (isinstance(steps, bool) or not isinstance(steps, int) or steps < 1):
            raise UserError(f"max_episode_steps must be an integer >= 1 or null, got {steps!r}")
        if not isinstance(self.fix_adroit_reward, bool):
            raise UserError(f"fix_adroit_reward must be true or false, got {self.fix_adroit_reward!r}")
        if self.domain_randomization is not None:
            # Checked (and normalized: a number becomes its range) where it enters, config.json included.
            self.domain_randomization = self.randomization().to_dict()

    def randomization(self):
        """The domain randomization of this env (a DomainRandomization), or None."""
        if self.domain_randomization is None:
            return None
        from manyhands.sim.randomization import from_dict

        return from_dict(self.domain_randomization, "domain_randomization")

    def make(self) -> gymnasium.Env:
        """Build the env (with the reward-sign fix where it applies)."""
        env_id = resolve_env_id(self.env_id)  # again: a spec's fields may have been changed since it was built
        kwargs = dict(self.kwargs)
        dr = self.randomization()
        if dr is not None:
            for key, value in dr.to_env_kwargs().items():
                if key in kwargs and kwargs[key] != value:
                    raise UserError(f"env kwarg {key}={kwargs[key]!r} contradicts the domain randomization's "
                                    f"{value!r}; set it in one place")
                kwargs[key] = value
        if self.max_episode_steps is not None:
            kwargs["max_episode_steps"] = self.max_episode_steps
        try:
            env = gymnasium.make(env_id, **kwargs)
        except TypeError as exc:
            # An unknown keyword is the user's input; any other TypeError is a bug and keeps its traceback.
            if "unexpected keyword argument" not in str(exc):
                raise
            raise UserError(f"{env_id}: {' '.join(str(exc).split())}") from None
        if dr is not None:
            from manyhands.sim.randomization import apply

            env = apply(env, dr)  # reseeded by every reset(seed=...), so rollouts stay reproducible
        task = _ADROIT_SIGN_BUG.get(env_id)
        if task is not None and self.fix_adroit_reward:
            env = AdroitDAPGRewardSign(env, task)
        return env

    def horizon(self) -> int:
        """The episode length the env is truncated at."""
        if self.max_episode_steps is not None:
            return self.max_episode_steps
        spec = gymnasium.spec(self.env_id) if not self.env_id.startswith("Adroit") else None
        if spec is None:
            env = self.make()
            steps = env.spec.max_episode_steps if env.spec else None
            env.close()
        else:
            steps = spec.max_episode_steps
        if steps is None:
            raise UserError(f"{self.env_id} has no time limit: give max_episode_steps")
        return int(steps)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for run configs)."""
        return to_plain(self)

    @classmethod
    def from_dict(cls, data: Any) -> EnvSpec:
        """Inverse of :meth:`to_dict` (each field checked: UserError naming it)."""
        return from_plain(cls, data)
