"""Recorded depth frames: a ``.npz`` sequence or a folder of 16-bit PNGs, read as a frame source.

Two layouts, both z16 (unsigned 16-bit, 0 = no data) times a depth scale (m per
unit; a RealSense's is usually 0.001), as a depth camera delivers them:

* ``NAME.npz`` with ``depth`` (N, H, W) uint16, ``depth_scale`` (scalar),
  ``intrinsics`` (the JSON of :class:`~manyhands.real.calibration.CameraIntrinsics`)
  and optionally ``timestamps`` (N,) seconds (:func:`save_depth_npz` writes it);
* a folder of ``*.png`` 16-bit images (sorted by name) with ``intrinsics.json``
  (the intrinsics' fields plus ``depth_scale`` and optionally ``fps``).

:class:`DepthFileSource` yields :class:`~manyhands.perception.types.CameraFrame`
with depth in metres and no RGB, as :class:`~manyhands.perception.sources.RealSenseSource`
does with RGB for a live camera, so :meth:`ObjectPoseEstimator.estimate_frame`
takes either.
"""

from __future__ import annotations

import json
import math
import zipfile
from pathlib import Path

import numpy as np

from manyhands.errors import UserError
from manyhands.perception.sources.base import FrameSource
from manyhands.perception.types import CameraFrame
from manyhands.real.calibration import CameraIntrinsics

DEFAULT_DEPTH_SCALE = 0.001
DEFAULT_FPS = 30.0


def save_depth_npz(path: str | Path, depths_m, intrinsics: CameraIntrinsics,
                   depth_scale: float = DEFAULT_DEPTH_SCALE, timestamps=None) -> Path:
    """Write depth frames (metres; 0 or NaN: no data) as a z16 ``.npz`` sequence."""
    depth = np.asarray(depths_m, dtype=np.float64)
    if depth.ndim == 2:
        depth = depth[None]
    if depth.ndim != 3 or depth.shape[1:] != (intrinsics.height, intrinsics.width):
        raise UserError(f"depth frames must be (N, {intrinsics.height}, {intrinsics.width}), got {depth.shape}")
    units = np.round(np.nan_to_num(depth, nan=0.0) / depth_scale)
    stamps = np.arange(len(depth)) / DEFAULT_FPS if timestamps is None else np.asarray(timestamps, dtype=float)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, depth=np.clip(units, 0, 65535).astype(np.uint16), depth_scale=float(depth_scale),
                        intrinsics=json.dumps(intrinsics.to_dict()), timestamps=stamps)
    return path


def _scale(value, where: str) -> float:
    try:
        scale = float(value)
    except (TypeError, ValueError) as exc:
        raise UserError(f"{where}: depth_scale must be a number (m per unit)") from exc
    if not (math.isfinite(scale) and 0 < scale <= 1):
        raise UserError(f"{where}: depth_scale must be in (0, 1] m per unit, got {scale}")
    return scale


