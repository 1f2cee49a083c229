"""The scripted operator's building blocks: hand targets, task scripts, smooth motion, direct drive.

A :class:`TaskScript` is a synthetic human: called at increasing times ``t`` it
returns where the operator's wrist is and how their fingers are posed (the
*human hand model*'s joint angles), watching the scene as a person would. The
motion is made human-like by :class:`SmoothWrist` (bounded speed and
acceleration) and :class:`SmoothPose` (bounded joint speed), so it looks the
same whether it is sampled at 25 fps by a camera wrapper or at the env's
control rate by :func:`run_direct`.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import mat_to_quat, quat_to_mat
from manyhands.hand.limits import POSE_LOWER, POSE_UPPER, clip_pose
from manyhands.hand.skeleton import N_JOINTS
from manyhands.sim.teleop_driver import TeleopDriver

# Human-like motion limits (a relaxed reaching movement).
MAX_WRIST_SPEED = 0.5  # m/s
MAX_WRIST_ACCEL = 3.0  # m/s^2
MAX_WRIST_ANGULAR_SPEED = 3.0  # rad/s
MAX_JOINT_SPEED = 6.0  # rad/s, finger joints
# Correcting for a robot hand that sits off the operator's (see SmoothScript._watch_own_hand).
OFFSET_STILL_SPEED = 0.03  # m/s: estimate only while the wrist moves slower than this
OFFSET_TIME_CONSTANT = 0.3  # s
OFFSET_RATE = 0.03  # m/s: the correction never moves the hand faster than this
MAX_OFFSET = 0.03  # m


@dataclass
class HandTarget:
    """One frame of operator motion: wrist pose in the world and the hand model's pose."""

    wrist_pos: np.ndarray  # (3,) world, metres
    wrist_rot: np.ndarray  # (3, 3) world orientation of the wrist frame
    pose: np.ndarray  # (15, 3) human-model joint angles, inside POSE_LOWER/UPPER

    def root_target(self) -> np.ndarray:
        """The wrist pose as ``[x, y, z, qw, qx, qy, qz]`` for ``TeleopDriver.step``."""
        return np.r_[self.wrist_pos, mat_to_quat(self.wrist_rot)]


def rot_x(a: float) -> np.ndarray:
    """Rotation matrix about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    """Rotation matrix about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    """Rotation matrix about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotvec_from_matrix(rot: np.ndarray) -> np.ndarray:
    """Axis-angle vector (3,) of a rotation matrix."""
    cos = max(-1.0, min(1.0, 0.5 * (np.trace(rot) - 1.0)))
    angle = math.acos(cos)
    w = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    if angle < 1e-9:
        return 0.5 * w
    if math.pi - angle < 1e-6:
        # Near a half turn: the axis from the symmetric part.
        axis = np.sqrt(np.maximum(np.diag(rot) + 1.0, 0.0) / 2.0)
        k = int(np.argmax(axis))
        axis = (rot[:, k] + np.eye(3)[k]) / (2.0 * axis[k])
        return angle * axis / np.linalg.norm(axis)
    return angle * w / (2.0 * math.sin(angle))


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrix of an axis-angle vector (Rodrigues)."""
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3)
    k = np.asarray(v) / angle
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * kx + (1.0 - math.cos(angle)) * kx @ kx


def smoothstep(u: float) -> float:
    """Cosine ease from 0 to 1 over u in [0, 1] (clipped), zero slope at both ends."""
    u = min(max(u, 0.0), 1.0)
    return 0.5 - 0.5 * math.cos(math.pi * u)


def blend_pose(a: np.ndarray, b: np.ndarray, u: float) -> np.ndarray:
    """Eased blend of two poses; the box of joint limits is convex, so it stays inside."""
    s = smoothstep(u)
    return (1.0 - s) * a + s * b


