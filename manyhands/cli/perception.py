"""``manyhands detect``: MediaPipe landmarks of a video, saved as a replayable landmark stream."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

# Fewer valid frames than this give no shape estimate.
MIN_SHAPE_FRAMES = 5


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``detect`` command."""
    p = subparsers.add_parser(
        "detect", help="detect the hand in a video; write its landmark stream (HDF5) and fit the hand shape"
    )
    p.add_argument("video", type=Path, help="a video file OpenCV can read")
    p.add_argument("--out", type=Path, required=True, help="landmark stream to write (.h5)")
    p.add_argument("--hand-model", type=Path, help="hand_landmarker.task (default: the cached model)")
    p.add_argument("--hand", choices=("Right", "Left", "any"), default="Right", help="which hand to keep")
    p.add_argument("--mirrored", action="store_true", help="the video is mirrored (a flipped selfie view)")
    p.add_argument("--swap-handedness", action="store_true",
                   help="swap the model's Left/Right labels (a bundle with the mirrored-selfie convention)")
    p.add_argument("--fps", type=float, help="frame rate, if the file reports none")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_detect)


def _fit_shape(world: list[np.ndarray], labels: list[str]) -> dict[str, Any] | None:
    """Shape betas fitted on the valid world landmarks (left hands mirrored), or None if too few."""
    if len(world) < MIN_SHAPE_FRAMES:
        return None
    from manyhands.hand.fitting import fit_shape, mirror_left

    keypoints = np.stack([mirror_left(w) if label == "Left" else w for w, label in zip(world, labels)])
    fit = fit_shape(keypoints)
    return {
        "betas": [round(float(b), 6) for b in fit.shape.betas],
        "frames_used": int(fit.frames_used),
        "max_bone_residual_m": round(float(fit.max_bone_residual), 6),
    }


def _detect(args: argparse.Namespace) -> int:
    import math

    from manyhands.data.landmark_stream import LandmarkStreamWriter
    from manyhands.errors import UserError

    if args.fps is not None and not (math.isfinite(args.fps) and 0 < args.fps <= 10_000):
        raise UserError(f"--fps must be a frame rate above 0 (frames per second), got {args.fps}")
    from manyhands.perception.detector import HandDetector
    from manyhands.perception.sources import VideoFileSource

    world: list[np.ndarray] = []
    labels: list[str] = []
    with VideoFileSource(args.video, fps=args.fps) as source, HandDetector(
        args.hand_model, hand=args.hand, mirrored=args.mirrored, swap_handedness=args.swap_handedness
    ) as detector:
        started = time.perf_counter()  # detection time only, not MediaPipe's start-up
        writer = LandmarkStreamWriter(
            args.out, fps=source.fps, source=f"video:{args.video}",
            extra={"hand": args.hand, "mirrored": args.mirrored, "swap_handedness": args.swap_handedness,
                   "model": str(detector.model_path)},
        )
        try:
            for frame in source:
                landmarks = detector.detect(frame)
                writer.append(landmarks)
                if landmarks.valid:
                    world.append(landmarks.world)
                    labels.append(landmarks.handedness)
        except BaseException:
            writer.discard()
            raise
        out = writer.close()
        elapsed = time.perf_counter() - started
        stats = dict(detector.stats)
        fps = source.fps
    frames = stats["frames"]
    summary: dict[str, Any] = {
        "video": str(args.video),
        "out": str(out),
        "frames": frames,
        "detected": stats["detected"],
        "detection_rate": round(stats["detected"] / frames, 4) if frames else 0.0,
        "other_hand_frames": stats["other_hand"],
        "fps": fps,
        "ms_per_frame": round(1000.0 * elapsed / frames, 2) if frames else None,
        "shape": _fit_shape(world, labels),
    }
    if stats["other_hand"] > stats["detected"]:
        summary["warning"] = (
            f"{stats['other_hand']} frames had only a hand not labelled {args.hand}: if that is the operator's "
            "hand, pass --hand any or --swap-handedness"
        )
    if args.json:
        print(json.dumps(summary))
    else:
        print(f"{frames} frames, hand detected in {stats['detected']} ({100 * summary['detection_rate']:.1f}%)"
              f" -> {out}")
        if summary["shape"] is None:
            print(f"shape: not fitted (fewer than {MIN_SHAPE_FRAMES} frames with a hand)")
        else:
            print("shape betas: " + " ".join(f"{b:+.3f}" for b in summary["shape"]["betas"]))
        if "warning" in summary:
            print(f"warning: {summary['warning']}", file=sys.stderr)
    return 0
