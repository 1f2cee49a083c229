"""The browser's camera as a :class:`FrameSource`, so its frames go through the one teleoperation loop.

The websocket handler (the server's event loop) hands each frame message to
:meth:`BrowserCameraSource.push`; the session's thread calls ``read()``, which
blocks for the next frame. Only the newest frame is kept: when the pipeline is
slower than the camera, older frames are dropped (and counted) rather than
queued, so latency stays bounded instead of growing.

While the camera page is away, ``read()`` gives one "no hand" landmark frame (so
the hand holds still at confidence 0 and the page shows it) and then blocks:
the simulation pauses until the page reconnects. A command from the operator
page wakes it with one more "no hand" frame, so save / discard / start are
handled even with no camera. ``interrupt()`` ends the stream once (the
operator picked another task while calibrating). ``finish()`` (server shutdown) makes ``read()``
return None: the end of the stream, which ends calibration, the wait for start,
or the episode (which is then saved) the ordinary way.

Timestamps. Every frame's timestamp is the server's monotonic clock when
:meth:`~BrowserCameraSource.push` received it (seconds since the source was
made), made strictly increasing: the detector's VIDEO mode refuses a timestamp
that does not increase, for good, so it never sees the page's own capture time
(which is a client's number: the server checks it and keeps it for the latency
figure only).
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass

from manyhands.perception.sources.base import FrameSource
from manyhands.perception.types import CameraFrame, LandmarkFrame
from manyhands.web.protocol import BadMessage, FrameMessage, decode_jpeg

log = logging.getLogger(__name__)


@dataclass
class SourceStats:
    """Counters of what the source received and what the pipeline took."""

    received: int = 0  # frame messages pushed
    used: int = 0  # frames read by the pipeline
    dropped_stale: int = 0  # replaced by a newer frame before the pipeline read them
    dropped_bad: int = 0  # failed to decode
    hold_frames: int = 0  # "no hand" frames given while the camera was away


class BrowserCameraSource(FrameSource):
    """Frames from the camera page; ``read()`` blocks for the next one (see the module docstring)."""

    def __init__(self, fps: float = 30.0, clock_origin_ms: float | None = None) -> None:
        super().__init__()
        self._nominal_fps = float(fps)
        # Wall-clock ms when the source was made (pages and tests compare capture times with it).
        self.clock_origin_ms = time.time() * 1000.0 if clock_origin_ms is None else clock_origin_ms
        # Frame timestamps: seconds on the server's monotonic clock since this origin, strictly increasing.
        self._mono_origin = time.monotonic()
        self._last_timestamp = -1.0
        self._cond = threading.Condition()
        self._latest: FrameMessage | None = None
        self._latest_at = 0.0  # when the newest frame arrived (monotonic seconds)
        self._connected = False
        self._announce_gap = False  # give one "no hand" frame after a disconnect
        self._wake = False  # a command arrived: give one "no hand" frame so the loop handles it
        self._finished = False
        self._interrupt = False  # end the stream once (to leave calibration), then go on
        self._index = 0
        self._last_size = (640, 480)
        self.current: FrameMessage | None = None  # the frame the pipeline is working on
        self.current_read_ms = 0.0  # when the pipeline took it (server clock)
        self.stats = SourceStats()

    # ------------------------------------------------------- event-loop side
    def push(self, message: FrameMessage) -> None:
        """Hand over a received frame (replacing one the pipeline has not read yet)."""
        arrived = time.monotonic()
        with self._cond:
            if self._latest is not None:
                self.stats.dropped_stale += 1
            self._latest, self._latest_at = message, arrived
            self.stats.received += 1
            self._cond.notify_all()

    def set_connected(self, connected: bool) -> None:
        """The camera page connected or went away."""
        with self._cond:
            if self._connected and not connected:
                self._announce_gap = True
                self._latest = None
            self._connected = connected
            self._cond.notify_all()

    def wake(self) -> None:
        """Let a blocked ``read()`` return, so the loop sees a pending command."""
        with self._cond:
            self._wake = True
            self._cond.notify_all()

    def interrupt(self) -> None:
        """Make the next ``read()`` return None once (the end of the stream for whoever reads it), then go on."""
        with self._cond:
            self._interrupt = True
            self._cond.notify_all()

    def finish(self) -> None:
        """End the stream: ``read()`` returns None from now on."""
        with self._cond:
            self._finished = True
            self._cond.notify_all()

    @property
    def connected(self) -> bool:
        """Whether a camera page is connected now."""
        return self._connected

    # ------------------------------------------------------- pipeline side
    @property
    def fps(self) -> float | None:
        """The rate the pipeline should assume (the page's target rate)."""
        return self._nominal_fps

    def _open(self) -> None:
        """Nothing to acquire: the server feeds the source."""

    def _close(self) -> None:
        self.finish()

    def _read(self) -> CameraFrame | LandmarkFrame | None:
        while True:
            with self._cond:
                while not (self._finished or self._interrupt or self._latest is not None or self._announce_gap
                           or self._wake):
                    self._cond.wait()
                if self._finished or self._interrupt:
                    self._interrupt = False
                    return None
                message, self._latest = self._latest, None
                arrived = self._latest_at
                if message is None:  # a disconnect or a command, and no frame: the hand holds still
                    self._announce_gap = self._wake = False
                    self.stats.hold_frames += 1
                    self._index += 1
                    self.current = None
                    return LandmarkFrame.missing(self._now(), self._index, self._last_size)
                self._wake = False
            try:
                rgb = decode_jpeg(message)  # outside the lock: the event loop keeps pushing meanwhile
            except BadMessage as exc:
                self.stats.dropped_bad += 1
                log.warning("dropped a camera frame: %s", exc)
                continue
            self._index += 1
            self.stats.used += 1
            self.current = message
            self.current_read_ms = time.time() * 1000.0
            self._last_size = (message.width, message.height)
            return CameraFrame(timestamp=self._stamp(arrived), rgb=rgb, index=self._index)

    def _now(self) -> float:
        return self._stamp(time.monotonic())

    def _stamp(self, monotonic_s: float) -> float:
        # Strictly increasing by at least a millisecond (the detector rounds to whole ms).
        timestamp = max(monotonic_s - self._mono_origin, self._last_timestamp + 1e-3)
        self._last_timestamp = timestamp
        return timestamp
