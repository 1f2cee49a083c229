"""A stand-in for camera + MediaPipe: true 3D keypoints -> the LandmarkFrame a detector would give.

The scripted operator moves a parametric hand in front of a virtual pinhole
camera; this module turns those keypoints into what MediaPipe reports (metric
world landmarks centred on the hand in the camera's orientation, pixels, the
depth a depth camera reads at each landmark) with detector-like noise,
dropouts and occasional gross errors, so the whole pipeline after detection
runs unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manyhands.perception.types import LandmarkFrame
from manyhands.perception.wrist_pose import SKIN_TO_JOINT_DEPTH, default_intrinsics, project


@dataclass
class DetectorNoise:
    """How wrong the synthetic detector is."""

    world_std: float = 0.004  # m, per landmark, on MediaPipe's world landmarks
    pixel_std: float = 1.5  # px on the image landmarks
    depth_std: float = 0.004  # m on the per-landmark depth
    dropout: float = 0.02  # probability a frame has no detection
    gross_error: float = 0.01  # probability a frame's landmarks are badly wrong
    gross_std: float = 0.03  # m, size of a gross error

    @classmethod
    def none(cls) -> DetectorNoise:
        """A perfect detector."""
        return cls(0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


@dataclass
class VirtualCamera:
    """A pinhole camera at ``rotation``/``position`` in the world (OpenCV axes: z forward, y down)."""

    width: int = 640
    height: int = 480
    intrinsics: np.ndarray = field(default_factory=lambda: default_intrinsics(640, 480))
    rotation: np.ndarray = field(default_factory=lambda: np.eye(3))  # camera axes in the world
    position: np.ndarray = field(default_factory=lambda: np.zeros(3))
    has_depth: bool = True

    def to_camera(self, points: np.ndarray) -> np.ndarray:
        """World points (..., 3) -> camera-frame points."""
        return (np.asarray(points) - self.position) @ self.rotation

    @classmethod
    def looking_down_at(cls, target: np.ndarray, distance: float = 0.5, has_depth: bool = True,
                        fov_deg: float = 60.0) -> VirtualCamera:
        """A camera ``distance`` above ``target`` looking straight down (image x = world x)."""
        # Columns are the camera's x, y, z axes in the world: x = +x, y = -y, z = -z.
        rotation = np.column_stack([[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]])
        position = np.asarray(target, dtype=float) + np.array([0.0, 0.0, distance])
        return cls(intrinsics=default_intrinsics(640, 480, fov_deg), rotation=rotation, position=position,
                   has_depth=has_depth)


def synthesize_frame(
    keypoints_world: np.ndarray,
    camera: VirtualCamera,
    timestamp: float,
    rng: np.random.Generator,
    noise: DetectorNoise | None = None,
    index: int = 0,
) -> LandmarkFrame:
    """The detector's view of a hand whose 21 keypoints are ``keypoints_world`` (metres)."""
    noise = noise or DetectorNoise()
    size = (camera.width, camera.height)
    if rng.random() < noise.dropout:
        return LandmarkFrame.missing(timestamp, index, size)
    cam = camera.to_camera(keypoints_world)
    if np.any(cam[:, 2] <= 0.05):
        return LandmarkFrame.missing(timestamp, index, size)
    uv = project(cam, camera.intrinsics)
    if np.any((uv < 0) | (uv >= np.array(size))):
        return LandmarkFrame.missing(timestamp, index, size)  # the hand left the frame
    world = cam - cam.mean(axis=0) + rng.normal(0.0, noise.world_std, cam.shape)
    if rng.random() < noise.gross_error:
        world = world + rng.normal(0.0, noise.gross_std, cam.shape)
    # MediaPipe's relative depth, in pixel units like the detector reports it.
    rel_z = (cam[:, 2] - cam[0, 2]) * camera.intrinsics[0, 0] / cam[0, 2]
    image = np.column_stack([uv + rng.normal(0.0, noise.pixel_std, uv.shape), rel_z])
    depth = None
    if camera.has_depth:
        depth = cam[:, 2] - SKIN_TO_JOINT_DEPTH + rng.normal(0.0, noise.depth_std, len(cam))
    return LandmarkFrame(
        timestamp=timestamp, world=world, image=image, valid=True, handedness="Right", score=0.95,
        depth=depth, intrinsics=camera.intrinsics.copy(), image_size=size, index=index,
    )