class DepthFileSource(FrameSource):
    """Frames of a recorded depth sequence (``.npz`` or a folder of 16-bit PNGs), depth in metres."""

    def __init__(self, path: str | Path) -> None:
        super().__init__()
        self.path = Path(path)
        self._frames: list = []  # uint16 arrays, or PNG paths read when their turn comes
        self._stamps: np.ndarray = np.zeros(0)
        self._scale = DEFAULT_DEPTH_SCALE
        self._camera: CameraIntrinsics | None = None
        self._fps = DEFAULT_FPS
        self._next = 0

    @property
    def fps(self) -> float | None:
        """The recording's frame rate."""
        return self._fps

    @property
    def intrinsics(self) -> np.ndarray | None:
        """K of the depth images (known once open)."""
        return None if self._camera is None else self._camera.matrix

    @property
    def camera(self) -> CameraIntrinsics | None:
        """The recording's intrinsics (known once open)."""
        return self._camera

    def _open(self) -> None:
        if self.path.is_dir():
            self._open_folder()
        elif self.path.suffix == ".npz":
            self._open_npz()
        elif not self.path.exists():
            raise FileNotFoundError(f"no such depth recording: {self.path}")
        else:
            raise UserError(f"{self.path}: a depth recording is a .npz file or a folder of 16-bit PNGs")
        self._next = 0

    def _open_npz(self) -> None:
        where = str(self.path)
        try:
            with np.load(self.path, allow_pickle=False) as data:
                missing = [k for k in ("depth", "depth_scale", "intrinsics") if k not in data.files]
                if missing:
                    raise UserError(f"{where} lacks {', '.join(missing)}")
                depth, scale = data["depth"], data["depth_scale"]
                intrinsics = str(data["intrinsics"])
                stamps = data["timestamps"] if "timestamps" in data.files else None
        except (zipfile.BadZipFile, OSError, ValueError) as exc:
            if isinstance(exc, UserError):
                raise
            raise UserError(f"{where}: not a readable .npz file ({exc})") from exc
        try:
            camera = CameraIntrinsics.from_dict(json.loads(intrinsics), f"{where}: intrinsics")
        except json.JSONDecodeError as exc:
            raise UserError(f"{where}: intrinsics is not JSON") from exc
        if depth.dtype != np.uint16 or depth.ndim != 3 or depth.shape[1:] != (camera.height, camera.width):
            raise UserError(f"{where}: depth must be uint16 (N, {camera.height}, {camera.width}), "
                            f"got {depth.dtype} {depth.shape}")
        if stamps is not None and (stamps.shape != (len(depth),) or not np.all(np.isfinite(stamps))):
            raise UserError(f"{where}: timestamps must be {len(depth)} finite numbers")
        self._camera, self._scale, self._frames = camera, _scale(scale, where), list(depth)
        self._stamps = np.arange(len(depth)) / DEFAULT_FPS if stamps is None else stamps.astype(float)
        if len(self._stamps) > 1 and self._stamps[-1] > self._stamps[0]:
            self._fps = (len(self._stamps) - 1) / float(self._stamps[-1] - self._stamps[0])

    def _open_folder(self) -> None:
        meta_path = self.path / "intrinsics.json"
        if not meta_path.exists():
            raise UserError(f"{self.path}: a folder of depth PNGs needs intrinsics.json beside them")
        try:
            meta = json.loads(meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise UserError(f"{meta_path}: not JSON ({exc.msg})") from exc
        if not isinstance(meta, dict):
            raise UserError(f"{meta_path}: must be an object")
        self._camera = CameraIntrinsics.from_dict({k: v for k, v in meta.items() if k not in ("depth_scale", "fps")},
                                                  str(meta_path))
        self._scale = _scale(meta.get("depth_scale", DEFAULT_DEPTH_SCALE), str(meta_path))
        fps = meta.get("fps", DEFAULT_FPS)
        if not (isinstance(fps, (int, float)) and math.isfinite(fps) and fps > 0):
            raise UserError(f"{meta_path}: fps must be a positive number, got {fps!r}")
        self._fps = float(fps)
        self._frames = sorted(self.path.glob("*.png"))
        if not self._frames:
            raise UserError(f"{self.path}: no .png depth images")
        self._stamps = np.arange(len(self._frames)) / self._fps

    def _read(self) -> CameraFrame | None:
        if self._next >= len(self._frames):
            return None
        item = self._frames[self._next]
        if isinstance(item, Path):
            import cv2

            item = cv2.imread(str(item), cv2.IMREAD_UNCHANGED)
            camera = self._camera
            if item is None or item.dtype != np.uint16 or item.shape != (camera.height, camera.width):
                got = "unreadable" if item is None else f"{item.dtype} {item.shape}"
                raise UserError(f"{self._frames[self._next]}: must be a 16-bit grey PNG of "
                                f"{camera.width} x {camera.height}, got {got}")
        frame = CameraFrame(timestamp=float(self._stamps[self._next]), rgb=None,
                            depth=item.astype(np.float32) * np.float32(self._scale),
                            intrinsics=self._camera.matrix, index=self._next)
        self._next += 1
        return frame

    def _close(self) -> None:
        self._frames = []
