"""The safety layer in front of every real command: limits, workspace, table, watchdog, e-stop, slow mode.

:class:`SafeRobot` wraps any :class:`~manyhands.real.robot.Robot` and is one itself. Each
arm or hand target passes, in order:

1. joint position limits: the target is clamped into range;
2. velocity and acceleration limits: the step from the last command that went out is
   limited per joint (with a braking profile, so a stop at the target needs no more
   than the acceleration limit); slow mode scales both limits down;
3. palm step: the palm may move at most ``palm_step`` per command (the vendor's servo
   guide asks for steps under 10 mm); the joint step is scaled down to keep it;
4. workspace box and table: forward kinematics of the commanded state (arm and hand,
   the xarm6_allegro model) must keep the palm inside the box and the palm, knuckles and
   fingertips ``table_margin`` above the table; a step that leaves the safe set, or
   goes deeper out of it, is refused and the last safe command is held instead.

A watchdog holds the last safe command when no fresh command or state has come for
``watchdog_hold`` seconds and stops the robot after ``watchdog_stop``. An :class:`EStop`
(SIGINT, the keyboard, the web console's ``{"type": "estop"}``) stops it at once. Every
intervention is logged in :attr:`SafeRobot.events`.

Positions are in the arm base frame (the xarm6_allegro model's world): z up, the base
at the origin, the table top at ``table_z``.
"""

from __future__ import annotations

import os
import select
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from manyhands.errors import UserError
from manyhands.real import allegro_can, xarm
from manyhands.real.robot import ArmTarget, HandTarget, JointState, Robot, RobotStopped
from manyhands.robots.xarm6 import build_xarm6_allegro

# Points checked against the table: the palm, knuckles (pip/mcp) and the four tips.
TABLE_SITES = ("palm", "ff_pip", "mf_pip", "rf_pip", "th_mcp", "ff_tip", "mf_tip", "rf_tip", "th_tip")
PALM_SITE = "palm"


@dataclass(frozen=True)
class SafetyConfig:
    """Every limit the safety layer enforces (rad, rad/s, rad/s^2, m, s)."""

    arm_lower: tuple[float, ...] = tuple(xarm.LOWER)
    arm_upper: tuple[float, ...] = tuple(xarm.UPPER)
    arm_velocity: float = 1.0  # a quarter of the controller's 4 rad/s default: teleoperation, not racing
    arm_acceleration: float = 5.0
    hand_lower: tuple[float, ...] = tuple(allegro_can.LOWER)
    hand_upper: tuple[float, ...] = tuple(allegro_can.UPPER)
    hand_velocity: float = allegro_can.VELOCITY_LIMIT
    hand_acceleration: float = 200.0
    palm_step: float = 0.01  # m per command
    workspace_lo: tuple[float, float, float] = (0.15, -0.5, 0.0)
    workspace_hi: tuple[float, float, float] = (0.85, 0.5, 1.0)
    table_z: float = 0.0
    table_margin: float = 0.03
    watchdog_hold: float = 0.1
    watchdog_stop: float = 0.5  # s of staleness (from the last fresh command or state) before stop()
    slow: bool = False
    slow_scale: float = 0.25  # velocity and acceleration limits in slow mode, as a fraction
    # The arm pose the hand's table check assumes on a hand without an arm; None: no check.
    fixed_arm_q: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        positive = ("arm_velocity", "arm_acceleration", "hand_velocity", "hand_acceleration", "palm_step",
                    "watchdog_hold", "watchdog_stop", "slow_scale")
        for name in positive:
            if not getattr(self, name) > 0:
                raise UserError(f"safety {name} must be positive, got {getattr(self, name)!r}")
        if self.watchdog_stop < self.watchdog_hold:
            raise UserError("safety watchdog_stop must not be shorter than watchdog_hold")
        if self.slow_scale > 1:
            raise UserError(f"safety slow_scale is a fraction of the limits (<= 1), got {self.slow_scale!r}")
        if np.any(np.asarray(self.workspace_lo) >= np.asarray(self.workspace_hi)):
            raise UserError("safety workspace: every lower corner coordinate must be below the upper one")

    def scale(self) -> float:
        """The factor on velocity and acceleration limits (slow mode or not)."""
        return self.slow_scale if self.slow else 1.0


