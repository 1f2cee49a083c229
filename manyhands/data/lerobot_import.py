"""Read a LeRobotDataset v3.0 from disk (pyarrow, PyAV): episodes, their features, their video frames.

Reads any dataset of the published v3.0 layout (:mod:`manyhands.data.lerobot_format`),
not only those manyhands wrote: ``meta/info.json``, the episodes table, the data
files it points to and, on request, the frames of a video feature. Every problem of
the folder (not a dataset, another format version, a missing or truncated file, rows
that disagree with the episodes table) is one ``UserError`` naming the file.
:func:`load_demos` gives the (observations, actions) episodes ``manyhands train``
learns from.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.data.lerobot_format import EPISODES_PATH, INFO_PATH, TASKS_PATH
from manyhands.errors import UserError

# Features a demo's observation is made of, in order of preference: manyhands' whole
# env observation, else LeRobot's usual state (and environment state) vectors.
OBSERVATION_KEYS = (("observation.vector",), ("observation.state", "observation.environment_state"),
                    ("observation.state",))


@dataclass
class VideoSpan:
    """Where one episode's frames of one camera lie: a file and a time range in it (s)."""

    path: Path
    from_timestamp: float
    to_timestamp: float


@dataclass
class LeRobotEpisode:
    """One episode: its task, its numeric features (T, n) and where its video frames are."""

    index: int
    task: str
    length: int
    columns: dict[str, np.ndarray]
    videos: dict[str, VideoSpan] = field(default_factory=dict)


@dataclass
class LeRobotData:
    """A dataset read from disk."""

    root: Path
    info: dict[str, Any]
    episodes: list[LeRobotEpisode]

    @property
    def fps(self) -> int:
        """Frames per second."""
        return int(self.info["fps"])

    @property
    def features(self) -> dict[str, dict[str, Any]]:
        """info.json's features."""
        return self.info["features"]

    @property
    def video_keys(self) -> list[str]:
        """The features stored as videos."""
        return [k for k, f in self.features.items() if f.get("dtype") == "video"]

    @property
    def total_frames(self) -> int:
        """Frames of every episode."""
        return sum(e.length for e in self.episodes)


def _read_table(path: Path, what: str):
    import pyarrow as pa
    import pyarrow.parquet as pq

    if not path.is_file():
        raise UserError(f"{path}: missing ({what} of a LeRobot dataset)")
    try:
        return pq.read_table(path)
    except (OSError, pa.ArrowException) as exc:
        raise UserError(f"{path}: not a readable parquet file ({' '.join(str(exc).split())})") from None


def _to_numpy(column, shape: tuple[int, ...]) -> np.ndarray:
    """A parquet column as an (rows, *shape) array (plain, list or fixed-size list columns)."""
    import pyarrow as pa
    import pyarrow.compute as pc

    column = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    n = len(column)
    while pa.types.is_list(column.type) or pa.types.is_fixed_size_list(column.type) \
            or pa.types.is_large_list(column.type):
        column = pc.list_flatten(column)
    values = column.to_numpy(zero_copy_only=False)
    return values.reshape((n, *shape))


def read_info(root: str | Path) -> dict[str, Any]:
    """meta/info.json of a v3 dataset, checked."""
    root = Path(root)
    if not root.is_dir():
        raise UserError(f"{root}: no such folder")
    path = root / INFO_PATH
    if not path.is_file():
        raise UserError(f"{root} is not a LeRobot dataset: no {INFO_PATH}")
    try:
        info = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise UserError(f"{path}: not valid JSON ({exc})") from None
    version = str(info.get("codebase_version", "")) if isinstance(info, dict) else ""
    if not version.startswith("v3."):
        raise UserError(f"{root}: LeRobot dataset format {version or 'unknown'}; this reader reads v3.x")
    for key in ("fps", "features", "data_path", "total_episodes", "total_frames"):
        if key not in info:
            raise UserError(f"{path} lacks {key!r}")
    if not isinstance(info["fps"], int) or info["fps"] < 1 or not isinstance(info["features"], dict):
        raise UserError(f"{path}: fps must be a whole number >= 1 and features a mapping")
    return info


def _tasks(root: Path) -> dict[int, str]:
    """task_index -> task string (the strings are tasks.parquet's pandas index, whatever its name)."""
    import pyarrow as pa

    table = _read_table(root / TASKS_PATH, "the task list")
    strings = [name for name in table.column_names if pa.types.is_string(table.schema.field(name).type)
               or pa.types.is_large_string(table.schema.field(name).type)]
    if "task_index" not in table.column_names or not strings:
        raise UserError(f"{root / TASKS_PATH}: needs a task_index column and the task strings")
    return dict(zip(table.column("task_index").to_pylist(), table.column(strings[0]).to_pylist()))


