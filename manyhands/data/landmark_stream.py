"""Recorded landmark streams: what the detector saw, frame by frame, replayable as a source.

Layout (schema ``manyhands/landmarks``, version :data:`SCHEMA_VERSION`)::

    /          attrs: schema, schema_version, complete, n_frames, fps (NaN: unknown),
                      source (what produced it, e.g. "video:clip.mp4"), extra (JSON)
    /frames/   timestamp (T,) s; world (T, 21, 3) m; image (T, 21, 3) u, v px, rel. z;
               valid (T,) bool; handedness (T,) bytes "Right"/"Left"; score (T,);
               depth (T, 21) m, NaN where unknown; has_depth (T,) bool;
               intrinsics (T, 3, 3), NaN where unknown; image_size (T, 2) width, height;
               index (T,) source frame index

Invalid frames keep their NaN landmarks, so a replay has the same gaps and the
same timing as the live run. Written like an episode: ``NAME.partial.h5`` while
recording, renamed atomically when complete.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Self

import h5py
import numpy as np

from manyhands.data.hdf5 import (
    DEFAULT_CHUNK,
    RowAppender,
    check_schema,
    finish_atomically,
    is_partial,
    open_for_reading,
    partial_path,
    read_json_attr,
    to_json,
)
from manyhands.errors import UserError
from manyhands.perception.types import LandmarkFrame

SCHEMA = "manyhands/landmarks"
SCHEMA_VERSION = 1
FRAME_FIELDS: dict[str, tuple[int, ...]] = {
    "timestamp": (), "world": (21, 3), "image": (21, 3), "valid": (), "handedness": (), "score": (),
    "depth": (21,), "has_depth": (), "intrinsics": (3, 3), "image_size": (2,), "index": (),
}
_NAN21 = np.full(21, np.nan)
_NAN33 = np.full((3, 3), np.nan)


def _frame_row(frame: LandmarkFrame) -> dict[str, Any]:
    world = np.asarray(frame.world, dtype=np.float64)
    image = np.asarray(frame.image, dtype=np.float64)
    if world.shape != (21, 3) or image.shape != (21, 3):
        raise UserError(f"frame {frame.index}: world and image landmarks must be (21, 3)")
    depth = _NAN21 if frame.depth is None else np.asarray(frame.depth, dtype=np.float64).reshape(21)
    k = _NAN33 if frame.intrinsics is None else np.asarray(frame.intrinsics, dtype=np.float64).reshape(3, 3)
    return {
        "timestamp": float(frame.timestamp), "world": world, "image": image, "valid": bool(frame.valid),
        "handedness": str(frame.handedness), "score": float(frame.score), "depth": depth,
        "has_depth": frame.depth is not None, "intrinsics": k,
        "image_size": np.asarray(frame.image_size, dtype=np.int64).reshape(2), "index": int(frame.index),
    }


class LandmarkStreamWriter:
    """Append :class:`LandmarkFrame` objects to a landmark stream file; ``close()`` makes it final."""

    def __init__(
        self,
        path: str | Path,
        fps: float | None = None,
        source: str = "",
        extra: Mapping[str, Any] | None = None,
        overwrite: bool = True,
        chunk: int = DEFAULT_CHUNK,
    ) -> None:
        self.path = Path(path)
        if is_partial(self.path):
            raise UserError(f"{self.path}: give the final name, not the .partial.h5 one")
        if self.path.exists() and not overwrite:
            raise FileExistsError(f"{self.path} exists")
        self._overwrite = overwrite
        self.partial = partial_path(self.path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: h5py.File | None = h5py.File(self.partial, "w")
        self._file.attrs.update({
            "schema": SCHEMA, "schema_version": SCHEMA_VERSION, "complete": False, "n_frames": 0,
            "fps": float("nan") if fps is None else float(fps), "source": str(source),
            "extra": to_json(dict(extra or {}), "extra"),
        })
        self._rows = RowAppender(self._file.create_group("frames"), chunk)
        # The layout is fixed: declare it now, so even an empty stream reads back.
        self._rows.declare(_frame_row(LandmarkFrame.missing(0.0)))

    @property
    def n_frames(self) -> int:
        """Frames appended so far."""
        return self._rows.n_rows

    def append(self, frame: LandmarkFrame) -> None:
        """Add one frame (valid or not)."""
        if self._file is None:
            raise UserError(f"{self.path}: the stream is already closed")
        self._rows.append(_frame_row(frame))

    def close(self) -> Path:
        """Flush, mark complete and rename to the final path; returns it."""
        if self._file is None:
            raise UserError(f"{self.path}: the stream is already closed")
        self._rows.flush()
        self._file.attrs.update({"complete": True, "n_frames": self.n_frames})
        self._file.close()
        self._file = None
        return finish_atomically(self.partial, self.path, overwrite=self._overwrite)

    def discard(self) -> None:
        """Abandon the stream and delete the partial file."""
        if self._file is not None:
            self._file.close()
            self._file = None
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: object, *rest: object) -> None:
        # A clean exit finishes the stream; an exception leaves the partial file.
        if self._file is None:
            return
        if exc_type is None:
            self.close()
        else:
            self._rows.flush()
            self._file.close()
            self._file = None


def write_landmark_stream(
    path: str | Path,
    frames: Iterable[LandmarkFrame],
    fps: float | None = None,
    source: str = "",
    extra: Mapping[str, Any] | None = None,
) -> Path:
    """Write frames (a list or a generator) to a landmark stream file; returns its path."""
    writer = LandmarkStreamWriter(path, fps=fps, source=source, extra=extra)
    try:
        for frame in frames:
            writer.append(frame)
    except BaseException:
        writer.discard()
        raise
    return writer.close()


@dataclass
class LandmarkStream:
    """A landmark stream in memory: per-frame arrays plus the file's attributes."""

    path: Path
    arrays: dict[str, np.ndarray]
    fps: float | None
    source: str
    extra: dict[str, Any] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.arrays["timestamp"])

    def frame(self, i: int) -> LandmarkFrame:
        """Frame ``i`` as a :class:`LandmarkFrame` (depth / intrinsics None where not recorded)."""
        a = self.arrays
        k = a["intrinsics"][i]
        return LandmarkFrame(
            timestamp=float(a["timestamp"][i]),
            world=a["world"][i].copy(),
            image=a["image"][i].copy(),
            valid=bool(a["valid"][i]),
            handedness=a["handedness"][i].decode(),
            score=float(a["score"][i]),
            depth=a["depth"][i].copy() if a["has_depth"][i] else None,
            intrinsics=None if np.isnan(k).all() else k.copy(),
            image_size=(int(a["image_size"][i][0]), int(a["image_size"][i][1])),
            index=int(a["index"][i]),
        )

    def frames(self) -> list[LandmarkFrame]:
        """Every frame, in order."""
        return [self.frame(i) for i in range(len(self))]


