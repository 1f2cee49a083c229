"""The pipeline side of the browser console: one thread running :class:`TeleopSession` on the browser's frames.

:class:`ConsoleController` owns the run: the scene (rebuilt when the operator
picks another task, object or hand, and once the operator's hand shape is
calibrated), the detector, and the episode files. It is the same loop as
``manyhands teleop``; what differs is only where frames come from
(:class:`~manyhands.web.source.BrowserCameraSource`), where the view goes
(:class:`BrowserSink`, which sends body poses and the status instead of an
image) and where commands come from (the operator page).

A stage that fails (an exception from detection, fitting or the simulation) does
not end the run: the loop starts over with a fresh detector and a fresh scene
(the operator's calibration is kept), after a short wait that grows with each
failure, and says so on the operator page (a ``warning``) and in ``/api/stats``.
Only after :data:`RESTART_LIMIT` failures within :data:`RESTART_WINDOW_S` does
it stop and report an ``error``; a command from the operator page then tries again.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from manyhands.errors import UserError
from manyhands.perception.detector import make_detector  # noqa: F401  (the console's detector)
from manyhands.perception.types import LandmarkFrame
from manyhands.teleop.tasks import ENV_IDS, RELOCATE_OBJECTS
from manyhands.teleop.view import ViewStatus
from manyhands.web.protocol import COMMANDS, body_poses, scene_description
from manyhands.web.source import BrowserCameraSource

log = logging.getLogger(__name__)
HANDS = ("any", "Right", "Left")  # which of the operator's hands the detector follows
RESTART_LIMIT = 5  # failures within the window after which the pipeline stops restarting itself
RESTART_WINDOW_S = 60.0
RESTART_BACKOFF_S = (0.25, 4.0)  # the wait before the first restart, and the longest wait
WARNING_SHOWN_S = 30.0  # how long the page keeps showing that a stage was restarted


class StageFailure(Exception):
    """A pipeline stage raised; carries which stage, so the page can say what was restarted."""

    def __init__(self, stage: str, cause: BaseException):
        super().__init__(f"{stage} failed ({type(cause).__name__}: {cause})")
        self.stage, self.cause = stage, cause


class GuardedDetector:
    """Wraps a detector so its failures surface as :class:`StageFailure`, not as an end of calibration."""

    def __init__(self, detector: Any):
        self.detector = detector

    def detect(self, frame):
        """The wrapped detector's result; any exception from it becomes a StageFailure("detection")."""
        try:
            return self.detector.detect(frame)
        except Exception as exc:
            raise StageFailure("detection", exc) from exc

    def close(self) -> None:
        """Close the wrapped detector (if it can be closed)."""
        if hasattr(self.detector, "close"):
            self.detector.close()


def relocate_choices() -> tuple[str, ...]:
    """The objects the console's Relocate offers: the task's own, then those added from meshes."""
    from manyhands.sim.object_library import object_names

    return RELOCATE_OBJECTS + tuple(n for n in object_names() if n not in RELOCATE_OBJECTS)


@dataclass
class ConsoleConfig:
    """What the operator page can choose: the task, its object, the operator's hand."""

    task: str = "relocate"
    object: str | None = "tomato_soup_can"
    hand: str = "any"

    def checked(self) -> ConsoleConfig:
        """This config if valid; raises ValueError naming the bad field."""
        if self.task not in ENV_IDS:
            raise UserError(f"unknown task {self.task!r}")
        if self.task == "relocate" and (self.object or RELOCATE_OBJECTS[0]) not in (known := relocate_choices()):
            raise UserError(f"unknown object {self.object!r}; choose from {', '.join(known)}")
        if self.hand not in HANDS:
            raise UserError(f"unknown hand {self.hand!r}")
        return self

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"task": self.task, "object": self.object, "hand": self.hand}


