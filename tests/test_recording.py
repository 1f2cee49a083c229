"""Episode files and landmark streams: round trips, atomic finish, and clear errors on bad files."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import mujoco
import numpy as np
import pytest

from manyhands.data.landmark_stream import (
    LandmarkStreamWriter,
    read_landmark_stream,
    write_landmark_stream,
)
from manyhands.data.recording import (
    REQUIRED_STEP_FIELDS,
    SCHEMA_VERSION,
    EpisodeMetadata,
    EpisodeWriter,
    list_episodes,
    read_episode,
)
from manyhands.perception.types import LandmarkFrame

SIMPLE_MJCF = '<mujoco><worldbody><body><freejoint/><geom size="0.05"/></body></worldbody></mujoco>'


def _state_setup() -> tuple[mujoco.MjModel, mujoco.MjData, int]:
    model = mujoco.MjModel.from_xml_string(SIMPLE_MJCF)
    return model, mujoco.MjData(model), int(mujoco.mjtState.mjSTATE_INTEGRATION)


def _metadata(**overrides: object) -> EpisodeMetadata:
    kwargs: dict = {
        "task": "manyhands/Relocate-v0", "env_kwargs": {"object": "tomato_soup_can", "horizon": 250}, "seed": 7,
        "betas": np.linspace(-1, 1, 10), "hand_mjcf": SIMPLE_MJCF, "timestep": 0.025,
        "extra": {"operator": "test", "gains": np.array([1.0, 2.0])},
    }
    return EpisodeMetadata(**(kwargs | overrides))


def _step(t: int, model: mujoco.MjModel, data: mujoco.MjData, spec: int, nu: int = 4) -> dict:
    data.qvel[:] = 0.01 * (t + 1)
    mujoco.mj_step(model, data)
    state = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, data, state, spec)
    rng = np.random.default_rng(t)
    return {
        "time": data.time,
        "landmarks_world": rng.normal(size=(21, 3)),
        "landmarks_image": rng.uniform(0, 640, size=(21, 3)),
        "pose": rng.normal(size=(15, 3)),
        "wrist_pos": rng.normal(size=3),
        "wrist_rot": np.eye(3),
        "confidence": 0.9,
        "joint_targets": rng.normal(size=nu),
        "state": state,
        "stage1": t > 10,
        "stage2": t > 50,
        "success": t > 90,
        "reward": float(t),
        "tracking": True,  # an extra field, stored alongside
    }


def _write_episode(path: Path, n: int = 100) -> tuple[list[dict], Path]:
    model, data, spec = _state_setup()
    steps = [_step(t, model, data, spec) for t in range(n)]
    writer = EpisodeWriter(path, _metadata())
    for step in steps:
        writer.append(step)
    final = writer.close(success=True, info={"reason": "object at target"})
    return steps, final


def test_episode_round_trip(tmp_path: Path) -> None:
    path = tmp_path / "ep_0001.h5"
    steps, final = _write_episode(path, n=100)  # crosses a chunk boundary (64)
    assert final == path and path.is_file()
    assert not (tmp_path / "ep_0001.partial.h5").exists()
    episode = read_episode(path)
    assert episode.schema_version == SCHEMA_VERSION and episode.complete
    assert len(episode) == 100 and episode.success and episode.final_info == {"reason": "object at target"}
    for name in REQUIRED_STEP_FIELDS + ("tracking",):
        np.testing.assert_array_equal(episode[name], np.stack([np.asarray(s[name]) for s in steps]))
    assert episode["state"].dtype == np.float64 and episode["success"].dtype == bool
    meta = episode.metadata
    assert meta.task == "manyhands/Relocate-v0" and meta.seed == 7 and meta.timestep == 0.025
    assert meta.env_kwargs == {"object": "tomato_soup_can", "horizon": 250}
    assert meta.extra == {"operator": "test", "gains": [1.0, 2.0]}
    np.testing.assert_array_equal(meta.betas, np.linspace(-1, 1, 10))
    assert meta.hand_mjcf == SIMPLE_MJCF
    assert meta.state_spec == int(mujoco.mjtState.mjSTATE_INTEGRATION)
    assert "mujoco" in meta.versions and "h5py" in meta.versions
    assert list_episodes(tmp_path) == [path]


def test_stored_state_restores_the_simulation(tmp_path: Path) -> None:
    model, data, spec = _state_setup()
    path = tmp_path / "ep.h5"
    with EpisodeWriter(path, {"task": "manyhands/Relocate-v0", "hand_mjcf": SIMPLE_MJCF}) as writer:
        for t in range(20):
            writer.append(_step(t, model, data, spec))
        writer.close(success=False)
    episode = read_episode(path)
    assert episode.metadata.seed is None and episode.metadata.betas is None
    # Restore step 9 and step once: the result must be step 10's stored state.
    replay = mujoco.MjData(model)
    mujoco.mj_setState(model, replay, episode["state"][9], episode.metadata.state_spec)
    replay.qvel[:] = 0.01 * 11
    mujoco.mj_step(model, replay)
    after = np.zeros(mujoco.mj_stateSize(model, spec))
    mujoco.mj_getState(model, replay, after, spec)
    np.testing.assert_allclose(after, episode["state"][10], rtol=0, atol=1e-12)


def test_interrupted_episode_leaves_only_the_partial_file(tmp_path: Path) -> None:
    model, data, spec = _state_setup()
    path = tmp_path / "ep.h5"
    with pytest.raises(KeyboardInterrupt), EpisodeWriter(path, _metadata()) as writer:
        for t in range(70):
            writer.append(_step(t, model, data, spec))
        raise KeyboardInterrupt
    partial = tmp_path / "ep.partial.h5"
    assert partial.is_file() and not path.exists()
    assert list_episodes(tmp_path) == []
    with pytest.raises(ValueError, match="unfinished"):
        read_episode(partial)
    salvaged = read_episode(partial, allow_partial=True)
    assert not salvaged.complete and len(salvaged) == 70
    # The dead partial file is the only copy of its steps: recording the episode again is refused...
    with pytest.raises(FileExistsError, match="unfinished"):
        EpisodeWriter(path, _metadata())
    assert read_episode(partial, allow_partial=True).n_steps == 70
    # ... unless the caller means it.
    writer = EpisodeWriter(path, _metadata(), overwrite=True)
    writer.append(_step(0, model, data, spec))
    writer.close(success=True)
    assert read_episode(path).n_steps == 1 and not partial.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ep.h5"]  # the step log is gone too


def test_discard_removes_the_partial_file(tmp_path: Path) -> None:
    model, data, spec = _state_setup()
    writer = EpisodeWriter(tmp_path / "ep.h5", _metadata())
    writer.append(_step(0, model, data, spec))
    writer.discard()
    assert list(tmp_path.iterdir()) == []


def test_bad_steps_and_metadata_are_refused(tmp_path: Path) -> None:
    model, data, spec = _state_setup()
    writer = EpisodeWriter(tmp_path / "ep.h5", _metadata())
    step = _step(0, model, data, spec)
    with pytest.raises(ValueError, match="joint_targets"):
        writer.append({k: v for k, v in step.items() if k != "joint_targets"})
    with pytest.raises(ValueError, match="pose"):
        writer.append(dict(step, pose=np.zeros((16, 3))))
    with pytest.raises(ValueError, match="success"):
        writer.append(dict(step, success=0.5))
    writer.append(step)
    with pytest.raises(ValueError, match="joint_targets"):
        writer.append(dict(step, joint_targets=np.zeros(5)))  # the first step fixed nu = 4
    with pytest.raises(ValueError, match="tracking"):
        writer.append({k: v for k, v in step.items() if k != "tracking"})
    writer.discard()
    with pytest.raises(ValueError, match="at least one step"):
        EpisodeWriter(tmp_path / "empty.h5", _metadata()).close(success=True)
    with pytest.raises(ValueError, match="JSON"):
        _metadata(env_kwargs={"fn": print})
    with pytest.raises(ValueError, match="task"):
        _metadata(task="")
    _write_episode(tmp_path / "done.h5", n=2)
    with pytest.raises(FileExistsError):
        EpisodeWriter(tmp_path / "done.h5", _metadata())


@pytest.mark.parametrize("fraction", [0.02, 0.3, 0.6, 0.9, 0.995])
def test_truncated_episode_is_a_clear_error(tmp_path: Path, fraction: float) -> None:
    path = tmp_path / "ep.h5"
    _write_episode(path, n=200)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * fraction)])
    with pytest.raises(ValueError, match=str(path.name)):
        read_episode(path)


def test_corrupt_and_wrong_files_are_clear_errors(tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.h5"
    garbage.write_bytes(b"not an hdf5 file" * 100)
    with pytest.raises(ValueError, match="corrupt or truncated"):
        read_episode(garbage)
    with pytest.raises(FileNotFoundError):
        read_episode(tmp_path / "absent.h5")

    # Flipped bytes in the middle of the data: a clear error, never garbage arrays.
    path = tmp_path / "ep.h5"
    _write_episode(path, n=200)
    raw = bytearray(path.read_bytes())
    for offset in range(len(raw) // 3, 2 * len(raw) // 3, 97):
        raw[offset] ^= 0xFF
    flipped = tmp_path / "flipped.h5"
    flipped.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match="flipped.h5"):  # per-chunk checksums catch it
        read_episode(flipped)

    stream = write_landmark_stream(tmp_path / "stream.h5", [LandmarkFrame.missing(0.0)])
    with pytest.raises(ValueError, match="schema"):
        read_episode(stream)

    future = tmp_path / "future.h5"
    _write_episode(future, n=2)
    with h5py.File(future, "r+") as f:
        f.attrs["schema_version"] = SCHEMA_VERSION + 1
    with pytest.raises(ValueError, match="schema version"):
        read_episode(future)

    missing = tmp_path / "missing.h5"
    _write_episode(missing, n=2)
    with h5py.File(missing, "r+") as f:
        del f["steps/reward"]
    with pytest.raises(ValueError, match="reward"):
        read_episode(missing)

    short = tmp_path / "short.h5"
    _write_episode(short, n=5)
    with h5py.File(short, "r+") as f:
        f["steps/confidence"].resize(3, axis=0)
    with pytest.raises(ValueError, match="confidence"):
        read_episode(short)

    bad_json = tmp_path / "bad_json.h5"
    _write_episode(bad_json, n=2)
    with h5py.File(bad_json, "r+") as f:
        f["meta"].attrs["env_kwargs"] = "{not json"
    with pytest.raises(ValueError, match="env_kwargs"):
        read_episode(bad_json)


def _landmark_frames() -> list[LandmarkFrame]:
    rng = np.random.default_rng(0)
    k = np.array([[600.0, 0, 320], [0, 600.0, 240], [0, 0, 1]])
    frames = []
    for i in range(10):
        if i in (3, 4):
            frames.append(LandmarkFrame.missing(i / 25, index=i, image_size=(640, 480)))
            continue
        frames.append(LandmarkFrame(
            timestamp=i / 25, world=rng.normal(size=(21, 3)), image=rng.uniform(0, 480, size=(21, 3)),
            valid=True, handedness="Left" if i == 7 else "Right", score=0.9,
            depth=rng.uniform(0.3, 0.6, size=21) if i % 2 == 0 else None,
            intrinsics=k if i < 8 else None, image_size=(640, 480), index=i,
        ))
    return frames


def test_landmark_stream_round_trip(tmp_path: Path) -> None:
    frames = _landmark_frames()
    path = write_landmark_stream(tmp_path / "lm.h5", frames, fps=25.0, source="video:x.mp4", extra={"a": 1})
    stream = read_landmark_stream(path)
    assert len(stream) == 10 and stream.fps == 25.0 and stream.source == "video:x.mp4" and stream.extra == {"a": 1}
    for original, restored in zip(frames, stream.frames()):
        assert restored.valid == original.valid and restored.index == original.index
        assert restored.handedness == original.handedness and restored.image_size == original.image_size
        assert restored.timestamp == original.timestamp and restored.score == original.score
        np.testing.assert_array_equal(restored.world, original.world)
        np.testing.assert_array_equal(restored.image, original.image)
        assert (restored.depth is None) == (original.depth is None)
        if original.depth is not None:
            np.testing.assert_array_equal(restored.depth, original.depth)
        assert (restored.intrinsics is None) == (original.intrinsics is None)


def test_landmark_stream_empty_partial_and_truncated(tmp_path: Path) -> None:
    empty = write_landmark_stream(tmp_path / "empty.h5", [])
    assert len(read_landmark_stream(empty)) == 0

    with pytest.raises(RuntimeError), LandmarkStreamWriter(tmp_path / "cut.h5") as writer:
        writer.append(_landmark_frames()[0])
        raise RuntimeError("camera lost")
    assert not (tmp_path / "cut.h5").exists()
    with pytest.raises(ValueError, match="unfinished"):
        read_landmark_stream(tmp_path / "cut.partial.h5")

    path = write_landmark_stream(tmp_path / "lm.h5", _landmark_frames() * 30)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="lm.h5"):
        read_landmark_stream(path)


def test_no_object_or_pickled_data_in_files(tmp_path: Path) -> None:
    _, path = _write_episode(tmp_path / "ep.h5", n=3)
    kinds = []
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: kinds.append(obj.dtype.kind) if isinstance(obj, h5py.Dataset) else None)
        json.loads(f["meta"].attrs["versions"])
    # numbers, booleans and strings only (an h5py string is an 'O' of str, checked by reading it as text)
    assert set(kinds) <= {"f", "b", "i", "u", "S", "O"}
    assert read_episode(path).metadata.hand_mjcf == SIMPLE_MJCF


def test_a_reused_buffer_is_copied_per_step(tmp_path):
    """Callers reuse one state array between steps (mj_getState into a buffer): every row must differ."""
    from manyhands.data.recording import STEP_FIELDS, EpisodeMetadata, EpisodeWriter, read_episode

    buf = np.zeros(5)
    writer = EpisodeWriter(tmp_path / "e.h5", EpisodeMetadata(task="t"))
    for i in range(70):  # more than one chunk
        buf[:] = i
        row = {name: np.zeros(shape) if shape else 0.0 for name, (shape, kind, _) in STEP_FIELDS.items()
               if kind == "f"}
        row.update({name: False for name, (_, kind, _) in STEP_FIELDS.items() if kind == "b"})
        row.update(state=buf, joint_targets=np.zeros(2))
        writer.append(row)
    episode = read_episode(writer.close(True))
    assert np.array_equal(episode["state"][:, 0], np.arange(70))


def test_a_full_buffer_is_written_one_dataset_per_append(tmp_path: Path) -> None:
    """The write of a full buffer is spread over the next appends; flush writes the rest."""
    from manyhands.data.hdf5 import RowAppender

    with h5py.File(tmp_path / "rows.h5", "w") as f:
        rows = RowAppender(f.create_group("g"), chunk=4)
        lengths = []
        for i in range(7):
            rows.append({"a": float(i), "b": np.full(3, i), "c": i % 2 == 0})
            lengths.append([f["g"][name].shape[0] for name in ("a", "b", "c")])
        assert lengths[3] == [0, 0, 0]  # the 4th row filled the buffer: queued, not written
        assert lengths[4:] == [[4, 0, 0], [4, 4, 0], [4, 4, 4]]
        rows.flush()
        assert [f["g"][name].shape[0] for name in ("a", "b", "c")] == [7, 7, 7]
        np.testing.assert_array_equal(f["g"]["a"][()], np.arange(7.0))


def test_a_partial_file_cut_mid_write_reads_as_its_complete_rows(tmp_path: Path) -> None:
    """A crash in the middle of a step-log write: the salvaged episode keeps the whole rows before it."""
    from manyhands.data.steplog import log_path

    model, data, spec = _state_setup()
    path = tmp_path / "ep.h5"
    partial = tmp_path / "ep.partial.h5"
    writer = EpisodeWriter(path, _metadata())
    assert read_episode(partial, allow_partial=True).n_steps == 0  # the header alone already opens
    steps = [_step(t, model, data, spec) for t in range(11)]
    for step in steps:
        writer.append(step)
    writer.flush()
    log = log_path(partial)
    with log.open("ab") as f:  # the next write torn by the kill: half a record
        f.write(b"\x01" * 100)
    salvaged = read_episode(partial, allow_partial=True)
    assert len(salvaged) == 11 and all(len(v) == 11 for v in salvaged.steps.values())
    np.testing.assert_array_equal(salvaged["state"], np.stack([s["state"] for s in steps]))
    assert salvaged.metadata.seed == 7 and not salvaged.complete


def test_the_final_rename_never_replaces_a_file(tmp_path: Path) -> None:
    """A file that appeared under the final name while recording is kept; the recording stays partial."""
    model, data, spec = _state_setup()
    path = tmp_path / "ep.h5"
    writer = EpisodeWriter(path, _metadata())
    writer.append(_step(0, model, data, spec))
    path.write_bytes(b"someone else's demo")
    with pytest.raises(FileExistsError, match="never replaced"):
        writer.close(success=True)
    assert path.read_bytes() == b"someone else's demo"
    assert read_episode(tmp_path / "ep.partial.h5").n_steps == 1  # complete, under its partial name


def test_episodes_continue_the_folder_numbering(tmp_path: Path) -> None:
    from manyhands.data.recording import episode_file_name, new_episode_writer, next_episode_number

    model, data, spec = _state_setup()
    assert next_episode_number(tmp_path) == 0
    (tmp_path / "episode_0003_seed9.partial.h5").write_bytes(b"a crashed run's")  # counts: never reused
    (tmp_path / "notes_0007.h5").write_bytes(b"")  # not an episode name
    assert next_episode_number(tmp_path) == 4
    first = new_episode_writer(tmp_path, 0, _metadata())
    second = new_episode_writer(tmp_path, 0, _metadata())  # open at the same time: the next number
    for writer in (first, second):
        writer.append(_step(0, model, data, spec))
    assert first.close(True).name == episode_file_name(4, 0) == "episode_0004_seed0.h5"
    assert second.close(True).name == "episode_0005_seed0.h5"
    assert (tmp_path / "episode_0003_seed9.partial.h5").read_bytes() == b"a crashed run's"


def test_a_text_file_is_one_clear_error(tmp_path: Path) -> None:
    from manyhands.data.recording import episode_header
    from manyhands.errors import UserError

    text = tmp_path / "x.h5"
    text.write_text("hello\n")
    for read in (read_episode, episode_header):
        with pytest.raises(UserError, match="x.h5"):
            read(text)
