"""An Intel RealSense camera through ``pyrealsense2``: RGB with depth aligned to it.

What is used of ``pyrealsense2``: ``context().query_devices()``, ``pipeline``,
``config`` (``enable_device``, ``enable_stream``), ``pipeline.start`` ->
profile (``get_device().first_depth_sensor().get_depth_scale()``,
``get_stream(stream.color).as_video_stream_profile().get_intrinsics()``),
``align(stream.color).process``, ``wait_for_frames(timeout_ms)`` (raises
RuntimeError on a timeout), ``get_color_frame`` / ``get_depth_frame`` /
``get_data`` / ``get_timestamp`` (ms), and ``pipeline.stop``. On Linux it needs
``libusb-1.0-0``.
"""

from __future__ import annotations

from types import ModuleType
from typing import Any

import numpy as np

from manyhands.perception.sources.base import (
    FrameSource,
    SourceDisconnected,
    SourceUnavailable,
    import_optional,
)
from manyhands.perception.types import CameraFrame

# Frames the aligner can deliver without one of the two images (rare, at start-up).
_INCOMPLETE_RETRIES = 3


class RealSenseSource(FrameSource):
    """RGB-D frames from a RealSense (depth aligned to the colour image, metres; intrinsics of colour).

    ``serial`` picks a camera when several are connected. Timestamps are the
    device's (seconds since the first frame). ``module`` replaces ``pyrealsense2``
    (a stand-in device in tests).
    """

    def __init__(
        self,
        serial: str | None = None,
        width: int = 640,
        height: int = 480,
        fps: int = 30,
        timeout_ms: int = 1000,
        module: ModuleType | Any | None = None,
    ) -> None:
        super().__init__()
        self.serial = serial or None
        self.width, self.height, self._fps = int(width), int(height), int(fps)
        self.timeout_ms = int(timeout_ms)
        self._module = module
        self._rs: Any = None
        self._pipeline: Any = None
        self._align: Any = None
        self._depth_scale = 0.001
        self._intrinsics: np.ndarray | None = None
        self._t0: float | None = None
        self._count = 0

    @property
    def fps(self) -> float | None:
        """The configured stream rate."""
        return float(self._fps)

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the colour stream (known once open)."""
        return self._intrinsics

    def _open(self) -> None:
        rs = self._module or import_optional("pyrealsense2")
        if len(rs.context().query_devices()) == 0:
            raise SourceUnavailable("no RealSense camera found (is it plugged into a USB 3 port?)")
        config = rs.config()
        if self.serial:
            config.enable_device(self.serial)
        config.enable_stream(rs.stream.color, self.width, self.height, rs.format.rgb8, self._fps)
        config.enable_stream(rs.stream.depth, self.width, self.height, rs.format.z16, self._fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as exc:
            raise SourceUnavailable(f"cannot start the RealSense stream: {exc}") from exc
        self._depth_scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        intr = profile.get_stream(rs.stream.color).as_video_stream_profile().get_intrinsics()
        self._intrinsics = np.array([[intr.fx, 0.0, intr.ppx], [0.0, intr.fy, intr.ppy], [0.0, 0.0, 1.0]])
        self._rs, self._pipeline = rs, pipeline
        self._align = rs.align(rs.stream.color)
        self._t0 = None
        self._count = 0

    def _read(self) -> CameraFrame:
        for _ in range(_INCOMPLETE_RETRIES):
            try:
                frames = self._pipeline.wait_for_frames(self.timeout_ms)
            except RuntimeError as exc:
                raise SourceDisconnected(f"RealSense delivered no frame in {self.timeout_ms} ms: {exc}") from exc
            aligned = self._align.process(frames)
            color, depth = aligned.get_color_frame(), aligned.get_depth_frame()
            if color and depth:
                break
        else:
            raise SourceDisconnected("RealSense keeps delivering frames without colour or depth")
        stamp = float(frames.get_timestamp()) / 1000.0
        if self._t0 is None:
            self._t0 = stamp
        depth_m = np.asanyarray(depth.get_data()).astype(np.float32) * np.float32(self._depth_scale)
        frame = CameraFrame(
            timestamp=stamp - self._t0,
            rgb=np.array(np.asanyarray(color.get_data()), dtype=np.uint8),  # copy: the buffer is reused
            depth=depth_m,
            intrinsics=self._intrinsics,
            index=self._count,
        )
        self._count += 1
        return frame

    def _close(self) -> None:
        pipeline, self._pipeline = self._pipeline, None
        if pipeline is not None:
            pipeline.stop()
