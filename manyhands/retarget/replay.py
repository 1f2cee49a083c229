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

import math
from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.sim.action_codec import ActionCodec

# Per-step info entries kept (booleans of the task's judgement).
INFO_KEYS = ("success", "stage1", "stage2", "unstable")


@dataclass
class ReplayResult:
    """What an open-loop replay did (N = T + 1 observations for T actions; the hold's steps are not in the arrays)."""

    success: bool  # the judgement: success after the hold (after the last action without one), and never unstable
    observations: np.ndarray  # (N, n_obs) float32
    rewards: np.ndarray  # (T,)
    terminations: np.ndarray  # (T,) bool
    truncations: np.ndarray  # (T,) bool
    infos: dict[str, np.ndarray]  # name -> (N,) bool, row 0 from reset
    robot_qpos: np.ndarray  # (N, n_joints) root then finger joints, as simulated
    stage1: bool = False  # reached at any step
    stage2: bool = False
    unstable: bool = False  # in the demo's steps or the hold's
    success_at_end: bool = False  # the task's success after the last action (no instability up to there)
    success_after_hold: bool = False  # the same at the end of the hold; equals success_at_end when none ran
    hold_steps: int = 0  # control steps of the hold that ran (fewer than asked only on instability)
    extra: dict = field(default_factory=dict)


# A hold is a settling check, not a second episode: beyond this it only costs time.
MAX_HOLD_S = 10.0


def check_hold_seconds(hold_s: object, what: str = "the replay hold") -> float:
    """``hold_s`` as seconds in [0, MAX_HOLD_S], else a UserError naming ``what``."""
    try:
        seconds = float(hold_s)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        seconds = math.nan
    if not (math.isfinite(seconds) and 0 <= seconds <= MAX_HOLD_S):
        raise UserError(f"{what} must be a number of seconds from 0 to {MAX_HOLD_S:g}, got {hold_s!r}")
    return seconds


def hold_steps(env, hold_s: float) -> int:
    """Control steps of a hold of ``hold_s`` seconds in ``env`` (its control period, rounded to the nearest step)."""
    return round(check_hold_seconds(hold_s) / float(env.unwrapped.control_dt))


def replay_actions(
    env, seed: int | None, actions: np.ndarray, qpos_ids: np.ndarray, codec: ActionCodec | None = None,
    hold_s: float = 0.0,
) -> ReplayResult:
    """Reset ``env`` (a gymnasium env, wrapped or not) with ``seed`` and step ``actions`` (T, n_act) open loop.

    ``qpos_ids``: qpos addresses of the robot joints to record (root, then fingers).
    ``codec``: the action mapping the actions were computed for
    (``TranslatedActions.codec``); replaying them in an env that decodes
    differently is refused rather than run.
    ``hold_s``: after the last action the hand keeps its last targets this many
    seconds (:func:`hold_steps` control steps: no palm motion, the last
    action's finger targets), and success is judged at the end of the hold:
    the object has to get, or stay, where the task wants it with the hand
    still. A demo that succeeded at its last action but not after the hold
    fails. The hold runs past the env's time limit and is left out of the
    recorded arrays.
    """
    raw = env.unwrapped
    env_codec = ActionCodec.from_env(env)
    if codec is not None and codec != env_codec:
        raise UserError("these actions were computed for another action mapping than this env's "
                        "(scaling, ranges or limits differ); translate them again for this env")
    actions = np.asarray(actions)
    if actions.ndim != 2 or actions.shape[1] != env_codec.n_actions:
        raise UserError(f"actions must be (T, {env_codec.n_actions}), got {actions.shape}")
    n_hold = hold_steps(env, hold_s)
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
    unstable = bool(infos["unstable"].any())
    at_end = bool(infos["success"][-1]) and not unstable
    after_hold, ran = at_end, 0
    if n_hold and last and not unstable:  # nothing ran, nothing to hold
        after_hold, ran, unstable = _hold(raw, actions[last - 1], n_hold)
    return ReplayResult(
        success=after_hold and not unstable,
        observations=observations, rewards=rewards, terminations=terminations, truncations=truncations,
        infos=infos, robot_qpos=qpos, stage1=bool(infos["stage1"].any()), stage2=bool(infos["stage2"].any()),
        unstable=unstable, success_at_end=at_end, success_after_hold=after_hold and not unstable, hold_steps=ran,
    )


def _hold(raw, last_action: np.ndarray, n: int) -> tuple[bool, int, bool]:
    """Step the raw env ``n`` times with the hand at its last targets; (success then, steps run, unstable).

    The palm twist is zeroed and the finger entries kept: repeating the last
    action whole would keep the palm moving at its last speed, not hold it.
    The raw env, not the wrapped one: the demo's T steps fill the registered
    time limit (200 for Flip mug), and past it a gymnasium ``TimeLimit``
    reports every step truncated, the episode over; the raw env has no limit
    of its own, so the hold is physics only.
    """
    action = np.zeros(raw.action_space.shape, dtype=np.float32)
    action[6:] = last_action[6:]
    success = False
    for t in range(n):
        _, _, _, _, info = raw.step(action)
        if info.get("unstable", False):
            return False, t + 1, True
        success = bool(info.get("success", False))
    return success, n, False
