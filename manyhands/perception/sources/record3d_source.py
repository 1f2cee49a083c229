"""An iPhone / iPad streaming RGB-D over USB through the Record3D app (the paper's camera).

Uses the ``record3d`` package (``pip install record3d``; the Record3D app on the
device, USB streaming on). What is used of its API: ``Record3DStream`` with
``get_connected_devices()``, ``connect(device)``, the ``on_new_frame`` /
``on_stream_stopped`` callbacks (called from the library's thread),
``get_rgb_frame()`` (H, W, 3 uint8 RGB), ``get_depth_frame()`` (h, w float32,
metres), ``get_intrinsic_mat()`` (``fx, fy, tx, ty`` of the RGB image) and
``get_device_type()`` (0 TrueDepth front camera, 1 LiDAR back camera).

Depth comes at a lower resolution than RGB; it is resized to the RGB size with
nearest-neighbour interpolation (averaging would invent depths between the hand
and the background) so the detector can read depth at landmark pixels. The
TrueDepth stream arrives mirrored, so by default it is flipped back (as Record3D's
own demo does; the principal point is flipped with it): frames are the camera's
own, non-mirrored view like every other source's.
"""

from __future__ import annotations

import threading
import time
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

DEVICE_TYPE_TRUEDEPTH = 0
DEVICE_TYPE_LIDAR = 1
_POLL_S = 0.02  # how often read() looks for a stopped stream while waiting


def resize_nearest(depth: np.ndarray, width: int, height: int) -> np.ndarray:
    """Nearest-neighbour resize of a depth map to (height, width); no blending across edges."""
    h, w = depth.shape[:2]
    if (w, h) == (width, height):
        return depth
    rows = np.minimum((np.arange(height) + 0.5) * h / height, h - 1).astype(int)
    cols = np.minimum((np.arange(width) + 0.5) * w / width, w - 1).astype(int)
    return depth[rows[:, None], cols[None, :]]


def clean_depth(depth: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Depth as float32 metres with 0 wherever it is unknown (NaN, inf, negative)."""
    out = np.asarray(depth, dtype=np.float32) * np.float32(scale)
    out[~np.isfinite(out) | (out < 0)] = 0.0
    return out


class Record3DSource(FrameSource):
    """RGB-D frames from a Record3D device; ``intrinsics`` from the stream, depth in metres.

    ``read()`` waits up to ``timeout`` seconds for a frame and raises
    :class:`SourceDisconnected` if none comes or the stream stopped.
    ``depth_scale`` converts the stream's depth to metres (1.0: Record3D already
    sends metres). ``module`` replaces the ``record3d`` package (a stand-in
    device in tests).
    """

    def __init__(
        self,
        device_index: int = 0,
        timeout: float = 2.0,
        unmirror_truedepth: bool = True,
        depth_scale: float = 1.0,
        module: ModuleType | Any | None = None,
    ) -> None:
        super().__init__()
        self.device_index = int(device_index)
        self.timeout = float(timeout)
        self.unmirror_truedepth = unmirror_truedepth
        self.depth_scale = float(depth_scale)
        self._module = module
        self._session: Any = None
        self._new_frame = threading.Event()
        self._stopped = threading.Event()
        self._intrinsics: np.ndarray | None = None
        self._t0 = 0.0
        self._count = 0

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the RGB image as delivered (after un-mirroring), known after the first frame."""
        return self._intrinsics

    def _open(self) -> None:
        r3d = self._module or import_optional("record3d")
        devices = list(r3d.Record3DStream.get_connected_devices())
        if not devices:
            raise SourceUnavailable(
                "no Record3D device found: connect the iPhone/iPad by USB and start USB streaming in the Record3D app"
            )
        if self.device_index >= len(devices):
            raise SourceUnavailable(f"Record3D device {self.device_index} requested, {len(devices)} connected")
        session = r3d.Record3DStream()
        self._new_frame.clear()
        self._stopped.clear()
        session.on_new_frame = self._new_frame.set
        session.on_stream_stopped = self._stopped.set
        if session.connect(devices[self.device_index]) is False:
            raise SourceUnavailable(f"could not connect to Record3D device {self.device_index}")
        self._session = session
        self._t0 = time.monotonic()
        self._count = 0

    def _read(self) -> CameraFrame:
        # Poll both events: a stopped stream never signals a new frame.
        deadline = time.monotonic() + self.timeout
        while not self._new_frame.wait(_POLL_S):
            if self._stopped.is_set():
                raise SourceDisconnected("the Record3D stream stopped (app closed or cable unplugged)")
            if time.monotonic() > deadline:
                raise SourceDisconnected(f"no frame from the Record3D device in {self.timeout:.1f} s")
        self._new_frame.clear()
        session = self._session
        rgb = np.asarray(session.get_rgb_frame())
        depth = np.asarray(session.get_depth_frame())
        coeffs = session.get_intrinsic_mat()
        height, width = rgb.shape[:2]
        k = np.array([[coeffs.fx, 0.0, coeffs.tx], [0.0, coeffs.fy, coeffs.ty], [0.0, 0.0, 1.0]])
        depth = resize_nearest(clean_depth(depth, self.depth_scale), width, height)
        if self.unmirror_truedepth and session.get_device_type() == DEVICE_TYPE_TRUEDEPTH:
            rgb, depth = rgb[:, ::-1], depth[:, ::-1]
            k[0, 2] = width - 1 - k[0, 2]
        self._intrinsics = k
        frame = CameraFrame(
            timestamp=time.monotonic() - self._t0,
            rgb=np.ascontiguousarray(rgb, dtype=np.uint8),
            depth=np.ascontiguousarray(depth),
            intrinsics=k,
            index=self._count,
        )
        self._count += 1
        return frame

    def _close(self) -> None:
        session, self._session = self._session, None
        if session is not None and hasattr(session, "disconnect"):
            session.disconnect()