@dataclass
class SmoothWrist:
    """A wrist that follows a (jumping) goal like a human arm: critically damped, speed and acceleration capped.

    The goal may change every call (closed loop on the scene); the wrist keeps
    its velocity continuous, so the motion is smooth whatever the sampling rate.
    """

    pos: np.ndarray
    rot: np.ndarray
    omega: float = 12.0  # rad/s natural frequency of the position follower
    max_speed: float = MAX_WRIST_SPEED - OFFSET_RATE  # room for the offset correction on top
    max_accel: float = MAX_WRIST_ACCEL
    max_angular_speed: float = MAX_WRIST_ANGULAR_SPEED
    rot_rate: float = 8.0  # 1/s exponential approach of the orientation
    vel: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def update(self, goal_pos: np.ndarray, goal_rot: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` towards the goal pose."""
        if dt <= 0.0:
            return
        # Sub-steps keep the follower stable and rate-independent at 25-50 Hz.
        n = max(1, math.ceil(dt / 0.005))
        h = dt / n
        for _ in range(n):
            acc = self.omega**2 * (goal_pos - self.pos) - 2.0 * self.omega * self.vel
            a = float(np.linalg.norm(acc))
            if a > self.max_accel:
                acc *= self.max_accel / a
            self.vel = self.vel + h * acc
            v = float(np.linalg.norm(self.vel))
            if v > self.max_speed:
                self.vel *= self.max_speed / v
            self.pos = self.pos + h * self.vel
        err = rotvec_from_matrix(goal_rot @ self.rot.T)
        angle = float(np.linalg.norm(err))
        step = min(angle * (1.0 - math.exp(-self.rot_rate * dt)), self.max_angular_speed * dt)
        if angle > 1e-9:
            self.rot = matrix_from_rotvec(err * (step / angle)) @ self.rot


@dataclass
class SmoothPose:
    """Finger pose following a goal with bounded joint speed (first-order, rate limited)."""

    pose: np.ndarray
    rate: float = 12.0  # 1/s exponential approach
    max_speed: float = MAX_JOINT_SPEED

    def update(self, goal: np.ndarray, dt: float) -> None:
        """Advance by ``dt`` towards ``goal`` (15, 3)."""
        if dt <= 0.0:
            return
        step = (goal - self.pose) * (1.0 - math.exp(-self.rate * dt))
        np.clip(step, -self.max_speed * dt, self.max_speed * dt, out=step)
        self.pose = clip_pose(self.pose + step)


class TaskScript(ABC):
    """Synthetic human motion for one task, closed loop on the scene."""

    duration: float  # seconds of motion the script needs (<= the env's horizon * control_dt)

    @abstractmethod
    def reset(self, env, rng: np.random.Generator) -> None:
        """Start a new episode; ``env`` is the unwrapped ManyHandsEnv right after reset."""

    @abstractmethod
    def __call__(self, env, t: float) -> HandTarget:
        """The operator's hand at ``t`` seconds since the task motion began (reads the scene from env)."""


class SmoothScript(TaskScript):
    """A script whose wrist and fingers follow per-phase goals through the smooth followers.

    Subclasses implement :meth:`goal` (wrist goal pose and finger goal pose at
    time t); this class starts at the robot's start pose and moves smoothly.
    """

    duration: float = 5.0

    def __init__(self, shape) -> None:
        self.shape = shape
        self.skeleton = shape.rest_skeleton()
        self._wrist: SmoothWrist | None = None
        self._pose: SmoothPose | None = None
        self._t = 0.0

    def reset(self, env, rng: np.random.Generator) -> None:
        """Start from the robot's start pose, flat hand."""
        self.rng = rng
        self.start_pos = np.asarray(env.wrist_pos, dtype=float).copy()
        self.start_rot = quat_to_mat(np.asarray(env.wrist_quat, dtype=float))
        self._wrist = SmoothWrist(self.start_pos.copy(), self.start_rot.copy(), **self.wrist_params())
        self._pose = SmoothPose(np.zeros((N_JOINTS, 3)))
        self._t = 0.0
        self.offset = np.zeros(3)  # robot wrist minus operator command, as the operator perceives it
        self._last_out: np.ndarray | None = None
        # Scripts switch this on while the hand moves free of contact (a held or
        # pushing hand sits off its command because of the force, not a bias).
        self.watch_offset = False
        self.setup(env, rng)

    def wrist_params(self) -> dict:
        """Keyword overrides of :class:`SmoothWrist` for this task."""
        return {}

    def setup(self, env, rng: np.random.Generator) -> None:
        """Task-specific planning at reset (reads the scene)."""

    @abstractmethod
    def goal(self, env, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Wrist goal position (3,), rotation (3, 3) and finger goal pose (15, 3) at time t."""

    def __call__(self, env, t: float) -> HandTarget:
        """Advance the followers to ``t`` and return the operator's hand."""
        if self._wrist is None or self._pose is None:
            raise RuntimeError("call reset(env, rng) before sampling the script")
        dt = t - self._t
        if dt > 0.0:
            self._watch_own_hand(env, dt)
            pos, rot, pose = self.goal(env, t)
            self._wrist.update(pos, rot, dt)
            self._pose.update(clip_pose(pose), dt)
            self._t = t
        out = self._wrist.pos - self.offset
        self._last_out = out
        return HandTarget(out.copy(), self._wrist.rot.copy(), self._pose.pose.copy())

    def _watch_own_hand(self, env, dt: float) -> None:
        """Learn where the robot hand is relative to where the operator means it (the operator view).

        A person teleoperating sees the robot hand sit a little off their own
        (calibration, depth error) and shifts their hand to put it where they
        want it. Estimated only while the hand is nearly still (during motion the
        difference is mostly control lag), slowly, and bounded.
        """
        if not self.watch_offset or self._last_out is None:
            return
        if float(np.linalg.norm(self._wrist.vel)) > OFFSET_STILL_SPEED:
            return
        actual, _ = wrist_pose_actual(env)
        bias = actual - self._last_out  # what the robot adds to the operator's command
        gain = 1.0 - math.exp(-dt / OFFSET_TIME_CONSTANT)
        step = np.clip(gain * (bias - self.offset), -OFFSET_RATE * dt, OFFSET_RATE * dt)
        self.offset = np.clip(self.offset + step, -MAX_OFFSET, MAX_OFFSET)


def wrist_pose_actual(env) -> tuple[np.ndarray, np.ndarray]:
    """The robot's actual wrist (root body) position and rotation in the world."""
    body = env.model.body(env.hand.root_body).id
    return env.data.xpos[body].copy(), env.data.xmat[body].reshape(3, 3).copy()


@dataclass(frozen=True)
class TargetNoise:
    """Perturbations of the script's targets standing in for perception error (robustness checks).

    A per-episode wrist position bias (a calibration / depth error), per-frame
    wrist jitter, and per-frame finger-angle noise (all Gaussian std), and a
    latency of a few control steps.
    """

    # Defaults measured on the perception pipeline (ScriptedOperator + TeleopSession,
    # 4 mm landmark noise): per-frame wrist orientation error ~4 deg std, position ~3 mm,
    # finger angles ~0.1 rad, a few mm of bias.
    wrist_bias: float = 0.005  # m
    wrist_jitter: float = 0.003  # m
    wrist_rot_jitter: float = 0.07  # rad
    pose_jitter: float = 0.1  # rad
    delay_steps: int = 2  # control steps of latency (camera + detector + fitting)

    @classmethod
    def mild(cls) -> TargetNoise:
        """A gentler perturbation (1 deg orientation jitter): grasp-offset and latency robustness only."""
        return cls(wrist_jitter=0.002, wrist_rot_jitter=0.02, pose_jitter=0.03)

    def sampler(self, rng: np.random.Generator):
        """A function HandTarget -> perturbed (and delayed) HandTarget for one episode."""
        bias = rng.normal(0.0, self.wrist_bias, 3)
        queue: list[HandTarget] = []

        def perturb(target: HandTarget) -> HandTarget:
            queue.append(target)
            target = queue.pop(0) if len(queue) > self.delay_steps else queue[0]
            pos = target.wrist_pos + bias + rng.normal(0.0, self.wrist_jitter, 3)
            rot = matrix_from_rotvec(rng.normal(0.0, self.wrist_rot_jitter, 3)) @ target.wrist_rot
            pose = clip_pose(target.pose + rng.normal(0.0, self.pose_jitter, target.pose.shape))
            return HandTarget(pos, rot, pose)

        return perturb


def run_direct(
    env, script: TaskScript, seed: int, horizon: int | None = None, noise: TargetNoise | None = None
) -> dict:
    """Drive ``env`` (unwrapped) with ``script`` directly, no perception; the episode's outcome.

    Target k is ``script(env, k * env.control_dt)``, sent with confidence 1. With
    ``noise`` the targets are perturbed (the script still sees the true scene).
    Returns ``success`` (final), ``stage1``/``stage2`` (reached at any step),
    ``stage1_time``/``stage2_time``/``success_time`` (seconds of first reach, or None)
    and ``unstable``.
    """
    teleop = TeleopDriver(env)
    teleop.reset(seed=seed)
    script.reset(env, np.random.default_rng(seed))
    perturb = noise.sampler(np.random.default_rng([seed, 7])) if noise is not None else None
    horizon = int(horizon or env.horizon)
    first: dict[str, float | None] = {"stage1": None, "stage2": None, "success": None}
    info: dict = {"success": False}
    unstable = False
    for k in range(horizon):
        t = k * env.control_dt
        target = script(env, t)
        if perturb is not None:
            target = perturb(target)
        _, _, _, _, info = teleop.step(target.root_target(), target.pose.ravel(), 1.0)
        for key, when in first.items():
            if info.get(key) and when is None:
                first[key] = t
        if info.get("unstable"):
            unstable = True
            break
    return {
        "success": bool(info["success"]) and not unstable,
        "stage1": first["stage1"] is not None,
        "stage2": first["stage2"] is not None,
        "stage1_time": first["stage1"],
        "stage2_time": first["stage2"],
        "success_time": first["success"],
        "unstable": unstable,
    }


def make_task_env(task: str, shape, object: str | None = None, **kwargs):
    """The unwrapped env of a scripted task for an operator's customized hand.

    ``task`` is "relocate" (``object`` one of the YCB names; objects come at a
    random yaw), "flip" or "door"; ``kwargs`` go to the env.
    """
    import gymnasium

    import manyhands.sim  # noqa: F401  (registers the ids)

    hand = {"hand": "customized", "hand_kwargs": {"shape": shape}}
    if task == "relocate":
        kwargs.setdefault("object_yaw_range", math.pi)
        env = gymnasium.make("manyhands/Relocate-v0", object=object or "tomato_soup_can", **hand, **kwargs)
    elif task == "flip":
        env = gymnasium.make("manyhands/FlipMug-v0", **hand, **kwargs)
    elif task == "door":
        env = gymnasium.make("manyhands/OpenDoor-v0", **hand, **kwargs)
    else:
        raise UserError(f"unknown task {task!r}")
    return env.unwrapped


def pose_in_limits(pose: np.ndarray) -> bool:
    """Whether a pose (15, 3) is inside the hand model's limits."""
    return bool(np.all(pose >= POSE_LOWER - 1e-9) and np.all(pose <= POSE_UPPER + 1e-9))
