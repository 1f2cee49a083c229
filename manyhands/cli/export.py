"""``manyhands export lerobot``: translated demos of one hand as a LeRobotDataset (format v3.0).

It fails (one line, exit 2) when it would write nothing: a folder that is not a
translation's output, an unknown hand, no episodes for the hand, an ``--out`` that
exists and is not empty, a bad ``--fps`` or an unknown camera. The dataset is moved
into ``--out`` whole, or not at all.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from manyhands.errors import UserError


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``export`` command group."""
    p = subparsers.add_parser("export", help="write demos in another project's dataset format")
    sub = p.add_subparsers(dest="export_format", required=True)
    q = sub.add_parser("lerobot", help="translated demos of one hand as a LeRobotDataset v3.0 (parquet + AV1 videos)")
    q.add_argument("translated_dir", type=Path, help="the --out folder of manyhands translate")
    q.add_argument("--hand", required=True, help="the translated hand to export (e.g. allegro)")
    q.add_argument("--out", type=Path, required=True, help="a new (or empty) folder for the dataset")
    q.add_argument("--cameras", default="front",
                   help="comma-separated cameras: front (= operator), wrist, or the scene's operator, side, top; "
                        "'none' for no videos (default: front)")
    q.add_argument("--fps", default=None,
                   help="frames per second: a whole divisor of the demos' control rate (default: that rate)")
    q.add_argument("--width", default="256", help="video width, px (default 256)")
    q.add_argument("--height", default="256", help="video height, px (default 256)")
    q.add_argument("--dataset", help="export only this Minari dataset id of the folder (needed when the hand "
                                     "has datasets of several tasks)")
    q.add_argument("--json", action="store_true", help="print the summary as JSON")
    q.set_defaults(func=_export_lerobot)


def _whole(flag: str, text: str | None) -> int | None:
    """A whole-number flag value, or one line saying what it must be."""
    if text is None:
        return None
    try:
        return int(text)
    except ValueError:
        raise UserError(f"{flag} must be a whole number, got {text!r}") from None


def _export_lerobot(args: argparse.Namespace) -> int:
    from manyhands.data.lerobot_export import ExportOptions, export_lerobot

    cameras = [c.strip() for c in args.cameras.split(",") if c.strip()]
    if cameras == ["none"]:
        cameras = []
    elif not cameras:
        raise UserError("--cameras names no camera (give 'none' for a dataset without videos)")
    options = ExportOptions(hand=args.hand.strip(), cameras=tuple(cameras), fps=_whole("--fps", args.fps),
                            width=_whole("--width", args.width), height=_whole("--height", args.height),
                            dataset=args.dataset)
    progress = None
    if not args.json and sys.stderr.isatty():
        def progress(done: int, total: int) -> None:
            print(f"\rexport: episode {done}/{total}", end="" if done < total else "\n", file=sys.stderr)

    report = export_lerobot(args.translated_dir, args.out, options, progress)
    summary = report.to_dict()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    print(f"{report.episodes} episodes, {report.frames} frames at {report.fps} fps, "
          f"cameras: {', '.join(k.rsplit('.', 1)[-1] + '=' + v for k, v in report.cameras.items()) or 'none'}")
    print(f"{report.bytes / 2**20:.1f} MiB ({summary['bytes_per_episode'] / 2**20:.2f} MiB per episode), "
          f"{report.seconds:.1f} s ({summary['seconds_per_episode']:.1f} s per episode)")
    print(f"dataset: {report.out} (LeRobotDataset(repo_id, root={str(report.out)!r}))")
    return 0
