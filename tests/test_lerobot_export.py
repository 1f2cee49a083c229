"""``manyhands export lerobot``: translated demos as a LeRobotDataset v3.0, read back, replayed, loaded by LeRobot."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pyarrow", reason="the LeRobot export needs pyarrow: pip install 'manyhands[lerobot]'")
pytest.importorskip("av", reason="the LeRobot export needs PyAV: pip install 'manyhands[lerobot]'")

import gymnasium as gym
from conftest import scripted_relocate_session

import manyhands  # noqa: F401  (registers the envs)
from manyhands.cli.main import main
from manyhands.data.lerobot_export import ExportOptions, export_lerobot
from manyhands.data.lerobot_import import decode_video, load_demos, read_dataset, read_info
from manyhands.errors import UserError

RELOCATE = "manyhands/Relocate-v0"
OBJECT = {"object": "tomato_soup_can"}
DATASET = "manyhands/relocate-tomato_soup_can-allegro-v0"
REPO = Path(__file__).resolve().parents[1]
LEROBOT_VENV = Path(os.environ.get("LEROBOT_VENV", REPO / ".venv-lerobot"))
# Installed (not merely created): its site-packages hold LeRobot's dataset package.
HAS_LOADER = any(LEROBOT_VENV.glob("lib/python*/site-packages/ledataset/datasets/lerobot_dataset.py"))


@pytest.fixture(scope="module")
def translated(tmp_path_factory) -> Path:
    """Two successful scripted-operator Relocate episodes, translated to the Allegro hand (manyhands translate)."""
    demos = tmp_path_factory.mktemp("demos")
    session = scripted_relocate_session(demos)
    # The scripted operator solves seeds 0 and 1 of this shape, and Allegro replays both (test_translate.py).
    assert all(session.run_episode(seed=seed).success for seed in (0, 1))
    session.close()
    out = tmp_path_factory.mktemp("translated")
    assert main(["translate", str(demos), "--hands", "allegro", "--out", str(out), "--workers", "1", "--json"]) == 0
    return out


@pytest.fixture(scope="module")
def minari_episodes(translated):
    from manyhands.data.minari_export import episode_metadata, load_dataset

    data = load_dataset(DATASET, translated / "minari")
    return [(ep, episode_metadata(data, i)) for i, ep in enumerate(data.iterate_episodes())]


@pytest.fixture(scope="module")
def state_only(translated, tmp_path_factory) -> Path:
    """The export at the control rate, without videos (what a replay needs), into an existing empty folder."""
    out = tmp_path_factory.mktemp("lerobot_state") / "dataset"
    out.mkdir()
    report = export_lerobot(translated, out, ExportOptions(hand="allegro", cameras=()))
    assert report.episodes == 2 and report.fps == 40 and report.cameras == {}
    return out


@pytest.fixture(scope="module")
def with_videos(translated, tmp_path_factory) -> Path:
    """The export with two cameras at 2 fps (every 20th control step), small frames: through the CLI."""
    out = tmp_path_factory.mktemp("lerobot_video") / "dataset"
    assert main(["export", "lerobot", str(translated), "--hand", "allegro", "--out", str(out),
                 "--cameras", "front,wrist", "--fps", "2", "--width", "64", "--height", "48", "--json"]) == 0
    return out


def test_export_reads_back_as_the_translated_episodes(state_only, minari_episodes):
    data = read_dataset(state_only)
    info = read_info(state_only)
    assert info["codebase_version"] == "v3.0" and info["fps"] == 40 and info["video_path"] is None
    assert len(data.episodes) == len(minari_episodes) == 2
    assert info["total_frames"] == sum(len(ep.actions) for ep, _ in minari_episodes) == data.total_frames
    meta = json.loads((state_only / "meta" / "manyhands.json").read_text())
    from manyhands.data.recording import read_episode

    for episode, (source, translation) in zip(data.episodes, minari_episodes):
        n = len(source.actions)
        cols = episode.columns
        assert episode.length == n and episode.task == "pick up the tomato soup can and move it to the target"
        assert np.array_equal(cols["action"], source.actions)
        assert np.array_equal(cols["observation.vector"], source.observations[:-1])
        assert np.array_equal(cols["observation.state"], source.observations[:-1, :22])
        assert np.array_equal(cols["frame_index"][:, 0], np.arange(n))
        assert np.allclose(cols["timestamp"][:, 0], np.arange(n) / 40)
        # The object pose is the simulator's: where the observation says (no observation noise here).
        assert np.allclose(cols["observation.environment_state"][:, :3], source.observations[:-1, 31:34], atol=1e-6)
        assert np.allclose(np.linalg.norm(cols["observation.environment_state"][:, 3:], axis=1), 1.0, atol=1e-5)
        assert bool(cols["next.success"][-1, 0]) is translation["replay_success"] is True
        assert cols["next.done"][:, 0].tolist() == [False] * (n - 1) + [True]
        # The operator's raw landmarks and hand shape, as the source recording holds them.
        recording = read_episode(translation["source_episode"])
        assert np.array_equal(cols["operator.landmarks_world"].reshape(n, 21, 3),
                              recording["landmarks_world"].astype(np.float32), equal_nan=True)
        assert np.allclose(cols["operator.hand_shape"], recording.metadata.betas[None, :])
        record = meta["episodes"][episode.index]
        assert record["seed"] == translation["source_seed"] and record["env_id"] == RELOCATE
    assert [r["seed"] for r in meta["episodes"]] == [0, 1]


def test_exported_actions_replay_to_the_source_success(state_only, minari_episodes):
    from manyhands.retarget.replay import replay_actions

    data = read_dataset(state_only)
    meta = json.loads((state_only / "meta" / "manyhands.json").read_text())["episodes"]
    for episode, record, (_, translation) in zip(data.episodes, meta, minari_episodes):
        env = gym.make(record["env_id"], disable_env_checker=True, **record["env_kwargs"])
        raw = env.unwrapped
        qpos_ids = np.array([raw.model.jnt_qposadr[raw.model.joint(n).id]
                             for n in raw.hand.root_joints + raw.hand.all_finger_joints])
        replay = replay_actions(env, record["seed"], episode.columns["action"], qpos_ids)
        assert replay.success == translation["replay_success"] is True
        assert np.allclose(replay.observations[:-1], episode.columns["observation.vector"], atol=1e-5)
        env.close()


def test_videos_decode_and_show_the_replayed_scene(with_videos, state_only):
    data = read_dataset(with_videos)
    assert data.fps == 2 and set(data.video_keys) == {"observation.images.front", "observation.images.wrist"}
    assert [e.length for e in data.episodes] == [13, 13]  # ceil(250 / 20) frames each
    full = read_dataset(state_only)
    for short, long in zip(data.episodes, full.episodes):  # every 20th frame of the full-rate export
        assert np.array_equal(short.columns["action"], long.columns["action"][::20])
    decoded = {}
    for episode in data.episodes:
        for key, span in episode.videos.items():
            frames = decode_video(span, data.fps)
            assert frames.shape == (episode.length, 48, 64, 3) and frames.dtype == np.uint8
            assert frames.std() > 10  # a scene, not a blank picture
            decoded[episode.index, key] = frames
    # Both episodes share one video file per camera; the second starts where the first ended.
    second = data.episodes[1].videos["observation.images.front"]
    assert second.path == data.episodes[0].videos["observation.images.front"].path
    assert second.from_timestamp == pytest.approx(13 / 2)
    # The hand moves: the wrist view changes over an episode; the front view shows the can carried off.
    wrist = decoded[0, "observation.images.wrist"].astype(float)
    assert np.abs(wrist[0] - wrist[-1]).mean() > 10
    # A frame is the render of the replayed state (AV1 is lossy: close, not equal).
    from manyhands.data.lerobot_export import SceneCamera

    env = gym.make(RELOCATE, hand="allegro", disable_env_checker=True, **OBJECT)
    raw = env.unwrapped
    camera = SceneCamera(raw, {"front": "operator"}, 64, 48)
    env.reset(seed=1)
    actions = full.episodes[1].columns["action"]
    for t in range(20):
        env.step(actions[t])
    image = camera.render(raw.data)["front"].astype(float)
    camera.close()
    env.close()
    frame = decoded[1, "observation.images.front"][1].astype(float)  # frame 1 = control step 20
    other = decoded[1, "observation.images.front"][10].astype(float)
    assert np.abs(frame - image).mean() < 6 < np.abs(other - image).mean()


def test_train_reads_lerobot_demos(state_only, with_videos):
    from manyhands.learn.demos import check_spaces
    from manyhands.learn.demos import load_demos as train_demos

    demos = train_demos(f"lerobot:{state_only}")
    assert len(demos) == 2 and demos.obs.shape == (500, 41) and demos.actions.shape == (500, 22)
    env = gym.make(RELOCATE, hand="allegro", disable_env_checker=True, **OBJECT)
    check_spaces(demos, env.observation_space, env.action_space)
    env.close()
    assert len(train_demos(f"lerobot:{with_videos}", num=1)) == 1
    assert [len(o) for o, _ in load_demos(with_videos)] == [13, 13]
    with pytest.raises(UserError, match="not a LeRobot dataset"):
        train_demos(f"lerobot:{state_only / 'meta'}")


def test_reader_refuses_what_is_not_a_v3_dataset(state_only, tmp_path):
    import shutil

    with pytest.raises(UserError, match="no such folder"):
        read_dataset(tmp_path / "absent")
    copy = tmp_path / "copy"
    shutil.copytree(state_only, copy)
    info = json.loads((copy / "meta" / "info.json").read_text())
    (copy / "meta" / "info.json").write_text(json.dumps({**info, "codebase_version": "v2.1"}))
    with pytest.raises(UserError, match="format v2.1"):
        read_dataset(copy)
    (copy / "meta" / "info.json").write_text(json.dumps(info))
    data_file = copy / "data" / "chunk-000" / "file-000.parquet"
    data_file.write_bytes(data_file.read_bytes()[:200])
    with pytest.raises(UserError, match="not a readable parquet file"):
        read_dataset(copy)


def _one_line_error(argv, capsys) -> str:
    assert main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured.err
    return captured.err


def test_bad_input_is_one_line_and_writes_nothing(translated, tmp_path, capsys):
    out = tmp_path / "out"
    base = ["export", "lerobot", str(translated), "--hand", "allegro", "--out", str(out)]
    cases = [
        (["export", "lerobot", str(tmp_path / "absent"), "--hand", "allegro", "--out", str(out)], "no such folder"),
        (["export", "lerobot", str(tmp_path), "--hand", "allegro", "--out", str(out)], "no minari/ folder"),
        (base[:3] + ["--hand", "nohand", "--out", str(out)], "unknown hand 'nohand'"),
        (base[:3] + ["--hand", "svh", "--out", str(out)], "no translated episodes for hand 'svh'"),
        (base + ["--fps", "7"], "--fps must divide the demos' 40 Hz control rate"),
        (base + ["--fps", "fast"], "--fps must be a whole number"),
        (base + ["--fps", "0"], "--fps must divide"),
        (base + ["--cameras", "front,belly"], "unknown camera 'belly'"),
        (base + ["--cameras", "front,operator"], "given twice"),
        (base + ["--width", "8"], "--width/--height must be whole numbers of pixels"),
        (base + ["--dataset", "manyhands/nothing-v0"], "no dataset 'manyhands/nothing-v0'"),
    ]
    for argv, expected in cases:
        assert expected in _one_line_error(argv, capsys), argv
        assert not out.exists()
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    assert "exists and is not empty" in _one_line_error(base, capsys)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    # No staging folder is left beside it.
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


@pytest.mark.skipif(not HAS_LOADER,
                    reason=f"no LeRobot loader venv at {LEROBOT_VENV}: run bash scripts/install_lerobot_loader.sh")
def test_lerobot_dataset_loads_the_export(with_videos):
    """LeRobot's own LeRobotDataset (lerobot-dataset 0.4.4, in its own venv) loads and decodes the export."""
    result = subprocess.run([str(LEROBOT_VENV / "bin" / "python"), str(REPO / "scripts" / "lerobot_load_check.py"),
                             str(with_videos)], capture_output=True, text=True, timeout=300,
                            env={**os.environ, "HF_HUB_OFFLINE": "1"}, check=False)
    assert result.returncode == 0, result.stderr[-2000:]
    seen = json.loads(result.stdout.strip().splitlines()[-1])
    data = read_dataset(with_videos)
    assert seen["episodes"] == 2 and seen["frames"] == data.total_frames == 26 and seen["fps"] == 2
    assert seen["episode_lengths"] == [13, 13]
    features = seen["features"]
    assert features["observation.state"] == [22] and features["action"] == [22]
    assert features["observation.vector"] == [41] and features["operator.landmarks_world"] == [63]
    assert features["observation.images.front"] == features["observation.images.wrist"] == [3, 48, 64]
    assert set(seen["tasks"]) == {"pick up the tomato soup can and move it to the target"}
    for key in data.video_keys:
        video = seen["videos"][key]
        assert video["decoded"] == 6 and 0.0 <= video["min"] < video["max"] <= 1.0
        # LeRobot's decoder (torchcodec) gives the frames PyAV gives, at the same time stamps.
        ours = [decode_video(e.videos[key], data.fps) for e in data.episodes]
        means = [ours[i // 3][[0, 6, 12][i % 3]].mean() / 255.0 for i in range(6)]
        assert np.allclose(seen["frame_means"][key], means, atol=2e-3)
    assert "observation.images.front" in seen["stats_keys"] and "action" in seen["stats_keys"]
