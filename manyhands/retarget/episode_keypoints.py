"""The customized hand's keypoint trajectories, read back from a recorded episode.

An episode stores the full MuJoCo state after every control step, not the
keypoints themselves. To get them we rebuild the recorded scene (the task env
with the very customized hand that was teleoperated), reset it with the
episode's seed (frame 0: the scene before the first step), then ``mj_setState``
every recorded state and read the landmark sites, the palm site and the wrist
(hand root body) frame with forward kinematics.

Frames are state-aligned: frame 0 is the reset state, frame t (1..T) the state
after control step t, so a trajectory of T steps has T + 1 frames.

Two things beyond reading states back:

* the finger keypoints are read by default at the fingers' PD targets, not at
  the simulated finger joints (see :func:`extract_source`: the squeeze of a grasp
  lives in the targets);
* a recording whose stored states are stale (their simulation time is not their
  step's: a recorder that appended a reused buffer by reference) is re-simulated
  from the commands it recorded, and the re-simulation is checked against the
  stored states that are right (:func:`stale_rows`, :func:`resimulate_states`).

The object's track (:class:`~manyhands.retarget.clearance.ObjectTrack`) also
carries, per frame, where each of the operator's fingertips touched the object
(:mod:`manyhands.retarget.contacts`) and how far past that touch its finger
targets pressed, read from the same states, and each hand part's distance to the
object at the finger targets (the per-part clearance).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any

import gymnasium as gym
import mujoco
import numpy as np

from manyhands.data.recording import Episode
from manyhands.errors import UserError
from manyhands.hand.skeleton import LANDMARK_NAMES
from manyhands.retarget.clearance import (
    HAND_PARTS,
    ObjectTrack,
    geom_parts,
    hand_object_distance,
    obstacle_geoms,
    part_distances,
)
from manyhands.retarget.contacts import TIP_LANDMARKS, fingertip_contacts, fingertip_geoms
from manyhands.sim.teleop_driver import TeleopDriver

# Largest allowed difference between the reset scene and the recorded first
# state for the task object (m): the object rests during the first step, so a
# bigger gap means the seed no longer reproduces the recorded scene.
SCENE_TOLERANCE = 0.005
# Joint-position difference (m or rad) between re-simulated and recorded states:
# below the first a re-simulation is taken as is; up to the second the other
# re-simulation is tried and the closer one taken (contacts amplify rounding, a
# long grasp can drift a few mm and is still the same demonstration); beyond it
# the scene or the hand is not the recorded one.
RESIMULATION_EXACT = 1e-4
RESIMULATION_TOLERANCE = 1e-2


@dataclass
class SourceTrajectory:
    """Keypoints of the customized hand over one episode (T + 1 state-aligned frames)."""

    episode: str  # path of the source episode file
    task: str  # registered env id
    env_kwargs: dict[str, Any]  # task kwargs of the recording (no hand arguments)
    seed: int | None
    control_dt: float  # s per frame
    keypoints: dict[str, np.ndarray]  # landmark name (and "palm") -> (T + 1, 3) world positions, m
    wrist_pos: np.ndarray  # (T + 1, 3) hand root body position, world
    wrist_rot: np.ndarray  # (T + 1, 3, 3) hand root body rotation, world
    object_pos: np.ndarray  # (T + 1, 3) task object position (diagnostics)
    success: bool  # the source episode's own success
    extra: dict[str, Any] = field(default_factory=dict)
    objects: ObjectTrack | None = None  # the task object's geoms, poses and distance to the (simulated) hand

    @property
    def n_frames(self) -> int:
        """T + 1: the reset frame plus one per control step."""
        return len(self.wrist_pos)

    def keypoint_array(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Positions of the given landmarks stacked as (T + 1, K, 3)."""
        return np.stack([self.keypoints[n] for n in names], axis=1)


HAND_ARGUMENTS = ("hand", "hand_kwargs")


def task_kwargs(env_kwargs: dict[str, Any]) -> dict[str, Any]:
    """A recording's env kwargs without the hand arguments (the translation picks the hand)."""
    return {k: v for k, v in env_kwargs.items() if k not in HAND_ARGUMENTS}


