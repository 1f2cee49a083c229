"""Landmark frames -> hand states: pose fit, wrist pose, confidence, guards and filters.

One :class:`HandTracker` per operator, built from their :class:`Calibration`. It
never raises on bad input: a missing hand, NaN landmarks, a wrist that jumps or a
fit that does not match make the state ``tracking=False`` with confidence 0, and
the last good pose is held (the robot then holds still rather than jumping).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from manyhands.filters import (
    JumpGuard,
    LowPassFilter,
    OneEuroFilter,
    RotationLowPass,
    RotationOneEuro,
)
from manyhands.hand.fitting import fit_pose
from manyhands.hand.skeleton import WRIST
from manyhands.perception.calibration import Calibration, frame_intrinsics
from manyhands.perception.confidence import ShapeConsistency
from manyhands.perception.types import HandState, LandmarkFrame
from manyhands.perception.wrist_pose import translation_from_pixels, wrist_from_depth, wrist_from_pnp


@dataclass
class TrackerConfig:
    """Tuning of the per-frame hand tracker."""

    rate_hz: float = 25.0  # camera frame rate
    cutoff_hz: float | None = None  # low-pass on pose and wrist; None: leave it to the controller
    max_wrist_step: float = 0.08  # m between frames (2 m/s at 25 fps) before a frame is a jump
    max_residual: float = 0.02  # m, mean keypoint residual above which a fit is not trusted
    fit_iterations: int = 6
    init_sigma: float | None = 0.15  # rad: pull each frame's fit towards the last (steadier fingers)
    # One-Euro filter on the wrist (None: off). Jitter of a few degrees at the wrist
    # shakes a held object loose, lag spoils a reach: the cutoff rises with speed.
    wrist_min_cutoff_hz: float | None = 1.0
    wrist_beta: float = 4.0  # cutoff gain per m/s of wrist speed
    rotation_min_cutoff_hz: float = 0.8
    rotation_beta: float = 2.0  # cutoff gain per unit/s of quaternion speed (~ half the rad/s)
    # A frame or two without a hand is detector noise: hold the confidence that long,
    # then let it fall (halving each frame), so a grasp does not go limp at once.
    dropout_hold_frames: int = 2
    dropout_decay: float = 0.5


def mirror_frame(frame: LandmarkFrame) -> LandmarkFrame:
    """A left hand seen as a right one: reflect the camera's x axis (world, pixels, intrinsics)."""
    width = frame.image_size[0] or 640
    world = frame.world.copy()
    world[:, 0] *= -1.0
    image = frame.image.copy()
    image[:, 0] = width - image[:, 0]
    intrinsics = frame_intrinsics(frame).copy()
    intrinsics[0, 2] = width - intrinsics[0, 2]
    return LandmarkFrame(
        frame.timestamp, world, image, frame.valid, "Right", frame.score, frame.depth, intrinsics,
        frame.image_size, frame.index,
    )


