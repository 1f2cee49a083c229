"""The operator view: simulated scene beside the camera image, with the state of the session.

What the operator sees (the paper's GUI): the task scene from the operator
camera; the camera image with the detected landmarks drawn (a dark canvas when
the source has no image, e.g. the scripted operator); calibration progress,
confidence, task stage, episode timer and the demo count. ``OperatorWindow``
shows it in a native window and reads keys; ``VideoSink`` writes the same frames
to a video file for headless runs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from manyhands.hand.skeleton import LANDMARK_PARENT
from manyhands.perception.types import LandmarkFrame

KEYS = {"s": "start", "r": "reset", "w": "save", "d": "discard", "q": "quit", "c": "recalibrate"}
_GREEN, _RED, _WHITE, _YELLOW, _GREY = (60, 200, 80), (230, 60, 50), (245, 245, 245), (240, 200, 40), (90, 90, 90)


@dataclass
class ViewStatus:
    """The numbers shown beside the images."""

    mode: str = "calibrating"  # calibrating | ready | recording | saved | discarded
    calibration_progress: float = 0.0
    calibration_hint: str = ""
    confidence: float = 0.0
    tracking: bool = False
    stage: str = ""  # e.g. "stage 1: lifted"
    elapsed: float = 0.0  # s in the current episode
    demos: int = 0
    task: str = ""
    fps: float = 0.0


def draw_landmarks(image: np.ndarray, frame: LandmarkFrame | None) -> np.ndarray:
    """Draw the 21 landmarks and their bones onto a copy of ``image`` (pixel coordinates)."""
    import cv2

    out = np.ascontiguousarray(image.copy())
    if frame is None or not frame.valid:
        return out
    width, height = frame.image_size if frame.image_size[0] else (out.shape[1], out.shape[0])
    scale = np.array([out.shape[1] / width, out.shape[0] / height])
    uv = frame.image[:, :2] * scale
    if not np.all(np.isfinite(uv)):
        return out
    points = uv.astype(int)
    for child, parent in enumerate(LANDMARK_PARENT):
        if parent >= 0:
            cv2.line(out, tuple(points[parent]), tuple(points[child]), _WHITE, 2, cv2.LINE_AA)
    for i, p in enumerate(points):
        cv2.circle(out, tuple(p), 4 if i % 4 else 6, _RED if i % 4 == 0 else _GREEN, -1, cv2.LINE_AA)
    return out


def compose_view(
    scene: np.ndarray,
    camera: np.ndarray | None,
    landmarks: LandmarkFrame | None,
    status: ViewStatus,
    panel_height: int = 96,
) -> np.ndarray:
    """One RGB image: scene left, camera (with landmarks) right, status panel below."""
    import cv2

    height = scene.shape[0]
    if camera is None:
        size = landmarks.image_size if landmarks is not None and landmarks.image_size[0] else (640, 480)
        camera = np.full((size[1], size[0], 3), 28, np.uint8)
    camera = draw_landmarks(camera, landmarks)
    # An even width: H.264 encoders refuse odd frame sizes.
    cam_width = 2 * round(camera.shape[1] * height / camera.shape[0] / 2)
    camera = cv2.resize(camera, (cam_width, height), interpolation=cv2.INTER_AREA)
    top = np.concatenate([scene, camera], axis=1)
    panel = np.full((panel_height, top.shape[1], 3), 18, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX

    def text(s: str, x: int, y: int, color=_WHITE, size=0.55):
        cv2.putText(panel, s, (x, y), font, size, color, 1, cv2.LINE_AA)

    mode_color = {"recording": _RED, "ready": _GREEN, "calibrating": _YELLOW}.get(status.mode, _WHITE)
    text(status.mode.upper(), 12, 28, mode_color, 0.8)
    text(f"task: {status.task}", 12, 56)
    text(f"demos: {status.demos}", 12, 82)
    # Calibration progress, then confidence, as bars.
    x0, bar_w = 310, 200
    for row, (label, value, color) in enumerate(
        (("calibration", status.calibration_progress, _YELLOW), ("confidence", status.confidence, _GREEN))
    ):
        y = 14 + 30 * row
        text(label, x0, y + 14)
        cv2.rectangle(panel, (x0 + 110, y), (x0 + 110 + bar_w, y + 18), _GREY, 1)
        cv2.rectangle(panel, (x0 + 110, y), (x0 + 110 + int(bar_w * np.clip(value, 0, 1)), y + 18), color, -1)
        text(f"{value:4.2f}", x0 + 120 + bar_w, y + 14)
    hint = status.calibration_hint if status.mode == "calibrating" else ("" if status.tracking else "hand lost")
    text(hint, x0, 82, _YELLOW)
    x1 = x0 + 110 + bar_w + 80
    text(f"time {status.elapsed:5.1f} s", x1, 28)
    text(status.stage, x1, 56, _GREEN)
    text(f"{status.fps:4.1f} fps   keys: s start  r reset  w save  d discard  q quit", x1, 82, _GREY, 0.45)
    out = np.concatenate([top, panel], axis=0)
    return out[: out.shape[0] // 2 * 2, : out.shape[1] // 2 * 2]


class VideoSink:
    """Writes view frames to a video file (headless mode)."""

    def __init__(self, path: str | Path, fps: float = 25.0):
        import imageio.v2 as imageio

        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._writer = imageio.get_writer(str(path), fps=fps, macro_block_size=1)
        self.frames = 0

    def show(self, image: np.ndarray) -> str | None:
        """Append a frame; a file has no keys, so returns None."""
        self._writer.append_data(image)
        self.frames += 1
        return None

    def close(self) -> None:
        """Finish the file."""
        self._writer.close()


class OperatorWindow:
    """A native window (OpenCV highgui) that shows view frames and returns the operator's commands."""

    def __init__(self, title: str = "manyhands"):
        import cv2

        self._cv2 = cv2
        self.title = title
        cv2.namedWindow(title, cv2.WINDOW_NORMAL)

    def show(self, image: np.ndarray) -> str | None:
        """Show a frame; returns the command of a pressed key (see ``KEYS``), if any."""
        self._cv2.imshow(self.title, self._cv2.cvtColor(image, self._cv2.COLOR_RGB2BGR))
        key = self._cv2.waitKey(1) & 0xFF
        return KEYS.get(chr(key)) if key != 255 else None

    def close(self) -> None:
        """Close the window."""
        self._cv2.destroyWindow(self.title)
