"""Replay check: run translated actions open loop in the target hand's task env from the recorded scene.

The env is reset with the source episode's seed, which (scene randomization
comes only from that seed) puts the object and the target where the operator
had them, then the actions are stepped one by one with no feedback. A
translated demo counts as successful when the task reports success at the end
of the replay, the paper's criterion. The replay also records everything a
Minari episode needs (observations incl. the initial one, rewards,
terminations, truncations, per-step infos) and the robot's joint trajectory for
the tracking error.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.sim.action_codec import ActionCodec

# Per-step info entries kept (booleans of the task's judgement).
INFO_KEYS = ("success", "stage1", "stage2", "unstable")


@dataclass
class ReplayResult:
    """What an open-loop replay did (N = T + 1 observations for T actions)."""

    success: bool  # the task's success after the last action
    observations: np.ndarray  # (N, n_obs) float32
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray]  # name -> (N,) bool, row 0 from reset
    robot_qpos: np.ndarray  # (N, n_joints) root then finger joints, as simulated
    stage1: bool = False  # reached at any step
    stage2: bool = False
    unstable: bool = False
    extra: dict = field(default_factory=dict)


def replay_actions(
    env, seed: int | None, actions: np.ndarray, qpos_ids: np.ndarray, codec: ActionCodec | None = None
) -> ReplayResult:
    """Reset ``env`` (a gymnasium env, wrapped or not) with ``seed`` and step ``actions`` (T, n_act) open loop.

    ``qpos_ids``: qpos addresses of the robot joints to record (root, then fingers).
    ``codec``: the action mapping the actions were computed for
    (``TranslatedActions.codec``); replaying them in an env that decodes
    differently is refused rather than run.
    """
    raw = env.unwrapped
    env_codec = ActionCodec.from_env(env)
    if codec is not None and codec != env_codec:
        raise UserError("these actions were computed for another action mapping than this env's "
                        "(scaling, ranges or limits differ); translate them again for this env")
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != env_codec.n_actions:
        raise UserError(f"actions must be (T, {env_codec.n_actions}), got {actions.shape}")
    n = len(actions)
    obs, info = env.reset(seed=seed)
    observations = np.empty((n + 1, obs.shape[0]), dtype=np.float32)
    qpos = np.empty((n + 1, len(qpos_ids)))
    infos = {k: np.zeros(n + 1, dtype=bool) for k in INFO_KEYS}
    rewards = np.zeros(n)
    terminations = np.zeros(n, dtype=bool)
    truncations = np.zeros(n, dtype=bool)
    observations[0], qpos[0] = obs, raw.data.qpos[qpos_ids]
    for key in INFO_KEYS:
        infos[key][0] = bool(info.get(key, False))
    last = n
    for t in range(n):
        obs, reward, terminated, truncated, info = env.step(actions[t])
        observations[t + 1], qpos[t + 1] = obs, raw.data.qpos[qpos_ids]
        rewards[t], terminations[t], truncations[t] = reward, terminated, truncated
        for key in INFO_KEYS:
            infos[key][t + 1] = bool(info.get(key, False))
        if terminated or truncated:
            last = t + 1
            break
    if last < n:
        # The env ended the episode early (instability or its time limit): keep what ran.
        observations, qpos = observations[: last + 1], qpos[: last + 1]
        rewards, terminations, truncations = rewards[:last], terminations[:last], truncations[:last]
        infos = {k: v[: last + 1] for k, v in infos.items()}
    return ReplayResult(
        success=bool(infos["success"][-1]) and not bool(infos["unstable"].any()),
        observations=observations, rewards=rewards, terminations=terminations, truncations=truncations,
        infos=infos, robot_qpos=qpos, stage1=bool(infos["stage1"].any()), stage2=bool(infos["stage2"].any()),
        unstable=bool(infos["unstable"].any()),
    )