class Kinematics:
    """Forward kinematics of the xarm6_allegro model: site positions of an (arm q, hand q in CAN order)."""

    def __init__(self) -> None:
        self.model = build_xarm6_allegro().compile()
        self.data = mujoco.MjData(self.model)
        m = self.model
        self._arm = [m.jnt_qposadr[m.joint(f"joint{i}").id] for i in range(1, 7)]
        self._hand = [m.jnt_qposadr[m.joint(j).id] for j in allegro_can.JOINT_NAMES]
        self._sites = [m.site(s).id for s in TABLE_SITES]
        mujoco.mj_resetDataKeyframe(m, self.data, m.key("home").id)

    def points(self, arm_q, hand_q) -> np.ndarray:
        """Positions (len(TABLE_SITES) x 3) of the checked sites; the palm first."""
        self.data.qpos[self._arm] = arm_q
        self.data.qpos[self._hand] = hand_q
        mujoco.mj_kinematics(self.model, self.data)
        return self.data.site_xpos[self._sites].copy()


@dataclass(frozen=True)
class Event:
    """One intervention of the safety layer."""

    t: float
    kind: str  # "position", "velocity", "palm_step", "workspace", "table", "hold", "stop", ...
    detail: str


@dataclass
class _Part:
    """The last command that went out for the arm or the hand, and its velocity."""

    lower: np.ndarray
    upper: np.ndarray
    q: np.ndarray | None = None
    v: np.ndarray | None = None
    t: float | None = None
    sent: bool = False  # at least one command went out (so a hold has something to repeat)
    dt_next: float = 1.0  # the step time of the command being checked
    t_next: float = 0.0


def limit_step(q_prev, v_prev, target, dt: float, vmax: float, amax: float) -> np.ndarray:
    """The velocity per joint towards ``target``: braking profile, then acceleration and velocity limits."""
    d = target - q_prev
    # The fastest speed from which steps slowing by amax dt each still stop at the target
    # (v dt + (v - a dt) dt + ... <= d), so no step overshoots it.
    half = 0.5 * amax * dt
    brake = np.sqrt(half * half + 2.0 * amax * np.abs(d)) - half
    v = np.sign(d) * np.minimum(np.abs(d) / dt, brake)
    v = np.clip(v, v_prev - amax * dt, v_prev + amax * dt)
    return np.clip(v, -vmax, vmax)