class HandTracker:
    """Turns each :class:`LandmarkFrame` into a :class:`HandState` in the camera frame."""

    def __init__(self, calibration: Calibration, config: TrackerConfig | None = None):
        self.calibration = calibration
        self.config = config or TrackerConfig()
        self.skeleton = calibration.shape.rest_skeleton()
        self.consistency = ShapeConsistency(calibration.shape.betas, calibration.sigma)
        self._jump = JumpGuard(self.config.max_wrist_step)
        cutoff = self.config.cutoff_hz
        rate = self.config.rate_hz
        dt = 1.0 / rate if rate > 0 else 0.0  # the filters refuse dt <= 0 with a UserError
        self._pose_filter = LowPassFilter(cutoff, dt=dt) if cutoff else None
        self._pos_filter = LowPassFilter(cutoff, dt=dt) if cutoff else None
        self._rot_filter = RotationLowPass(cutoff, dt=dt) if cutoff else None
        c = self.config
        self._wrist_pos_euro = self._wrist_rot_euro = None
        if c.wrist_min_cutoff_hz:
            self._wrist_pos_euro = OneEuroFilter(c.rate_hz, c.wrist_min_cutoff_hz, c.wrist_beta)
            self._wrist_rot_euro = RotationOneEuro(c.rate_hz, c.rotation_min_cutoff_hz, c.rotation_beta)
        self._misses = 0
        self.last = HandState(
            timestamp=0.0, wrist_pos=calibration.wrist_pos.copy(), wrist_rot=calibration.wrist_rot.copy()
        )

    def reset(self) -> None:
        """Forget the motion history (the next frame is taken as it is)."""
        self._jump.reset()
        self._misses = 0
        for f in (self._pose_filter, self._pos_filter, self._rot_filter, self._wrist_pos_euro, self._wrist_rot_euro):
            if f is not None:
                f.reset()

    def _hold(self, frame: LandmarkFrame, betas: np.ndarray | None = None) -> HandState:
        self._misses += 1
        c = self.config
        fading = max(0, self._misses - c.dropout_hold_frames)
        confidence = self.last.confidence * c.dropout_decay**fading if self._misses <= 30 else 0.0
        return HandState(
            timestamp=frame.timestamp, pose=self.last.pose.copy(), wrist_pos=self.last.wrist_pos.copy(),
            wrist_rot=self.last.wrist_rot.copy(), confidence=float(confidence), betas=betas, tracking=False,
            index=frame.index,
        )

    def update(self, frame: LandmarkFrame) -> HandState:
        """Process one frame; always returns a state (held with confidence 0 when the frame is bad)."""
        if not frame.valid or not (np.all(np.isfinite(frame.world)) and np.all(np.isfinite(frame.image[:, :2]))):
            return self._hold(frame)
        if frame.handedness == "Left":
            frame = mirror_frame(frame)
        fit = fit_pose(
            frame.world, self.skeleton, init=self.last.pose, iterations=self.config.fit_iterations,
            init_sigma=self.config.init_sigma if self.last.tracking else None,
        )
        confidence, betas = self.consistency(frame.world)
        if float(fit.residual_mean) > self.config.max_residual:
            return self._hold(frame, betas)
        rot = np.asarray(fit.wrist_rot)
        relative = np.asarray(fit.keypoints) - np.asarray(fit.wrist_pos)  # camera orientation
        intrinsics = frame_intrinsics(frame)
        uv = frame.image[:, :2]
        pos = None
        if frame.depth is not None:
            pos = wrist_from_depth(uv, frame.depth, intrinsics, relative)
        if pos is None:
            in_wrist = relative @ rot  # rot.T applied to each point
            guess = translation_from_pixels(uv, relative, intrinsics)
            pos, rot, _ = wrist_from_pnp(uv, intrinsics, in_wrist, rot, guess)
        if not self._jump.accept(pos):
            return self._hold(frame, betas)
        pose = np.asarray(fit.pose)
        if self._wrist_pos_euro is not None:
            pos = self._wrist_pos_euro(pos)
            rot = self._wrist_rot_euro(rot)
        if self._pose_filter is not None:
            pose = self._pose_filter(pose)
            pos = self._pos_filter(pos)
            rot = self._rot_filter(rot)
        state = HandState(
            timestamp=frame.timestamp, pose=pose, wrist_pos=np.asarray(pos, dtype=float), wrist_rot=rot,
            confidence=float(confidence), residual=float(fit.residual_mean), betas=betas, tracking=True,
            index=frame.index,
        )
        self.last = state
        self._misses = 0
        return state


def wrist_camera_position(frame: LandmarkFrame) -> np.ndarray:
    """Rough wrist position in the camera (no shape needed), for views and diagnostics."""
    relative = frame.world - frame.world[WRIST]
    return translation_from_pixels(frame.image[:, :2], relative, frame_intrinsics(frame))
