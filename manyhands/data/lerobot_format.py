"""The LeRobotDataset format v3.0 on disk: its constants, and a writer of it (pyarrow and PyAV).

A dataset folder (the published layout of LeRobot's ``codebase_version`` "v3.0")::

    meta/info.json                          fps, features, totals, path templates
    meta/stats.json                         per feature: min max mean std count q01 q10 q50 q90 q99
    meta/tasks.parquet                      task strings (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: length, where its rows
                                            and video frames lie, its own stats
    data/chunk-CCC/file-FFF.parquet         one row per frame, every non-video feature
    videos/KEY/chunk-CCC/file-FFF.mp4       the frames of every episode in turn, per camera

Files hold many episodes: a data file grows to about :data:`DATA_FILE_MB`, a video
file to :data:`VIDEO_FILE_MB`, then the next one starts; a chunk folder holds at
most :data:`CHUNKS_SIZE` files. Videos are AV1 (SVT-AV1), yuv420p, a key frame every
:data:`GOP` frames (LeRobot's own defaults, so random access stays cheap).
LeRobot's writer lives in ``lerobot`` (Python 3.12 and later) and ``lerobot-dataset``,
whose OpenCV pin would replace the ``cv2`` manyhands needs, so the format is
written here from its published description; ``tests/test_lerobot_export.py``
loads the result with ``lerobot-dataset``'s ``LeRobotDataset`` in a venv of its own.

:class:`LeRobotWriter` writes into a folder it owns; nothing is valid until
:meth:`LeRobotWriter.finalize` wrote the meta files (the caller moves the folder
into place only then).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000
DATA_FILE_MB = 100
VIDEO_FILE_MB = 200
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
VIDEO_PATH = "videos/{video_key}/" + CHUNK_FILE + ".mp4"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"
INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)
# Video encoding, as LeRobot encodes by default (AV1 at CRF 30, key frame every 2 frames).
VIDEO_CODEC, PIX_FMT, GOP, CRF, PRESET = "libsvtav1", "yuv420p", 2, 30, 12
# Frames per episode (and pixels per side) kept for the image statistics: they describe
# the colour distribution, which a subsample gives as well as every pixel.
STAT_FRAMES, STAT_PIXELS = 32, 64
# The per-frame bookkeeping columns every LeRobot dataset has, after its own features.
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}
NUMERIC_DTYPES = ("float32", "float64", "int32", "int64", "bool")


@dataclass(frozen=True)
class Feature:
    """One per-frame feature: a numeric vector (dtype, shape (n,)) or a camera ("video", (h, w, 3))."""

    dtype: str
    shape: tuple[int, ...]
    names: tuple[str, ...] | None = None

    def __post_init__(self) -> None:
        if self.dtype == "video":
            if len(self.shape) != 3 or self.shape[2] != 3:
                raise UserError(f"a video feature is (height, width, 3), got {self.shape}")
        elif self.dtype not in NUMERIC_DTYPES or len(self.shape) != 1 or self.shape[0] < 1:
            raise UserError(f"a numeric feature is one of {NUMERIC_DTYPES} of shape (n,), got {self.dtype} {self.shape}")
        if self.names is not None and self.dtype != "video" and len(self.names) != self.shape[0]:
            raise UserError(f"{len(self.names)} names for a feature of shape {self.shape}")

    def to_info(self) -> dict[str, Any]:
        """The feature's entry in info.json."""
        names = ["height", "width", "channels"] if self.dtype == "video" else self.names
        return {"dtype": self.dtype, "shape": list(self.shape), "names": None if names is None else list(names)}


def feature_stats(values: np.ndarray, axis: int | tuple[int, ...] = 0) -> dict[str, list]:
    """LeRobot's statistics of one feature over ``axis`` (NaN entries, e.g. no hand seen, left out)."""
    values = np.asarray(values, dtype=np.float64)
    count = int(values.shape[0]) if values.ndim else 1

    def reduce(fn) -> np.ndarray:
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN entry: no data, written as 0
            return np.nan_to_num(fn(values, axis=axis), nan=0.0)

    stats = {"min": reduce(np.nanmin), "max": reduce(np.nanmax), "mean": reduce(np.nanmean),
             "std": reduce(np.nanstd), "count": np.array([count])}
    for q in QUANTILES:
        stats[f"q{round(q * 100):02d}"] = reduce(lambda v, axis, q=q: np.nanquantile(v, q, axis=axis))
    return {k: np.asarray(v).tolist() for k, v in stats.items()}


