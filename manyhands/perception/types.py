"""What crosses the perception boundaries: camera frames, landmark frames, hand states.

Camera frame convention (OpenCV): x right, y down, z forward (into the scene);
pixel (u, v) with u along x. Times are seconds on the source's clock.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manyhands.hand.skeleton import N_JOINTS, N_LANDMARKS


@dataclass
class CameraFrame:
    """One frame from a source: RGB, optional depth (metres) and intrinsics."""

    timestamp: float
    rgb: np.ndarray | None  # (H, W, 3) uint8
    depth: np.ndarray | None = None  # (H, W) float32 metres, 0 where unknown
    intrinsics: np.ndarray | None = None  # (3, 3) K
    index: int = 0

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) of the frame."""
        image = self.rgb if self.rgb is not None else self.depth
        if image is None:
            return (0, 0)
        return (int(image.shape[1]), int(image.shape[0]))


@dataclass
class LandmarkFrame:
    """The detector's output for one frame (MediaPipe's, or the scripted operator's).

    ``world`` are MediaPipe's metric world landmarks: metres, origin near the hand's
    centre, axes aligned with the camera's. ``image`` are pixel coordinates (u, v)
    and MediaPipe's relative depth. ``depth`` is the measured depth (metres) at
    each landmark's pixel where the source has depth, else None. Invalid frames
    (no hand) carry NaN arrays and ``valid = False``.
    """

    timestamp: float
    world: np.ndarray  # (21, 3)
    image: np.ndarray  # (21, 3): u px, v px, relative z
    valid: bool = True
    handedness: str = "Right"
    score: float = 1.0
    depth: np.ndarray | None = None  # (21,) metres
    intrinsics: np.ndarray | None = None  # (3, 3)
    image_size: tuple[int, int] = (0, 0)  # (width, height)
    index: int = 0

    @classmethod
    def missing(cls, timestamp: float, index: int = 0, image_size: tuple[int, int] = (0, 0)) -> LandmarkFrame:
        """A frame in which no hand was found."""
        nan = np.full((N_LANDMARKS, 3), np.nan)
        return cls(timestamp, nan, nan.copy(), valid=False, score=0.0, image_size=image_size, index=index)


@dataclass
class HandState:
    """The operator's hand for one frame, ready to drive a robot hand.

    ``pose`` is the (filtered) per-joint pose of :mod:`manyhands.hand`;
    ``wrist_pos`` / ``wrist_rot`` the wrist frame in the camera frame (or the scene
    frame once aligned); ``confidence`` in [0, 1] (the paper's shape-consistency
    density); ``tracking`` False while the hand is lost (the robot then holds still).
    """

    timestamp: float
    pose: np.ndarray = field(default_factory=lambda: np.zeros((N_JOINTS, 3)))
    wrist_pos: np.ndarray = field(default_factory=lambda: np.zeros(3))
    wrist_rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    confidence: float = 0.0
    residual: float = float("nan")  # mean keypoint residual of the pose fit, metres
    betas: np.ndarray | None = None  # this frame's shape estimate
    tracking: bool = False
    index: int = 0