def read_dataset(root: str | Path, columns: tuple[str, ...] | None = None) -> LeRobotData:
    """Every episode of the dataset at ``root`` with its numeric features (only ``columns`` if given)."""
    import pyarrow as pa

    root = Path(root)
    info = read_info(root)
    features = info["features"]
    numeric = [k for k, f in features.items() if f.get("dtype") not in ("video", "image", "string")]
    wanted = numeric if columns is None else [k for k in columns if k in numeric]
    absent = sorted(set(columns or ()) - set(numeric))
    if absent:
        raise UserError(f"{root}: no numeric feature(s) {absent}")
    episode_files = sorted((root / "meta" / "episodes").glob("*/*.parquet"))
    if not episode_files:
        raise UserError(f"{root}: no episodes table ({EPISODES_PATH.format(chunk_index=0, file_index=0)})")
    table = pa.concat_tables([_read_table(p, "the episodes table") for p in episode_files])
    needed = ("episode_index", "length", "dataset_from_index", "dataset_to_index", "data/chunk_index",
              "data/file_index")
    lacking = [c for c in needed if c not in table.column_names]
    if lacking:
        raise UserError(f"{episode_files[0]}: the episodes table lacks {lacking}")
    rows = table.drop_columns([c for c in table.column_names if c.startswith("stats/")]).to_pylist()
    tasks = _tasks(root)
    data_cache: dict[Path, Any] = {}
    episodes = []
    for row in sorted(rows, key=lambda r: r["episode_index"]):
        path = root / info["data_path"].format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
        if path not in data_cache:
            data_cache[path] = _read_table(path, "a data file")
        data = data_cache[path]
        episode_rows = _episode_rows(data, row, path)
        cols = {}
        for key in wanted:
            if key not in data.column_names:
                raise UserError(f"{path}: lacks the column of feature {key!r}")
            cols[key] = _to_numpy(episode_rows.column(key), tuple(features[key]["shape"]))
        task_index = int(episode_rows.column("task_index")[0].as_py()) if "task_index" in data.column_names else 0
        videos = {}
        for key in (k for k, f in features.items() if f.get("dtype") == "video"):
            if info.get("video_path") is None or f"videos/{key}/chunk_index" not in row:
                raise UserError(f"{root}: video feature {key!r} without a video path in the episodes table")
            video = root / info["video_path"].format(video_key=key, chunk_index=row[f"videos/{key}/chunk_index"],
                                                     file_index=row[f"videos/{key}/file_index"])
            videos[key] = VideoSpan(video, float(row[f"videos/{key}/from_timestamp"]),
                                    float(row[f"videos/{key}/to_timestamp"]))
        episodes.append(LeRobotEpisode(int(row["episode_index"]), tasks.get(task_index, ""), int(row["length"]),
                                       cols, videos))
    if len(episodes) != info["total_episodes"] or sum(e.length for e in episodes) != info["total_frames"]:
        raise UserError(f"{root}: info.json counts {info['total_episodes']} episodes / {info['total_frames']} frames,"
                        f" the episodes table {len(episodes)} / {sum(e.length for e in episodes)}")
    return LeRobotData(root, info, episodes)


def _episode_rows(data, row: dict[str, Any], path: Path):
    """The rows of one episode in its data file, checked against the episodes table."""
    import pyarrow.compute as pc

    if "episode_index" not in data.column_names:
        raise UserError(f"{path}: no episode_index column")
    rows = data.filter(pc.equal(data.column("episode_index"), row["episode_index"]))
    expected = int(row["dataset_to_index"]) - int(row["dataset_from_index"])
    if rows.num_rows != int(row["length"]) or rows.num_rows != expected:
        raise UserError(f"{path}: episode {row['episode_index']} has {rows.num_rows} rows, the episodes table "
                        f"says {row['length']}")
    if "frame_index" in data.column_names:
        order = rows.column("frame_index").to_numpy()
        if not np.array_equal(order, np.arange(rows.num_rows)):
            rows = rows.take(np.argsort(order, kind="stable"))
    return rows


def decode_video(span: VideoSpan, fps: int) -> np.ndarray:
    """The episode's frames of one camera, (n, h, w, 3) uint8, decoded with PyAV."""
    import av

    if not span.path.is_file():
        raise UserError(f"{span.path}: missing video file")
    # Frames are matched to their time stamps to half a frame: timestamps are k / fps.
    half = 0.5 / fps
    frames = []
    try:
        with av.open(str(span.path)) as container:
            stream = container.streams.video[0]
            for frame in container.decode(stream):
                t = float(frame.pts * frame.time_base) if frame.pts is not None else float(frame.time)
                if span.from_timestamp - half <= t < span.to_timestamp - half:
                    frames.append(frame.to_ndarray(format="rgb24"))
                elif t >= span.to_timestamp:
                    break
    except av.FFmpegError as exc:
        raise UserError(f"{span.path}: not a decodable video ({exc})") from None
    if not frames:
        raise UserError(f"{span.path}: no frames between {span.from_timestamp:g} s and {span.to_timestamp:g} s")
    return np.stack(frames)


def load_demos(root: str | Path) -> list[tuple[np.ndarray, np.ndarray]]:
    """(observations, actions) per episode: ``observation.vector``, else ``observation.state`` (+ environment state)."""
    info = read_info(root)
    features = info["features"]
    if "action" not in features:
        raise UserError(f"{root}: the dataset has no 'action' feature")
    keys = next((keys for keys in OBSERVATION_KEYS if all(k in features for k in keys)), None)
    if keys is None:
        raise UserError(f"{root}: no observation feature (one of observation.vector, observation.state)")
    data = read_dataset(root, (*keys, "action"))
    return [(np.concatenate([e.columns[k].reshape(e.length, -1) for k in keys], axis=1).astype(np.float32),
             e.columns["action"].reshape(e.length, -1).astype(np.float32)) for e in data.episodes]
