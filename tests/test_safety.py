"""The safety layer: every limit gets a command that tries to break it, and the test shows what went out instead.

The robot is the real drivers (XArm, AllegroCAN) on the twin (TwinRig); the twin records every
command that reached its hardware, which is what "went out" means here.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from manyhands.errors import UserError
from manyhands.real import allegro_can as ac
from manyhands.real import xarm
from manyhands.real.robot import ArmTarget, HandTarget, RateLoop, RobotStopped
from manyhands.real.safety import EStop, Kinematics, SafeRobot, SafetyConfig
from manyhands.real.twin import TwinConfig
from manyhands.real.twin_rig import TwinRig
from manyhands.robots.xarm6 import HOME_ARM

PERIOD = 0.01  # the rig's arm streams at 100 Hz
REPO = Path(__file__).resolve().parents[1]
HAND_OPEN = np.clip(np.zeros(16), ac.LOWER, ac.UPPER)
HAND_CLOSED = np.clip(np.array([0.0, 1.2, 1.2, 1.0] * 3 + [1.2, 0.8, 0.8, 0.8]), ac.LOWER, ac.UPPER)


@pytest.fixture(scope="module")
def kin():
    return Kinematics()


def make(config=None, arm_q0=HOME_ARM, **kwargs):
    rig = TwinRig(TwinConfig(arm_q0=tuple(arm_q0)))
    safe = SafeRobot(rig.robot, config or SafetyConfig(), kinematics=kwargs.pop("kinematics", None), **kwargs)
    return rig, safe


def close(rig, safe):
    safe.close()
    rig.close()


def sent_arm(rig) -> np.ndarray:
    return np.array([s.values for s in rig.twin.sent_of("arm_q")])


def stream(safe, duration, arm=None, hand=None, read=True):
    """Send the same targets at 100 Hz for ``duration`` s; returns the commands that went out."""
    outs, loop = [], RateLoop(1.0 / PERIOD)

    def step(_t):
        if read:
            safe.read()
        outs.append((safe.send_arm(ArmTarget(arm)) if arm is not None else None,
                     safe.send_hand(HandTarget(hand)) if hand is not None else None))
    loop.run(step, duration)
    return outs


class FakeClock:
    """Advances one period per call of tick(): exact steps for the velocity / acceleration bounds."""

    def __init__(self):
        self.t = 1000.0

    def __call__(self):
        return self.t

    def tick(self):
        self.t += PERIOD


def wait_until(predicate, timeout: float = 1.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end and not predicate():
        time.sleep(0.005)
    return predicate()


def target_arm(delta, joint=0):
    q = np.array(HOME_ARM, dtype=float)
    q[joint] += delta
    return q


# ---------------------------------------------------------------- joint position limits


def test_arm_position_limit_clamps_the_target():
    start = target_arm(2 * np.pi - 0.05)  # J1 just inside +2 pi
    rig, safe = make(arm_q0=start)
    try:
        stream(safe, 0.4, arm=target_arm(7.5))  # 7.5 rad: beyond J1's range
        out = sent_arm(rig)
        assert np.all(out[:, 0] <= xarm.UPPER[0] + 1e-12)
        assert out[-1, 0] == pytest.approx(xarm.UPPER[0])  # what went out instead: the limit itself
        assert safe.events_of("position")
        assert not rig.twin.sent_of("arm_fault")  # the controller never saw an out-of-range target
    finally:
        close(rig, safe)


def test_hand_position_limit_clamps_the_target():
    rig, safe = make()
    try:
        outs = stream(safe, 0.5, hand=np.full(16, 3.0))
        hand_out = np.array([o[1] for o in outs])
        assert np.all(hand_out <= ac.UPPER + 1e-12)
        assert np.allclose(hand_out[-1], ac.UPPER)  # the PD's target went out at the limits
        time.sleep(0.2)
        assert np.all(rig.hand.read().hand_q <= ac.UPPER + 0.03)  # and the fingers stop there
    finally:
        close(rig, safe)


# ---------------------------------------------------------------- velocity and acceleration


def test_arm_velocity_limit_bounds_every_step():
    # A fake clock: on a loaded machine the real-time loop sends fewer, closer-spaced commands,
    # and how far the arm gets in 0.6 s of wall time says nothing about the limit.
    clock = FakeClock()
    rig, safe = make(SafetyConfig(arm_velocity=1.0), clock=clock, watchdog=False)
    try:
        for _ in range(60):  # 0.6 s of 100 Hz commands, each a 0.5 rad jump from home
            clock.tick()
            safe.send_arm(ArmTarget(target_arm(0.5)))
        out = sent_arm(rig)
        steps = np.abs(np.diff(out[:, 0]))
        assert steps.max() <= 1.0 * PERIOD + 1e-9  # never faster than 1 rad/s per 10 ms command
        assert out[-1, 0] - HOME_ARM[0] > 0.15  # but it does move on
        assert not rig.twin.sent_of("arm_fault")  # sent raw, the jump trips the controller's error 24
    finally:
        close(rig, safe)


def test_arm_acceleration_limit_ramps_up_and_brakes_without_overshoot():
    clock = FakeClock()
    config = SafetyConfig(arm_velocity=1.0, arm_acceleration=5.0)
    rig, safe = make(config, clock=clock, watchdog=False)
    try:
        goal = target_arm(0.15)
        for _ in range(40):
            clock.tick()
            safe.send_arm(ArmTarget(goal))
        out = np.concatenate([[HOME_ARM[0]], sent_arm(rig)[:, 0]])
        v = np.diff(out) / PERIOD
        assert v[0] == pytest.approx(5.0 * PERIOD)  # from rest: a dt in one step
        assert np.all(np.abs(np.diff(v)) <= 5.0 * PERIOD + 1e-9)  # speed changes by at most a dt
        assert out.max() <= goal[0] + 1e-4  # the braking profile stops at the goal (0.1 mrad of rounding)
        assert out[-1] == pytest.approx(goal[0], abs=1e-4)
    finally:
        close(rig, safe)


def test_hand_velocity_limit_bounds_every_step():
    config = SafetyConfig(hand_velocity=2.0, hand_acceleration=1e4)
    rig, safe = make(config)
    try:
        outs = stream(safe, 0.3, hand=HAND_CLOSED)
        hand_out = np.array([o[1] for o in outs])
        steps = np.abs(np.diff(hand_out, axis=0))
        assert steps.max() <= 2.0 * PERIOD + 1e-9
        assert steps.max() == pytest.approx(2.0 * PERIOD, rel=1e-6)
    finally:
        close(rig, safe)


def test_slow_mode_scales_the_velocity_limit_down():
    clock = FakeClock()
    rig, safe = make(SafetyConfig(arm_velocity=1.0, slow=True, slow_scale=0.25), clock=clock, watchdog=False)
    try:
        for _ in range(30):
            clock.tick()
            safe.send_arm(ArmTarget(target_arm(0.5)))
        slow_steps = np.abs(np.diff(sent_arm(rig)[:, 0]))
        assert slow_steps.max() == pytest.approx(0.25 * PERIOD)  # 0.25 rad/s, not 1
        safe.set_slow(False)
        for _ in range(30):
            clock.tick()
            safe.send_arm(ArmTarget(target_arm(0.5)))
        fast_steps = np.abs(np.diff(sent_arm(rig)[-30:, 0]))
        assert fast_steps.max() == pytest.approx(1.0 * PERIOD)
    finally:
        close(rig, safe)


# ---------------------------------------------------------------- palm step, workspace, table


def test_palm_step_limit_scales_big_joint_steps(kin):
    config = SafetyConfig(arm_velocity=3.0, arm_acceleration=1e4, palm_step=0.005)
    rig, safe = make(config)
    try:
        outs = stream(safe, 0.3, arm=target_arm(0.5), hand=HAND_OPEN)
        palms = np.array([kin.points(a, h)[0] for a, h in outs])
        assert np.linalg.norm(np.diff(palms, axis=0), axis=1).max() <= 0.005 * 1.01
        assert safe.events_of("palm_step")  # 3 rad/s at 0.54 m would be 16 mm per command
    finally:
        close(rig, safe)


def test_workspace_box_refuses_commands_that_leave_it(kin):
    config = SafetyConfig(workspace_hi=(0.85, 0.1, 1.0))
    rig, safe = make(config)
    try:
        outs = stream(safe, 0.7, arm=target_arm(0.6), hand=HAND_OPEN)  # J1 swings the palm to y = 0.3 m
        out = sent_arm(rig)
        palm_y = np.array([kin.points(a, h)[0][1] for a, h in outs])
        assert palm_y.max() <= 0.1 + 1e-9
        assert palm_y.max() > 0.09  # it went up to the wall
        assert np.allclose(out[-1], out[-2])  # and what goes out now is the held last safe command
        assert safe.events_of("workspace")
        assert rig.twin.site_pos("palm")[1] < 0.11
    finally:
        close(rig, safe)


def test_table_check_refuses_commands_into_the_table(kin):
    config = SafetyConfig(table_z=0.58, table_margin=0.03)  # a table top 0.58 m up in the base frame
    rig, safe = make(config)
    try:
        outs = stream(safe, 1.0, arm=target_arm(0.6, joint=1), hand=HAND_OPEN)  # J2 forward: the hand dives
        out = sent_arm(rig)
        lowest = np.array([kin.points(a, h)[:, 2].min() for a, h in outs])
        assert lowest.min() >= 0.61 - 1e-9
        assert lowest.min() < 0.62  # it came down to the margin
        assert safe.events_of("table")
        assert out[-1, 1] < HOME_ARM[1] + 0.6 - 0.05  # the target was never reached
    finally:
        close(rig, safe)


def test_table_check_refuses_hand_commands_into_the_table(kin):
    config = SafetyConfig(table_z=0.61, table_margin=0.03)
    rig, safe = make(config)
    try:
        before = kin.points(HOME_ARM, rig.hand.read().hand_q)[:, 2].min()
        assert before >= 0.64
        outs = stream(safe, 0.5, hand=HAND_CLOSED)  # curling the fingers down towards the table
        hand_out = np.array([o[1] for o in outs])
        lowest = np.array([kin.points(HOME_ARM, h)[:, 2].min() for h in hand_out])
        assert lowest.min() >= 0.64 - 1e-9
        assert not np.allclose(hand_out[-1], HAND_CLOSED)
        assert safe.events_of("table")
    finally:
        close(rig, safe)


# ---------------------------------------------------------------- watchdog


def test_watchdog_holds_then_stops_without_fresh_commands():
    rig, safe = make()
    try:
        stream(safe, 0.2, arm=target_arm(0.05), hand=HAND_CLOSED)
        last = sent_arm(rig)[-1]
        t_last = rig.twin.sent_of("arm_q")[-1].t
        deadline = time.monotonic() + 0.8
        while time.monotonic() < deadline and not safe.stopped:
            safe.read()  # the state stays fresh: only the commands stop
            time.sleep(0.01)
        holds = [s for s in rig.twin.sent_of("arm_q") if s.t > t_last]
        assert len(holds) == 1 and np.allclose(holds[0].values, last)  # the hold: the last command again
        assert 0.09 <= holds[0].t - t_last <= 0.2
        stop = rig.twin.sent_of("arm_stop")
        assert stop and 0.45 <= stop[0].t - t_last <= 0.7
        assert safe.events_of("hold") and "command" in safe.events_of("stop")[0].detail
        assert wait_until(lambda: rig.twin.sent_of("hand_servo")[-1].values == (0.0,))  # the bus is asynchronous
        with pytest.raises(RobotStopped):
            safe.send_arm(ArmTarget(target_arm(0.05)))
    finally:
        close(rig, safe)


def test_watchdog_holds_then_stops_without_fresh_state():
    rig, safe = make()
    try:
        stream(safe, 0.2, arm=target_arm(0.05))
        rig.allegro_twin.muted = True  # the hand goes silent: its state stops being fresh
        n_before = len(rig.twin.sent_of("arm_q"))
        outs = []
        deadline = time.monotonic() + 0.8
        while time.monotonic() < deadline:
            try:
                safe.read()
                outs.append(safe.send_arm(ArmTarget(target_arm(0.3))))  # still asking to move on
            except RobotStopped:
                break
            time.sleep(0.01)
        assert safe.stopped and "state" in safe.events_of("stop")[0].detail
        held = sent_arm(rig)[n_before:]
        # Once the hold began nothing new went out: every command after it equals the held one.
        hold_t = safe.events_of("hold")[0].t
        after = [s.values for s in rig.twin.sent_of("arm_q")[n_before:] if s.t > hold_t + 0.001]
        assert all(np.allclose(v, after[0]) for v in after)
        assert held[:, 0].max() < HOME_ARM[0] + 0.2  # far short of the 0.3 rad asked for
        assert rig.twin.sent_of("arm_stop")
    finally:
        close(rig, safe)


# ---------------------------------------------------------------- e-stop


def test_estop_from_the_keyboard():
    read_fd, write_fd = os.pipe()
    estop = EStop()
    rig, safe = make(estop=estop)
    try:
        estop.watch_keyboard(read_fd)
        stream(safe, 0.1, arm=target_arm(0.02))
        os.write(write_fd, b" ")
        assert estop.wait(1.0) and estop.reason == "keyboard"
        assert rig.twin.sent_of("arm_stop")
        with pytest.raises(RobotStopped, match="keyboard"):
            safe.send_arm(ArmTarget(target_arm(0.02)))
    finally:
        os.close(write_fd)
        os.close(read_fd)
        close(rig, safe)


def test_estop_from_the_web_console():
    rig, safe = make()
    try:
        assert not safe.estop.console_message({"type": "ping"})
        assert safe.estop.console_message({"type": "estop"})
        assert safe.stopped and rig.twin.sent_of("arm_stop")
        assert "web console" in safe.events_of("stop")[0].detail
    finally:
        close(rig, safe)


SIGINT_CHILD = textwrap.dedent("""
    import json, sys, time
    import numpy as np
    from manyhands.real.robot import ArmTarget, HandTarget, RateLoop, RobotStopped
    from manyhands.real.safety import EStop, SafeRobot
    from manyhands.real.twin_rig import TwinRig
    rig = TwinRig()
    estop = EStop()
    estop.install_sigint()
    safe = SafeRobot(rig.robot, estop=estop)
    q = safe.read().arm_q
    loop = RateLoop(100)
    print("ready", flush=True)
    sent = 0
    try:
        for i in range(1000):
            loop.tick()
            q[0] += 0.002
            safe.send_arm(ArmTarget(q))
            safe.send_hand(HandTarget(np.full(16, 0.4)))
            sent += 1
    except RobotStopped as exc:
        stopped = str(exc)
    time.sleep(0.1)
    servo = rig.twin.sent_of("hand_servo")[-1]
    after = [s.values for s in rig.twin.sent if s.kind == "hand_pwm" and s.t > servo.t]
    print(json.dumps({"stopped": stopped, "reason": estop.reason, "arm_stop": len(rig.twin.sent_of("arm_stop")),
                      "servo": servo.values, "torque_after_off": any(any(v) for v in after), "sent": sent}))
    safe.close(); rig.close()
