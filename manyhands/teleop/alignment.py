"""Camera -> scene alignment: the calibrated wrist pose is where the robot hand starts.

The paper's operators first hold their hand still so the system can "construct
the frame alignment between simulated robot hand and real human hand". We take
the wrist pose seen during calibration to be the robot's start pose in the task
scene; every later wrist pose is mapped by the same rigid transform, with an
optional motion scale about the start point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from manyhands.perception.calibration import Calibration
from manyhands.perception.types import HandState


@dataclass(frozen=True)
class SceneAlignment:
    """scene_pose = (R, start + scale * R (cam_pos - cam_start)), R = start_rot cam_start_rot^T."""

    rotation: np.ndarray  # camera -> scene
    camera_start: np.ndarray  # wrist position at calibration, camera frame
    scene_start: np.ndarray  # robot start position, scene frame
    scale: float = 1.0

    @classmethod
    def from_calibration(
        cls, calibration: Calibration, start_pos: np.ndarray, start_rot: np.ndarray, scale: float = 1.0
    ) -> SceneAlignment:
        """Align so that the calibrated wrist pose maps onto the robot's start pose."""
        rotation = np.asarray(start_rot, dtype=float) @ np.asarray(calibration.wrist_rot, dtype=float).T
        return cls(rotation, np.asarray(calibration.wrist_pos, dtype=float), np.asarray(start_pos, dtype=float),
                   scale)

    def wrist_in_scene(self, state: HandState) -> tuple[np.ndarray, np.ndarray]:
        """The tracked wrist pose (camera frame) as a pose in the scene."""
        pos = self.scene_start + self.scale * self.rotation @ (state.wrist_pos - self.camera_start)
        return pos, self.rotation @ state.wrist_rot