def recorded_hand(episode: Episode) -> str:
    """Name of the hand an episode was teleoperated with (recorders before the ``hand`` kwarg: customized)."""
    meta = episode.metadata
    return str(meta.env_kwargs.get("hand") or meta.extra.get("hand") or "customized")


def source_hand(episode: Episode):
    """The customized RobotHand the episode was recorded with (its stored MJCF when present)."""
    from manyhands.hand.shape import HandShape
    from manyhands.robots.customized import build_customized_hand

    meta = episode.metadata
    if recorded_hand(episode) != "customized":
        raise UserError(
            f"{episode.path}: recorded with the {recorded_hand(episode)!r} hand; translation reads the "
            "customized hand's keypoints, so it needs customized-hand episodes"
        )
    if meta.betas is None and not meta.hand_mjcf:
        raise UserError(f"{episode.path}: neither betas nor the hand's MJCF are stored; cannot rebuild the hand")
    hand = build_customized_hand(HandShape(meta.betas) if meta.betas is not None else None)
    if meta.hand_mjcf:
        # The stored MJCF is the hand that was actually simulated; the betas are
        # the calibration's estimate and can differ from it by millimetres.
        hand = dataclasses.replace(hand, spec=mujoco.MjSpec.from_string(meta.hand_mjcf))
    return hand


def rebuild_scene(episode: Episode, **overrides: Any):
    """The recorded task env (unwrapped) with the episode's customized hand (``overrides``: env kwargs)."""
    import manyhands  # noqa: F401  (registers the env ids)

    kwargs = {**task_kwargs(episode.metadata.env_kwargs), **overrides}
    env = gym.make(episode.metadata.task, hand=source_hand(episode), disable_env_checker=True, **kwargs)
    return env.unwrapped


def stale_rows(episode: Episode) -> np.ndarray:
    """Rows (T,) of the recorded states whose simulation time is not their step's time.

    A recorder that appended one reused state buffer by reference wrote, for
    every chunk of rows, the chunk's last state into all of them; the time
    stored inside each state (mjSTATE_TIME) shows it.
    """
    states = np.asarray(episode.steps["state"])
    if not episode.metadata.state_spec & int(mujoco.mjtState.mjSTATE_TIME) or "time" not in episode.steps:
        return np.zeros(len(states), dtype=bool)
    return ~np.isclose(states[:, 0], np.asarray(episode.steps["time"], dtype=float), rtol=0.0, atol=1e-9)


RESIMULATIONS = ("session", "targets")


