"""The teleoperation loop: frames -> hand states -> confidence-weighted PD in the task scene -> recordings.

One loop for every source: a camera (frames go through the MediaPipe detector),
a recorded landmark stream, or the scripted operator (landmark frames straight
away). Per frame:

    source -> [detector] -> calibrator (until calibrated) -> tracker -> scene alignment
           -> TeleopDriver.step (as many control steps as the frame lasts)
           -> recorder (every control step) -> operator view

The loop never stops on bad input: a lost hand holds the robot still
(confidence 0), a camera that disconnects ends the session after saving
nothing partial as final (the episode in progress stays a ``.partial.h5``,
which also keeps all but the last second of an episode if the process is killed).

Recording into a folder: each episode takes the folder's next free number
(:func:`~manyhands.data.recording.new_episode_writer`; a second run continues the
numbering, never replacing a file), and the session's run record
(``run_<id>.json``, :mod:`manyhands.data.runs`) lists the episodes it wrote.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import mujoco
import numpy as np

from manyhands.data.recording import EpisodeMetadata, default_state_spec, new_episode_writer
from manyhands.data.runs import RunRecord
from manyhands.errors import UserError
from manyhands.geometry import quat_to_mat
from manyhands.perception.calibration import Calibration, CalibrationConfig, Calibrator
from manyhands.perception.tracker import HandTracker, TrackerConfig
from manyhands.perception.types import CameraFrame, HandState, LandmarkFrame
from manyhands.sim.teleop_driver import TeleopDriver
from manyhands.teleop.alignment import SceneAlignment
from manyhands.teleop.view import ViewStatus, compose_view


@dataclass
class SessionConfig:
    """How a teleoperation session runs."""

    fps: float = 25.0  # camera rate when the source does not say
    motion_scale: float = 1.0  # wrist motion in the scene per metre of hand motion
    calibration: CalibrationConfig = field(default_factory=CalibrationConfig)
    tracker: TrackerConfig = field(default_factory=TrackerConfig)
    max_calibration_frames: int = 2000  # give up calibrating after this many frames
    auto_start: bool = True  # start each episode as soon as calibrated (headless, scripted)
    view_every: int = 1  # compose the operator view every n frames (0: never)


@dataclass
class EpisodeResult:
    """What one episode gave: success, stage times (None if never reached), the file."""

    seed: int
    success: bool
    stage1: bool
    stage2: bool
    stage1_time: float | None
    stage2_time: float | None
    steps: int
    seconds: float  # wall-clock time the episode took
    path: Path | None = None
    mean_confidence: float = 0.0
    run: str | None = None  # the run id stored in the episode's metadata

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        out = dict(self.__dict__)
        out["path"] = None if self.path is None else str(self.path)
        return out


class StageTimer:
    """Wall-clock milliseconds per pipeline stage, for the latency benchmark and the view."""

    def __init__(self) -> None:
        self.samples: dict[str, list[float]] = {}

    def add(self, stage: str, seconds: float) -> None:
        """Record one duration."""
        self.samples.setdefault(stage, []).append(1000.0 * seconds)

    def summary(self) -> dict[str, dict[str, float]]:
        """Median and p95 per stage, milliseconds."""
        return {
            k: {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "n": len(v)}
            for k, v in self.samples.items() if v
        }


class TeleopSession:
    """Runs calibration and episodes of teleoperation of ``env`` from ``source``.

    With ``out_dir`` it records every episode there; ``run`` is the record that
    lists them (default: a new one in ``out_dir``, written at the first episode).
    """

    def __init__(
        self,
        env,
        source,
        *,
        detector=None,
        out_dir: str | Path | None = None,
        sink=None,
        config: SessionConfig | None = None,
        calibration: Calibration | None = None,
        env_id: str = "",
        env_kwargs: dict | None = None,
        on_command: Callable[[], str | None] | None = None,
        run: RunRecord | None = None,
    ):
        self.env = env.unwrapped if hasattr(env, "unwrapped") else env
        self.source = source
        self.detector = detector
        self.out_dir = Path(out_dir) if out_dir is not None else None
        if run is None and self.out_dir is not None:
            run = RunRecord(self.out_dir, command="session")
        self.run = run
        self.sink = sink
        self.config = config or SessionConfig()
        self.calibration = calibration
        self.env_id, self.env_kwargs = env_id, dict(env_kwargs or {})
        self.on_command = on_command
        self.timer = StageTimer()
        self.demos = 0
        self.results: list[EpisodeResult] = []
        self._last_landmarks: LandmarkFrame | None = None
        self._last_image: np.ndarray | None = None
        self._detect_seconds = 0.0
        self._status = ViewStatus(task=env_id or self.env.task_name)
        if calibration is not None:
            self._status.mode, self._status.calibration_progress = "ready", 1.0
        if hasattr(source, "attach"):
            source.attach(self.env)
        if not source.is_open:
            source.open()
        self.fps = float(getattr(source, "fps", None) or self.config.fps)

    # ---------------------------------------------------------------- frames
    def _next_landmarks(self) -> LandmarkFrame | None:
        """Read one frame (detecting landmarks on camera frames); None at the end of the stream."""
        frame = self.source.read()
        if frame is None:
            return None
        if isinstance(frame, CameraFrame):
            if self.detector is None:
                raise UserError("a camera source needs a HandDetector")
            self._last_image = frame.rgb
            start = time.perf_counter()
            landmarks = self.detector.detect(frame)
            self._detect_seconds = time.perf_counter() - start
            self.timer.add("detection", self._detect_seconds)
        else:
            landmarks = frame
            self._detect_seconds = 0.0
        self._last_landmarks = landmarks
        return landmarks

    def _show(self, frame_index: int) -> str | None:
        if self.sink is None or not self.config.view_every or frame_index % self.config.view_every:
            return None
        start = time.perf_counter()
        if hasattr(self.sink, "publish"):
            # A sink that draws the view itself (the browser console) takes the state, not a composed image.
            command = self.sink.publish(self.env, self._status, self._last_image, self._last_landmarks)
            self.timer.add("view", time.perf_counter() - start)
            return command
        scene = self.env.render() if self.env.render_mode == "rgb_array" else np.zeros((480, 480, 3), np.uint8)
        image = compose_view(scene, self._last_image, self._last_landmarks, self._status)
        command = self.sink.show(image)
        self.timer.add("view", time.perf_counter() - start)
        return command

    # ------------------------------------------------------------ calibration
    def calibrate(self) -> Calibration:
        """Read frames until the operator's flat, still hand has been calibrated."""
        self.env.reset(seed=0)  # the operator sees the scene (and the robot at its start pose) meanwhile
        if hasattr(self.source, "begin_calibration"):
            self.source.begin_calibration()
        calibrator = Calibrator(self.config.calibration)
        self._status.mode = "calibrating"
        for i in range(self.config.max_calibration_frames):
            landmarks = self._next_landmarks()
            if landmarks is None:
                raise RuntimeError("the source ended before calibration finished")
            calibrator.update(landmarks)
            self._status.calibration_progress = calibrator.progress
            self._status.calibration_hint = calibrator.last_reason
            self._show(i)
            if calibrator.done:
                self.calibration = calibrator.result
                self._status.mode = "ready"
                return self.calibration
        raise RuntimeError(
            f"no calibration after {self.config.max_calibration_frames} frames ({calibrator.last_reason})"
        )

    def wait_for_start(self) -> str:
        """Follow nothing, show the view, until the operator presses start (or quit); returns the command."""
        self._status.mode = "ready"
        i = 0
        while True:
            if self._next_landmarks() is None:
                return "quit"
            command = self._show(i) or (self.on_command() if self.on_command else None)
            if command in ("start", "quit"):
                return command
            if command == "recalibrate":
                self.calibrate()
            i += 1

    # ---------------------------------------------------------------- episode
    def _metadata(self, seed: int) -> EpisodeMetadata:
        hand = self.env.hand
        return EpisodeMetadata(
            task=self.env_id or self.env.task_name,
            env_kwargs=self.env_kwargs,
            seed=seed,
            betas=None if self.calibration is None else self.calibration.shape.betas,
            hand_mjcf=hand.spec.to_xml() if hand.name == "customized" else "",
            timestep=float(self.env.control_dt),
            state_spec=default_state_spec(),
            extra={"hand": hand.name, "fps": self.fps, "source": type(self.source).__name__,
                   "run": None if self.run is None else self.run.run_id},
        )

    def run_episode(
        self, seed: int, record: bool = True, on_frame: Callable[[int, int], None] | None = None
    ) -> EpisodeResult:
        """Reset the scene with ``seed`` and teleoperate one episode to the horizon.

        ``on_frame(steps, horizon)`` is called after every frame (a progress bar).
        """
        if self.calibration is None:
            self.calibrate()
        env = self.env
        teleop = TeleopDriver(env)  # the filtered, confidence-weighted PD control of the episode
        teleop.reset(seed=seed)
        if hasattr(self.source, "begin_episode"):
            self.source.begin_episode(np.random.default_rng(seed))
        tracker = HandTracker(self.calibration, TrackerConfig(**{**self.config.tracker.__dict__, "rate_hz": self.fps}))
        driver = None
        if env.hand.name != "customized":
            # A specified hand: the paper's baseline, online retargeting every frame.
            from manyhands.teleop.specified import SpecifiedHandDriver

            driver = SpecifiedHandDriver(env, tracker.skeleton)
        start_rot = quat_to_mat(env.wrist_quat)
        alignment = SceneAlignment.from_calibration(
            self.calibration, np.asarray(env.wrist_pos, dtype=float), start_rot, self.config.motion_scale
        )
        horizon = int(getattr(env, "horizon", 250))
        writer = None
        if record and self.out_dir is not None:
            if self.run is not None:
                self.run.claim()  # the run id goes into the episode's metadata: make it this run's for good
            # The folder's next free number. Steps stay in memory and go to the episode's step log
            # twice a second with one write; the HDF5 datasets are written when it ends (HDF5 writes
            # on the frame path would take the stages after detection's whole budget,
            # docs/teleop/README.md#episode-files-runs-and-crashes).
            writer = new_episode_writer(self.out_dir, seed, self._metadata(seed))
        steps, frame_index = 0, 0
        stage_times: dict[str, float | None] = {"stage1": None, "stage2": None}
        info: dict[str, Any] = {"success": False, "stage1": False, "stage2": False}
        confidences = []
        state_buf = np.zeros(mujoco.mj_stateSize(env.model, default_state_spec()))
        self._status.mode = "recording"
        wall_start = time.perf_counter()
        command = None
        try:
            while steps < horizon:
                landmarks = self._next_landmarks()
                if landmarks is None:
                    break
                t0 = time.perf_counter()
                hand = tracker.update(landmarks)
                t1 = time.perf_counter()
                self.timer.add("fitting", t1 - t0)
                pos, rot = alignment.wrist_in_scene(hand)
                quat = np.zeros(4)
                mujoco.mju_mat2Quat(quat, np.ascontiguousarray(rot).ravel())
                root_target = np.r_[pos, quat]
                fingers = hand.pose.reshape(-1) if driver is None else driver.finger_targets(hand)
                # Control steps until simulated time catches up with the frame clock.
                frame_end = (frame_index + 1) / self.fps
                while steps < horizon and steps * env.control_dt < frame_end - 1e-9:
                    _, reward, _, _, info = teleop.step(root_target, fingers, hand.confidence)
                    steps += 1
                    for key, reached in stage_times.items():
                        if info.get(key) and reached is None:
                            stage_times[key] = steps * env.control_dt
                    if writer is not None:
                        mujoco.mj_getState(env.model, env.data, state_buf, default_state_spec())
                        writer.append(self._step_row(env, landmarks, hand, pos, rot, state_buf.copy(), info, reward))
                    if info.get("unstable"):
                        break
                t2 = time.perf_counter()
                self.timer.add("control_sim", t2 - t1)
                # Everything but the camera and the window, for the latency budget.
                self.timer.add("pipeline", self._detect_seconds + (t2 - t0))
                self.timer.add("after_detection", t2 - t0)
                confidences.append(hand.confidence)
                self._status.confidence, self._status.tracking = hand.confidence, hand.tracking
                self._status.elapsed = steps * env.control_dt
                self._status.fps = (frame_index + 1) / max(time.perf_counter() - wall_start, 1e-6)
                self._status.stage = _stage_label(info)
                command = self._show(frame_index) or (self.on_command() if self.on_command else None)
                frame_index += 1
                if on_frame is not None:
                    on_frame(steps, horizon)
                if command in ("save", "discard", "reset", "quit") or info.get("unstable"):
                    break
        except BaseException:
            # The camera went away, Ctrl-C, a bug: the partial file keeps what was recorded.
            if writer is not None:
                writer.abandon()
            raise
        success = bool(info.get("success", False))
        path = None
        if writer is not None:
            if command in ("discard", "reset") or writer.n_steps == 0:
                writer.discard()
            else:
                path = writer.close(success, {k: bool(info.get(k, False)) for k in ("success", "stage1", "stage2")})
                if self.run is not None:
                    self.run.add_episode(path, seed, success, steps)
        result = EpisodeResult(
            seed=seed, success=success, stage1=stage_times["stage1"] is not None,
            stage2=stage_times["stage2"] is not None, stage1_time=stage_times["stage1"],
            stage2_time=stage_times["stage2"], steps=steps, seconds=time.perf_counter() - wall_start,
            path=path, mean_confidence=float(np.mean(confidences)) if confidences else 0.0,
            run=None if path is None or self.run is None else self.run.run_id,
        )
        if success:
            self.demos += 1
            self._status.demos = self.demos
        self._status.mode = "saved" if path is not None else "ready"
        self.results.append(result)
        return result

    @staticmethod
    def _step_row(env, landmarks: LandmarkFrame, hand: HandState, pos, rot, state, info, reward) -> dict:
        return {
            "time": float(env.data.time),
            "landmarks_world": landmarks.world,
            "landmarks_image": landmarks.image,
            "pose": hand.pose,
            "wrist_pos": pos,
            "wrist_rot": rot,
            "confidence": float(hand.confidence),
            "joint_targets": env.data.ctrl.copy(),
            "state": state,
            "stage1": bool(info.get("stage1", False)),
            "stage2": bool(info.get("stage2", False)),
            "success": bool(info.get("success", False)),
            "reward": float(reward),
        }

    def close(self) -> None:
        """Close the source, the detector and the view."""
        self.source.close()
        for thing in (self.detector, self.sink):
            if thing is not None and hasattr(thing, "close"):
                thing.close()


def _stage_label(info: dict) -> str:
    if info.get("success"):
        return "success"
    if info.get("stage2"):
        return "stage 2 reached"
    if info.get("stage1"):
        return "stage 1 reached"
    return ""
