"""OpenCV sources: a webcam (:class:`WebcamSource`) and a video file (:class:`VideoFileSource`).

Frames are converted from OpenCV's BGR to RGB and are never mirrored (a webcam
preview is often shown mirrored; the detector wants the sensor's own view, see
:mod:`manyhands.perception.detector`).
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.perception.sources.base import (
    FrameSource,
    SourceDisconnected,
    SourceUnavailable,
    import_optional,
)
from manyhands.perception.types import CameraFrame

# A webcam sometimes drops a frame or two (USB hiccups); this many failed grabs
# in a row mean the camera is gone.
DEFAULT_MAX_FAILED_READS = 10


def _cv2() -> Any:
    return import_optional("cv2", "opencv-python")


def _bgr_to_rgb(bgr: np.ndarray) -> np.ndarray:
    """OpenCV's BGR frame as RGB (cvtColor: several times faster than a reversed-axis copy)."""
    cv2 = _cv2()
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB) if bgr.ndim == 3 and bgr.shape[2] == 3 else bgr[..., ::-1].copy()


@contextlib.contextmanager
def _quiet_opencv(cv2: Any) -> Iterator[None]:
    """Silence OpenCV's own log (it prints every backend it tried) for the duration of the block."""
    logging = getattr(getattr(cv2, "utils", None), "logging", None)
    if logging is None or not hasattr(logging, "setLogLevel"):
        yield
        return
    previous = logging.getLogLevel()
    logging.setLogLevel(logging.LOG_LEVEL_SILENT)
    try:
        yield
    finally:
        logging.setLogLevel(previous)


def _as_intrinsics(intrinsics: np.ndarray | None) -> np.ndarray | None:
    if intrinsics is None:
        return None
    k = np.asarray(intrinsics, dtype=float)
    if k.shape != (3, 3):
        raise UserError(f"intrinsics must be a (3, 3) matrix, got shape {k.shape}")
    return k


class WebcamSource(FrameSource):
    """A camera OpenCV can open by index (``cv2.VideoCapture(index)``); RGB only.

    Timestamps are seconds of a monotonic clock since ``open()``, taken when the
    frame arrives. ``intrinsics`` are None unless given (a webcam does not report
    them; calibrate it, or downstream code assumes a typical field of view).
    ``capture_factory`` replaces ``cv2.VideoCapture`` (tests, other backends).
    """

    def __init__(
        self,
        index: int = 0,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        intrinsics: np.ndarray | None = None,
        max_failed_reads: int = DEFAULT_MAX_FAILED_READS,
        capture_factory: Callable[[int], Any] | None = None,
    ) -> None:
        super().__init__()
        self.index = int(index)
        self.width, self.height, self._requested_fps = width, height, fps
        self._intrinsics = _as_intrinsics(intrinsics)
        self.max_failed_reads = max(1, int(max_failed_reads))
        self._factory = capture_factory
        self._capture: Any = None
        self._fps: float | None = None
        self._t0 = 0.0
        self._count = 0

    @property
    def fps(self) -> float | None:
        """The rate the camera reports (or was asked for); None where it reports none."""
        return self._fps

    @property
    def intrinsics(self) -> np.ndarray | None:
        """The K given at construction, else None."""
        return self._intrinsics

    def _open(self) -> None:
        cv2 = _cv2()
        with _quiet_opencv(cv2):  # a missing camera is one line below, not a page of OpenCV warnings
            capture = (self._factory or cv2.VideoCapture)(self.index)
        if not capture.isOpened():
            capture.release()
            raise SourceUnavailable(f"no webcam at index {self.index} (is it connected, or in use by another program?)")
        if self.width:
            capture.set(cv2.CAP_PROP_FRAME_WIDTH, self.width)
        if self.height:
            capture.set(cv2.CAP_PROP_FRAME_HEIGHT, self.height)
        if self._requested_fps:
            capture.set(cv2.CAP_PROP_FPS, self._requested_fps)
        reported = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self._fps = reported if math.isfinite(reported) and reported > 0 else self._requested_fps
        self._capture = capture
        self._t0 = time.monotonic()
        self._count = 0

    def _read(self) -> CameraFrame:
        # A live camera has no end of stream: failing to grab is a disconnect.
        for _ in range(self.max_failed_reads):
            ok, bgr = self._capture.read()
            if ok and bgr is not None:
                frame = CameraFrame(
                    timestamp=time.monotonic() - self._t0,
                    rgb=_bgr_to_rgb(bgr),
                    intrinsics=self._intrinsics,
                    index=self._count,
                )
                self._count += 1
                return frame
        raise SourceDisconnected(f"webcam {self.index} stopped delivering frames ({self.max_failed_reads} failed reads)")

    def _close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None


class VideoFileSource(FrameSource):
    """Frames of a video file; timestamp of frame i is ``i / fps`` (the file's rate unless ``fps`` is given).

    ``decode_threads``: the decoder's threads (None: OpenCV's choice, one per
    core). With more than one, FFmpeg decodes the next frames in the background
    while the caller works on this one; 1 decodes each frame inside ``read()``,
    as a camera hands frames over, so the stages after it have the cores to
    themselves (what a latency measurement wants).
    """

    def __init__(
        self, path: str | Path, fps: float | None = None, intrinsics: np.ndarray | None = None,
        decode_threads: int | None = None,
    ) -> None:
        super().__init__()
        if decode_threads is not None and decode_threads < 1:
            raise UserError(f"decode_threads must be at least 1, got {decode_threads}")
        self.path = Path(path)
        self.decode_threads = decode_threads
        self._fps_override = fps
        self._fps: float | None = fps
        self._intrinsics = _as_intrinsics(intrinsics)
        self._capture: Any = None
        self._count = 0
        self.frame_count: int | None = None

    @property
    def fps(self) -> float | None:
        """The file's frame rate (or the override)."""
        return self._fps

    @property
    def intrinsics(self) -> np.ndarray | None:
        """The K given at construction, else None (a video file carries none)."""
        return self._intrinsics

    def _open(self) -> None:
        if not self.path.is_file():
            raise FileNotFoundError(f"no video file at {self.path}")
        cv2 = _cv2()
        params = [] if self.decode_threads is None else [cv2.CAP_PROP_N_THREADS, int(self.decode_threads)]
        capture = cv2.VideoCapture(str(self.path), cv2.CAP_ANY, params)
        if not capture.isOpened():
            capture.release()
            raise UserError(f"OpenCV cannot decode {self.path} (not a video, or an unsupported codec)")
        if self._fps_override is None:
            rate = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
            if not (math.isfinite(rate) and rate > 0):
                capture.release()
                raise UserError(f"{self.path} reports no frame rate: pass fps= (video:PATH needs a rate)")
            self._fps = rate
        count = int(capture.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        self.frame_count = count if count > 0 else None
        self._capture = capture
        self._count = 0

    def _read(self) -> CameraFrame | None:
        ok, bgr = self._capture.read()
        if not ok or bgr is None:
            return None
        assert self._fps is not None
        frame = CameraFrame(
            timestamp=self._count / self._fps,
            rgb=_bgr_to_rgb(bgr),
            intrinsics=self._intrinsics,
            index=self._count,
        )
        self._count += 1
        return frame

    def _close(self) -> None:
        if self._capture is not None:
            self._capture.release()
            self._capture = None
