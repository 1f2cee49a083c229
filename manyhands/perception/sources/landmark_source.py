"""Replay a recorded landmark stream (:mod:`manyhands.data.landmark_stream`) as a live source."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from manyhands.data.landmark_stream import LandmarkStream, read_landmark_stream
from manyhands.perception.sources.base import LandmarkSource
from manyhands.perception.types import LandmarkFrame


class LandmarkStreamSource(LandmarkSource):
    """Yields the recorded :class:`LandmarkFrame` objects in order (gaps included).

    ``realtime`` paces ``read()`` to the recorded timestamps (a replay that looks
    live to the teleop loop); by default frames come as fast as they are read.
    """

    def __init__(self, path: str | Path, realtime: bool = False) -> None:
        super().__init__()
        self.path = Path(path)
        self.realtime = realtime
        self._stream: LandmarkStream | None = None
        self._next = 0
        self._start = 0.0

    @property
    def fps(self) -> float | None:
        """The recorded rate, else the median rate of the timestamps."""
        stream = self._stream
        if stream is None:
            return None
        if stream.fps:
            return stream.fps
        dt = np.diff(stream.arrays["timestamp"])
        dt = dt[dt > 0]
        return float(1.0 / np.median(dt)) if len(dt) else None

    @property
    def intrinsics(self) -> np.ndarray | None:
        """The first recorded intrinsics, if any frame has them."""
        if self._stream is None:
            return None
        k = self._stream.arrays["intrinsics"]
        known = np.flatnonzero(~np.isnan(k).all(axis=(1, 2)))
        return k[known[0]].copy() if len(known) else None

    def __len__(self) -> int:
        return 0 if self._stream is None else len(self._stream)

    def _open(self) -> None:
        self._stream = read_landmark_stream(self.path)
        self._next = 0
        self._start = time.monotonic()

    def _read(self) -> LandmarkFrame | None:
        assert self._stream is not None
        if self._next >= len(self._stream):
            return None
        frame = self._stream.frame(self._next)
        self._next += 1
        if self.realtime:
            t0 = float(self._stream.arrays["timestamp"][0])
            wait = (frame.timestamp - t0) - (time.monotonic() - self._start)
            if wait > 0:
                time.sleep(wait)
        return frame

    def _close(self) -> None:
        self._stream = None
