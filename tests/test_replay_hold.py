"""The replay check's hold: the hand kept at its last targets past the time limit, success judged after it."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import gymnasium as gym
import numpy as np
import pytest

import manyhands  # noqa: F401  (registers the envs)
from manyhands.errors import UserError
from manyhands.retarget.actions import RobotModel
from manyhands.retarget.replay import ReplayResult, check_hold_seconds, hold_steps, replay_actions
from manyhands.retarget.translate import (
    TranslateConfig,
    TranslatedDemo,
    TranslationReport,
    default_task_replay_holds,
)

FLIP = "manyhands/FlipMug-v0"
HORIZON = 200  # FlipMug-v0's registered max_episode_steps


@pytest.fixture(scope="module")
def flip():
    """Flip mug with the Allegro (a flying wrist), inside gymnasium's TimeLimit, and its robot model."""
    env = gym.make(FLIP, hand="allegro", disable_env_checker=True)
    assert env.spec.max_episode_steps == HORIZON
    yield env, RobotModel(env.unwrapped)
    env.close()


def _actions(env, twist_x: float = 0.0) -> np.ndarray:
    """A full horizon of still actions (fingers mid-range); the last one moves the palm along +x at ``twist_x``."""
    actions = np.zeros((HORIZON, env.action_space.shape[0]), dtype=np.float32)
    actions[:, 6:] = 0.3
    actions[-1, 0] = twist_x
    return actions


def _success_when(monkeypatch, raw, judge) -> None:
    """Make the task's success a function of simulated time alone (``judge(t)``), the rest of its judgement kept."""
    evaluate = raw._evaluate

    def patched():
        terms, _, stage1, stage2 = evaluate()
        return terms, judge(float(raw.data.time)), stage1, stage2

    monkeypatch.setattr(raw, "_evaluate", patched)


def test_the_hold_runs_past_the_time_limit_and_success_is_judged_after_it(flip, monkeypatch):
    env, robot = flip
    raw = env.unwrapped
    end = HORIZON * raw.control_dt
    # Success only after the horizon, as a mug still on its way up at the last action.
    _success_when(monkeypatch, raw, lambda t: t > end + 0.5 * raw.control_dt)
    actions = _actions(env)
    plain = replay_actions(env, 3, actions, robot.qpos_ids)
    assert not plain.success and not plain.success_at_end and plain.hold_steps == 0
    held = replay_actions(env, 3, actions, robot.qpos_ids, hold_s=1.0)
    assert held.hold_steps == round(1.0 / raw.control_dt) == 50
    assert math.isclose(raw.data.time, end + 1.0, abs_tol=1e-9)  # 250 steps ran, the TimeLimit's 200 and 50
    assert held.success and held.success_after_hold and not held.success_at_end and not held.unstable
    # The recorded demo is the T steps of its actions: the dataset gets no hold step.
    for result in (plain, held):
        assert result.observations.shape[0] == HORIZON + 1 and result.robot_qpos.shape[0] == HORIZON + 1
        assert result.rewards.shape == result.truncations.shape == (HORIZON,)
        assert all(v.shape == (HORIZON + 1,) for v in result.infos.values())
        assert result.truncations[-1] and not result.truncations[:-1].any()  # the TimeLimit ended the demo
        assert not result.infos["success"].any()
    assert np.array_equal(plain.observations, held.observations) and np.array_equal(plain.rewards, held.rewards)


def test_a_demo_successful_at_its_last_action_but_not_after_the_hold_fails(flip, monkeypatch):
    env, robot = flip
    raw = env.unwrapped
    end = HORIZON * raw.control_dt
    # Upright at the last action, fallen over during the hold.
    _success_when(monkeypatch, raw, lambda t: t < end + 0.5 * raw.control_dt)
    result = replay_actions(env, 3, _actions(env), robot.qpos_ids, hold_s=0.5)
    assert result.success_at_end and not result.success_after_hold and not result.success
    assert result.hold_steps == 25 and result.infos["success"][-1]
    assert replay_actions(env, 3, _actions(env), robot.qpos_ids).success  # judged at the last action


def test_the_hold_keeps_the_last_targets_and_does_not_repeat_the_palm_twist(flip):
    env, robot = flip
    raw = env.unwrapped
    actions = _actions(env, twist_x=1.0)  # the last action moves the palm: the hold must not go on moving it
    replay_actions(env, 5, actions, robot.qpos_ids)
    targets = raw.data.ctrl.copy()
    replay_actions(env, 5, actions, robot.qpos_ids, hold_s=1.0)
    assert np.allclose(raw.data.ctrl, targets, atol=1e-9)
    # Repeating the last action whole would have driven the wrist target on by 50 control steps.
    assert raw.data.ctrl[robot.root_act][0] == pytest.approx(targets[robot.root_act][0], abs=1e-9)


