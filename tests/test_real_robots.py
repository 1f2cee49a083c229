"""The robot interface and its drivers: the Allegro CAN driver on python-can's virtual bus against the
twin, the xArm driver above the SDK boundary against the SDK twin and on the SDK's own objects."""

from __future__ import annotations

import math
import time

import can
import numpy as np
import pytest

from manyhands.errors import UserError
from manyhands.real import allegro_can as ac
from manyhands.real import xarm
from manyhands.real.robot import ArmTarget, HandTarget, RateLoop, RobotError, RobotStopped
from manyhands.real.twin import Twin, TwinConfig, TwinGap
from manyhands.real.twin_rig import TwinRig

HAND_TARGET = np.clip(np.array([0.1, 0.6, 0.5, 0.4] * 3 + [0.6, 0.2, 0.2, 0.2]), ac.LOWER, ac.UPPER)


@pytest.fixture
def rig():
    with TwinRig() as r:
        yield r


def wait_until(predicate, timeout: float = 1.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.005)
    return predicate()


# ---------------------------------------------------------------- the CAN protocol


def test_frames_are_standard_ids_with_the_device_in_the_low_bits():
    msg = ac.frame(ac.MSG_TORQUE + 3, ac.pack_int16([1, -2, 300, -32768]), device_id=2)
    assert msg.arbitration_id == (0x63 << 2) | 2 and not msg.is_extended_id
    assert ac.split_id(msg.arbitration_id) == (0x63, 2)
    assert ac.unpack_int16(msg.data).tolist() == [1, -2, 300, -32768]
    remote = ac.frame(ac.MSG_INFO, remote=True)
    assert remote.is_remote_frame and remote.dlc == 0


def test_position_counts_round_trip_and_saturate():
    q = np.array([-0.47, 0.0, 1.0, 1.709])
    raw = ac.rad_to_raw(q)
    assert np.allclose(ac.raw_to_rad(raw), q, atol=ac.RAW_TO_RAD)
    assert math.isclose(ac.raw_to_rad(65536 / 333.3)[()], math.radians(1.0))
    assert ac.unpack_int16(ac.pack_int16([1e9, -1e9, 0, 0]))[:2].tolist() == [32767, -32768]


def test_pwm_clamps_are_per_joint():
    out = ac.clamp_pwm(np.full(16, 5000.0))
    assert out[:4].tolist() == [375, 675, 450, 285]  # index: roll, near, middle, far
    assert out[12:].tolist() == [525, 405, 270, 270]  # thumb
    assert ac.clamp_pwm(np.full(16, -5000.0))[12] == -525


def test_pd_gains_reject_bad_values():
    with pytest.raises(UserError, match="kp"):
        ac.PDGains((1.0,) * 15, (0.0,) * 16)
    with pytest.raises(UserError, match="kd"):
        ac.PDGains((1.0,) * 16, (-1.0,) + (0.0,) * 15)
    gains = ac.PDGains.v4()
    pwm = gains.pwm(np.full(16, 0.01), np.zeros(16), np.zeros(16))
    assert pwm[0] == 5 and pwm[12] == 10  # 500 and 1000 PWM/rad on index roll and thumb roll


# ---------------------------------------------------------------- AllegroCAN against the twin


def test_allegro_start_follows_the_vendor_handshake(rig):
    kinds = [(s.kind, s.values) for s in rig.twin.sent if s.kind in ("hand_servo", "hand_period")]
    assert kinds[:3] == [("hand_servo", (0.0,)), ("hand_period", (3.0,)), ("hand_servo", (1.0,))]
    info = rig.hand.wait_info()
    assert info.hardware_version >> 8 == 4 and info.right
    assert rig.hand.torque_to_pwm == 1200.0
    assert wait_until(lambda: rig.hand.serial == "TWIN0001")


def test_allegro_streams_positions_at_the_hands_rate(rig):
    start = rig.hand._stream.sets
    time.sleep(0.5)
    rate = (rig.hand._stream.sets - start) / 0.5
    assert 250 < rate < 345, rate  # 3 ms period = 333 Hz
    state = rig.hand.read()
    assert state.hand_q.shape == (16,) and state.arm_q.size == 0
    assert time.monotonic() - state.stamp < 0.05


