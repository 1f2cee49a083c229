"""Translation throughput: a 50-episode x 250-step Relocate set to Allegro, SVH and Adroit on 2 processes.

The full translation of every (episode, hand): source keypoints (with the
re-simulation a stale recording needs), keypoint retargeting, low-pass filter,
inverse dynamics, actions, open-loop replay check, and the Minari datasets.
The floor from the issue: <= 120 s on 2 cores.

Episodes come from ``--demos DIR`` or are recorded once with the scripted
operator into ``--cache`` (Relocate, tomato soup can, seeds 0..N-1). Every
episode is translated, solved by the operator or not (``include_failed_sources``):
the work per episode is the same, and a set of 50 solved ones would need ~3x as
many recordings. The recording is not timed. Besides the wall time the report
gives the workers' CPU seconds over the worker count (``cpu_bound_seconds``):
on a machine others load too, that is what two free cores would take.

Usage::

    python benchmarks/translate_speed.py --json
    python benchmarks/translate_speed.py --demos /path/to/demos --hands allegro,adroit --workers 2
"""

from __future__ import annotations

import os

# Small matrices everywhere: BLAS threads would only fight the pool's processes for the cores.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

FLOOR_SECONDS = 120.0


def record_demos(out: Path, episodes: int, seed: int = 0) -> Path:
    """Record ``episodes`` scripted-operator Relocate episodes into ``out`` (kept when already there)."""
    from manyhands.data.recording import list_episodes

    if len(list_episodes(out)) >= episodes:
        return out
    import contextlib

    from manyhands.cli.main import main

    with contextlib.redirect_stdout(sys.stderr):  # keep stdout for this benchmark's own report
        rc = main(["operator", "--task", "relocate", "--object", "tomato_soup_can", "--episodes", str(episodes),
                   "--seed", str(seed), "--out", str(out), "--json"])
    if rc != 0:
        raise SystemExit(f"recording the demos failed (exit {rc})")
    return out


def main() -> int:
    """Run the benchmark; prints a summary (JSON with --json)."""
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--demos", type=Path, help="folder of episodes (default: record them into --cache)")
    parser.add_argument("--cache", type=Path, default=Path(tempfile.gettempdir()) / "manyhands_translate_bench",
                        help="where recorded episodes are kept between runs")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--hands", default="allegro,svh,adroit")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()

    from manyhands.data.recording import list_episodes
    from manyhands.retarget.translate import TranslateConfig, translate_folder

    demo_dir = args.demos or record_demos(args.cache / f"relocate_{args.episodes}", args.episodes)
    paths = list_episodes(demo_dir)[: args.episodes]
    if args.demos is not None and len(paths) < len(list_episodes(demo_dir)):
        raise SystemExit(f"{demo_dir} holds more than {args.episodes} episodes: pass a folder of exactly the set")
    hands = [h for h in args.hands.split(",") if h]
    with tempfile.TemporaryDirectory() as tmp:
        start, cpu_start = time.perf_counter(), time.process_time()
        report = translate_folder(demo_dir, hands, Path(tmp) / "minari",
                                  TranslateConfig(include_failed_sources=True), workers=args.workers,
                                  progress=not args.json)
        seconds = time.perf_counter() - start
        parent_cpu = time.process_time() - cpu_start  # the datasets, the pool's bookkeeping
    # On a shared machine the wall time counts other people's work too; the
    # workers' CPU seconds spread over the workers say what 2 free cores take.
    worker_cpu = sum(d.timings.get("cpu", 0.0) for d in report.demos)
    cpu_bound = worker_cpu / max(1, min(args.workers, os.cpu_count() or 1)) + parent_cpu
    summary = report.summary()
    steps = sum(len(d.actions) for d in report.demos)
    result = {
        "episodes": len(paths),
        "hands": hands,
        "jobs": len(paths) * len(hands),
        "translated": len(report.demos),
        "failures": len(report.failures),
        "steps_translated": steps,
        "workers": args.workers,
        "seconds": seconds,
        "worker_cpu_seconds": worker_cpu,
        "parent_cpu_seconds": parent_cpu,
        "cpu_bound_seconds": cpu_bound,
        "load_average_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "floor_seconds": FLOOR_SECONDS,
        "within_floor": seconds <= FLOOR_SECONDS,
        "per_hand": {h: {k: row.get(k) for k in ("translated", "replay_success_rate", "mean_keypoint_error_mm",
                                                  "seconds", "stage_seconds", "tracking")}
                     for h, row in summary["hands"].items()},
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
    }
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(f"{result['jobs']} translations ({steps} steps) in {seconds:.1f} s on {args.workers} workers "
              f"(floor {FLOOR_SECONDS:.0f} s: {'ok' if result['within_floor'] else 'MISSED'}); "
              f"CPU-bound {cpu_bound:.1f} s, load average {result['load_average_1min']}")
        for hand, row in result["per_hand"].items():
            print(f"  {hand}: {row['translated']} demos, replay success {row['replay_success_rate']:.0%}, "
                  f"{row['seconds']:.1f} worker-s {row['stage_seconds']}")
    return 0 if result["within_floor"] else 1


if __name__ == "__main__":
    sys.exit(main())
