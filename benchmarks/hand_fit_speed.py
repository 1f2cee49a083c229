"""Speed of :func:`manyhands.hand.fit_pose`: ms per frame, single-frame calls and batched.

Run: ``python benchmarks/hand_fit_speed.py [--frames 1000] [--noise 0.003]``; prints JSON.
The data is a smooth synthetic motion (random shape, wrist turning and moving) with
Gaussian landmark noise, as a live camera stream would give.
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import numpy as np

from manyhands.hand import HandShape, fit_pose, forward_kinematics, random_pose_sequence
from manyhands.hand.limits import wrist_motion


def _stats(seconds: np.ndarray) -> dict:
    ms = 1e3 * np.asarray(seconds)
    return {"median_ms": round(float(np.median(ms)), 4), "p95_ms": round(float(np.percentile(ms, 95)), 4)}


def main() -> None:
    """Time single-frame (cold and warm-started) and batched fits; print JSON."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1000)
    parser.add_argument("--noise", type=float, default=0.003, help="landmark noise per axis, metres")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()

    rng = np.random.default_rng(args.seed)
    skeleton = HandShape.random(rng).rest_skeleton()
    pose = random_pose_sequence(rng, args.frames, n_keys=max(2, args.frames // 100), scale=0.8)
    wrist_pos, wrist_rot = wrist_motion(args.frames)
    keypoints = forward_kinematics(skeleton, pose, wrist_pos, wrist_rot)
    keypoints = keypoints + rng.normal(0.0, args.noise, keypoints.shape)
    fit_pose(keypoints[:10], skeleton)  # warm up caches

    cold, warm, errors = [], [], []
    previous = None
    for frame in keypoints:
        t0 = time.perf_counter()
        fit_pose(frame, skeleton)
        t1 = time.perf_counter()
        result = fit_pose(frame, skeleton, init=previous)
        t2 = time.perf_counter()
        previous = result.pose
        cold.append(t1 - t0)
        warm.append(t2 - t1)
        errors.append(result.residual_mean)
    t0 = time.perf_counter()
    batched = fit_pose(keypoints, skeleton)
    batched_s = time.perf_counter() - t0

    report = {
        "frames": args.frames,
        "noise_m": args.noise,
        "single_frame_cold": _stats(np.array(cold)),
        "single_frame_warm_start": _stats(np.array(warm)),
        "batched_ms_per_frame": round(1e3 * batched_s / args.frames, 4),
        "residual_mean_mm": round(1e3 * float(np.mean(batched.residual_mean)), 3),
        "warm_residual_mean_mm": round(1e3 * float(np.mean(errors)), 3),
        "python": platform.python_version(),
        "numpy": np.__version__,
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