def resimulate_states(episode: Episode, env, commands: str = "session") -> tuple[np.ndarray, float]:
    """Re-run the episode's teleoperation; the states (T, nstate) and the largest joint-position
    difference (m or rad) from the recorded states that are right (their time matches).

    The teleop control is deterministic given its inputs. ``commands="session"``
    sends what the session sent each step (the wrist pose in the scene, the
    fitted hand pose, the confidence; all recorded) through a ``TeleopDriver``
    in the recording's env; ``"targets"`` sends the recorded actuator targets
    (``joint_targets``, already filtered) and needs an env with
    ``teleop_filter_hz=0``. Rounding differs between the two and contacts can
    amplify it, so :func:`extract_source` tries both.
    """
    if commands not in RESIMULATIONS:
        raise UserError(f"commands must be one of {RESIMULATIONS}, got {commands!r}")
    meta = episode.metadata
    model, hand = env.model, env.hand
    steps = episode.steps
    confidence = np.asarray(steps["confidence"], dtype=float)
    n = len(confidence)
    env.reset(seed=meta.seed)
    teleop = TeleopDriver(env)
    states = np.empty((n, mujoco.mj_stateSize(model, meta.state_spec)))
    if commands == "session":
        wrist_pos = np.asarray(steps["wrist_pos"], dtype=float)
        wrist_rot = np.asarray(steps["wrist_rot"], dtype=float)
        pose = np.asarray(steps["pose"], dtype=float).reshape(n, -1)
        quat = np.zeros(4)
        for t in range(n):
            mujoco.mju_mat2Quat(quat, np.ascontiguousarray(wrist_rot[t]).ravel())
            teleop.step(np.r_[wrist_pos[t], quat], pose[t], float(confidence[t]))
            mujoco.mj_getState(model, env.data, states[t], meta.state_spec)
    else:
        root = np.array([model.actuator(a).id for a in hand.root_actuators], dtype=np.intp)
        fingers = np.array([model.actuator(a).id for a in hand.finger_actuators], dtype=np.intp)
        targets = np.asarray(steps["joint_targets"], dtype=float)
        for t in range(n):
            teleop.step(targets[t, root], targets[t, fingers], float(confidence[t]))
            mujoco.mj_getState(model, env.data, states[t], meta.state_spec)
    good = ~stale_rows(episode)
    recorded = np.asarray(episode.steps["state"], dtype=float)
    # Joint positions only: velocities and solver warm starts drift apart by
    # rounding through contacts sooner, without changing the motion.
    a, b = mujoco.MjData(model), mujoco.MjData(model)
    error = float("nan") if not good.any() else 0.0
    for t in np.flatnonzero(good):
        mujoco.mj_setState(model, a, states[t], meta.state_spec)
        mujoco.mj_setState(model, b, recorded[t], meta.state_spec)
        error = max(error, float(np.abs(a.qpos - b.qpos).max()))
    return states, error


FINGER_POSES = ("target", "state")