def image_stats(frames: np.ndarray) -> dict[str, list]:
    """Per-channel statistics of (n, h, w, 3) uint8 frames in [0, 1], each of shape (3, 1, 1) as LeRobot keeps them."""
    chw = np.moveaxis(np.asarray(frames, dtype=np.float64) / 255.0, -1, 1)  # (n, 3, h, w)
    stats = feature_stats(chw, axis=(0, 2, 3))
    return {k: (v if k == "count" else [[[c]] for c in v]) for k, v in stats.items()}


def _arrow_type(feature: Feature):
    import pyarrow as pa

    scalar = {"float32": pa.float32(), "float64": pa.float64(), "int32": pa.int32(), "int64": pa.int64(),
              "bool": pa.bool_()}[feature.dtype]
    # Shape (1,) is a plain column, (n,) a fixed-size list: what LeRobot's features map to in parquet.
    return scalar if feature.shape == (1,) else pa.list_(scalar, feature.shape[0])


def _column(values: np.ndarray, feature: Feature):
    import pyarrow as pa

    arr = np.ascontiguousarray(np.asarray(values).astype(feature.dtype, copy=False))
    if feature.shape == (1,):
        return pa.array(arr.reshape(-1), type=_arrow_type(feature))
    return pa.FixedSizeListArray.from_arrays(pa.array(arr.reshape(-1)), feature.shape[0])


class _Files:
    """Numbering of one kind of file: chunk and file index, the next file once the current one is full."""

    def __init__(self) -> None:
        self.chunk, self.file = 0, 0

    def advance(self) -> None:
        self.file += 1
        if self.file == CHUNKS_SIZE:
            self.chunk, self.file = self.chunk + 1, 0


@dataclass
class _Video:
    """The open video file of one camera."""

    files: _Files = field(default_factory=_Files)
    container: Any = None
    stream: Any = None
    path: Path | None = None
    frames_in_file: int = 0
    episode_frames: int = 0
    stats_frames: list = field(default_factory=list)
    all_stats_frames: list = field(default_factory=list)


