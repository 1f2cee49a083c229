"""``manyhands replay EPISODE --rerun``: an episode and its translated demos logged to a Rerun .rrd, read back."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rr = pytest.importorskip("rerun", reason="the Rerun log needs rerun-sdk: pip install 'manyhands[rerun]'")

from conftest import scripted_relocate_session

from manyhands.cli.main import main
from manyhands.data.recording import EpisodeWriter, read_episode

RELOCATE = "manyhands/Relocate-v0"
OBJECT = {"object": "tomato_soup_can"}


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    """One scripted-operator Relocate episode (250 steps), recorded through the teleop pipeline."""
    out = tmp_path_factory.mktemp("demos")
    session = scripted_relocate_session(out)
    path = session.run_episode(seed=0).path
    session.close()
    return path


@pytest.fixture(scope="module")
def translated(demo, tmp_path_factory) -> Path:
    """``manyhands translate`` of the demo's folder to the Allegro hand."""
    out = tmp_path_factory.mktemp("translated")
    assert main(["translate", str(demo.parent), "--hands", "allegro", "--out", str(out), "--workers", "1",
                 "--include-failed-sources", "--json"]) == 0
    return out


def _contents(path: Path) -> dict[str, dict]:
    """Per entity: its temporal frames, its component columns, and the list length of each temporal row."""
    from rerun.chunk import RrdReader

    entities: dict[str, dict] = {}
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        entry = entities.setdefault(chunk.entity_path, {"frames": [], "columns": set(), "lengths": {}, "values": {}})
        entry["columns"] |= set(batch.schema.names)
        if "frame" not in batch.schema.names:
            continue
        entry["frames"] += batch.column("frame").to_pylist()
        for name in batch.schema.names:
            if ":" in name:
                rows = batch.column(name).to_pylist()
                entry["lengths"].setdefault(name, []).extend(len(r) for r in rows)
                entry["values"].setdefault(name, []).extend(rows)
    return entities