""")


def test_estop_from_sigint_in_a_subprocess():
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen([sys.executable, "-c", SIGINT_CHILD], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert proc.stdout.readline().strip() == "ready"
        time.sleep(0.3)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        proc.kill()
    assert proc.returncode == 0
    result = json.loads(out.strip().splitlines()[-1])
    assert result["reason"] == "SIGINT" and "SIGINT" in result["stopped"]
    assert result["arm_stop"] == 1 and result["servo"] == [0.0]
    assert not result["torque_after_off"]
    assert 5 < result["sent"] < 1000  # it was streaming, and the stop ended the loop


# ---------------------------------------------------------------- bad input


def test_bad_targets_and_configs_are_one_line_errors():
    rig, safe = make()
    try:
        n = len(rig.twin.sent_of("arm_q"))
        with pytest.raises(UserError, match="finite"):
            safe.send_arm(ArmTarget(np.array([np.nan] * 6)))
        with pytest.raises(UserError, match="6 values"):
            safe.send_arm(ArmTarget(np.zeros(7)))
        assert len(rig.twin.sent_of("arm_q")) == n  # nothing went out
    finally:
        close(rig, safe)
    with pytest.raises(UserError, match="arm_velocity"):
        SafetyConfig(arm_velocity=0)
    with pytest.raises(UserError, match="workspace"):
        SafetyConfig(workspace_lo=(1.0, 0.0, 0.0), workspace_hi=(0.5, 1.0, 1.0))
    with pytest.raises(UserError, match="slow_scale"):
        SafetyConfig(slow_scale=2.0)
