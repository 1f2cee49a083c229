"""``manyhands demo``: the whole pipeline on the embedded default, headless, no camera, no download.

1. a seeded synthetic operator calibrates and collects Relocate (tomato soup can)
   demos with the customized hand built from their shape, through the same
   teleop pipeline a camera feeds (operator-view video of the first demo);
2. the demos are translated to Allegro, SVH and Adroit (retargeting, low-pass
   filter, inverse dynamics) and replay-checked; Minari datasets are written;
3. DAPG on Adroit, long enough to end with a policy that solves the task
   (``--rl-baseline``: and TRPO, the paper's RL baseline, at the same budget);
4. evaluation of both, a video of the learned policy;
5. a report folder: tables, curves, videos, summary.json.

Each stage calls the same command a user would (``manyhands operator``,
``translate``, ``train``, ``eval``, ``report``), so the demo is also their
integration test. ``--quick`` shrinks every budget to finish in a few minutes.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class DemoBudget:
    """How much work each stage does."""

    demos: int
    iterations: int
    trajectories: int
    eval_episodes: int
    video_steps: int  # steps of the learned policy's video
    rl_baseline: bool  # also train TRPO at the same budget (doubles the learning time)
    successes: bool = False  # demos counts successful episodes (else episodes)


# The full budget (docs/learning/README.md#the-demo): the paper's 50 demos, and DAPG with 20
# trajectories per update (two groups of 10 envs, one per worker). Per env step it learned faster
# than with mjrl's 200 (more updates for the same samples), which is what brings a working policy
# within the demo's 30 minutes on 2 cores. TRPO at the same budget would double the time, so it is a
# flag (--rl-baseline); Table II (docs/learning) has the comparison.
FULL = DemoBudget(demos=50, iterations=800, trajectories=20, eval_episodes=50, video_steps=250,
                  rl_baseline=False, successes=True)
QUICK = DemoBudget(demos=3, iterations=1, trajectories=4, eval_episodes=2, video_steps=60, rl_baseline=True)
TRANSLATE_HANDS = ("allegro", "svh", "adroit")
LEARN_HAND = "adroit"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``demo`` command."""
    p = subparsers.add_parser("demo", help="run the whole pipeline on the embedded default, headless")
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic operator and of training")
    p.add_argument("--quick", action="store_true", help="smallest budgets (a few minutes)")
    p.add_argument("--rl-baseline", action=argparse.BooleanOptionalAction, default=None,
                   help="also train TRPO (the RL baseline) at DAPG's budget (default: with --quick only)")
    p.set_defaults(func=run_demo)


def _call(argv: list[str]) -> dict:
    """Run one manyhands command and return the JSON it printed."""
    from manyhands.cli.main import main

    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = main(argv)
    if code != 0:
        raise RuntimeError(f"`manyhands {' '.join(argv)}` failed with exit code {code}")
    text = buffer.getvalue()
    start = text.find("{")
    return json.loads(text[start:]) if start >= 0 else {}


def _stage(summary: dict, name: str, started: float, **values) -> None:
    summary["stages"][name] = {**values, "seconds": round(time.perf_counter() - started, 1)}
    print(f"[demo] {name}: done in {summary['stages'][name]['seconds']} s", flush=True)


