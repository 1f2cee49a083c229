"""MediaPipe hand landmarks for camera frames: :class:`HandDetector` (Tasks ``HandLandmarker``, VIDEO mode).

What it returns, per :class:`~manyhands.perception.types.CameraFrame`, is one
:class:`~manyhands.perception.types.LandmarkFrame`:

* ``world``: MediaPipe's metric world landmarks (21, 3), metres, origin near the
  hand's centre, axes those of the camera (x right, y down, z forward);
* ``image``: pixel u, v (OpenCV convention, the centre of pixel k at k, as the
  intrinsics assume) and MediaPipe's relative z (wrist-relative depth) scaled
  to pixels the way u is (z times the image width, MediaPipe's own scale);
* ``depth``: where the frame has a depth map, the measured depth (m) at each
  landmark pixel: median of the valid readings in a small window, NaN where none
  (:func:`lookup_depth`);
* ``score``: the handedness score of the chosen hand; ``intrinsics`` passed through.

No hand (or not the wanted one) gives ``LandmarkFrame.missing``; blank, noisy or
odd-sized frames never raise.

Handedness. The Tasks API labels hands as seen in a non-mirrored image (the
view of the sensor; the legacy ``solutions`` API assumed a mirrored selfie image,
so its labels are the opposite). Every manyhands source delivers non-mirrored
frames. For frames that are mirrored (a preview flipped for display, a selfie
video), pass ``mirrored=True``: the detector flips the image (and depth) back
before detection, so labels, pixels and world landmarks all describe the
camera's true view, consistent with its intrinsics. ``hand`` picks the operator's
hand: "Right" (default) or "Left" take only a hand with that label; "any" takes
the highest-scoring hand. The label is the network's guess from the hand's
appearance, and a silhouette alone is ambiguous (the back of a left hand looks
like the palm of a right one). Which convention a model follows is a property
of the bundle (a MediaPipe maintainer reports it changed between releases); the
one built offline from the 0.10.21 wheel was not checked on real images here. Hence
``swap_handedness=True`` swaps the reported labels, and :attr:`HandDetector.stats`
counts frames whose only hand had the other label, so a wrong convention shows
up as a high ``other_hand`` count instead of silently losing the operator.

Timing. VIDEO mode needs strictly increasing integer millisecond timestamps;
frames whose rounded timestamp does not increase are given the last one plus
1 ms. One detector follows one stream; call :meth:`HandDetector.reset` before
feeding another (it restarts tracking and the clock).

One CPU. MediaPipe spreads each frame over worker threads on every core; with
two cores (this project's machines) the handoffs cost more than they save, and
the frame's work then also competes with everything else (a browser, a video
decoder). By default (``one_cpu=True``, Linux) the detector keeps MediaPipe on
one CPU: its threads are created there, and :meth:`HandDetector.detect` moves
the calling thread there for the call and back afterwards (faster on the
project's 2-core machines; timings in docs/web/README.md#speed).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal, Self

import numpy as np

from manyhands.errors import UserError
from manyhands.hand.skeleton import N_LANDMARKS
from manyhands.perception.hand_model_file import resolve_hand_model
from manyhands.perception.types import CameraFrame, LandmarkFrame

HandChoice = Literal["Right", "Left", "any"]
_OTHER_HAND = {"Right": "Left", "Left": "Right"}
DEFAULT_DEPTH_WINDOW = 5  # px, side of the box the per-landmark depth median is taken over


def lookup_depth(
    depth: np.ndarray,
    uv: np.ndarray,
    window: int = DEFAULT_DEPTH_WINDOW,
    image_size: tuple[int, int] | None = None,
) -> np.ndarray:
    """Depth (N,) at pixels ``uv`` (N, 2): median of valid readings (> 0, finite) in a box, NaN where none.

    ``window`` is the box's side in depth-map pixels (odd; even values grow by
    one). ``image_size`` (width, height) is the size ``uv`` refers to when the
    depth map has another resolution; pixels are scaled to the map. The median
    ignores holes (0) and, as long as most of the box is on the hand, the
    background at a finger's edge.
    """
    depth = np.asarray(depth, dtype=np.float64)
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    height, width = depth.shape[:2]
    if image_size is not None and image_size[0] > 0 and image_size[1] > 0:
        # Scale pixel-centre coordinates: edges (-0.5, size - 0.5) map onto edges.
        uv = (uv + 0.5) * np.array([width / image_size[0], height / image_size[1]]) - 0.5
    half = max(0, int(window) // 2)
    offsets = np.arange(-half, half + 1)
    out = np.full(len(uv), np.nan)
    finite = np.all(np.isfinite(uv), axis=1)
    if not np.any(finite):
        return out
    # Pixel k covers [k - 0.5, k + 0.5): round to the nearest pixel centre.
    centre = np.floor(uv[finite] + 0.5).astype(np.int64)
    rows = centre[:, 1, None, None] + offsets[None, :, None]  # (n, w, 1)
    colz = centre[:, 0, None, None] + offsets[None, None, :]  # (n, 1, w)
    inside = (rows >= 0) & (rows < height) & (colz >= 0) & (colz < width)
    values = depth[np.clip(rows, 0, height - 1), np.clip(colz, 0, width - 1)]
    valid = inside & np.isfinite(values) & (values > 0)
    values = np.where(valid, values, np.nan).reshape(len(centre), -1)
    has_any = valid.reshape(len(centre), -1).any(axis=1)
    medians = np.full(len(centre), np.nan)
    if np.any(has_any):
        medians[has_any] = np.nanmedian(values[has_any], axis=1)
    out[finite] = medians
    return out


def _as_rgb(image: np.ndarray) -> np.ndarray | None:
    """A contiguous (H, W, 3) uint8 image, or None if it cannot be one."""
    arr = np.asarray(image)
    if arr.ndim == 2:
        arr = np.repeat(arr[..., None], 3, axis=2)
    if arr.ndim != 3 or arr.shape[2] not in (3, 4) or arr.shape[0] < 2 or arr.shape[1] < 2:
        return None
    arr = arr[..., :3]
    if arr.dtype != np.uint8:
        if arr.dtype.kind == "f":  # float images in [0, 1]
            arr = np.clip(np.nan_to_num(arr) * 255.0 + 0.5, 0, 255)
        arr = arr.astype(np.uint8)
    return np.ascontiguousarray(arr)


class HandDetector:
    """MediaPipe ``HandLandmarker`` in VIDEO mode: one :class:`LandmarkFrame` per camera frame.

    ``model_path``: a ``hand_landmarker.task`` (default: the cached model, see
    ``manyhands models fetch``). ``num_hands`` is how many hands MediaPipe looks
    for; 2 (default) lets the operator's hand be picked when the other is in
    view too, at the cost of running the palm detector on frames with one hand.
    ``one_cpu``: keep MediaPipe on one CPU (see the module docstring).
    """

    def __init__(
        self,
        model_path: str | Path | None = None,
        hand: HandChoice = "Right",
        mirrored: bool = False,
        swap_handedness: bool = False,
        num_hands: int = 2,
        min_detection_confidence: float = 0.5,
        min_presence_confidence: float = 0.5,
        min_tracking_confidence: float = 0.5,
        depth_window: int = DEFAULT_DEPTH_WINDOW,
        one_cpu: bool = True,
    ) -> None:
        if hand not in ("Right", "Left", "any"):
            raise UserError(f"hand must be 'Right', 'Left' or 'any', got {hand!r}")
        self.model_path = resolve_hand_model(model_path)
        self.hand = hand
        self.mirrored = mirrored
        self.swap_handedness = swap_handedness
        # frames seen, frames with the chosen hand, frames with hands but none with the wanted label
        self.stats = {"frames": 0, "detected": 0, "other_hand": 0}
        self.num_hands = int(num_hands)
        self.min_detection_confidence = float(min_detection_confidence)
        self.min_presence_confidence = float(min_presence_confidence)
        self.min_tracking_confidence = float(min_tracking_confidence)
        self.depth_window = int(depth_window)
        # The CPU MediaPipe runs on (None: wherever the scheduler puts its threads).
        self.cpu: int | None = None
        if one_cpu and hasattr(os, "sched_setaffinity"):
            self.cpu = min(os.sched_getaffinity(0))
        self._last_ms = -1
        self._landmarker: Any = self._create()

    @contextlib.contextmanager
    def _on_cpu(self) -> Iterator[None]:
        """The calling thread on :attr:`cpu` for the block (threads it starts inherit that), then back."""
        if self.cpu is None:
            yield
            return
        before = os.sched_getaffinity(0)
        try:
            os.sched_setaffinity(0, {self.cpu})
        except OSError:  # the CPU was taken away from this process: run unpinned
            yield
            return
        try:
            yield
        finally:
            os.sched_setaffinity(0, before)

    def _create(self) -> Any:
        with self._on_cpu():
            return self._create_landmarker()

    def _create_landmarker(self) -> Any:
        from mediapipe.tasks.python import BaseOptions, vision

        options = vision.HandLandmarkerOptions(
            base_options=BaseOptions(model_asset_path=str(self.model_path)),
            running_mode=vision.RunningMode.VIDEO,
            num_hands=self.num_hands,
            min_hand_detection_confidence=self.min_detection_confidence,
            min_hand_presence_confidence=self.min_presence_confidence,
            min_tracking_confidence=self.min_tracking_confidence,
        )
        return vision.HandLandmarker.create_from_options(options)

    def reset(self) -> None:
        """Start over for a new stream: fresh tracking, timestamps may restart."""
        self.close()
        self._landmarker = self._create()
        self._last_ms = -1
        self.stats = dict.fromkeys(self.stats, 0)

    def close(self) -> None:
        """Release MediaPipe's graph (also done on exiting a ``with`` block)."""
        landmarker, self._landmarker = self._landmarker, None
        if landmarker is not None:
            landmarker.close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()

    def _timestamp_ms(self, seconds: float) -> int:
        ms = round(seconds * 1000.0) if np.isfinite(seconds) else self._last_ms + 1
        ms = max(ms, self._last_ms + 1)
        self._last_ms = ms
        return ms

    def detect(self, frame: CameraFrame) -> LandmarkFrame:
        """Landmarks of the chosen hand in ``frame``; ``LandmarkFrame.missing`` when there is none."""
        if self._landmarker is None:
            raise RuntimeError("the HandDetector is closed")
        self.stats["frames"] += 1
        size = frame.size
        rgb = _as_rgb(frame.rgb) if frame.rgb is not None else None
        if rgb is None:
            return LandmarkFrame.missing(frame.timestamp, frame.index, size)
        depth = frame.depth
        if self.mirrored:
            rgb = np.ascontiguousarray(rgb[:, ::-1])
            depth = None if depth is None else depth[:, ::-1]
        import mediapipe as mp

        image = mp.Image(image_format=mp.ImageFormat.SRGB, data=rgb)
        with self._on_cpu():
            result = self._landmarker.detect_for_video(image, self._timestamp_ms(frame.timestamp))
        chosen = self._choose(result.handedness)
        if chosen is None:
            if result.handedness:
                self.stats["other_hand"] += 1
            return LandmarkFrame.missing(frame.timestamp, frame.index, size)
        k, label, score = chosen
        width, height = rgb.shape[1], rgb.shape[0]
        # MediaPipe's normalized x spans the image's edges; OpenCV's pixel k (and K) is centred at k.
        image_lm = np.array(
            [[p.x * width - 0.5, p.y * height - 0.5, p.z * width] for p in result.hand_landmarks[k]]
        )
        world = np.array([[p.x, p.y, p.z] for p in result.hand_world_landmarks[k]])
        if image_lm.shape != (N_LANDMARKS, 3) or world.shape != (N_LANDMARKS, 3):
            return LandmarkFrame.missing(frame.timestamp, frame.index, size)
        self.stats["detected"] += 1
        landmark_depth = None
        if depth is not None:
            landmark_depth = lookup_depth(depth, image_lm[:, :2], self.depth_window, (width, height))
        return LandmarkFrame(
            timestamp=frame.timestamp, world=world, image=image_lm, valid=True, handedness=label, score=score,
            depth=landmark_depth, intrinsics=frame.intrinsics, image_size=(width, height), index=frame.index,
        )

    def _choose(self, handedness: Sequence[Sequence[Any]]) -> tuple[int, str, float] | None:
        """(index, label, score) of the hand to report, or None."""
        best: tuple[int, str, float] | None = None
        for k, categories in enumerate(handedness):
            if not categories:
                continue
            label, score = str(categories[0].category_name), float(categories[0].score)
            if self.swap_handedness:
                label = _OTHER_HAND.get(label, label)
            if self.hand != "any" and label != self.hand:
                continue
            if best is None or score > best[2]:
                best = (k, label, score)
        return best


def detect_video(
    path: str | Path,
    model_path: str | Path | None = None,
    fps: float | None = None,
    **detector_kwargs: Any,
) -> list[LandmarkFrame]:
    """Detect the hand in every frame of a video file (timestamps from its frame rate)."""
    from manyhands.perception.sources import VideoFileSource

    with VideoFileSource(path, fps=fps) as source, HandDetector(model_path, **detector_kwargs) as detector:
        return [detector.detect(frame) for frame in source]


def make_detector(model_path: str | Path | None, hand: str = "any") -> HandDetector:
    """The teleoperation detector for ``hand`` ("any", "Right" or "Left").

    Following "any" hand it looks for one hand only: while MediaPipe tracks a hand
    it then skips the palm detector, which it otherwise runs every frame looking
    for a second hand; that halves detection time (about 50 to 25 ms a frame here).
    Following a given hand it looks for two, so a wrong-label hand cannot hide it.
    """
    return HandDetector(model_path, hand=hand, num_hands=1 if hand == "any" else 2)  # type: ignore[arg-type]