def read_landmark_stream(path: str | Path) -> LandmarkStream:
    """Load and check a landmark stream file; a ValueError names what is wrong with a bad one."""
    path = Path(path)
    what = "manyhands landmark stream"
    file = open_for_reading(path, what)
    try:
        with file:
            check_schema(file, path, SCHEMA, SCHEMA_VERSION, what)
            if not bool(file.attrs.get("complete", False)):
                raise UserError(f"{path} is an unfinished landmark stream (recording stopped before close())")
            if "frames" not in file:
                raise UserError(f"{path} lacks the /frames group")
            group = file["frames"]
            absent = [name for name in FRAME_FIELDS if name not in group]
            if absent:
                raise UserError(f"{path} lacks frame field(s) {', '.join(absent)}")
            arrays = {name: np.asarray(group[name][()]) for name in FRAME_FIELDS}
            n = int(file.attrs.get("n_frames", -1))
            for name, shape in FRAME_FIELDS.items():
                if len(arrays[name]) != n or arrays[name].shape[1:] != shape:
                    raise UserError(
                        f"{path}: frame field {name!r} has shape {arrays[name].shape}, expected ({n},) + {shape}"
                    )
            fps = float(file.attrs.get("fps", float("nan")))
            source = file.attrs.get("source", "")
            return LandmarkStream(
                path=path, arrays=arrays, fps=fps if np.isfinite(fps) and fps > 0 else None,
                source=source.decode() if isinstance(source, bytes) else str(source),
                extra=read_json_attr(file, "extra", path),
            )
    except (OSError, KeyError, RuntimeError, TypeError) as exc:
        raise UserError(f"{path} is corrupt: {type(exc).__name__}: {exc}") from exc