def test_allegro_pd_reaches_position_targets_within_the_pwm_clamps(rig):
    rig.hand.send_hand(HandTarget(HAND_TARGET))
    assert wait_until(lambda: np.max(np.abs(rig.hand.read().hand_q - HAND_TARGET)) < 0.05, 1.5), \
        rig.hand.read().hand_q - HAND_TARGET
    pwm = np.array([s.values for s in rig.twin.sent_of("hand_pwm")])
    assert len(pwm) > 100 and np.all(np.abs(pwm) <= ac.PWM_LIMIT)
    assert np.any(np.abs(pwm) == ac.PWM_LIMIT)  # the first steps saturate: the clamps were active


def test_allegro_torque_mode_sends_clamped_pwm(rig):
    went_out = rig.hand.send_torque(np.full(16, 9999.0))
    assert went_out.tolist() == ac.PWM_LIMIT.tolist()
    assert wait_until(lambda: rig.twin.sent_of("hand_pwm")[-1].values == tuple(ac.PWM_LIMIT))


def test_allegro_stop_zeroes_torque_then_servo_off(rig):
    rig.hand.send_hand(HandTarget(HAND_TARGET))
    time.sleep(0.1)
    rig.hand.stop()
    time.sleep(0.05)
    sent = rig.twin.sent
    off = max(i for i, s in enumerate(sent) if s.kind == "hand_servo" and s.values == (0.0,))
    before = [s for s in sent[:off] if s.kind == "hand_pwm"]
    assert before[-1].values == (0.0,) * 16
    assert not [s for s in sent[off:] if s.kind == "hand_pwm" and any(s.values)]
    assert rig.twin.sent_of("hand_period")[-1].values == (0.0,)
    with pytest.raises(RobotStopped):
        rig.hand.send_hand(HandTarget(HAND_TARGET))


def test_allegro_bad_targets_and_a_silent_bus():
    hand = ac.AllegroCAN(can.Bus(channel="manyhands-silent", interface="virtual"))
    with pytest.raises(UserError, match="16 values"):
        hand.send_hand(HandTarget(np.zeros(15)))
    with pytest.raises(UserError, match="finite"):
        hand.send_hand(HandTarget(np.full(16, np.nan)))
    with pytest.raises(RobotError, match="no joint positions"):
        hand.start(timeout=0.1)
    hand.bus.shutdown()
    with pytest.raises(UserError, match="device id"):
        ac.AllegroCAN(hand.bus, device_id=4)


# ---------------------------------------------------------------- XArm against the SDK twin


def test_xarm_start_enables_servo_mode(rig):
    names = [c[0] for c in rig.xarm_api.calls]
    assert names[:4] == ["set_collision_sensitivity", "motion_enable", "set_mode", "set_state"]
    assert rig.xarm_api.mode == 1 and rig.xarm_api.calls[2][1] == (1,)
    state = rig.arm.read()
    assert state.arm_q.shape == (6,) and np.allclose(state.arm_q, rig.twin.config.arm_q0, atol=1e-3)


def test_xarm_streams_servo_targets_and_the_arm_follows(rig):
    q0 = rig.arm.read().arm_q
    loop = RateLoop(100)
    for i in range(40):
        loop.tick()
        q = q0.copy()
        q[0] += 0.005 * (i + 1)  # 0.5 rad/s
        rig.arm.send_arm(ArmTarget(q))
    assert wait_until(lambda: abs(rig.arm.read().arm_q[0] - q[0]) < 0.01)
    assert len(rig.twin.sent_of("arm_q")) == 40
    assert loop.overruns <= 5


def test_xarm_surfaces_the_controllers_speed_error_with_the_sdks_title(rig):
    q = rig.arm.read().arm_q + np.array([0.3, 0, 0, 0, 0, 0])
    with pytest.raises(RobotError, match="controller error 24: Speed Exceeds Limit") as info:
        rig.arm.send_arm(ArmTarget(q))
    assert info.value.code == 24
    with pytest.raises(RobotError, match="controller error 24"):  # held until cleared
        rig.arm.send_arm(ArmTarget(rig.arm.read().arm_q))
    rig.arm.recover()
    assert [c[0] for c in rig.xarm_api.calls][-5:-3] == ["clean_error", "set_collision_sensitivity"]
    rig.arm.send_arm(ArmTarget(rig.arm.read().arm_q))  # servo mode again


def test_xarm_start_refuses_a_held_error_and_reports_warnings(rig):
    rig.xarm_api.inject_error(31)
    rig.xarm_api.warn_code = 11
    with pytest.raises(RobotError, match="31: Collision Caused Abnormal Current"):
        rig.arm.start()
    assert rig.arm.warnings and rig.arm.warnings[-1].startswith("xArm warning 11")