class LeRobotWriter:
    """Write a LeRobotDataset v3.0 into ``root`` (a new, empty folder), episode by episode.

    Per episode: :meth:`add_video_frame` for each camera frame (in frame order), then
    :meth:`save_episode` with every numeric feature's (T, n) array and the task string.
    :meth:`finalize` writes the meta files; without it the folder is not a dataset.
    """

    def __init__(self, root: Path, fps: int, features: dict[str, Feature], robot_type: str | None = None,
                 extra_info: dict[str, Any] | None = None) -> None:
        if not isinstance(fps, int) or fps < 1:
            raise UserError(f"fps must be a whole number >= 1, got {fps!r}")
        clash = sorted(set(features) & set(DEFAULT_FEATURES))
        if clash:
            raise UserError(f"features {clash} are LeRobot's own bookkeeping columns")
        bad = sorted(k for k in features if "/" in k)
        if bad:
            raise UserError(f"feature names may not contain '/': {bad}")
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.fps = fps
        self.features = dict(features)
        self.robot_type = robot_type
        self.extra_info = dict(extra_info or {})
        self.numeric = {k: f for k, f in features.items() if f.dtype != "video"}
        self.videos = {k: _Video() for k, f in features.items() if f.dtype == "video"}
        self.tasks: dict[str, int] = {}
        self.episodes: list[dict[str, Any]] = []
        self.total_frames = 0
        self._data_files = _Files()
        self._data_writer = None
        self._data_path: Path | None = None
        # Every numeric column, for the dataset's statistics (small next to the videos).
        self._columns: dict[str, list[np.ndarray]] = {k: [] for k in [*self.numeric, *DEFAULT_FEATURES]}
        self._video_info: dict[str, dict[str, Any]] = {}

    # ------------------------------------------------------------------ frames

    def add_video_frame(self, key: str, image: np.ndarray) -> None:
        """Append one (h, w, 3) uint8 frame of camera ``key`` to the current episode."""
        import av

        video = self.videos.get(key)
        if video is None:
            raise UserError(f"{key!r} is not a video feature of this dataset ({', '.join(self.videos) or 'none'})")
        shape = self.features[key].shape
        image = np.asarray(image)
        if image.shape != shape or image.dtype != np.uint8:
            raise UserError(f"{key}: a frame must be {shape} uint8, got {image.shape} {image.dtype}")
        if video.container is None:
            self._open_video(key, video)
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(image), format="rgb24")
        frame.pts = video.frames_in_file + video.episode_frames
        frame.time_base = Fraction(1, self.fps)
        for packet in video.stream.encode(frame):
            video.container.mux(packet)
        video.episode_frames += 1
        video.stats_frames.append(image)

    def _open_video(self, key: str, video: _Video) -> None:
        import av

        path = self.root / VIDEO_PATH.format(video_key=key, chunk_index=video.files.chunk, file_index=video.files.file)
        path.parent.mkdir(parents=True, exist_ok=True)
        height, width, _ = self.features[key].shape
        # SVT-AV1 prints a banner per encoder on stderr unless told to log errors only.
        os.environ.setdefault("SVT_LOG", "1")
        video.container = av.open(str(path), "w")
        video.stream = video.container.add_stream(
            VIDEO_CODEC, rate=self.fps, options={"g": str(GOP), "crf": str(CRF), "preset": str(PRESET)})
        video.stream.width, video.stream.height, video.stream.pix_fmt = width, height, PIX_FMT
        video.stream.time_base = Fraction(1, self.fps)
        video.path = path
        video.frames_in_file = 0

    def _close_video(self, video: _Video) -> None:
        if video.container is None:
            return
        for packet in video.stream.encode():
            video.container.mux(packet)
        video.container.close()
        video.container = video.stream = None

    # ------------------------------------------------------------------ episodes

    def save_episode(self, columns: dict[str, np.ndarray], task: str) -> int:
        """Write one episode: ``columns`` holds every numeric feature as (T, n); returns its episode index."""
        missing = sorted(set(self.numeric) - set(columns))
        extra = sorted(set(columns) - set(self.numeric))
        if missing or extra:
            raise UserError(f"episode columns differ from the features (missing {missing}, unexpected {extra})")
        if not isinstance(task, str) or not task.strip():
            raise UserError("an episode needs a task string")
        arrays = {k: np.asarray(v).reshape(len(v), -1) for k, v in columns.items()}
        lengths = {len(a) for a in arrays.values()} | {v.episode_frames for v in self.videos.values()}
        if len(lengths) != 1 or 0 in lengths:
            raise UserError(f"an episode's features and video frames must have one length >= 1, got {sorted(lengths)}")
        n = lengths.pop()
        for key, a in arrays.items():
            if a.shape[1:] != self.numeric[key].shape:
                raise UserError(f"{key}: rows of shape {a.shape[1:]}, the feature is {self.numeric[key].shape}")
        index = len(self.episodes)
        task_index = self.tasks.setdefault(task, len(self.tasks))
        frame_index = np.arange(n)
        bookkeeping = {
            "timestamp": (frame_index / self.fps).astype(np.float32),
            "frame_index": frame_index,
            "episode_index": np.full(n, index),
            "index": np.arange(self.total_frames, self.total_frames + n),
            "task_index": np.full(n, task_index),
        }
        row: dict[str, Any] = {"episode_index": index, "tasks": [task], "length": n}
        row.update(self._write_rows(arrays, bookkeeping, n))
        for key, video in self.videos.items():
            row.update(self._finish_episode_video(key, video, n))
        row["meta/episodes/chunk_index"], row["meta/episodes/file_index"] = 0, 0
        per_frame = {**arrays, **{k: v[:, None] for k, v in bookkeeping.items()}}
        for key, a in per_frame.items():
            for stat, value in feature_stats(a).items():
                row[f"stats/{key}/{stat}"] = value
        for key, video in self.videos.items():
            for stat, value in image_stats(np.stack(video.stats_frames)).items():
                row[f"stats/{key}/{stat}"] = value
            video.all_stats_frames.extend(video.stats_frames)
            video.stats_frames = []
        for key, a in per_frame.items():
            self._columns[key].append(a)
        self.episodes.append(row)
        self.total_frames += n
        return index

    def _write_rows(self, arrays: dict[str, np.ndarray], bookkeeping: dict[str, np.ndarray], n: int) -> dict:
        import pyarrow as pa
        import pyarrow.parquet as pq

        if self._data_writer is not None and self._data_path.stat().st_size >= DATA_FILE_MB * 2**20:
            self._data_writer.close()
            self._data_writer = None
            self._data_files.advance()
        names, cols = [], []
        for key, feature in self.numeric.items():
            names.append(key)
            cols.append(_column(arrays[key], feature))
        for key, spec in DEFAULT_FEATURES.items():
            names.append(key)
            cols.append(_column(bookkeeping[key], Feature(spec["dtype"], (1,))))
        table = pa.table(cols, names=names)
        if self._data_writer is None:
            files = self._data_files
            self._data_path = self.root / DATA_PATH.format(chunk_index=files.chunk, file_index=files.file)
            self._data_path.parent.mkdir(parents=True, exist_ok=True)
            self._data_writer = pq.ParquetWriter(self._data_path, table.schema, compression="snappy")
        self._data_writer.write_table(table)
        return {"data/chunk_index": self._data_files.chunk, "data/file_index": self._data_files.file,
                "dataset_from_index": self.total_frames, "dataset_to_index": self.total_frames + n}

    def _finish_episode_video(self, key: str, video: _Video, n: int) -> dict:
        start = video.frames_in_file / self.fps
        row = {f"videos/{key}/chunk_index": video.files.chunk, f"videos/{key}/file_index": video.files.file,
               f"videos/{key}/from_timestamp": start, f"videos/{key}/to_timestamp": start + n / self.fps}
        video.frames_in_file += n
        video.episode_frames = 0
        # Keep a few frames, a few pixels each, for the statistics.
        step = max(1, len(video.stats_frames) // STAT_FRAMES)
        h, w, _ = self.features[key].shape
        px = max(1, max(h, w) // STAT_PIXELS)
        video.stats_frames = [f[::px, ::px] for f in video.stats_frames[::step]]
        # The next episode goes into a new file once this one is full (its size as muxed so far).
        if video.path is not None and video.path.stat().st_size >= VIDEO_FILE_MB * 2**20:
            self._close_video(video)
            self._video_info.setdefault(key, _video_info(video.path))
            video.files.advance()
        return row

    # ------------------------------------------------------------------ meta

    def finalize(self) -> None:
        """Close every file and write the meta files; the folder is a dataset from now on."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        if not self.episodes:
            raise UserError("no episodes were written")
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for key, video in self.videos.items():
            if video.container is not None:
                self._close_video(video)
                self._video_info.setdefault(key, _video_info(video.path))
        episodes = pa.Table.from_pylist(self.episodes)
        path = self.root / EPISODES_PATH.format(chunk_index=0, file_index=0)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(episodes, path, compression="snappy")
        self._write_tasks()
        stats: dict[str, Any] = {key: feature_stats(np.concatenate(parts)) for key, parts in self._columns.items()}
        for key, video in self.videos.items():
            stats[key] = image_stats(np.stack(video.all_stats_frames))
        _write_json(self.root / STATS_PATH, stats)
        features = {k: f.to_info() for k, f in self.features.items()}
        for key, info in self._video_info.items():
            features[key]["info"] = info
        features.update(DEFAULT_FEATURES)
        info = {
            "codebase_version": CODEBASE_VERSION,
            "robot_type": self.robot_type,
            "total_episodes": len(self.episodes),
            "total_frames": self.total_frames,
            "total_tasks": len(self.tasks),
            "chunks_size": CHUNKS_SIZE,
            "data_files_size_in_mb": DATA_FILE_MB,
            "video_files_size_in_mb": VIDEO_FILE_MB,
            "fps": self.fps,
            "splits": {"train": f"0:{len(self.episodes)}"},
            "data_path": DATA_PATH,
            "video_path": VIDEO_PATH if self.videos else None,
            "features": features,
            **self.extra_info,
        }
        _write_json(self.root / INFO_PATH, info)

    def _write_tasks(self) -> None:
        """tasks.parquet: the task strings as the (pandas) index of a ``task_index`` column."""
        import pyarrow as pa
        import pyarrow.parquet as pq

        tasks = sorted(self.tasks, key=self.tasks.get)
        # LeRobot reads this file with pandas, which restores the index from this schema
        # metadata (Arrow's documented "pandas" metadata); no pandas is needed to write it.
        pandas_meta = {
            "index_columns": ["task"],
            "column_indexes": [],
            "columns": [
                {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
                 "metadata": None},
                {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object",
                 "metadata": None},
            ],
            "creator": {"library": "pyarrow", "version": pa.__version__},
            "pandas_version": "2.2.0",
        }
        table = pa.table({"task_index": pa.array([self.tasks[t] for t in tasks], pa.int64()),
                          "task": pa.array(tasks, pa.string())})
        table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
        pq.write_table(table, self.root / TASKS_PATH)

    def abort(self) -> None:
        """Close whatever is open (after an error); the folder is left for the caller to remove."""
        if self._data_writer is not None:
            self._data_writer.close()
            self._data_writer = None
        for video in self.videos.values():
            try:
                self._close_video(video)
            except Exception:  # noqa: BLE001  (cleaning up after the error being raised: that one counts)
                video.container = video.stream = None


def _video_info(path: Path) -> dict[str, Any]:
    """The ``info`` block of a video feature, read from its first file."""
    import av

    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        return {
            "video.height": stream.height, "video.width": stream.width,
            "video.codec": stream.codec_context.codec.name, "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False, "video.fps": int(stream.average_rate or stream.base_rate),
            "video.channels": 3, "has_audio": bool(container.streams.audio),
        }


def _write_json(path: Path, value: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(value, indent=2, allow_nan=False) + "\n")
