"""The twin: a MuJoCo xArm6 + Allegro stepped in real time, standing in for the hardware behind the real protocols.

The twin replaces only the hardware. The Allegro twin (:mod:`manyhands.real.twin_allegro`)
answers the hand's CAN protocol on a python-can bus, so the real
:class:`~manyhands.real.allegro_can.AllegroCAN` driver is what runs against it; the
xArm twin (:mod:`manyhands.real.twin_xarm`) answers the SDK's method names and return
codes, so the real :class:`~manyhands.real.xarm.XArm` driver runs above it.

Physics: the ``xarm6_allegro`` model of :mod:`manyhands.robots.xarm6` with the arm's
position servos kept (the xArm controller closes its own loop) and the finger
actuators turned into torque motors (the Allegro takes PWM, not positions). A PWM
count becomes torque through :data:`NM_PER_PWM`, an assumption: no public source gives
the Allegro's N m per PWM count, so we take the model's 0.7 N m motor limit as the
torque of the full-scale 1200 counts (docs/sim2real/robots.md).

Every command that reaches the twin's "hardware" is recorded in :attr:`Twin.sent`
(time, kind, values), which is what the safety tests read to show what went out.
:class:`TwinGap` holds the deliberate offsets between twin and model; part 4 grows it
into the reality-gap simulator.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Self

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.real.allegro_can import JOINT_NAMES, N_JOINTS, TORQUE_TO_PWM
from manyhands.robots.allegro import DEFAULT_FORCE_LIMIT
from manyhands.robots.xarm6 import HOME_ARM, build_xarm6_allegro
from manyhands.sim.dynamics import refresh_mass_constants

# Assumed: the model's motor limit (0.7 N m) is what the full-scale 1200 PWM counts give.
NM_PER_PWM = DEFAULT_FORCE_LIMIT / TORQUE_TO_PWM[4]
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 7))
TIP_SITES = ("ff_tip", "mf_tip", "rf_tip", "th_tip")


@dataclass(frozen=True)
class TwinGap:
    """Deliberate differences between the twin's physics and the model the policy knows."""

    hand_torque_scale: float = 1.0  # true torque of a PWM count / the assumed NM_PER_PWM
    hand_friction: float = 0.0  # N m of dry friction added on every finger joint
    hand_damping_scale: float = 1.0
    mass_scale: float = 1.0  # every body's mass
    arm_kp_scale: float = 1.0  # stiffness of the arm's position servos
    encoder_offset: tuple[float, ...] = ()  # rad added to each reported hand position (CAN order)
    command_latency: float = 0.0  # s between a command's arrival and its effect
    latency_jitter: float = 0.0  # s: each command waits command_latency + U(0, jitter), in arrival order
    seed: int = 0  # of the jitter draws

    def __post_init__(self) -> None:
        for name in ("hand_torque_scale", "hand_damping_scale", "mass_scale", "arm_kp_scale"):
            if not getattr(self, name) > 0:
                raise UserError(f"twin gap {name} must be positive, got {getattr(self, name)!r}")
        if self.hand_friction < 0 or self.command_latency < 0 or self.latency_jitter < 0:
            raise UserError("twin gap hand_friction, command_latency and latency_jitter must not be negative")
        if self.encoder_offset and len(self.encoder_offset) != N_JOINTS:
            raise UserError(f"twin gap encoder_offset: expected {N_JOINTS} values, got {len(self.encoder_offset)}")


@dataclass(frozen=True)
class TwinConfig:
    """How the twin is built and stepped."""

    timestep: float = 0.001  # s; finer than the model's 4 ms, for a 333 Hz torque loop on light fingers
    arm_q0: tuple[float, ...] = HOME_ARM
    hand_q0: tuple[float, ...] | None = None  # CAN order; None: the model's home key
    gap: TwinGap = field(default_factory=TwinGap)


@dataclass(frozen=True)
class Sent:
    """One command as it reached the twin's hardware."""

    t: float  # time.monotonic()
    kind: str  # "arm_q", "hand_pwm", "hand_servo", "hand_period", "arm_stop", ...
    values: tuple


