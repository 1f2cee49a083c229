"""The teleoperation loop end to end on a simple synthetic operator: calibration, control, recording."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

import manyhands  # noqa: F401
from manyhands.data.recording import read_episode
from manyhands.geometry import quat_to_mat
from manyhands.hand.shape import HandShape
from manyhands.perception.synthetic import DetectorNoise
from manyhands.teleop.operator import OperatorConfig, ScriptedOperator
from manyhands.teleop.scripts.base import HandTarget
from manyhands.teleop.session import TeleopSession
from manyhands.teleop.study import summarize

SHAPE = HandShape.random(2)


class ReachDown:
    """Moves the wrist 10 cm forward and 5 cm down over a second and half-closes the fingers."""

    duration = 2.0

    def reset(self, env, rng):
        self.start = np.asarray(env.wrist_pos, dtype=float)
        self.rot = quat_to_mat(env.wrist_quat)

    def __call__(self, env, t):
        u = min(t, 1.0)
        pose = np.zeros((15, 3))
        pose[3:, 1] = 0.5 * u
        return HandTarget(self.start + np.array([0.1, 0.0, -0.05]) * u, self.rot, pose)


def _session(tmp_path, noise=None):
    env = gym.make("manyhands/FlipMug-v0", hand="customized", hand_kwargs={"shape": SHAPE})
    operator = ScriptedOperator("flip", SHAPE, seed=0, config=OperatorConfig(noise=noise or DetectorNoise()),
                                script=ReachDown())
    return TeleopSession(env, operator, out_dir=tmp_path, env_id="manyhands/FlipMug-v0"), env


def test_robot_follows_the_operator_and_the_episode_is_recorded(tmp_path):
    session, env = _session(tmp_path)
    calibration = session.calibrate()
    assert calibration.frames == 50
    assert np.abs(calibration.shape.rest_skeleton().hand_length - SHAPE.rest_skeleton().hand_length) < 0.008
    result = session.run_episode(seed=3)
    raw = env.unwrapped
    assert result.steps == raw.horizon and result.path is not None
    # The wrist went where the operator's did: 10 cm forward, 5 cm down from the start.
    wrist = raw.data.xpos[raw.model.body("hand_root").id]
    assert np.linalg.norm(wrist - (np.asarray(raw.wrist_pos) + [0.1, 0.0, -0.05])) < 0.02
    # Finger joints follow the half-closed pose (confidence-weighted PD, filtered);
    # single joints are noisy (4 mm landmark noise), the fingers' mean is not.
    flex = [raw.data.qpos[raw.model.joint(f"{f}_{j}_flex").qposadr[0]]
            for f in ("index", "middle", "ring", "little") for j in ("mcp", "pip", "dip")]
    assert 0.35 < np.mean(flex) < 0.7
    episode = read_episode(result.path)
    assert len(episode) == raw.horizon
    assert episode.metadata.task == "manyhands/FlipMug-v0" and episode.metadata.seed == 3
    assert np.allclose(episode.metadata.betas, calibration.shape.betas)
    assert 0.5 < np.mean(episode["confidence"]) <= 1.0
    assert episode.metadata.hand_mjcf.startswith("<mujoco")


def test_lost_hand_holds_the_robot_still(tmp_path):
    session, env = _session(tmp_path, DetectorNoise.none())
    session.calibrate()
    operator = session.source
    # From now on the detector finds nothing: the robot must not move.
    operator.config.noise = DetectorNoise(0, 0, 0, dropout=1.0, gross_error=0)
    result = session.run_episode(seed=0)
    episode = read_episode(result.path)
    assert np.all(episode["confidence"] == 0.0)
    raw = env.unwrapped
    wrist = raw.data.xpos[raw.model.body("hand_root").id]
    assert np.linalg.norm(wrist - np.asarray(raw.wrist_pos)) < 0.01


def test_study_summary_and_cli(tmp_path, capsys):
    from manyhands.cli.main import main

    session, _ = _session(tmp_path)
    session.calibrate()
    for seed in range(2):
        assert not session.run_episode(seed=seed).success  # reaching down never flips the mug
    # A third episode must succeed: the door script through the whole perception pipeline,
    # noise-free detection (with detector noise it solved 50 of 50, docs/teleop/README.md).
    env = gym.make("manyhands/OpenDoor-v0", hand="customized", hand_kwargs={"shape": SHAPE})
    operator = ScriptedOperator("door", SHAPE, seed=0, config=OperatorConfig(noise=DetectorNoise.none()))
    door = TeleopSession(env, operator, out_dir=tmp_path, env_id="manyhands/OpenDoor-v0")
    door.calibrate()
    opened = door.run_episode(seed=0)
    assert opened.success and opened.stage1 and opened.stage2, opened  # unlocked, then opened
    summary = summarize(tmp_path)
    assert summary["episodes"] == 3 and summary["successes"] == 1
    assert summary["success_rate"] == pytest.approx(1 / 3)
    assert [e["success"] for e in summary["per_episode"]] == [False, False, True]
    durations = [e["duration"] for e in summary["per_episode"]]
    assert durations[:2] == pytest.approx([200 * 0.02] * 2)  # FlipMug: 200 steps of 20 ms
    assert summary["demos_per_hour"] == pytest.approx(3600 / sum(durations))  # one success in that time
    assert main(["study", "summarize", str(tmp_path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["successes"] == 1


def test_replay_renders_the_recorded_states(tmp_path):
    from manyhands.cli.main import main

    session, _ = _session(tmp_path)
    result = session.run_episode(seed=1)
    video = tmp_path / "replay.mp4"
    assert main(["replay", str(result.path), "--out", str(video), "--width", "160", "--height", "120"]) == 0
    import imageio.v3 as iio

    frames = iio.imread(video, index=None)
    assert frames.shape[0] == 200 and frames.std() > 5


@pytest.mark.parametrize("hand", ["allegro", "svh"])
def test_specified_hand_teleop_by_online_retargeting(tmp_path, hand):
    env = gym.make("manyhands/FlipMug-v0", hand=hand)
    operator = ScriptedOperator("flip", SHAPE, seed=0, script=ReachDown())
    session = TeleopSession(env, operator, out_dir=tmp_path, env_id="manyhands/FlipMug-v0",
                            env_kwargs={"hand": hand})
    result = session.run_episode(seed=1)
    raw = env.unwrapped
    wrist = raw.data.xpos[raw.model.body("hand_root").id]
    assert np.linalg.norm(wrist - (np.asarray(raw.wrist_pos) + [0.1, 0.0, -0.05])) < 0.02
    # The half-closed human hand curls the robot's fingers too.
    flexed = [raw.data.qpos[raw.model.jnt_qposadr[raw.model.joint(j).id]] for j in raw.hand.finger_joints[1]]
    assert max(flexed) > 0.2
    assert read_episode(result.path).metadata.env_kwargs["hand"] == hand


def test_two_operator_runs_into_one_folder_keep_every_episode(tmp_path, capsys):
    """A second run continues the numbering; the summaries tell the runs' episodes apart."""
    from manyhands.cli.main import main

    out = tmp_path / "demos"
    args = ["operator", "--task", "door", "--episodes", "1", "--no-noise", "--out", str(out), "--json"]
    assert main([*args, "--seed", "0"]) == 0
    first = json.loads(capsys.readouterr().out)
    episode = out / first["episodes_this_run"][0]
    original = episode.read_bytes()
    assert main([*args, "--seed", "0"]) == 0  # the same seed: the same name before the fix
    second = json.loads(capsys.readouterr().out)
    assert first["episodes_this_run"] == ["episode_0000_seed0.h5"] and first["episodes_before"] == []
    assert second["episodes_this_run"] == ["episode_0001_seed0.h5"]
    assert second["episodes_before"] == ["episode_0000_seed0.h5"] and second["episodes"] == 1
    assert episode.read_bytes() == original  # the first demo is untouched
    assert first["run"] != second["run"]
    # Per-run files: the first run's under their plain names, the second's tagged with its id.
    assert first["files"]["calibration"] == "calibration.json"
    assert second["files"]["calibration"] == f"calibration_{second['run']}.json"
    assert second["files"]["summary"] == f"summary_{second['run']}.json"
    for run in (first, second):
        record = json.loads((out / f"run_{run['run']}.json").read_text())
        assert [e["file"] for e in record["episodes"]] == run["episodes_this_run"]
        assert all((out / name).is_file() for name in record["files"].values())
    assert read_episode(out / "episode_0001_seed0.h5").metadata.extra["run"] == second["run"]

    assert main(["study", "summarize", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["episodes"] == 2
    assert {run: group["files"] for run, group in summary["runs"].items()} == {
        first["run"]: ["episode_0000_seed0.h5"], second["run"]: ["episode_0001_seed0.h5"]}


def test_recording_commands_refuse_bad_input_in_one_line(tmp_path, capsys):
    from manyhands.cli.main import main

    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a folder")
    for command in (["operator", "--task", "door"], ["teleop", "--source", "operator", "--task", "door",
                                                     "--headless"]):
        assert main([*command, "--out", str(a_file)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "existing file" in err and "Traceback" not in err
        assert a_file.read_text() == "not a folder"
        for episodes in ("0", "-2"):  # refused before calibration runs, no folder left behind
            assert main([*command, "--episodes", episodes, "--out", str(tmp_path / "new")]) == 2
            assert "--episodes must be at least 1" in capsys.readouterr().err
            assert not (tmp_path / "new").exists()


def test_summarize_skips_partial_and_corrupt_files_and_refuses_a_negative_overhead(tmp_path, capsys):
    from manyhands.cli.main import main

    session, _ = _session(tmp_path)
    result = session.run_episode(seed=0)
    # A run killed mid-episode (its partial file and step log), and a text file named like an episode.
    with pytest.raises(KeyboardInterrupt):
        session.run_episode(seed=1, on_frame=lambda steps, horizon: _interrupt(steps))
    (tmp_path / "episode_0099_seed0.h5").write_text("not an episode")
    partial = next(tmp_path.glob("*.partial.h5"))
    assert read_episode(partial, allow_partial=True).n_steps >= 20
    summary = summarize(tmp_path)
    assert summary["episodes"] == 1 and summary["per_episode"][0]["file"] == result.path.name
    skipped = {s["path"]: s["reason"] for s in summary["skipped"]}
    assert set(skipped) == {str(partial), str(tmp_path / "episode_0099_seed0.h5")}
    assert "unfinished" in skipped[str(partial)] and "not a readable" in skipped[str(tmp_path / "episode_0099_seed0.h5")]
    assert main(["study", "summarize", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert f"skipped: {partial}" in text and "episode_0099_seed0.h5" in text
    for overhead in ("-100", "nan"):
        assert main(["study", "summarize", str(tmp_path), "--overhead", overhead]) == 2
        assert "--overhead" in capsys.readouterr().err
    assert main(["study", "summarize", str(result.path)]) == 2  # a file, not a folder
    assert "not a folder" in capsys.readouterr().err


def _interrupt(steps: int) -> None:
    if steps >= 30:
        raise KeyboardInterrupt  # Ctrl-C mid-episode


def test_replay_refuses_absurd_sizes_and_writes_nothing(tmp_path, capsys):
    from manyhands.cli.main import main

    session, _ = _session(tmp_path / "demos")
    result = session.run_episode(seed=1)
    out = tmp_path / "videos" / "replay.mp4"
    for flag, value in (("--width", "0"), ("--height", "100000"), ("--width", "-5")):
        assert main(["replay", str(result.path), "--out", str(out), flag, value]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and flag in err
    text = tmp_path / "demos" / "text.h5"
    text.write_text("hello")
    assert main(["replay", str(text), "--out", str(out)]) == 2
    assert "text.h5" in capsys.readouterr().err
    assert not (tmp_path / "videos").exists()
