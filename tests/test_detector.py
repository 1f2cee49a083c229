"""The MediaPipe hand detector, on images the tests draw, and the ``manyhands detect`` command.

The model is built once per session from the mediapipe 0.10.21 wheel: downloaded
from PyPI, or taken from ``$MANYHANDS_MEDIAPIPE_WHEEL`` when that names a local copy.
MediaPipe does fire on the flat, shaded open hand :func:`draw_open_hand` paints
(palm, five tapered fingers, forearm), which makes a positive test possible with
no photograph: its 21 landmarks are known, so the detected ones can be checked.
"""

from __future__ import annotations

import io
import json
import os
from contextlib import redirect_stdout
from pathlib import Path

import cv2
import numpy as np
import pytest

from manyhands.cli.main import main
from manyhands.data.landmark_stream import read_landmark_stream
from manyhands.hand.shape import N_SHAPE
from manyhands.perception.detector import HandDetector, detect_video, lookup_depth
from manyhands.perception.drawn_hand import SKIN, draw_open_hand, open_hand_landmarks  # noqa: F401
from manyhands.perception.sources import open_source as open_stream
from manyhands.perception.types import CameraFrame

WIDTH, HEIGHT = 640, 480




# ------------------------------------------------------------------ a hand to detect


def _pixel_error(detected: np.ndarray, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(detected[:, :2] - truth, axis=1)


def _write_video(path: Path, frames: list[np.ndarray], fps: float = 25.0) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (WIDTH, HEIGHT))
    for rgb in frames:
        writer.write(np.ascontiguousarray(rgb[..., ::-1]))
    writer.release()
    return path


def _hand_video(path: Path, n: int = 8) -> Path:
    return _write_video(path, [draw_open_hand(open_hand_landmarks((300 + 4 * i, 420)), seed=i)[0]
                               for i in range(n)])


# ------------------------------------------------------------------ depth lookup (no model)


def test_lookup_depth_median_ignores_holes_and_edges() -> None:
    depth = np.full((40, 60), 2.0, np.float32)  # background at 2 m
    depth[10:30, 10:40] = 0.5  # the hand at 0.5 m
    depth[18:23, 18:23] = 0.0  # a hole the size of the window
    depth[12, 12] = 0.0  # a single dropout
    depth[14, 30] = np.nan
    uv = np.array([
        [12, 12],  # on the hand next to a dropout: median of the rest
        [20, 20],  # in the middle of the hole: nothing valid -> NaN
        [10, 20],  # (u, v): on the hand's left edge, 3 of 5 columns on the hand: hand depth
        [11, 9],  # at a corner, mostly background (8 of 25 pixels on the hand)
        [-5, 20],  # outside the image
        [np.nan, 3],  # no landmark
        [59.4, 39.4],  # last pixel: a window clipped by the border
        [30, 14],  # next to a NaN reading
    ])
    got = lookup_depth(depth, uv, window=5)
    np.testing.assert_allclose(got[[0, 2, 6, 7]], [0.5, 0.5, 2.0, 0.5])
    assert got[3] == 2.0
    assert np.isnan(got[1]) and np.isnan(got[4]) and np.isnan(got[5])
    # window 1 reads single pixels; the map may have another resolution than the image.
    assert np.isnan(lookup_depth(depth, np.array([[12.0, 12.0]]), window=1)[0])
    half = depth[::2, ::2]
    np.testing.assert_allclose(lookup_depth(half, np.array([[30.0, 20.0]]), 3, image_size=(60, 40)), [0.5])
    assert lookup_depth(half, np.array([[50.0, 5.0]]), 3, image_size=(60, 40))[0] == 2.0


# ------------------------------------------------------------------ the detector


def test_blank_and_noise_frames_are_missing(hand_model: Path) -> None:
    rng = np.random.default_rng(0)
    frames = [
        np.zeros((HEIGHT, WIDTH, 3), np.uint8),
        np.full((HEIGHT, WIDTH, 3), 255, np.uint8),
        rng.integers(0, 256, (HEIGHT, WIDTH, 3), dtype=np.uint8),
        rng.integers(0, 256, (240, 320), dtype=np.uint8),  # grayscale
        rng.random((100, 80, 4)).astype(np.float32),  # float RGBA
        np.zeros((2, 2, 3), np.uint8),
        np.zeros((1, 1, 3), np.uint8),
        np.zeros((0, 0, 3), np.uint8),
        np.zeros((5, 5, 7), np.uint8),
        None,
    ]
    with HandDetector(hand_model, hand="any") as detector:
        for i, rgb in enumerate(frames):
            out = detector.detect(CameraFrame(timestamp=0.04 * i, rgb=rgb, index=i))
            assert not out.valid and out.score == 0.0 and out.index == i and out.timestamp == 0.04 * i
            assert np.isnan(out.world).all() and out.world.shape == (21, 3)
        assert detector.stats == {"frames": len(frames), "detected": 0, "other_hand": 0}
    with pytest.raises(RuntimeError, match="closed"):
        detector.detect(CameraFrame(1.0, frames[0]))
    with pytest.raises(ValueError, match="hand"):
        HandDetector(hand_model, hand="right")  # type: ignore[arg-type]


