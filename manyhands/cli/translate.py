"""``manyhands translate``: turn a folder of customized-hand episodes into Minari datasets for other hands.

It fails (one line, exit 2) when it translated nothing: an empty folder, one with
only unfinished or unreadable files, or one where every job failed. The report is
written whole (``atomic_output``) and the datasets each whole, or not at all.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from manyhands.errors import UserError
from manyhands.files import atomic_output, removed_if_left_empty


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``translate`` command."""
    p = subparsers.add_parser(
        "translate",
        help="retarget recorded demos to other hands, compute actions and torques, replay-check, write Minari datasets",
    )
    p.add_argument("demo_dir", type=Path, help="folder of episode files (manyhands operator / teleop --out)")
    p.add_argument("--hands", default="allegro,svh,adroit", help="comma-separated hand names")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder: report.json, and the datasets under OUT/minari (MINARI_DATASETS_PATH)")
    p.add_argument("--workers", type=int, default=2, help="processes (default 2)")
    p.add_argument("--keep-failed", action="store_true", help="also keep demos whose replay check failed")
    p.add_argument("--include-failed-sources", action="store_true",
                   help="also translate episodes the operator did not solve")
    p.add_argument("--finger-pose", choices=("target", "state"), default="target",
                   help="customized-hand fingers at their PD targets (default) or simulated joints")
    p.add_argument("--cutoff-hz", type=float, default=5.0, help="low-pass cutoff of the joint trajectories (0: off)")
    p.add_argument("--no-feedforward", action="store_true",
                   help="PD targets = next pose, without the inverse-dynamics force")
    p.add_argument("--retarget-config", type=Path, action="append", default=[], metavar="YAML",
                   help="a RetargetConfig YAML for the hand it names (repeatable); replaces that hand's "
                        "defaults, the per-task ones included")
    p.add_argument("--replay-hold", type=float, default=None, metavar="SECONDS",
                   help="after a demo's last action the replay check keeps the hand at its last targets this "
                        "long and judges success then, for every task (default: per task, Flip mug 1 s, "
                        "others 0: judged at the last action)")
    p.add_argument("--no-datasets", action="store_true", help="report only, write no datasets")
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=_translate)


def _translate(args: argparse.Namespace) -> int:
    from manyhands.retarget.actions import ActionConfig
    from manyhands.retarget.config import RetargetConfig
    from manyhands.retarget.translate import (
        TranslateConfig,
        default_retarget_configs,
        default_task_retarget_configs,
        translate_folder,
    )
    from manyhands.robots.registry import list_hands

    if args.demo_dir.is_file():
        raise UserError(f"{args.demo_dir} is a file; give the folder of episode files")
    if not args.demo_dir.is_dir():
        raise FileNotFoundError(f"{args.demo_dir} is not a folder")
    hands = [h.strip() for h in args.hands.split(",") if h.strip()]
    unknown = [h for h in hands if h not in list_hands()]
    if not hands or unknown:
        raise UserError(f"unknown hand(s) {unknown or hands}; registered: {', '.join(list_hands())}")
    retarget = default_retarget_configs()
    task_retarget = default_task_retarget_configs()
    for path in args.retarget_config:
        loaded = RetargetConfig.from_yaml(path)
        if loaded.hand not in hands:
            raise UserError(f"{path}: a config for hand {loaded.hand!r}, which --hands does not list")
        retarget[loaded.hand] = loaded
        for per_hand in task_retarget.values():  # a given config is that hand's for every task
            per_hand.pop(loaded.hand, None)
    config = TranslateConfig(
        actions=ActionConfig(cutoff_hz=args.cutoff_hz, feedforward=not args.no_feedforward),
        retarget=retarget, task_retarget=task_retarget, keep_failed=args.keep_failed, include_failed_sources=args.include_failed_sources,
        finger_pose=args.finger_pose, replay_hold=args.replay_hold,
    )
    with removed_if_left_empty(args.out):
        minari_root = None if args.no_datasets else args.out / "minari"
        report = translate_folder(args.demo_dir, hands, minari_root, config, workers=args.workers,
                                  progress=not args.json)
        if not report.demos:
            first = report.failures[0] if report.failures else None
            raise UserError(f"{args.demo_dir}: nothing was translated: all {len(report.failures)} jobs failed"
                            + (f" (first: {first.source_episode} -> {first.hand}: {first.error})" if first else ""))
        summary = report.summary(config.keep_failed)
        summary["minari_datasets_path"] = None if minari_root is None else str(minari_root.resolve())
        text = json.dumps(summary, indent=2) + "\n"
        with atomic_output(args.out / "report.json") as tmp:
            tmp.write_text(text)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        # "success" is judged after the replay hold; "at end" at the demo's last action.
        print(f"{'hand':10s} {'demos':>6s} {'success':>8s} {'at end':>7s} {'kp mean':>8s} {'kp max':>8s} "
              f"{'seconds':>8s}")
        for hand, row in summary["hands"].items():
            if not row["translated"]:
                print(f"{hand:10s} {0:6d}        -       -        -        - {row['seconds']:8.1f}")
                continue
            print(f"{hand:10s} {row['demos']:6d} {row['replay_success_rate']:8.0%} "
                  f"{row['success_at_end'] / row['translated']:7.0%} "
                  f"{row['mean_keypoint_error_mm']:6.1f}mm {row['max_keypoint_error_mm']:6.1f}mm {row['seconds']:8.1f}")
        for failure in summary["failures"]:
            print(f"failed: {failure['source_episode']} -> {failure['hand']}: {failure['error']}")
        for skipped in summary["skipped_partial"] + summary["skipped_unreadable"]:
            print(f"skipped: {skipped['path']}: {skipped['reason']}")
        if summary["datasets"]:
            print(f"datasets (MINARI_DATASETS_PATH={summary['minari_datasets_path']}):")
            for name in summary["datasets"].values():
                print(f"  {name}")
        print(f"{summary['seconds']:.1f} s; report: {args.out / 'report.json'}")
    return 0