def run_demo(args: argparse.Namespace) -> int:
    """Run every stage of the demo and write ``summary.json`` into ``args.out``."""
    import imageio.v3 as iio

    from manyhands.hand.shape import HandShape
    from manyhands.robots.customized import build_customized_hand
    from manyhands.robots.render import render_hand

    budget = QUICK if args.quick else FULL
    if args.rl_baseline is not None:
        budget = dataclasses.replace(budget, rl_baseline=args.rl_baseline)
    out: Path = args.out.resolve()
    report_dir = out / "report"
    report_dir.mkdir(parents=True, exist_ok=True)
    os.environ["MINARI_DATASETS_PATH"] = str(out / "translated" / "minari")
    summary: dict = {"seed": args.seed, "quick": args.quick, "budget": budget.__dict__, "stages": {}}
    start = time.perf_counter()

    # 0. The operator's own robot hand.
    t = time.perf_counter()
    shape = HandShape.random(args.seed)
    iio.imwrite(report_dir / "customized_hand.png", render_hand(build_customized_hand(shape)))
    _stage(summary, "customized_hand", t, hand_length_mm=round(1000 * shape.rest_skeleton().hand_length, 1))

    # 1. Demonstrations through the teleop pipeline.
    t = time.perf_counter()
    demos = out / "demos"
    collected = _call(["operator", "--task", "relocate", "--object", "tomato_soup_can",
                       "--successes" if budget.successes else "--episodes", str(budget.demos), "--seed", str(args.seed), "--out", str(demos), "--video", "--json"])
    _stage(summary, "teleop_demos", t, episodes=collected["episodes"], successes=collected["successes"],
           success_rate=collected["success_rate"], demos_per_hour=collected["demos_per_hour"],
           video=str(demos / collected["files"]["video"]))

    # 2. Translation to three hands with the replay check.
    t = time.perf_counter()
    translated = _call(["translate", str(demos), "--hands", ",".join(TRANSLATE_HANDS),
                        "--out", str(out / "translated"), "--json"])
    hands = {h: {k: row.get(k) for k in ("demos", "replay_success_rate", "mean_keypoint_error_mm")}
             for h, row in translated.get("hands", {}).items()}
    _stage(summary, "translation", t, hands=hands)

    # 3. DAPG (and, with the RL baseline, TRPO at the same budget) on one hand.
    runs = {}
    dataset = f"manyhands/relocate-tomato_soup_can-{LEARN_HAND}-v0"
    for algo in ("dapg", "trpo") if budget.rl_baseline else ("dapg",):
        t = time.perf_counter()
        run_dir = out / "runs" / f"{algo}_{LEARN_HAND}_relocate_tomato_soup_can_seed{args.seed}"
        argv = ["train", "--algo", algo, "--env", "manyhands/Relocate-v0", "--object", "tomato_soup_can",
                "--hand", LEARN_HAND, "--seed", str(args.seed), "--iterations", str(budget.iterations),
                "--trajectories-per-iter", str(budget.trajectories), "--out", str(run_dir)]
        if args.quick:
            argv.append("--quiet")  # the full run shows its progress bar (on stderr): it takes most of the demo
        if algo == "dapg":
            if hands.get(LEARN_HAND, {}).get("demos", 0) == 0:
                print(f"[demo] no replay-checked {LEARN_HAND} demos: skipping DAPG", flush=True)
                continue
            argv += ["--demos", dataset]
        _call(argv)
        evaluation = _call(["eval", str(run_dir), "--episodes", str(budget.eval_episodes), "--json"])
        runs[algo] = str(run_dir)
        _stage(summary, f"train_{algo}", t, run=str(run_dir), success_rate=evaluation["success_rate"],
               mean_return=evaluation["mean_return"])

    # 4. Report: curves, the success table, a video of the learned policy.
    t = time.perf_counter()
    if runs:
        _call(["report", *runs.values(), "--out", str(report_dir)])
        best = runs.get("dapg", next(iter(runs.values())))
        _policy_video(Path(best), report_dir / "policy.mp4", seed=args.seed, steps=budget.video_steps)
    # This run's video (a file name in the demos folder; an earlier run's keeps its own name).
    shutil.copy(demos / collected["files"]["video"], report_dir / "operator_view.mp4")
    _stage(summary, "report", t, folder=str(report_dir))

    summary["seconds"] = round(time.perf_counter() - start, 1)
    (report_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps(summary, indent=2))
    return 0


def _policy_video(run_dir: Path, path: Path, seed: int = 0, steps: int = 250) -> None:
    """One episode of the run's policy (mean action), rendered from the operator camera."""
    import gymnasium as gym
    import imageio.v2 as imageio
    import numpy as np
    import torch

    import manyhands  # noqa: F401
    from manyhands.learn.runner import load_policy

    config, policy = load_policy(run_dir)
    env = gym.make(config.env.env_id, **config.env.kwargs, render_mode="rgb_array")
    obs, _ = env.reset(seed=10_000 + seed)
    with imageio.get_writer(str(path), fps=env.metadata.get("render_fps", 40), macro_block_size=1) as writer:
        for _ in range(steps):
            with torch.no_grad():
                action = policy.mean(torch.as_tensor(np.asarray(obs, dtype=np.float32))[None])[0].numpy()
            obs, _, terminated, truncated, _ = env.step(np.clip(action, -1.0, 1.0))
            writer.append_data(env.render())
            if terminated or truncated:
                break
    env.close()