def test_episode_and_translation_are_logged_and_read_back(demo, translated, tmp_path, capsys):
    episode = read_episode(demo)
    n = episode.n_steps
    target = tmp_path / "episode.rrd"
    capsys.readouterr()
    assert main(["replay", str(demo), "--rerun", str(target), "--translated", str(translated)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["rerun"] == str(target) and printed["translated"] == ["allegro"]
    assert printed["frames"] == n + 1 and printed["bytes"] == target.stat().st_size > 0
    log = _contents(target)

    # The scene: frame 0 the reset, frames 1..T the recorded states; moving bodies per frame, shapes static.
    hand_root = log["/scene/bodies/hand_root"]
    assert sorted(hand_root["frames"]) == list(range(n + 1))
    assert "Transform3D:translation" in hand_root["columns"]
    assert any(c.startswith("Capsules3D:") for c in log["/scene/bodies/index_pip/capsules"]["columns"])
    assert sorted(log["/scene/bodies/object"]["frames"]) == list(range(n + 1))
    assert any(c.startswith("Cylinders3D:") for c in log["/scene/bodies/object/cylinders"]["columns"])
    assert not log["/scene/bodies/world"]["frames"]  # the table never moves: one static pose
    # The object was carried: its logged positions move by centimetres.
    positions = np.array(log["/scene/bodies/object"]["values"]["Transform3D:translation"]).reshape(-1, 3)
    assert np.ptp(positions[:, 2]) > 0.02

    # 21 landmarks and 20 bones per frame: the simulated hand's always, the detector's where it saw the hand.
    assert set(log["/scene/landmarks/points"]["lengths"]["Points3D:positions"]) == {21}
    assert set(log["/scene/landmarks/bones"]["lengths"]["LineStrips3D:strips"]) == {20}
    detected = log["/operator/landmarks/points"]
    assert sorted(detected["frames"]) == list(range(1, n + 1))
    seen = np.isfinite(episode["landmarks_world"]).all(axis=(1, 2))
    assert sorted(detected["lengths"]["Points3D:positions"]) == sorted(np.where(seen, 21, 0).tolist())
    assert seen.mean() > 0.9
    assert set(log["/scene/target/points"]["lengths"]["Points3D:positions"]) == {21}

    # The episode's numbers, one per step.
    for name in ("confidence", "stage1", "stage2", "success", "reward", "keypoint_error_mm"):
        plot = log[f"/plots/episode/{name}"]
        assert sorted(plot["frames"]) == list(range(1, n + 1)), name
    stage1 = np.array(log["/plots/episode/stage1"]["values"]["Scalars:scalars"]).ravel()
    assert set(stage1) <= {0.0, 1.0}
    assert stage1.sum() == episode["stage1"].sum()

    # The Allegro demo, replayed beside the scene under its own path, with its plots.
    allegro = log["/translated/allegro/bodies/hand_root"]
    assert len(allegro["frames"]) == n + 1  # reset + one per action (the replay ran to the horizon)
    offset = log["/translated/allegro"]["columns"]
    assert "Transform3D:translation" in offset
    for name in ("success", "stage1", "root_position_error_mm", "finger_joint_error_rms_rad",
                 "mean_keypoint_error_mm", "max_keypoint_error_mm"):
        assert f"/plots/translated/allegro/{name}" in log, name
    report = json.loads((translated / "report.json").read_text())
    kp = np.array(log["/plots/translated/allegro/mean_keypoint_error_mm"]["values"]["Scalars:scalars"]).ravel()
    assert kp[0] == pytest.approx(report["hands"]["allegro"]["mean_keypoint_error_mm"])
    assert "/info" in log and not list(tmp_path.glob(".*tmp*"))
    # The viewer's own check (the rerun executable of rerun-sdk) loads every archetype.
    viewer = Path(sys.executable).with_name("rerun")
    if viewer.is_file():
        done = subprocess.run([str(viewer), "rrd", "verify", str(target)], check=False, capture_output=True,
                              text=True, timeout=120)
        assert done.returncode == 0, done.stderr[-2000:]


def test_default_name_camera_frames_and_no_overwrite(demo, tmp_path, capsys):
    """Frames of an image field are logged; the default name is the episode's; an existing .rrd is kept."""
    episode = read_episode(demo)
    k = 12
    rng = np.random.default_rng(0)
    with EpisodeWriter(tmp_path / "cam" / demo.name, episode.metadata) as writer:
        for t in range(k):
            row = {name: values[t] for name, values in episode.steps.items()}
            writer.append({**row, "camera_rgb": rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)})
        copy = writer.close(episode.success)
    out = tmp_path / "rrd"
    assert main(["replay", str(copy), "--rerun", "--out", str(out)]) == 0
    target = out / demo.name.replace(".h5", ".rrd")
    assert json.loads(capsys.readouterr().out)["cameras"] == ["camera_rgb"]
    log = _contents(target)
    camera = log["/camera/camera_rgb"]
    assert sorted(camera["frames"]) == list(range(1, k + 1))
    assert any(c.startswith("Image:") for c in camera["columns"])
    assert set(log["/camera/camera_rgb/landmarks/points"]["lengths"]["Points2D:positions"]) <= {0, 21}
    assert sorted(log["/scene/bodies/hand_root"]["frames"]) == list(range(k + 1))
    # A second run never replaces it: one line, exit 2, the file as it was.
    before = target.read_bytes()
    assert main(["replay", str(copy), "--rerun", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "exists" in err and target.read_bytes() == before
    # Beside the episode when no --out is given.
    assert main(["replay", str(copy), "--rerun"]) == 0
    assert copy.with_suffix(".rrd").is_file()


def test_bad_input_is_one_line_and_writes_nothing(demo, translated, tmp_path, capsys, monkeypatch):
    text = tmp_path / "text.h5"
    text.write_text("hello")
    other = tmp_path / "other"
    other.mkdir()
    cases = [
        (["replay", str(tmp_path / "missing.h5"), "--rerun", str(tmp_path / "a.rrd")], "missing.h5"),
        (["replay", str(text), "--rerun", str(tmp_path / "b.rrd")], "text.h5"),
        (["replay", str(demo), "--rerun", str(tmp_path / "c.mp4")], ".rrd"),
        (["replay", str(demo), "--rerun", str(tmp_path / "d.rrd"), "--translated", str(other)], "report.json"),
        (["replay", str(demo), "--rerun", str(tmp_path / "e.rrd"), "--translated", str(tmp_path / "nope")],
         "not a folder"),
        (["replay", str(demo)], "--out"),
        (["replay", str(demo), "--out", str(tmp_path / "f.mp4"), "--translated", str(translated)], "--rerun"),
    ]
    for argv, words in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and words in err, (argv, err)
    # A translation folder that holds no demo of this episode (another file of the same name).
    copy = tmp_path / "elsewhere" / demo.name
    copy.parent.mkdir()
    copy.write_bytes(demo.read_bytes())
    assert main(["replay", str(copy), "--rerun", str(tmp_path / "g.rrd"), "--translated", str(translated)]) == 2
    assert "no translated demo" in capsys.readouterr().err
    existing = tmp_path / "kept.rrd"
    existing.write_bytes(b"mine")
    assert main(["replay", str(demo), "--rerun", str(existing)]) == 2
    assert "exists" in capsys.readouterr().err and existing.read_bytes() == b"mine"
    # Without rerun-sdk: one line naming the extra.
    monkeypatch.setitem(sys.modules, "rerun", None)
    assert main(["replay", str(demo), "--rerun", str(tmp_path / "h.rrd")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "pip install 'manyhands[rerun]'" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["elsewhere", "kept.rrd", "other", "text.h5"]


def test_replay_without_rerun_sdk_still_parses_and_runs():
    """``manyhands replay`` imports rerun only for --rerun: with it unimportable the video path still answers."""
    code = ("import sys; sys.modules['rerun'] = None\n"
            "from manyhands.cli.main import main\n"
            "sys.exit(main(['replay', 'no_such_episode.h5', '--out', 'x.mp4']))")
    done = subprocess.run([sys.executable, "-c", code], check=False, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2 and "no_such_episode.h5" in done.stderr and "rerun" not in done.stderr


def test_a_failure_midway_leaves_no_file(demo, tmp_path, monkeypatch):
    from manyhands.teleop import rerun_log

    def broken(*args, **kwargs):
        raise RuntimeError("disk gone")

    monkeypatch.setattr(rerun_log, "log_scalars", broken)
    with pytest.raises(RuntimeError, match="disk gone"):
        rerun_log.write_rrd(read_episode(demo), tmp_path / "x.rrd")
    assert list(tmp_path.iterdir()) == []