@dataclass
class LatencyLog:
    """Capture-to-simulation latencies (ms, server clock) of the frames the pipeline used, by session mode."""

    samples: dict[str, deque] = field(default_factory=dict)
    maxlen: int = 5000

    def add(self, mode: str, ms: float) -> None:
        """Record one latency."""
        self.samples.setdefault(mode, deque(maxlen=self.maxlen)).append(ms)

    def summary(self) -> dict[str, dict[str, float]]:
        """Median, p95 and count per mode."""
        return {m: {"median_ms": float(np.median(v)), "p95_ms": float(np.percentile(v, 95)), "n": len(v)}
                for m, v in self.samples.items() if v}


class BrowserSink:
    """The session's view sink: hands body poses, status and landmarks to the server each frame."""

    def __init__(self, source: BrowserCameraSource, post: Callable[[str, Any, bytes | None], None],
                 extra_status: Callable[[], dict[str, Any]]):
        self.source = source
        self._post = post  # thread-safe: (kind, payload, jpeg)
        self._extra_status = extra_status
        self._scene_of: int | None = None
        self.latency = LatencyLog()
        self.published = 0

    def publish_scene(self, env) -> None:
        """Send the geoms of ``env``'s model (once per scene)."""
        from manyhands.hand.skeleton import LANDMARK_PARENT

        raw = env.unwrapped if hasattr(env, "unwrapped") else env
        scene = scene_description(raw.model)
        scene["bones"] = list(LANDMARK_PARENT)
        self._scene_of = id(raw.model)
        self._post("scene", scene, None)

    def publish(self, env, status: ViewStatus, image: np.ndarray | None,
                landmarks: LandmarkFrame | None) -> str | None:
        """Send one frame's state; the latency of the frame it used is logged here, after its sim steps."""
        if self._scene_of != id(env.model):
            self.publish_scene(env)
        frame = self.source.current
        now_ms = time.time() * 1000.0
        latency = None
        if frame is not None:
            latency = now_ms - frame.capture_ms
            self.latency.add(status.mode, latency)
            # Where the time went: the browser and network, waiting for the pipeline, the pipeline.
            self.latency.add(f"{status.mode}/capture_to_server", frame.received_ms - frame.capture_ms)
            self.latency.add(f"{status.mode}/queued", self.source.current_read_ms - frame.received_ms)
            self.latency.add(f"{status.mode}/pipeline", now_ms - self.source.current_read_ms)
        marks = None
        if landmarks is not None and landmarks.valid and np.all(np.isfinite(landmarks.image[:, :2])):
            marks = np.round(landmarks.image[:, :2], 1).tolist()
        state = {
            "type": "state",
            "seq": None if frame is None else frame.seq,
            "latency_ms": latency,
            "poses": body_poses(env.data),
            "status": {k: (round(v, 4) if isinstance(v, float) else v) for k, v in status.__dict__.items()},
            "landmarks": marks,
            "image_size": None if frame is None else [frame.width, frame.height],
            **self._extra_status(),
        }
        self.published += 1
        # The page draws the camera's own JPEG: no re-encoding on the server.
        self._post("state", state, None if frame is None else frame.jpeg)
        return None


