"""``manyhands retarget``: retarget a landmark sequence (T, 21, 3) to a robot hand's joint trajectory."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``retarget`` command."""
    p = subparsers.add_parser(
        "retarget",
        help="retarget MediaPipe world landmarks (T, 21, 3) to a robot hand's finger joints",
        description=(
            "Read LANDMARKS.npy, a (T, 21, 3) array of MediaPipe world landmarks in metres, and write "
            "Q.npy, the finger-joint trajectory (T, n) in the hand's joint order (couplings applied). "
            "World landmarks carry no wrist pose, so the wrist frame is a Kabsch fit of the palm and "
            "no root joints are written."
        ),
    )
    p.add_argument("landmarks", type=Path, help="(T, 21, 3) .npy of MediaPipe world landmarks, metres")
    p.add_argument("--hand", required=True, help="registered hand name (see `manyhands hands list`)")
    p.add_argument(
        "--mode",
        choices=("online", "offline"),
        default="offline",
        help="offline: the paper's position cost, full iterations; online: the live per-frame solver",
    )
    p.add_argument(
        "--cost",
        choices=("position", "vector", "dexpilot"),
        default=None,
        help="online cost (default position, as offline); vector and dexpilot are online only",
    )
    p.add_argument("--config", type=Path, help="a RetargetConfig YAML (its 'hand' must match --hand)")
    p.add_argument("--left", action="store_true", help="the landmarks are of a left hand (mirrored first)")
    p.add_argument("--out", type=Path, required=True, help="output .npy joint trajectory")
    p.add_argument(
        "--json",
        nargs="?",
        const="-",
        default=None,
        metavar="FILE",
        help="print a JSON summary (or write it to FILE)",
    )
    p.set_defaults(func=_retarget)


def _retarget(args: argparse.Namespace) -> int:
    import numpy as np

    from manyhands.files import atomic_output
    from manyhands.hand.fitting import mirror_left
    from manyhands.hand.landmark_array import load_landmark_array
    from manyhands.retarget.config import RetargetConfig
    from manyhands.retarget.online import OnlineRetargeter
    from manyhands.retarget.trajectory import retarget_trajectory
    from manyhands.robots.registry import build_hand

    if args.out.is_dir():
        raise UserError(f"--out {args.out} is a folder; give a .npy file name")
    if args.json not in (None, "-") and Path(args.json).is_dir():
        raise UserError(f"--json {args.json} is a folder; give a file name")
    landmarks = load_landmark_array(args.landmarks)
    hand = build_hand(args.hand)
    config = RetargetConfig.from_yaml(args.config) if args.config else RetargetConfig(hand=hand.name)
    if args.mode == "online":
        cost = args.cost or "position"
        result = OnlineRetargeter(hand, mode=cost, config=config, left=args.left).retarget_sequence(landmarks)
    else:
        if args.cost not in (None, "position"):
            raise UserError(
                "offline retargeting uses the position cost; use --mode online for vector/dexpilot"
            )
        cost = "position"
        source = mirror_left(landmarks) if args.left else landmarks
        result = retarget_trajectory(source, hand, config, include_root=False)
    if not np.all(np.isfinite(result.q)):  # the checks above should make this impossible: a solver bug
        raise RuntimeError(f"retargeting {args.landmarks} gave non-finite joint values")
    # np.save(path) would append .npy to a temporary name: write through a file object.
    with atomic_output(args.out) as tmp, open(tmp, "wb") as f:
        np.save(f, result.q)
    ms = result.frame_ms
    summary = {
        "hand": hand.name,
        "mode": args.mode,
        "cost": cost,
        "frames": int(result.q.shape[0]),
        "median_ms": float(np.median(ms)),
        "p99_ms": float(np.percentile(ms, 99)),
        "mean_keypoint_error_mm": 1e3 * result.mean_keypoint_error,
        "max_keypoint_error_mm": 1e3 * float(np.max(result.keypoint_error)),
        "mean_iterations": float(np.mean(result.iterations)),
        "scale": result.config.scale,
        "joint_names": list(result.joint_names),
        "keypoints": list(result.keypoint_names),
        "out": str(args.out),
    }
    if args.json == "-":
        json.dump(summary, sys.stdout, indent=2)
        print()
    elif args.json:
        with atomic_output(args.json) as tmp:
            tmp.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    else:
        print(
            f"{summary['frames']} frames -> {args.out}: median {summary['median_ms']:.3f} ms/frame, "
            f"mean keypoint error {summary['mean_keypoint_error_mm']:.1f} mm"
        )
    return 0