def test_timestamps_are_made_strictly_increasing(hand_model: Path) -> None:
    blank = np.zeros((48, 64, 3), np.uint8)
    with HandDetector(hand_model) as detector:
        stamps = [0.0, 0.0, 0.0004, 0.5, 0.2, float("nan"), 0.5001]
        for t in stamps:
            assert detector.detect(CameraFrame(t, blank)).timestamp is t  # reported as given
        # MediaPipe saw 0, 1, 2, 500, 501, 502 (NaN), 503 ms: strictly increasing, or it would have raised.
        assert detector._last_ms == 503
    with HandDetector(hand_model) as detector:
        detector.detect(CameraFrame(10.0, blank))
        detector.reset()  # a new stream may restart its clock
        detector.detect(CameraFrame(0.0, blank))
        assert detector._last_ms == 0 and detector.stats["frames"] == 1


def test_detects_a_drawn_hand(hand_model: Path) -> None:
    truth = open_hand_landmarks()
    rgb, _ = draw_open_hand(truth)
    k = np.array([[550.0, 0, 319.5], [0, 550.0, 239.5], [0, 0, 1]])
    with HandDetector(hand_model, hand="any") as detector:
        out = detector.detect(CameraFrame(0.0, rgb, intrinsics=k, index=3))
    assert out.valid and out.handedness in ("Left", "Right") and out.score > 0.7
    assert out.index == 3 and out.image_size == (WIDTH, HEIGHT) and out.depth is None
    assert out.intrinsics is k
    error = _pixel_error(out.image, truth)
    assert np.median(error) < 15.0 and error.max() < 40.0, error.round(1)
    # Metric world landmarks: a hand-sized hand (wrist to middle knuckle 5-12 cm), fingers up (-y).
    assert 0.05 < np.linalg.norm(out.world[9] - out.world[0]) < 0.12
    assert out.world[12, 1] < out.world[0, 1]
    assert np.all(np.isfinite(out.image)) and abs(out.image[0, 2]) < 1.0  # z is wrist-relative


def _thread_ids() -> set[int]:
    return {int(t) for t in os.listdir("/proc/self/task")}


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity") or len(os.sched_getaffinity(0)) < 2,
                    reason="needs Linux and two CPUs")
def test_mediapipe_runs_on_one_cpu(hand_model: Path) -> None:
    allowed = os.sched_getaffinity(0)
    rgb, _ = draw_open_hand(open_hand_landmarks())
    before = _thread_ids()
    with HandDetector(hand_model, hand="any") as detector:
        assert detector.detect(CameraFrame(0.0, rgb)).valid
        started = _thread_ids() - before  # MediaPipe's workers
        assert started and detector.cpu == min(allowed)
        for tid in started:
            assert os.sched_getaffinity(tid) == {detector.cpu}
        assert os.sched_getaffinity(0) == allowed  # the caller is back where it was
    before = _thread_ids()
    with HandDetector(hand_model, hand="any", one_cpu=False) as detector:
        assert detector.cpu is None and detector.detect(CameraFrame(0.0, rgb)).valid
        assert all(os.sched_getaffinity(tid) == allowed for tid in _thread_ids() - before)


def test_handedness_follows_mirroring(hand_model: Path) -> None:
    truth = open_hand_landmarks()
    rgb, _ = draw_open_hand(truth)
    flipped = np.ascontiguousarray(rgb[:, ::-1])
    results = {}
    for name, image, mirrored in (("camera", rgb, False), ("flipped", flipped, False), ("unflipped", flipped, True)):
        with HandDetector(hand_model, hand="any", mirrored=mirrored) as detector:
            results[name] = detector.detect(CameraFrame(0.0, image))
    assert all(r.valid for r in results.values())
    assert {results["camera"].handedness, results["flipped"].handedness} == {"Left", "Right"}
    # mirrored=True undoes the flip: same label, landmarks in the un-mirrored image.
    assert results["unflipped"].handedness == results["camera"].handedness
    assert np.median(_pixel_error(results["unflipped"].image, truth)) < 15.0
    flipped_truth = truth.copy()
    flipped_truth[:, 0] = WIDTH - 1 - truth[:, 0]
    assert np.median(_pixel_error(results["flipped"].image, flipped_truth)) < 15.0