class ConsoleController:
    """Runs calibration and episodes in a thread, on commands from the operator page (see the module docstring)."""

    def __init__(self, source: BrowserCameraSource, out_dir: Path, config: ConsoleConfig,
                 post: Callable[[str, Any, bytes | None], None], detector_factory: Callable[[str], Any],
                 seed: int = 0, session_config=None):
        from manyhands.teleop.session import SessionConfig

        self.source = source
        self.out_dir = Path(out_dir)
        self.config = config.checked()
        self.detector_factory = detector_factory
        self.seed = seed
        self.session_config = session_config or SessionConfig(auto_start=False)
        self.sink = BrowserSink(source, post, self._extra_status)
        self._post = post
        self._commands: deque[str] = deque(maxlen=16)
        self._lock = threading.Lock()
        self._pending_config: ConsoleConfig | None = None
        self._recalibrate = False
        self._stopping = False
        self._stopped = threading.Event()  # wakes a restart's back-off wait at shutdown
        self._thread: threading.Thread | None = None
        self._failures: deque[float] = deque()  # when stages failed, within the restart window
        self.restarts = 0
        self.failures: deque[str] = deque(maxlen=10)  # the latest failure messages, for /api/stats
        self.warning: str | None = None
        self._warning_at = 0.0
        self.session = None
        self.calibration = None
        self.results: list[dict[str, Any]] = []
        self.error: str | None = None
        self._run_index = 0
        self._horizon_s: float | None = None  # the episode length of the current scene, for the page's timer

    # ------------------------------------------------------------- commands (any thread)
    def command(self, name: str) -> None:
        """Queue an operator command (start, reset, save, discard, recalibrate)."""
        if name not in COMMANDS:
            raise UserError(f"unknown command {name!r}")
        with self._lock:
            self._commands.append(name)
            retry = self.error is not None and not self.alive and not self._stopping
            if retry:  # the pipeline gave up; the operator asks again
                log.warning("restarting the pipeline on the operator's %r", name)
                self.error = None
                self._failures.clear()
                self._commands.clear()
                self.start()
        self.source.wake()

    def configure(self, config: ConsoleConfig) -> None:
        """Switch task, object or hand at the next pause between episodes (not during one)."""
        config.checked()
        with self._lock:
            self._pending_config = config
        if self.session is not None and self.session._status.mode == "calibrating":
            self.source.interrupt()  # calibration does not poll commands: end its stream to leave it
        else:
            self.source.wake()

    def _pop_command(self) -> str | None:
        # Called by the session between frames. Scene changes unwind the session with "quit"
        # (its way out of the wait for start); the loop in _run then knows why.
        mode = self.session._status.mode if self.session is not None else ""
        with self._lock:
            if mode != "recording" and (self._pending_config is not None or self._recalibrate):
                return "quit"
            if not self._commands:
                return None
            name = self._commands.popleft()
        if name == "recalibrate":
            if mode == "recording":
                return None
            self._recalibrate = True
            return "quit"
        return name

    # ------------------------------------------------------------- the run
    def start(self) -> None:
        """Start the pipeline thread."""
        self._thread = threading.Thread(target=self._run_guarded, name="manyhands-pipeline", daemon=True)
        self._thread.start()

    def stop(self, timeout: float = 30.0) -> None:
        """End the stream (an episode in progress is saved) and wait for the thread."""
        self._stopping = True
        self._stopped.set()
        self.source.finish()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def alive(self) -> bool:
        """Whether the pipeline thread is running."""
        return self._thread is not None and self._thread.is_alive()

    def _extra_status(self) -> dict[str, Any]:
        saved = [r for r in self.results if r.get("path")]
        return {
            "config": self.config.to_dict(),
            "episodes_saved": len(saved),
            "demos": sum(1 for r in saved if r.get("success")),
            "last_episode": self.results[-1] if self.results else None,
            "horizon_s": self._horizon_s,
            "calibrated": self.calibration is not None,
            "warning": self.current_warning(),
        }

    def current_warning(self) -> str | None:
        """The latest restart's message while it is recent (the page shows it), else None."""
        if self.warning is not None and time.monotonic() - self._warning_at < WARNING_SHOWN_S:
            return self.warning
        return None

    def health(self) -> dict[str, Any]:
        """Restarts so far, the latest failures and the current warning (for /api/stats)."""
        return {"restarts": self.restarts, "failures": list(self.failures), "warning": self.current_warning(),
                "error": self.error, "alive": self.alive}

    def _run_guarded(self) -> None:
        while not self._stopping:
            try:
                self._run()
                return
            except Exception as exc:  # a stage failed: restart it, and tell the page; the server stays up
                if self._stopping:
                    log.exception("the pipeline failed while stopping")
                    return
                if not self._restart_after(exc):
                    return

    def _restart_after(self, exc: Exception) -> bool:
        """Record a stage failure; wait and return True to restart, or report the end and return False."""
        if isinstance(exc, StageFailure):
            message = str(exc)
        else:
            mode = self.session._status.mode if self.session is not None else "starting"
            stage = {"recording": "the episode (fitting or simulation)", "calibrating": "calibration"}.get(
                mode, "the scene")
            message = f"{stage} failed ({type(exc).__name__}: {exc})"
        now = time.monotonic()
        self._failures.append(now)
        while self._failures and now - self._failures[0] > RESTART_WINDOW_S:
            self._failures.popleft()
        self.failures.append(message)
        if len(self._failures) > RESTART_LIMIT:
            log.error("the pipeline stopped: %s", message, exc_info=exc)
            self.error = (f"{message}; gave up after {RESTART_LIMIT} restarts in {RESTART_WINDOW_S:.0f} s "
                          "(a command from this page tries again)")
            self._post("error", {"type": "error", "message": self.error}, None)
            return False
        self.restarts += 1
        self.warning, self._warning_at = f"{message}; restarted it (restart {self.restarts})", now
        log.error("%s", self.warning, exc_info=exc)
        self._post("warning", {"type": "warning", "message": self.warning}, None)
        first, longest = RESTART_BACKOFF_S
        self._stopped.wait(min(first * 2 ** (len(self._failures) - 1), longest))
        return True

    def _new_detector(self, hand: str) -> GuardedDetector:
        try:
            return GuardedDetector(self.detector_factory(hand))
        except Exception as exc:  # a missing or broken model file, say: the page hears which stage
            raise StageFailure("starting the detector", exc) from exc

    def _make_env(self, shape):
        import gymnasium as gym

        import manyhands  # noqa: F401  (registers the envs)
        from manyhands.teleop.tasks import env_id_and_kwargs

        env_id, kwargs = env_id_and_kwargs(self.config.task, self.config.object if self.config.task == "relocate"
                                           else None)
        env = gym.make(env_id, hand="customized", hand_kwargs={"shape": shape}, **kwargs)
        return env, env_id, kwargs

    def _run(self) -> None:
        from manyhands.data.runs import write_new
        from manyhands.hand.shape import HandShape
        from manyhands.teleop.session import TeleopSession

        detector = self._new_detector(self.config.hand)
        try:
            while not self._stopping:
                with self._lock:
                    if self._pending_config is not None:
                        if self._pending_config.hand != self.config.hand:
                            self.calibration = None  # a calibration is of one hand
                            detector.close()
                            detector = self._new_detector(self._pending_config.hand)
                        self.config, self._pending_config = self._pending_config, None
                    if self._recalibrate:
                        self.calibration, self._recalibrate = None, False
                # Calibrate in a scene for the average hand, then rebuild it for the operator's shape.
                shape = self.calibration.shape if self.calibration is not None else HandShape()
                env, env_id, kwargs = self._make_env(shape)
                self._horizon_s = float(env.unwrapped.horizon * env.unwrapped.control_dt)
                slug = self.config.task + (f"_{self.config.object}" if self.config.task == "relocate" else "")
                out = self.out_dir / f"run{self._run_index:02d}_{slug}"
                session = TeleopSession(env, self.source, detector=detector, out_dir=out, sink=self.sink,
                                        config=self.session_config, calibration=self.calibration,
                                        env_id=env_id, env_kwargs=kwargs, on_command=self._pop_command)
                self.session = session
                self.sink.publish_scene(env)
                try:
                    if self.calibration is None:
                        try:
                            self.calibration = session.calibrate()
                        except RuntimeError as exc:
                            if self._stopping:
                                break
                            if self._pending_config is None:
                                log.warning("calibration did not finish: %s", exc)
                            continue
                        self.out_dir.mkdir(parents=True, exist_ok=True)
                        # calibration.json, or calibration_<id>.json if an earlier run's is there: never replaced
                        write_new(self.out_dir / "calibration.json", self.calibration.save)
                        continue
                    self._run_index += 1
                    while not self._stopping:
                        if session.wait_for_start() == "quit":
                            break
                        out.mkdir(parents=True, exist_ok=True)
                        result = session.run_episode(seed=self.seed)
                        self.seed += 1
                        self.results.append(result.to_dict())
                        log.info("episode %d: %s", len(self.results), result.to_dict())
                        with self._lock:
                            if self._pending_config is not None or self._recalibrate:
                                break
                finally:
                    env.close()
        finally:
            detector.close()