class SafeRobot:
    """A :class:`Robot` whose every command has passed the safety checks; see the module docstring."""

    def __init__(
        self,
        robot: Robot,
        config: SafetyConfig | None = None,
        estop: EStop | None = None,
        kinematics: Kinematics | None = None,
        clock: Callable[[], float] = time.monotonic,
        watchdog: bool = True,
    ) -> None:
        self.robot, self.config = robot, config or SafetyConfig()
        self.n_arm, self.n_hand, self.rate_hz = robot.n_arm, robot.n_hand, robot.rate_hz
        c = self.config
        if self.n_arm and len(c.arm_lower) != self.n_arm:
            raise UserError(f"safety arm limits: {len(c.arm_lower)} joints, the robot has {self.n_arm}")
        self.kin = kinematics or Kinematics()
        self.clock = clock
        self.events: deque[Event] = deque(maxlen=10000)
        self.estop = estop or EStop()
        self._arm = _Part(np.asarray(c.arm_lower, float), np.asarray(c.arm_upper, float))
        self._hand = _Part(np.asarray(c.hand_lower, float), np.asarray(c.hand_upper, float))
        self._lock = threading.RLock()  # re-entrant: a stop may come from a signal handler in this thread
        self._stopped = False
        self.holding = False
        state = robot.read()
        now = clock()
        self._last_command = now
        self._last_state = now
        self._init_part(self._arm, state.arm_q, now)
        # A robot without the hand still needs finger positions for the kinematics: the hand open.
        self._init_part(self._hand, state.hand_q if self.n_hand else np.zeros(len(c.hand_lower)), now)
        self._watch_stop = threading.Event()
        self._watcher = None
        if watchdog:
            self._watcher = threading.Thread(target=self._watch, name="manyhands-watchdog", daemon=True)
            self._watcher.start()
        # Last: an e-stop already triggered stops this robot at once (add() calls back then).
        self.estop.add(self._on_estop)

    @staticmethod
    def _init_part(part: _Part, q: np.ndarray, now: float) -> None:
        if q.size:
            part.q, part.v, part.t = np.clip(q, part.lower, part.upper), np.zeros(q.size), now

    def _event(self, kind: str, detail: str) -> None:
        self.events.append(Event(self.clock(), kind, detail))

    def events_of(self, kind: str) -> list[Event]:
        """The logged interventions of one kind."""
        return [e for e in list(self.events) if e.kind == kind]

    def set_slow(self, slow: bool) -> None:
        """Switch slow mode on or off."""
        self.config = replace(self.config, slow=slow)

    # ------------------------------------------------------------------ Robot protocol
    def read(self) -> JointState:
        """The robot's state; a fresh stamp feeds the watchdog."""
        state = self.robot.read()
        with self._lock:
            if state.stamp > self._state_stamp_seen:
                self._state_stamp_seen = state.stamp
                self._last_state = self.clock()
        return state

    _state_stamp_seen = -np.inf

    def send_arm(self, target: ArmTarget) -> np.ndarray:
        """Check, limit and send an arm target; returns the command that went out."""
        q = ArmTarget.of(target.q, self.n_arm).q if self.n_arm else None
        if q is None:
            raise UserError("this robot has no arm joints")
        with self._lock:
            if not self._check_running():
                return self._arm.q.copy()
            out = self._limited(self._arm, q, "arm", self.config.arm_velocity, self.config.arm_acceleration)
            out = self._palm_step(out)
            out = self._checked_pose(out, self._hand.q, "arm")
            self._commit(self._arm, out)
            self.robot.send_arm(ArmTarget(out))
            return out

    def send_hand(self, target: HandTarget) -> np.ndarray:
        """Check, limit and send a hand target; returns the command that went out."""
        q = HandTarget.of(target.q, self.n_hand).q if self.n_hand else None
        if q is None:
            raise UserError("this robot has no hand joints")
        with self._lock:
            if not self._check_running():
                return self._hand.q.copy()
            out = self._limited(self._hand, q, "hand", self.config.hand_velocity, self.config.hand_acceleration)
            arm_q = self._arm.q if self.n_arm else self.config.fixed_arm_q
            if arm_q is not None:
                out = self._checked_pose(np.asarray(arm_q, float), out, "hand")
            self._commit(self._hand, out)
            self.robot.send_hand(HandTarget(out))
            return out

    def stop(self, reason: str = "stop()") -> None:
        """Stop the robot now; every later command raises RobotStopped."""
        with self._lock:
            if self._stopped:
                return
            self._stopped = True
            self._event("stop", reason)
            self.robot.stop()

    def close(self) -> None:
        """End the watchdog thread and leave the e-stop (the robot is left as it is)."""
        self.estop.remove(self._on_estop)
        self._watch_stop.set()
        if self._watcher is not None:
            self._watcher.join(timeout=1.0)

    @property
    def stopped(self) -> bool:
        """True once stopped (by stop(), the watchdog or the e-stop)."""
        return self._stopped

    # ------------------------------------------------------------------ the checks
    def _check_running(self) -> bool:
        """Raise if stopped; False while a hold for a stale state lasts (the command is not sent)."""
        if self._stopped or self.estop.triggered:
            raise RobotStopped(f"the robot is stopped ({self.estop.reason or 'safety stop'})")
        now = self.clock()
        self._last_command = now
        if self.holding:
            if now - self._last_state > self.config.watchdog_hold:
                return False  # no fresh state: commands computed from an old one stay out
            self.holding = False
            self._event("resume", "fresh command and state after a hold")
        return True

    def _limited(self, part: _Part, q: np.ndarray, what: str, vmax: float, amax: float) -> np.ndarray:
        clamped = np.clip(q, part.lower, part.upper)
        if np.any(clamped != q):
            joints = np.flatnonzero(clamped != q).tolist()
            self._event("position", f"{what} joints {joints} clamped into their range")
        now = self.clock()
        period = 1.0 / self.rate_hz
        # The time since the last command, but no more than one period: a late loop must not
        # buy a bigger step, and a fast one gets proportionally smaller steps.
        dt = min(max(now - part.t, 1e-4), period)
        scale = self.config.scale()
        v = limit_step(part.q, part.v, clamped, dt, vmax * scale, amax * scale)
        out = np.clip(part.q + v * dt, part.lower, part.upper)
        if np.max(np.abs(out - clamped)) > 1e-9:
            self._event("velocity", f"{what} step limited (max {np.max(np.abs(out - clamped)):.4f} rad short)")
        part.dt_next, part.t_next = dt, now
        return out

    def _palm_step(self, arm_q: np.ndarray) -> np.ndarray:
        start = self.kin.points(self._arm.q, self._hand.q)[0]
        out = arm_q
        for _ in range(3):  # the palm is nearly linear in a small joint step; a few rescalings settle it
            moved = np.linalg.norm(self.kin.points(out, self._hand.q)[0] - start)
            if moved <= self.config.palm_step * 1.001:
                break
            out = self._arm.q + (out - self._arm.q) * (self.config.palm_step / moved)
            self._event("palm_step", f"palm step {moved * 1000:.1f} mm scaled to {self.config.palm_step * 1000:.0f} mm")
        return out

    def _violation(self, arm_q, hand_q) -> tuple[float, str]:
        """How far (m) the state is outside the safe set, and what it breaks."""
        pts = self.kin.points(arm_q, hand_q)
        lo, hi = np.asarray(self.config.workspace_lo), np.asarray(self.config.workspace_hi)
        box = float(np.sum(np.maximum(lo - pts[0], 0) + np.maximum(pts[0] - hi, 0)))
        floor = self.config.table_z + self.config.table_margin
        table = float(np.sum(np.maximum(floor - pts[:, 2], 0)))
        kind = "workspace" if box > 0 else "table" if table > 0 else ""
        return box + table, kind

    def _checked_pose(self, arm_q, hand_q, what: str):
        """The commanded part if the pose is safe (or safer than now), else the last safe command."""
        new, kind = self._violation(arm_q, hand_q)
        if new <= 0:
            return arm_q if what == "arm" else hand_q
        old, _ = self._violation(self._arm.q if self.n_arm else arm_q, self._hand.q)
        if new < old - 1e-6:
            return arm_q if what == "arm" else hand_q  # moving back towards the safe set
        part = self._arm if what == "arm" else self._hand
        self._event(kind, f"{what} command refused: {kind} by {new * 1000:.1f} mm; holding the last safe command")
        return part.q.copy()

    def _commit(self, part: _Part, out: np.ndarray) -> None:
        part.v = (out - part.q) / part.dt_next
        part.q, part.t, part.sent = out.copy(), part.t_next, True

    # ------------------------------------------------------------------ watchdog and e-stop
    def _watch(self) -> None:
        c = self.config
        while not self._watch_stop.wait(0.005):
            if self._stopped:
                return
            now = self.clock()
            if now - self._last_state > c.watchdog_hold / 2:
                self._poll_state()
            stale_cmd, stale_state = now - self._last_command, now - self._last_state
            stale = max(stale_cmd, stale_state)
            what = "command" if stale_cmd >= stale_state else "state"
            if stale > c.watchdog_stop:
                self.stop(f"watchdog: no fresh {what} for {stale * 1000:.0f} ms")
                return
            if stale > c.watchdog_hold and not self.holding:
                self._hold(f"no fresh {what} for {stale * 1000:.0f} ms")

    def _poll_state(self) -> None:
        try:
            self.read()
        except Exception as exc:  # noqa: BLE001 -- a failing read is a stale state; staleness stops
            self._event("state", f"read failed: {exc}")

    def _hold(self, why: str) -> None:
        with self._lock:
            if self._stopped:
                return
            self.holding = True
            self._event("hold", why)
            # Repeat the last safe command: the arm's servo and the hand's PD stay where they were sent.
            if self.n_arm and self._arm.sent:
                self._arm.v = np.zeros(self.n_arm)
                self.robot.send_arm(ArmTarget(self._arm.q.copy()))
            if self.n_hand and self._hand.sent:
                self._hand.v = np.zeros(self.n_hand)
                self.robot.send_hand(HandTarget(self._hand.q.copy()))

    def _on_estop(self, source: str) -> None:
        self.stop(f"e-stop: {source}")