def extract_source(episode: Episode, env=None, finger_pose: str = "target") -> SourceTrajectory:
    """Keypoint, palm and wrist trajectories of the customized hand over ``episode``.

    ``finger_pose``: "target" reads the finger keypoints at the finger joints'
    PD targets (what the operator commanded), "state" at the simulated finger
    joints. The wrist always comes from the simulated state. Targets are the
    default because a grasp's squeeze lives in them: the simulated fingers stop
    on the object's surface, their targets lie inside it, and it is that gap
    that makes the PD actuators press; a robot retargeted from the stopped
    fingers would only touch the object.
    """
    if finger_pose not in FINGER_POSES:
        raise UserError(f"finger_pose must be one of {FINGER_POSES}, got {finger_pose!r}")
    meta = episode.metadata
    env = env if env is not None else rebuild_scene(episode)
    model = env.model
    states = np.asarray(episode.steps["state"], dtype=float)
    size = mujoco.mj_stateSize(model, meta.state_spec)
    if states.ndim != 2 or states.shape[1] != size:
        raise UserError(
            f"{episode.path}: recorded states have shape {states.shape}, the rebuilt scene needs (T, {size}); "
            "the hand or the task changed since the recording"
        )
    extra: dict[str, Any] = {"n_steps": len(states), "states": "recorded", "finger_pose": finger_pose}
    stale = stale_rows(episode)
    if stale.any():
        states, error = resimulate_states(episode, env, "session")
        method = "session"
        if not error <= RESIMULATION_EXACT:
            other, other_error = resimulate_states(episode, rebuild_scene(episode, teleop_filter_hz=0.0), "targets")
            if other_error < error:
                states, error, method = other, other_error, "targets"
        if not error <= RESIMULATION_TOLERANCE:
            raise UserError(
                f"{episode.path}: {int(stale.sum())} of {len(stale)} recorded states are stale and re-simulating "
                f"the recorded targets does not reproduce the others (max difference {error:.3g})"
            )
        extra.update(states=f"resimulated from the {method} commands", stale_rows=int(stale.sum()),
                     resimulation_error=error)
    env.reset(seed=meta.seed)
    data = mujoco.MjData(model)  # our own data: the env's stays at the reset state
    initial = env.get_state()
    site_ids = [model.site(name).id for name in LANDMARK_NAMES] + [model.site(env.hand.palm_site).id]
    names = list(LANDMARK_NAMES) + ["palm"]
    root_id = model.body(env.hand.root_body).id
    obj_id = env.object_body_id
    n = len(states) + 1
    sites = np.empty((n, len(site_ids), 3))
    wrist_pos, wrist_rot, object_pos = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 3))
    integration = int(mujoco.mjtState.mjSTATE_INTEGRATION)
    # Finger actuator -> the qpos address of the joint it drives (one each on the customized hand).
    finger_act = np.array([model.actuator(a).id for a in env.hand.finger_actuators], dtype=np.intp)
    finger_qpos = model.jnt_qposadr[model.actuator_trnid[finger_act, 0]]
    object_geoms = env.object_geom_ids
    bodies, geoms = obstacle_geoms(model, object_geoms)
    body_ids = [model.body(b).id for b in bodies]
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    hand_geoms = np.flatnonzero(colliding & (model.body_rootid[model.geom_bodyid] == root_id))
    body_pos, body_rot = np.empty((n, len(body_ids), 3)), np.empty((n, len(body_ids), 3, 3))
    distance = np.empty(n)
    # Each hand part's distance to the object where the keypoints are read (the per-part clearance).
    parts = geom_parts(model, env.hand)
    part_distance = np.empty((n, len(HAND_PARTS)))
    # The fingertips' touches of the object (the contact-preserving term of the retargeting).
    tips = fingertip_geoms(model, {name: model.site(name).id for name in TIP_LANDMARKS})
    touched = np.empty((n, len(tips), 3))
    tip_sites = np.array([model.site(name).id for name in TIP_LANDMARKS])
    press = np.empty((n, len(tips), 3))
    for t in range(n):
        if t == 0:
            mujoco.mj_setState(model, data, initial, integration)
        else:
            mujoco.mj_setState(model, data, states[t - 1], meta.state_spec)
        # The simulated hand (not the targets) against the object: the clearance it kept.
        mujoco.mj_kinematics(model, data)
        distance[t] = hand_object_distance(model, data, hand_geoms, object_geoms)
        touched[t] = fingertip_contacts(data, tips, object_geoms)  # the contacts that pass left
        body_pos[t], body_rot[t] = data.xpos[body_ids], data.xmat[body_ids].reshape(-1, 3, 3)
        state_tips = data.site_xpos[tip_sites]  # fancy indexing: a copy
        if finger_pose == "state":
            sites[t] = data.site_xpos[site_ids]
            part_distance[t] = part_distances(model, data, parts, object_geoms)
        data.qpos[finger_qpos] = data.ctrl[finger_act]  # ctrl is part of the state: the targets
        mujoco.mj_kinematics(model, data)  # positions only: all the keypoints need
        # The squeeze lives in the targets: how far past the touch the operator commanded each fingertip.
        press[t] = data.site_xpos[tip_sites] - state_tips
        if finger_pose == "target":
            sites[t] = data.site_xpos[site_ids]
            part_distance[t] = part_distances(model, data, parts, object_geoms)
        wrist_pos[t] = data.xpos[root_id]
        wrist_rot[t] = data.xmat[root_id].reshape(3, 3)
        object_pos[t] = data.xpos[obj_id]
    gap = float(np.linalg.norm(object_pos[1] - object_pos[0])) if n > 1 else 0.0
    if gap > SCENE_TOLERANCE:
        raise UserError(
            f"{episode.path}: reset(seed={meta.seed}) puts the object {1000 * gap:.1f} mm from where the "
            "recording had it; the task's randomization changed since the recording"
        )
    return SourceTrajectory(
        episode=str(episode.path), task=meta.task, env_kwargs=task_kwargs(meta.env_kwargs), seed=meta.seed,
        control_dt=float(meta.timestep or env.control_dt),
        keypoints={name: sites[:, k].copy() for k, name in enumerate(names)},
        wrist_pos=wrist_pos, wrist_rot=wrist_rot, object_pos=object_pos, success=bool(episode.success),
        extra=extra, objects=ObjectTrack(
            bodies, geoms, body_pos, body_rot, distance, tuple(tips), touched, part_distance, press,
        ),
    )