def test_hand_choice_and_label_swap(hand_model: Path) -> None:
    rgb, _ = draw_open_hand(open_hand_landmarks())
    with HandDetector(hand_model, hand="any") as detector:
        label = detector.detect(CameraFrame(0.0, rgb)).handedness
    other = {"Left": "Right", "Right": "Left"}[label]
    with HandDetector(hand_model, hand=other) as detector:  # type: ignore[arg-type]
        assert not detector.detect(CameraFrame(0.0, rgb)).valid
        assert detector.stats == {"frames": 1, "detected": 0, "other_hand": 1}
    with HandDetector(hand_model, hand=other, swap_handedness=True) as detector:  # type: ignore[arg-type]
        out = detector.detect(CameraFrame(0.0, rgb))
        assert out.valid and out.handedness == other


def test_detection_fills_depth_at_landmarks(hand_model: Path) -> None:
    truth = open_hand_landmarks()
    rgb, mask = draw_open_hand(truth)
    rng = np.random.default_rng(3)
    depth = np.where(mask, 0.5, 1.5).astype(np.float32) + rng.normal(0, 0.002, mask.shape).astype(np.float32)
    depth[rng.random(mask.shape) < 0.2] = 0.0  # 20% holes, as a real sensor has
    with HandDetector(hand_model, hand="any") as detector:
        out = detector.detect(CameraFrame(0.0, rgb, depth=depth))
    assert out.valid and out.depth is not None and out.depth.shape == (21,)
    assert np.all(np.isfinite(out.depth))
    on_hand = np.abs(out.depth - 0.5) < 0.02
    assert on_hand.sum() >= 16, out.depth.round(3)  # tips sit on the outline; the rest on the hand


def test_detect_video(tmp_path: Path, hand_model: Path) -> None:
    video = _hand_video(tmp_path / "hand.avi", n=6)
    frames = detect_video(video, hand_model, hand="any")
    assert len(frames) == 6 and [f.index for f in frames] == list(range(6))
    np.testing.assert_allclose([f.timestamp for f in frames], np.arange(6) / 25.0)
    assert sum(f.valid for f in frames) >= 5


# ------------------------------------------------------------------ manyhands detect


def _run_cli(args: list[str]) -> tuple[int, dict]:
    out = io.StringIO()
    with redirect_stdout(out):
        code = main(args)
    return code, json.loads(out.getvalue())


def test_cli_detect(tmp_path: Path, hand_model: Path) -> None:
    video = _hand_video(tmp_path / "hand.avi", n=8)
    out = tmp_path / "hand_landmarks.h5"
    code, summary = _run_cli(["detect", str(video), "--out", str(out), "--json", "--hand-model", str(hand_model),
                              "--hand", "any"])
    assert code == 0
    assert summary["frames"] == 8 and summary["detected"] >= 6
    assert summary["detection_rate"] == pytest.approx(summary["detected"] / 8, abs=1e-4)
    assert summary["fps"] == 25.0 and summary["out"] == str(out)
    assert len(summary["shape"]["betas"]) == N_SHAPE and summary["shape"]["frames_used"] >= 1
    stream = read_landmark_stream(out)
    assert len(stream) == 8 and stream.fps == 25.0 and stream.source == f"video:{video}"
    assert int(stream.arrays["valid"].sum()) == summary["detected"]
    assert stream.extra["hand"] == "any"

    # Asking for the hand the drawing is not labelled: nothing kept, and the summary says why.
    with open_stream(out) as frames:
        label = next(f.handedness for f in frames if f.valid)
    other = {"Left": "Right", "Right": "Left"}[label]
    code, summary = _run_cli(["detect", str(video), "--out", str(out), "--json", "--hand-model", str(hand_model),
                              "--hand", other])
    assert code == 0 and summary["detected"] == 0 and summary["other_hand_frames"] >= 6
    assert summary["shape"] is None and "--swap-handedness" in summary["warning"]


def test_cli_detect_without_a_hand(tmp_path: Path, hand_model: Path) -> None:
    rng = np.random.default_rng(0)
    video = _write_video(tmp_path / "noise.avi", [rng.integers(0, 256, (HEIGHT, WIDTH, 3), np.uint8)
                                                  for _ in range(3)])
    code, summary = _run_cli(["detect", str(video), "--out", str(tmp_path / "n.h5"), "--json",
                              "--hand-model", str(hand_model)])
    assert code == 0 and summary["frames"] == 3 and summary["detected"] == 0
    assert summary["detection_rate"] == 0.0 and summary["shape"] is None
    assert len(read_landmark_stream(tmp_path / "n.h5")) == 3