def test_xarm_out_of_range_and_rate_cap(rig):
    q = rig.arm.read().arm_q.copy()
    bad = q.copy()
    bad[2] = 1.0  # J3 upper limit 0.17
    with pytest.raises(RobotError, match="API code -8: out of range"):
        rig.arm.send_arm(ArmTarget(bad))
    t = time.monotonic()
    for _ in range(6):
        rig.arm.send_arm(ArmTarget(q))
    assert time.monotonic() - t >= 5 / xarm.MAX_RATE_HZ - 1e-3  # no faster than 250 Hz
    with pytest.raises(UserError, match="no hand"):
        rig.arm.send_hand(HandTarget(np.zeros(16)))
    with pytest.raises(UserError, match="servo rate"):
        xarm.XArm(rig.xarm_api, rate_hz=500)


def test_arm_hand_reads_both_and_stops_both(rig):
    state = rig.robot.read()
    assert state.arm_q.shape == (6,) and state.hand_q.shape == (16,)
    rig.robot.stop()
    assert rig.twin.sent_of("arm_stop")
    assert wait_until(lambda: rig.twin.sent_of("hand_servo")[-1].values == (0.0,))  # the bus is asynchronous
    with pytest.raises(RobotStopped):
        rig.robot.send_arm(ArmTarget(state.arm_q))


# ---------------------------------------------------------------- XArm on the SDK's own objects


def test_xarm_driver_on_the_sdks_api_object_without_a_controller():
    wrapper = pytest.importorskip("xarm.wrapper")
    api = wrapper.XArmAPI("127.0.0.1", is_radian=True, do_not_open=True)
    arm = xarm.XArm(api)
    with pytest.raises(RobotError, match="API code -1: not connected"):
        arm.start()
    with pytest.raises(RobotError, match="not connected"):
        arm.read()
    with pytest.raises(RobotError, match="-1"):
        arm.send_arm(ArmTarget(np.zeros(6)))
    arm.stop()  # the SDK's emergency_stop returns without a controller
    with pytest.raises(RobotStopped):
        arm.send_arm(ArmTarget(np.zeros(6)))


def test_xarm_limits_lie_within_the_sdks_joint_tables():
    config = pytest.importorskip("xarm.core.config.x_config")
    robot = config.XCONF.Robot
    for kind in (robot.Type.XARM6_X4, robot.Type.XARM6_X4_1305):
        table = np.array(robot.JOINT_LIMITS[robot.Axis.XARM6][kind])
        assert np.all(xarm.LOWER >= table[:, 0] - 1e-9) and np.all(xarm.UPPER <= table[:, 1] + 1e-9)
    assert xarm.error_title(22) == "Self-Collision Error"


# ---------------------------------------------------------------- the loop and the twin


def test_rate_loop_counts_overruns_and_does_not_burst():
    now = [0.0]
    slept = []

    def sleep(dt):
        slept.append(dt)
        now[0] += dt

    loop = RateLoop(100, clock=lambda: now[0], sleep=sleep)
    loop.tick()
    loop.tick()
    assert slept == [pytest.approx(0.01)]
    now[0] += 0.05  # a step that took five periods
    loop.tick()
    assert loop.overruns == 1
    loop.tick()
    assert slept[-1] == pytest.approx(0.01)  # back on schedule from now, no burst of zero-sleep ticks
    with pytest.raises(UserError):
        RateLoop(0)


def test_twin_gap_offsets_and_latency():
    with pytest.raises(UserError, match="hand_torque_scale"):
        TwinGap(hand_torque_scale=0)
    offset = tuple([0.05] + [0.0] * 15)
    with Twin(TwinConfig(gap=TwinGap(encoder_offset=offset, command_latency=0.1))) as twin:
        q_true = twin.data.qpos[twin._hand_qadr][0]
        assert twin.hand_state()[0][0] == pytest.approx(q_true + 0.05)
        target = np.array(twin.config.arm_q0)
        target[0] += 0.01
        twin.command_arm(target)
        assert twin.sent_of("arm_q")  # recorded on arrival
        time.sleep(0.04)
        assert twin.data.ctrl[twin._arm_act][0] == pytest.approx(twin.config.arm_q0[0])  # not applied yet
        assert wait_until(lambda: twin.data.ctrl[twin._arm_act][0] == pytest.approx(target[0]), 0.5)
