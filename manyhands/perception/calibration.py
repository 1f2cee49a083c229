"""Calibration: a flat, still hand for 50 good frames gives the operator's shape.

As in the paper's code: a frame is good when the hand is flat (mean bend angle
between consecutive bones < 0.5 rad) and the wrist has not moved more than 5 cm
since the window began; a bad frame restarts the count. The shape is the
weighted fit over the window (flatter frames weigh more); the window also gives
the confidence's sigma (the detector's scatter on this camera) and the wrist
pose that the teleoperation aligns with the robot's start pose.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.fitting import fit_pose, fit_shape
from manyhands.hand.shape import HandShape
from manyhands.hand.skeleton import FINGER_LANDMARKS, WRIST
from manyhands.perception.confidence import ShapeConsistency, calibrate_sigma
from manyhands.perception.types import LandmarkFrame
from manyhands.perception.wrist_pose import default_intrinsics, translation_from_pixels, wrist_from_depth


@dataclass
class CalibrationConfig:
    """When a frame counts towards calibration."""

    frames: int = 50  # good frames in a row
    max_mean_bend: float = 0.5  # rad, mean angle between consecutive bones
    max_wrist_motion: float = 0.05  # m, from the first frame of the window
    max_bad_in_row: int = 3  # a dropped or bent frame is skipped; this many in a row restart


@dataclass
class Calibration:
    """The result: the operator's shape, the confidence's sigma, the wrist pose at calibration."""

    shape: HandShape
    sigma: np.ndarray
    wrist_pos: np.ndarray  # camera frame, m
    wrist_rot: np.ndarray  # camera frame
    frames: int
    handedness: str = "Right"
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """JSON-ready form."""
        return {
            "shape": self.shape.to_dict(),
            "sigma": self.sigma.tolist(),
            "wrist_pos": self.wrist_pos.tolist(),
            "wrist_rot": self.wrist_rot.tolist(),
            "frames": self.frames,
            "handedness": self.handedness,
            "extra": self.extra,
        }

    @classmethod
    def from_dict(cls, data: dict, what: str = "calibration") -> Calibration:
        """Inverse of :meth:`to_dict`; a missing or malformed field is a :class:`UserError` naming ``what``."""
        try:
            calibration = cls(
                shape=HandShape.from_dict(data["shape"], f"{what} shape"),
                sigma=np.asarray(data["sigma"], dtype=float),
                wrist_pos=np.asarray(data["wrist_pos"], dtype=float).reshape(3),
                wrist_rot=np.asarray(data["wrist_rot"], dtype=float).reshape(3, 3),
                frames=int(data["frames"]),
                handedness=str(data.get("handedness", "Right")),
                extra=dict(data.get("extra", {})),
            )
        except UserError:
            raise
        except (KeyError, TypeError, ValueError) as exc:
            raise UserError(f"{what}: missing or malformed field ({type(exc).__name__}: {exc})") from None
        if not all(np.isfinite(v).all() for v in (calibration.sigma, calibration.wrist_pos, calibration.wrist_rot)):
            raise UserError(f"{what}: sigma, wrist_pos and wrist_rot must be finite")
        return calibration

    def save(self, path: str | Path) -> None:
        """Write as JSON."""
        Path(path).write_text(json.dumps(self.to_dict(), indent=2))

    @classmethod
    def load(cls, path: str | Path) -> Calibration:
        """Read a calibration written by :meth:`save`."""
        try:
            data = json.loads(Path(path).read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise UserError(f"{path}: not a JSON calibration ({exc})") from None
        return cls.from_dict(data, str(path))


def mean_bend(world: np.ndarray) -> float:
    """Mean angle (rad) between consecutive bones of the fingers (thumb from its MCP on)."""
    angles = []
    for f, chain in enumerate(FINGER_LANDMARKS):
        points = [world[WRIST]] + [world[i] for i in chain]
        bones = np.diff(np.array(points), axis=0)
        start = 1 if f == 0 else 0  # the thumb's metacarpal leaves the palm at an angle by nature
        for a, b in zip(bones[start:-1], bones[start + 1:]):
            cos = np.dot(a, b) / (np.linalg.norm(a) * np.linalg.norm(b) + 1e-12)
            angles.append(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float(np.mean(angles))


def frame_intrinsics(frame: LandmarkFrame) -> np.ndarray:
    """The frame's intrinsics, or a typical webcam's for its image size."""
    if frame.intrinsics is not None:
        return np.asarray(frame.intrinsics, dtype=float)
    width, height = frame.image_size if frame.image_size[0] else (640, 480)
    return default_intrinsics(width, height)


def rough_wrist_position(frame: LandmarkFrame) -> np.ndarray:
    """Wrist in the camera frame without a calibrated shape (depth, else linear PnP)."""
    relative = frame.world - frame.world[WRIST]
    intrinsics = frame_intrinsics(frame)
    if frame.depth is not None:
        pos = wrist_from_depth(frame.image[:, :2], frame.depth, intrinsics, relative)
        if pos is not None:
            return pos
    return translation_from_pixels(frame.image[:, :2], relative, intrinsics)


class Calibrator:
    """Feed landmark frames; after ``config.frames`` good ones in a row, ``result`` is set."""

    def __init__(self, config: CalibrationConfig | None = None):
        self.config = config or CalibrationConfig()
        self.reset()

    def reset(self) -> None:
        """Start over (e.g. the operator pressed reset)."""
        self._frames: list[LandmarkFrame] = []
        self._bends: list[float] = []
        self._anchor: np.ndarray | None = None
        self._bad_in_row = 0
        self.result: Calibration | None = None
        self.last_reason = "waiting for a flat, still hand"

    @property
    def progress(self) -> float:
        """Fraction of the good frames collected, 0..1."""
        return min(1.0, len(self._frames) / self.config.frames)

    @property
    def done(self) -> bool:
        """True once calibrated."""
        return self.result is not None

    def update(self, frame: LandmarkFrame) -> bool:
        """Consider one frame; returns True when calibration has just completed (or is done)."""
        if self.done:
            return True
        if not frame.valid or not np.all(np.isfinite(frame.world)):
            return self._bad_frame("no hand in view")
        bend = mean_bend(frame.world)
        if bend > self.config.max_mean_bend:
            return self._bad_frame(f"hand not flat (mean bend {bend:.2f} rad)")
        self._bad_in_row = 0
        wrist = rough_wrist_position(frame)
        if self._anchor is None:
            self._anchor = wrist
        elif np.linalg.norm(wrist - self._anchor) > self.config.max_wrist_motion:
            self._restart("hand moved; hold it still")
            self._anchor = wrist
            return False
        self._frames.append(frame)
        self._bends.append(bend)
        self.last_reason = "hold still"
        if len(self._frames) >= self.config.frames:
            self.result = self._finish()
            self.last_reason = "calibrated"
            return True
        return False

    def _bad_frame(self, reason: str) -> bool:
        # One dropped or garbled frame is detector noise; several mean the operator moved.
        self._bad_in_row += 1
        if self._bad_in_row >= self.config.max_bad_in_row:
            self._restart(reason)
        else:
            self.last_reason = reason
        return False

    def _restart(self, reason: str) -> None:
        self._frames, self._bends, self._anchor = [], [], None
        self.last_reason = reason

    def _finish(self) -> Calibration:
        world = np.stack([f.world for f in self._frames])
        # Flatter frames are the better views of the hand's true proportions.
        weights = np.exp(-np.asarray(self._bends) / 0.25)
        shape = fit_shape(world, weights=weights).shape
        betas = ShapeConsistency(shape.betas).frame_betas(world)
        sigma = calibrate_sigma(betas, shape.betas)
        fit = fit_pose(world, shape)
        rot = _mean_rotation(fit.wrist_rot)
        positions = []
        for frame, fitted, wrist in zip(self._frames, fit.keypoints, fit.wrist_pos):
            relative = fitted - wrist
            intrinsics = frame_intrinsics(frame)
            pos = None
            if frame.depth is not None:
                pos = wrist_from_depth(frame.image[:, :2], frame.depth, intrinsics, relative)
            if pos is None:
                pos = translation_from_pixels(frame.image[:, :2], relative, intrinsics)
            positions.append(pos)
        return Calibration(
            shape=shape,
            sigma=sigma,
            wrist_pos=np.median(np.array(positions), axis=0),
            wrist_rot=rot,
            frames=len(self._frames),
            handedness=self._frames[-1].handedness,
        )


def _mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """Chordal mean of rotation matrices (projection of their average onto SO(3))."""
    u, _, vt = np.linalg.svd(np.mean(rotations, axis=0))
    d = np.sign(np.linalg.det(u @ vt))
    return u @ np.diag([1.0, 1.0, d]) @ vt