def test_an_instability_in_the_hold_fails_the_demo_and_ends_the_hold(flip, monkeypatch):
    env, robot = flip
    raw = env.unwrapped
    end = HORIZON * raw.control_dt
    _success_when(monkeypatch, raw, lambda t: True)
    step = raw.step

    def unstable_after_two_hold_steps(action):
        obs, reward, terminated, truncated, info = step(action)
        if raw.data.time > end + 2.5 * raw.control_dt:
            info = {**info, "unstable": True}
        return obs, reward, terminated, truncated, info

    monkeypatch.setattr(raw, "step", unstable_after_two_hold_steps)
    result = replay_actions(env, 3, _actions(env), robot.qpos_ids, hold_s=1.0)
    assert result.success_at_end and result.unstable and not result.success and not result.success_after_hold
    assert result.hold_steps == 3


@pytest.mark.parametrize("bad", [-0.5, math.nan, math.inf, 11.0, "soon", None])
def test_a_bad_hold_is_one_clear_user_error(flip, bad):
    env, robot = flip
    with pytest.raises(UserError, match="replay hold must be a number of seconds from 0 to 10") as error:
        replay_actions(env, 3, _actions(env), robot.qpos_ids, hold_s=bad)
    assert "\n" not in str(error.value)
    with pytest.raises(UserError, match="replay hold"):
        check_hold_seconds(bad)
    with pytest.raises(UserError, match="replay hold"):
        hold_steps(env, bad)
    if bad is not None:
        with pytest.raises(UserError, match="replay hold"):
            TranslateConfig(replay_hold=bad)
    with pytest.raises(UserError, match=f"replay hold of {FLIP}"):
        TranslateConfig(task_replay_hold={FLIP: bad})


def test_per_task_default_and_the_override():
    assert default_task_replay_holds() == {FLIP: 1.0}  # the CLI's --replay-hold help says so too
    config = TranslateConfig()
    assert config.replay_hold is None
    assert config.hold_seconds(FLIP) == 1.0 and config.hold_seconds("manyhands/Relocate-v0") == 0.0
    config = TranslateConfig(replay_hold=0.0)
    assert config.hold_seconds(FLIP) == 0.0 and config.hold_seconds("manyhands/OpenDoor-v0") == 0.0
    assert TranslateConfig(replay_hold=2.5).hold_seconds("manyhands/Relocate-v0") == 2.5


def _demo(hand: str, at_end: bool, after_hold: bool) -> TranslatedDemo:
    """A translated demo with only what the report reads."""
    replay = ReplayResult(
        success=after_hold, observations=np.zeros((2, 1), np.float32), rewards=np.zeros(1),
        terminations=np.zeros(1, bool), truncations=np.zeros(1, bool), infos={}, robot_qpos=np.zeros((2, 1)),
        success_at_end=at_end, success_after_hold=after_hold, hold_steps=50,
    )
    return TranslatedDemo(source_episode=f"e{at_end:d}{after_hold:d}.h5", hand=hand, task=FLIP, env_kwargs={},
                          seed=0, translated=SimpleNamespace(saturation=0.0), replay=replay, keypoint_error_mm=np.full((2, 3), 10.0),
                          tracking={"finger_rms_rad": 0.01}, seconds=1.0, hold_s=1.0)


def test_the_report_counts_success_at_the_end_and_after_the_hold():
    cases = [(True, True), (False, True), (False, True), (True, False), (False, False)]
    report = TranslationReport([_demo("adroit", *c) for c in cases], [], [], 1.0, 1)
    summary = report.summary()
    for row in (summary["hands"]["adroit"], summary["cells"][f"{FLIP}|-|adroit"]):
        assert row["translated"] == 5 and row["demos"] == row["replay_successes"] == 3
        assert row["replay_success_rate"] == pytest.approx(0.6)
        assert row["success_at_end"] == 2 and row["success_after_hold"] == 3
        assert row["passed_only_after_hold"] == 2 and row["lost_in_hold"] == 1
        assert row["replay_hold_s"] == [1.0]
    json.dumps(summary)  # the CLI writes it as JSON
    meta = report.demos[1].metadata()
    assert meta["replay_success"] is True and meta["replay_success_at_end"] is False
    assert meta["replay_hold_steps"] == 50


def test_the_flag_reaches_the_config_and_a_bad_value_is_one_line(tmp_path, monkeypatch, capsys):
    from manyhands.cli.main import main
    from manyhands.retarget import translate

    seen = []

    def stop(demo_dir, hands, minari_root, config, **_):
        seen.append(config)
        raise UserError("stopped before translating")

    monkeypatch.setattr(translate, "translate_folder", stop)
    demos, out = tmp_path / "demos", tmp_path / "out"
    demos.mkdir()
    args = ["translate", str(demos), "--hands", "adroit", "--out", str(out), "--no-datasets"]
    assert main([*args, "--replay-hold", "0.5"]) == 2
    assert main(args) == 2
    assert seen[0].replay_hold == 0.5 and seen[0].hold_seconds(FLIP) == 0.5
    assert seen[1].replay_hold is None and seen[1].hold_seconds(FLIP) == 1.0
    capsys.readouterr()
    for bad in ("-1", "nan", "20"):
        assert main([*args, f"--replay-hold={bad}"]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "replay hold must be a number of seconds" in err, err
    assert len(seen) == 2 and not out.exists()  # a bad value stops before any work, leaves no folder