class Twin:
    """A real-time MuJoCo xArm6 + Allegro; drivers reach it through the responders built on it.

    ``spec``: a scene holding the xarm6_allegro (e.g. a task env's ``spec_scene``, with its
    table and object; copied, not changed); None: the bare robot, its base at the origin.
    """

    def __init__(self, config: TwinConfig | None = None, spec: mujoco.MjSpec | None = None) -> None:
        self.config = config or TwinConfig()
        gap = self.config.gap
        spec = spec.copy() if spec is not None else build_xarm6_allegro().spec
        spec.option.timestep = self.config.timestep
        max_torque = TORQUE_TO_PWM[4] * NM_PER_PWM * gap.hand_torque_scale
        for name in JOINT_NAMES:
            act = spec.actuator(f"{name}_act")
            act.set_to_motor()
            act.ctrlrange = [-max_torque, max_torque]
            act.forcerange = [-max_torque, max_torque]
            joint = spec.joint(name)
            joint.frictionloss = gap.hand_friction
            joint.damping = joint.damping * gap.hand_damping_scale
        for name in ARM_JOINTS:
            act = spec.actuator(f"{name}_act")
            act.gainprm[0] *= gap.arm_kp_scale
            act.biasprm[1] *= gap.arm_kp_scale
        self.model = spec.compile()
        # Scaled after compiling: the spec's masses live on geoms, the model's on bodies.
        self.model.body_mass[:] *= gap.mass_scale
        self.model.body_inertia[:] *= gap.mass_scale
        refresh_mass_constants(self.model, mujoco.MjData(self.model))  # the mass matrix follows the masses
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self._arm_vadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in ARM_JOINTS])
        self._hand_qadr = np.array([m.jnt_qposadr[m.joint(j).id] for j in JOINT_NAMES])
        self._hand_vadr = np.array([m.jnt_dofadr[m.joint(j).id] for j in JOINT_NAMES])
        self._arm_act = np.array([m.actuator(f"{j}_act").id for j in ARM_JOINTS])
        self._hand_act = np.array([m.actuator(f"{j}_act").id for j in JOINT_NAMES])
        self.hand_lower = m.jnt_range[[m.joint(j).id for j in JOINT_NAMES], 0].copy()
        self.hand_upper = m.jnt_range[[m.joint(j).id for j in JOINT_NAMES], 1].copy()
        self._encoder_offset = np.asarray(gap.encoder_offset or np.zeros(N_JOINTS), dtype=float)
        self._reset()
        self.sent: list[Sent] = []
        self._pending: deque[tuple[float, Callable[[], None]]] = deque()
        self._rng = np.random.default_rng(gap.seed)
        self._last_due = 0.0
        self._periodic: dict[str, list] = {}  # name -> [period, next_due, fn]
        self._lock = threading.RLock()
        self._thread: threading.Thread | None = None
        self._running = threading.Event()
        self._t0 = 0.0
        self.steps = 0

    def _reset(self) -> None:
        m, d = self.model, self.data
        key = m.key("home").id
        mujoco.mj_resetDataKeyframe(m, d, key)
        d.qpos[self._arm_qadr] = self.config.arm_q0
        if self.config.hand_q0 is not None:
            if len(self.config.hand_q0) != N_JOINTS:
                raise UserError(f"twin hand_q0: expected {N_JOINTS} values, got {len(self.config.hand_q0)}")
            d.qpos[self._hand_qadr] = self.config.hand_q0
        d.ctrl[:] = 0.0
        d.ctrl[self._arm_act] = self.config.arm_q0
        mujoco.mj_forward(m, d)

    # ------------------------------------------------------------------ running
    def start(self) -> Twin:
        """Step in real time on a thread of its own (returns self)."""
        if self._thread is None:
            self._running.set()
            self._t0 = time.monotonic() - self.data.time
            self._thread = threading.Thread(target=self._run, name="manyhands-twin", daemon=True)
            self._thread.start()
        return self

    def close(self) -> None:
        """Stop the stepping thread."""
        self._running.clear()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def _run(self) -> None:
        while self._running.is_set():
            now = time.monotonic()
            with self._lock:
                self._apply_due(now)
                target = now - self._t0
                # Catch up with the wall clock, but never more than 50 ms per pass (a stalled
                # process should not freeze the twin's publishers while it steps).
                n = min(int((target - self.data.time) / self.model.opt.timestep), 50)
                for _ in range(max(n, 0)):
                    mujoco.mj_step(self.model, self.data)
                self.steps += max(n, 0)
                due = []
                for entry in self._periodic.values():
                    if now >= entry[1]:
                        entry[1] = max(entry[1] + entry[0], now - entry[0])
                        due.append(entry[2])
            for fn in due:
                fn()
            time.sleep(0.0005)

    def _apply_due(self, now: float) -> None:
        while self._pending and self._pending[0][0] <= now:
            self._pending.popleft()[1]()

    def every(self, name: str, period: float | None, fn: Callable[[], None] | None = None) -> None:
        """Call ``fn`` from the twin's thread every ``period`` seconds; a None period removes ``name``."""
        with self._lock:
            if period is None or period <= 0:
                self._periodic.pop(name, None)
            else:
                self._periodic[name] = [period, time.monotonic(), fn]

    # ------------------------------------------------------------------ hardware side
    def record(self, kind: str, values=()) -> None:
        """Log a command as it reached the hardware."""
        with self._lock:
            self.sent.append(Sent(time.monotonic(), kind, tuple(float(v) for v in np.ravel(values))))

    def sent_of(self, kind: str) -> list[Sent]:
        """The recorded commands of one kind, oldest first."""
        with self._lock:
            return [s for s in self.sent if s.kind == kind]

    def _later(self, fn: Callable[[], None]) -> None:
        gap = self.config.gap
        latency = gap.command_latency + (self._rng.uniform(0.0, gap.latency_jitter) if gap.latency_jitter else 0.0)
        if latency <= 0:
            fn()
        else:
            # Never before an earlier command: a link delays its frames, it does not reorder them.
            self._last_due = max(time.monotonic() + latency, self._last_due)
            self._pending.append((self._last_due, fn))

    def command_arm(self, q) -> None:
        """Set the arm servos' position targets (after the command latency)."""
        q = np.array(q, dtype=float)
        with self._lock:
            self.record("arm_q", q)

            def apply() -> None:
                self.data.ctrl[self._arm_act] = q
            self._later(apply)

    def command_hand_pwm(self, pwm) -> None:
        """Set the finger motor torques from PWM counts (CAN order, after the command latency)."""
        pwm = np.array(pwm, dtype=float)
        with self._lock:
            self.record("hand_pwm", pwm)
            torque = pwm * NM_PER_PWM * self.config.gap.hand_torque_scale

            def apply() -> None:
                self.data.ctrl[self._hand_act] = torque
            self._later(apply)

    def hold_arm(self) -> None:
        """Hold the arm where it is (a controller's stop)."""
        with self._lock:
            q = self.data.qpos[self._arm_qadr].copy()
            self.data.ctrl[self._arm_act] = q
            self._pending.clear()

    # ------------------------------------------------------------------ state
    def arm_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Arm joint positions and velocities."""
        with self._lock:
            return self.data.qpos[self._arm_qadr].copy(), self.data.qvel[self._arm_vadr].copy()

    def hand_state(self) -> tuple[np.ndarray, np.ndarray]:
        """Hand joint positions (as the encoders report them, CAN order) and velocities."""
        with self._lock:
            q = self.data.qpos[self._hand_qadr] + self._encoder_offset
            return q, self.data.qvel[self._hand_vadr].copy()

    def site_pos(self, name: str) -> np.ndarray:
        """World position of a model site (the bare robot's arm base stands at the origin)."""
        with self._lock:
            return self.data.site_xpos[self.model.site(name).id].copy()

    def place_free_body(self, joint: str, pos, quat) -> None:
        """Put a free-jointed body (the task object) at a world pose, at rest (the setup, not a command)."""
        with self._lock:
            j = self.model.joint(joint).id
            qadr, vadr = self.model.jnt_qposadr[j], self.model.jnt_dofadr[j]
            self.data.qpos[qadr:qadr + 3] = pos
            self.data.qpos[qadr + 3:qadr + 7] = np.asarray(quat, float) / np.linalg.norm(quat)
            self.data.qvel[vadr:vadr + 6] = 0.0
            mujoco.mj_forward(self.model, self.data)

    def body_pose(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """World position and quaternion of a body (ground truth: for evaluation, never for a policy)."""
        with self._lock:
            b = self.model.body(name).id
            return self.data.xpos[b].copy(), self.data.xquat[b].copy()

    def snapshot(self, data: mujoco.MjData) -> None:
        """Copy the current positions (and mocap poses) into ``data`` of the same model, for rendering."""
        with self._lock:
            data.qpos[:] = self.data.qpos
            data.mocap_pos[:] = self.data.mocap_pos
            data.mocap_quat[:] = self.data.mocap_quat