@dataclass
class EStop:
    """An emergency stop shared by the keyboard, the web console and SIGINT; triggering it stops every robot added."""

    reason: str | None = None
    _callbacks: list = field(default_factory=list)
    _event: threading.Event = field(default_factory=threading.Event)  # set on trigger
    _done: threading.Event = field(default_factory=threading.Event)  # set once every callback ran
    _closed: threading.Event = field(default_factory=threading.Event)  # set by close(): the key watcher ends
    _keys: threading.Thread | None = None
    _previous_sigint: object = None

    @property
    def triggered(self) -> bool:
        """True once triggered."""
        return self._event.is_set()

    def add(self, callback: Callable[[str], None]) -> None:
        """Call ``callback(source)`` on trigger; at once if it was triggered already (what it guards must stop)."""
        self._callbacks.append(callback)
        if self._event.is_set():
            callback(self.reason or "e-stop")

    def remove(self, callback: Callable[[str], None]) -> None:
        """Stop calling ``callback`` (its robot is gone); unknown callbacks are ignored."""
        try:
            self._callbacks.remove(callback)
        except ValueError:
            pass

    def trigger(self, source: str, background: bool = False) -> None:
        """Stop everything now (``background``: from a thread of its own, as a signal handler needs)."""
        if self._event.is_set():
            return
        self.reason = source
        self._event.set()  # first, so every later command is refused at once

        def run() -> None:
            for callback in list(self._callbacks):  # a copy: a robot may leave (remove) meanwhile
                try:
                    callback(source)
                except Exception as exc:  # noqa: BLE001 -- one failing must not keep the others going
                    print(f"manyhands: e-stop: {exc}", file=sys.stderr)
            self._done.set()
        if background:
            # A signal handler runs inside whatever the main thread was doing, maybe halfway
            # through a CAN write: stop from a thread that waits for that write to finish.
            threading.Thread(target=run, name="manyhands-estop", daemon=True).start()
        else:
            run()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until triggered and every robot stopped (or the timeout); returns whether it was."""
        return self._done.wait(timeout)

    # ------------------------------------------------------------------ the hooks
    def install_sigint(self) -> None:
        """Make Ctrl-C (SIGINT) trigger the stop; a second Ctrl-C acts as before (main thread only)."""
        self._previous_sigint = signal.signal(signal.SIGINT, self._on_sigint)

    def uninstall_sigint(self) -> None:
        """Put back the SIGINT handler there was."""
        if self._previous_sigint is not None:
            signal.signal(signal.SIGINT, self._previous_sigint)
            self._previous_sigint = None

    def _on_sigint(self, signum, frame) -> None:
        self.uninstall_sigint()
        self.trigger("SIGINT", background=True)

    def console_message(self, message: dict) -> bool:
        """Handle a web-console message; ``{"type": "estop"}`` triggers. Returns whether it was one."""
        if isinstance(message, dict) and message.get("type") == "estop":
            self.trigger("web console")
            return True
        return False

    def watch_keyboard(self, fd: int | None = None, keys: str = " q\x1b") -> threading.Thread:
        """Trigger on any of ``keys`` (space, q, Esc) read from ``fd`` (stdin, in cbreak mode on a terminal)."""
        fd = sys.stdin.fileno() if fd is None else fd
        thread = threading.Thread(target=self._read_keys, args=(fd, keys), name="manyhands-estop-keys", daemon=True)
        thread.start()
        self._keys = thread
        return thread

    def close(self) -> None:
        """End the hooks: the key watcher (its terminal back as it was) and the SIGINT handler; a trigger stays."""
        self._closed.set()
        self.uninstall_sigint()
        if self._keys is not None and self._keys is not threading.current_thread():
            self._keys.join(timeout=1.0)

    def _read_keys(self, fd: int, keys: str) -> None:
        restore = _cbreak(fd)
        try:
            while not self.triggered and not self._closed.is_set():
                ready, _, _ = select.select([fd], [], [], 0.05)
                if not ready:
                    continue
                try:
                    chunk = os.read(fd, 64)
                except OSError:  # the terminal went away (a closed pty reads as EIO)
                    return
                if not chunk:
                    return  # end of input: no keyboard to watch
                if any(k in chunk.decode("latin-1") for k in keys):
                    self.trigger("keyboard")
        finally:
            restore()


def _cbreak(fd: int) -> Callable[[], None]:
    """Put a terminal in cbreak mode (keys without Enter); returns the undo. No-op on a pipe."""
    if not os.isatty(fd):
        return lambda: None
    import termios
    import tty

    saved = termios.tcgetattr(fd)
    tty.setcbreak(fd)
    return lambda: termios.tcsetattr(fd, termios.TCSADRAIN, saved)
