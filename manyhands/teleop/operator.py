"""The scripted operator: a synthetic human who calibrates, then solves the task, seen by a virtual camera.

It is a :class:`LandmarkSource`: its frames enter the pipeline exactly where
MediaPipe's do, so calibration, pose fitting, wrist pose, confidence and the
confidence-weighted PD all run on them. The operator works in the scene's own
coordinates (a person looks at the operator view and moves accordingly):

1. calibration: the flat hand held still at the robot's start pose;
2. the task: the motion of a :class:`~manyhands.teleop.scripts.base.TaskScript`,
   closed loop on the scene (it reads the object pose like a person watching).

A :class:`~manyhands.perception.synthetic.VirtualCamera` above the workspace and
:class:`~manyhands.perception.synthetic.DetectorNoise` turn the true keypoints
into detector output (noise, dropouts, gross errors, the hand leaving the frame).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from manyhands.errors import UserError
from manyhands.geometry import quat_to_mat
from manyhands.hand.kinematics import forward_kinematics
from manyhands.hand.shape import HandShape
from manyhands.perception.sources.base import LandmarkSource
from manyhands.perception.synthetic import DetectorNoise, VirtualCamera, synthesize_frame
from manyhands.perception.types import LandmarkFrame

TASKS = ("relocate", "flip", "door")


@dataclass
class OperatorConfig:
    """The synthetic operator and its camera."""

    fps: float = 25.0
    noise: DetectorNoise = field(default_factory=DetectorNoise)
    camera_height: float = 0.8  # m above the robot's start pose, looking down at the workspace centre
    camera_fov_deg: float = 75.0  # wide enough to keep the hand in view across every task
    camera_has_depth: bool = True  # an RGB-D camera, as the paper's iPad
    calibration_jitter: float = 0.001  # m, the hand is never perfectly still


class ScriptedOperator(LandmarkSource):
    """Landmark frames of a synthetic human operating ``env`` (attach it before reading)."""

    def __init__(
        self,
        task: str,
        shape: HandShape,
        seed: int = 0,
        config: OperatorConfig | None = None,
        script=None,
        **script_kwargs,
    ):
        super().__init__()
        if task not in TASKS:
            raise UserError(f"unknown task {task!r}: use one of {', '.join(TASKS)}")
        if script is None:
            from manyhands.teleop.scripts import make_script

            script = make_script(task, shape, **script_kwargs)
        self.task = task
        self.shape = shape
        self.skeleton = shape.rest_skeleton()
        self.config = config or OperatorConfig()
        self.rng = np.random.default_rng(seed)
        self.script = script  # a TaskScript: the motion that solves the task
        self.env = None
        self.camera: VirtualCamera | None = None
        self.phase = "calibrate"
        self._frame = 0
        self._phase_start = 0

    @property
    def fps(self) -> float:
        """Frames per second of the synthetic camera."""
        return self.config.fps

    @property
    def intrinsics(self) -> np.ndarray | None:
        """The virtual camera's K (once attached)."""
        return None if self.camera is None else self.camera.intrinsics

    def attach(self, env) -> None:
        """Watch (and calibrate against) this env (the unwrapped ManyHandsEnv)."""
        self.env = env
        start = np.asarray(env.wrist_pos, dtype=float)
        centre = np.array([0.0, 0.0, start[2]])  # the scene's objects lie around the world origin
        self.camera = VirtualCamera.looking_down_at(
            centre, self.config.camera_height, self.config.camera_has_depth, self.config.camera_fov_deg
        )

    def begin_calibration(self) -> None:
        """Hold the flat hand still at the robot's start pose."""
        self.phase, self._phase_start = "calibrate", self._frame

    def begin_episode(self, rng: np.random.Generator | None = None) -> None:
        """Start the task motion (after the env was reset)."""
        if self.env is None:
            raise RuntimeError("attach(env) the scripted operator before starting an episode")
        self.script.reset(self.env, rng if rng is not None else self.rng)
        self.phase, self._phase_start = "task", self._frame

    def hand_target(self, t: float):
        """The hand's true wrist pose and joint pose at ``t`` seconds into the current phase."""
        from manyhands.teleop.scripts.base import HandTarget

        if self.phase == "calibrate":
            jitter = self.rng.normal(0.0, self.config.calibration_jitter, 3)
            return HandTarget(np.asarray(self.env.wrist_pos, dtype=float) + jitter, quat_to_mat(self.env.wrist_quat),
                              np.zeros((15, 3)))
        return self.script(self.env, t)

    def _open(self) -> None:
        if self.env is None:
            raise RuntimeError("attach(env) the scripted operator before opening it")

    def _read(self) -> LandmarkFrame | None:
        t = (self._frame - self._phase_start) / self.config.fps
        target = self.hand_target(t)
        keypoints = forward_kinematics(self.skeleton, target.pose, target.wrist_pos, target.wrist_rot)
        frame = synthesize_frame(
            keypoints, self.camera, self._frame / self.config.fps, self.rng, self.config.noise, self._frame
        )
        self._frame += 1
        return frame

    def _close(self) -> None:
        pass
