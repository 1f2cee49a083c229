"""``manyhands teleop | operator | replay | study``: collect, replay and summarize demonstrations.

Recording commands never replace a file in ``--out``: episodes continue the
folder's numbering, and each run writes ``run_<id>.json`` (its episodes and
files) with its calibration, video and summary under their plain names when free,
``NAME_<id>.EXT`` otherwise (see :mod:`manyhands.data.runs`).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

from manyhands.errors import UserError
from manyhands.files import atomic_output, removed_if_left_empty

TASKS = ("relocate", "flip", "door")
VIDEO_SIZE = (16, 4096)  # pixels: smaller is no picture, larger no renderer's buffer


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the teleoperation commands."""
    p = subparsers.add_parser("teleop", help="teleoperate the customized hand from a camera or stream")
    p.add_argument("--source", required=True,
                   help="webcam[:N] | video:PATH | record3d | realsense | keypoints:PATH | operator")
    _task_args(p)
    p.add_argument("--out", type=Path, required=True,
                   help="folder for the episode files (and view.mp4); episodes already there are kept")
    p.add_argument("--headless", action="store_true", help="no window: write the operator view to OUT/view.mp4")
    p.add_argument("--episodes", type=int, default=1, help="episodes to record (at least 1)")
    p.add_argument("--seed", type=int, default=0, help="first scene seed (and the scripted operator's)")
    p.add_argument("--hand-model", type=Path, help="a MediaPipe hand_landmarker.task (default: the cached one)")
    p.add_argument("--motion-scale", type=float, default=1.0)
    p.add_argument("--operator-hand", choices=("any", "Right", "Left"), default="any",
                   help="which of the operator's hands to follow (a left hand is mirrored)")
    p.set_defaults(func=_teleop)

    p = subparsers.add_parser("operator", help="the scripted operator collects demos through the teleop pipeline")
    _task_args(p)
    p.add_argument("--episodes", type=int, default=10, help="episodes to record (at least 1)")
    p.add_argument("--successes", type=int, metavar="N",
                   help="instead of --episodes: record until N episodes succeed (at most --max-episodes)")
    p.add_argument("--max-episodes", type=int, metavar="M",
                   help="with --successes: give up after M episodes (default 3 N); exit status 2 if short")
    p.add_argument("--seed", type=int, default=0, help="operator shape and first scene seed")
    p.add_argument("--out", type=Path, required=True, help="folder for the episodes; episodes already there are kept")
    p.add_argument("--video", action="store_true", help="also write the operator view of the first episode")
    p.add_argument("--no-noise", action="store_true", help="a perfect detector (no noise or dropouts)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_operator)

    p = subparsers.add_parser("replay", help="re-render a recorded episode from its simulator states")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, help="an .mp4 file; with --rerun, the folder for the default .rrd name")
    p.add_argument("--rerun", nargs="?", const="", metavar="FILE.rrd",
                   help="log the episode to a Rerun recording instead of a video (default name: the episode's, "
                        "with .rrd, beside it or under --out); pip install 'manyhands[rerun]'")
    p.add_argument("--translated", type=Path, metavar="DIR",
                   help="with --rerun: a manyhands translate --out folder; this episode's translated demos "
                        "are replayed beside it")
    p.add_argument("--camera", default="operator")
    p.add_argument("--width", type=int, default=480, help=f"pixels, {VIDEO_SIZE[0]}..{VIDEO_SIZE[1]}")
    p.add_argument("--height", type=int, default=480, help=f"pixels, {VIDEO_SIZE[0]}..{VIDEO_SIZE[1]}")
    p.set_defaults(func=_replay)

    p = subparsers.add_parser("study", help="operator-study metrics of recorded episodes")
    sub = p.add_subparsers(dest="study_command", required=True)
    q = sub.add_parser("summarize", help="stage success, completion times and demos per hour of a folder")
    q.add_argument("dir", type=Path)
    q.add_argument("--overhead", type=float, default=0.0, help="seconds (>= 0) of reset/setup per episode")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_summarize)


def _task_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", choices=TASKS, required=True)
    p.add_argument("--object", help="relocate: tomato_soup_can | potted_meat_can | mustard_bottle, "
                                    "or an object of `manyhands objects list`")
    p.add_argument("--ycb-root", type=Path,
                   help="relocate, flip: real meshes from this copy of the YCB object set "
                        "(default $MANYHANDS_YCB_ROOT; without either, the primitive shapes)")
    p.add_argument("--hand", default="customized",
                   help="customized (the operator's own hand, no retargeting) or a specified hand "
                        "(allegro, svh, adroit, ...: online retargeting, the paper's baseline)")


def _make_env(task: str, object_name: str | None, shape, render: bool, hand: str = "customized",
              ycb_root: Path | None = None):
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the envs)
    from manyhands.sim.objects import OBJECTS
    from manyhands.sim.ycb import ycb_root_option
    from manyhands.teleop.tasks import env_id_and_kwargs

    env_id, kwargs = env_id_and_kwargs(task, object_name)
    has_ycb_mesh = task == "flip" or (task == "relocate" and bool(getattr(OBJECTS.get(kwargs["object"]), "ycb_id", "")))
    ycb_root = ycb_root_option(ycb_root, applies=has_ycb_mesh)
    if ycb_root is not None:
        if task == "door":
            raise UserError("--ycb-root applies to the relocate and flip tasks, not door")
        kwargs["ycb_root"] = str(ycb_root.resolve())  # recorded with the episodes, so translate finds it
    hand_kwargs = {"shape": shape} if hand == "customized" else {}
    env = gym.make(env_id, hand=hand, hand_kwargs=hand_kwargs, **kwargs,
                   render_mode="rgb_array" if render else None)
    kwargs = {**kwargs, "hand": hand}
    return env, env_id, kwargs


def _calibrated_session(args: argparse.Namespace, source, run, detector=None, sink=None, config=None,
                        render=True):
    """Calibrate, then a session in a scene holding the robot hand built from the calibrated shape.

    The scene needs a hand before anyone is calibrated, so calibration runs in a
    scene built for the average hand; the customized hand of the episodes is
    then built from the shape the calibration measured (the paper's "on the fly").
    """
    from manyhands.hand.shape import HandShape
    from manyhands.teleop.session import TeleopSession

    env, env_id, kwargs = _make_env(args.task, args.object, HandShape(), render=render, hand=args.hand,
                                    ycb_root=args.ycb_root)
    probe = TeleopSession(env, source, detector=detector, sink=sink, config=config, env_id=env_id, env_kwargs=kwargs)
    calibration = probe.calibrate()
    env.close()
    env, env_id, kwargs = _make_env(args.task, args.object, calibration.shape, render=render, hand=args.hand,
                                    ycb_root=args.ycb_root)
    session = TeleopSession(env, source, detector=detector, out_dir=args.out, sink=sink, config=config,
                            calibration=calibration, env_id=env_id, env_kwargs=kwargs, run=run)
    run.write_file("calibration", "calibration.json", calibration.save)
    return session


def _check_episodes(episodes: int) -> None:
    if episodes < 1:
        raise UserError(f"--episodes must be at least 1, got {episodes}")


@contextlib.contextmanager
def _episode_bar(k: int, n: int, seed: int, enabled: bool) -> Iterator[Callable[[int, int], None]]:
    """A progress bar (stderr) over one episode's control steps; yields the session's ``on_frame``."""
    from tqdm import tqdm

    with tqdm(desc=f"episode {k + 1}/{n} seed {seed}", unit="step", file=sys.stderr,
              disable=None if enabled else True) as bar:

        def on_frame(steps: int, horizon: int) -> None:
            bar.total = horizon
            bar.update(steps - bar.n)

        yield on_frame


def episode_budget(episodes: int, successes: int | None, max_episodes: int | None) -> tuple[int, int | None]:
    """The most episodes an operator run records and the successes it stops at (None: record them all)."""
    if successes is None:
        if max_episodes is not None:
            raise UserError("--max-episodes goes with --successes")
        _check_episodes(episodes)
        return episodes, None
    if successes < 1:
        raise UserError(f"--successes must be at least 1, got {successes}")
    cap = 3 * successes if max_episodes is None else max_episodes
    if cap < successes:
        raise UserError(f"--max-episodes ({cap}) must be at least --successes ({successes})")
    return cap, successes


def _operator(args: argparse.Namespace) -> int:
    args.episode_cap, args.stop_at = episode_budget(args.episodes, args.successes, args.max_episodes)
    with removed_if_left_empty(args.out):
        return _record_operator(args)


def _record_operator(args: argparse.Namespace) -> int:
    from manyhands.data.recording import list_episodes
    from manyhands.data.runs import RunRecord
    from manyhands.hand.shape import HandShape
    from manyhands.perception.synthetic import DetectorNoise
    from manyhands.teleop.operator import OperatorConfig, ScriptedOperator
    from manyhands.teleop.study import summarize
    from manyhands.teleop.view import VideoSink

    before = [p.name for p in list_episodes(args.out)]
    run = RunRecord(args.out, command="operator")
    shape = HandShape.random(args.seed)  # the synthetic operator's own hand
    config = OperatorConfig(noise=DetectorNoise.none() if args.no_noise else DetectorNoise())
    operator = ScriptedOperator(args.task, shape, seed=args.seed, config=config)
    sink = None
    if args.video:
        video = run.per_run_path("operator_view.mp4")
        sink = VideoSink(video)
        run.add_file("video", video)
    start = time.perf_counter()
    session = _calibrated_session(args, operator, run, sink=sink, render=args.video)
    cap, stop_at = args.episode_cap, args.stop_at
    successes = 0
    for k in range(cap):
        with _episode_bar(k, cap, args.seed + k, enabled=not args.json) as on_frame:
            successes += bool(session.run_episode(seed=args.seed + k, on_frame=on_frame).success)
        if k == 0 and sink is not None:
            sink.close()
            session.sink = None
        if stop_at is not None and successes >= stop_at:
            break
    wall = time.perf_counter() - start
    session.close()
    summary = summarize(args.out, run=run.run_id)
    summary.update({
        "task": args.task, "env_id": session.env_id, "env_kwargs": session.env_kwargs, "hand": args.hand,
        "wall_seconds": wall,
        "latency": session.timer.summary(),
        "calibration_seconds": session.calibration.frames / operator.fps,
        "calibrated_hand_length_mm": 1000 * session.calibration.shape.rest_skeleton().hand_length,
        "operator_hand_length_mm": 1000 * shape.rest_skeleton().hand_length,
        "run_file": str(run.path),
        "files": dict(run.files),
    })
    summary["episodes_before"] = before  # in the folder when the run began: kept, not counted here
    summary["successes_wanted"] = stop_at
    summary["episode_cap"] = cap if stop_at is not None else None
    short = stop_at is not None and successes < stop_at
    summary.pop("per_episode")
    text = json.dumps(summary, indent=2)
    summary_path = run.write_file("summary", "summary.json", lambda tmp: tmp.write_text(text))
    if args.json:
        print(json.dumps({**summary, "files": dict(run.files)}, indent=2))
    else:
        print(f"{summary['successes']}/{summary['episodes']} successful ({100 * summary['success_rate']:.0f} %), "
              f"{summary['demos_per_hour']:.0f} demos per hour of operator time")
        if summary["episodes_before"]:
            print(f"({len(summary['episodes_before'])} earlier episodes in {args.out} kept, not counted)")
        for skipped in summary["skipped"]:
            print(f"skipped: {skipped['path']}: {skipped['reason']}")
        print(f"run {run.run_id}: {run.path}, summary {summary_path}")
    if short:
        print(f"error: only {successes} of the {stop_at} successful episodes wanted in {cap} episodes "
              f"(the cap); raise --max-episodes or check the task", file=sys.stderr)
        return 2
    return 0


def _teleop(args: argparse.Namespace) -> int:
    _check_episodes(args.episodes)
    with removed_if_left_empty(args.out):
        return _record_teleop(args)


def _record_teleop(args: argparse.Namespace) -> int:
    from manyhands.data.recording import list_episodes
    from manyhands.data.runs import RunRecord
    from manyhands.hand.shape import HandShape
    from manyhands.perception.sources import open_source
    from manyhands.teleop.session import SessionConfig
    from manyhands.teleop.view import OperatorWindow, VideoSink

    before = [p.name for p in list_episodes(args.out)]
    run = RunRecord(args.out, command="teleop")
    if args.source == "operator":
        from manyhands.teleop.operator import ScriptedOperator

        source = ScriptedOperator(args.task, HandShape.random(args.seed), seed=args.seed)
        detector = None
    else:
        from manyhands.perception.detector import make_detector
        from manyhands.perception.hand_model_file import resolve_hand_model

        source = open_source(args.source)
        detector = None if source.kind == "landmarks" else make_detector(resolve_hand_model(args.hand_model),
                                                                         args.operator_hand)
    if args.headless:
        video = run.per_run_path("view.mp4")
        sink = VideoSink(video)
        run.add_file("video", video)
    else:
        sink = OperatorWindow()
    config = SessionConfig(auto_start=args.headless, motion_scale=args.motion_scale)
    session = _calibrated_session(args, source, run, detector, sink, config)
    results = []
    for k in range(args.episodes):
        if not args.headless and session.wait_for_start() == "quit":
            break
        results.append(session.run_episode(seed=args.seed + k).to_dict())
    session.close()
    print(json.dumps({"run": run.run_id, "run_file": str(run.path), "files": dict(run.files),
                      "episodes": len(results), "successes": sum(r["success"] for r in results),
                      "episodes_this_run": [Path(r["path"]).name for r in results if r["path"]],
                      "episodes_before": before, "results": results}, indent=2))
    return 0


def _replay(args: argparse.Namespace) -> int:
    from manyhands.data.recording import read_episode

    if args.rerun is not None:
        return _replay_rerun(args)
    if args.translated is not None:
        raise UserError("--translated goes with --rerun")
    if args.out is None:
        raise UserError("replay needs --out FILE.mp4, or --rerun [FILE.rrd]")
    for name in ("width", "height"):
        value = getattr(args, name)
        if not VIDEO_SIZE[0] <= value <= VIDEO_SIZE[1]:
            raise UserError(f"--{name} must be {VIDEO_SIZE[0]}..{VIDEO_SIZE[1]} pixels, got {value}")
    if args.out.is_dir():
        raise UserError(f"--out {args.out} is a folder; give an .mp4 file name")
    episode = read_episode(args.file)
    with removed_if_left_empty(args.out.parent):
        frames = _render_replay(episode, args)
    print(json.dumps({"file": str(args.file), "frames": frames, "video": str(args.out),
                      "success": episode.success}))
    return 0


def _replay_rerun(args: argparse.Namespace) -> int:
    """``replay --rerun``: the episode, and its translated demos, as a Rerun recording (.rrd)."""
    try:
        import rerun  # noqa: F401  (optional: only this flag needs it)
    except ImportError:
        raise UserError("--rerun needs rerun-sdk: pip install 'manyhands[rerun]'") from None
    from manyhands.teleop.rerun_log import log_episode, rrd_target

    if args.rerun and args.out is not None:
        raise UserError("give --rerun FILE.rrd or --out FOLDER, not both")
    if args.out is not None and args.out.suffix == ".mp4":
        raise UserError(f"--out {args.out}: with --rerun, --out is the folder for the .rrd")
    target = rrd_target(args.file, args.rerun, args.out)
    with removed_if_left_empty(target.parent):
        summary = log_episode(args.file, target, args.translated)
    print(json.dumps({"file": str(args.file), **summary.to_dict()}))
    return 0


def _render_replay(episode, args: argparse.Namespace) -> int:
    """Render every stored state of ``episode`` into ``args.out`` (complete or not at all); returns the frames."""
    import gymnasium as gym
    import imageio.v2 as imageio
    import mujoco
    import numpy as np

    import manyhands  # noqa: F401
    from manyhands.hand.shape import HandShape

    meta = episode.metadata
    kwargs = dict(meta.env_kwargs)
    if meta.betas is not None and kwargs.get("hand", "customized") == "customized":
        kwargs.update(hand="customized", hand_kwargs={"shape": HandShape(meta.betas)})
    env = gym.make(meta.task, **kwargs, render_mode="rgb_array", render_camera=args.camera,
                   render_width=args.width, render_height=args.height)
    try:
        raw = env.unwrapped
        env.reset(seed=meta.seed if meta.seed is not None and meta.seed >= 0 else None)
        states = episode["state"]
        if states.shape[1] != mujoco.mj_stateSize(raw.model, meta.state_spec):
            raise UserError(f"{args.file}: its states do not fit the rebuilt scene ({meta.task})")
        fps = max(1, round(1.0 / meta.timestep)) if meta.timestep else 40
        with atomic_output(args.out) as tmp, imageio.get_writer(str(tmp), fps=fps, macro_block_size=1) as writer:
            for state in states:
                mujoco.mj_setState(raw.model, raw.data, np.ascontiguousarray(state), meta.state_spec)
                mujoco.mj_forward(raw.model, raw.data)
                writer.append_data(raw.render())
    finally:
        env.close()
    return len(states)


def _summarize(args: argparse.Namespace) -> int:
    from manyhands.teleop.study import summarize

    if not math.isfinite(args.overhead) or args.overhead < 0:
        raise UserError(f"--overhead must be a number of seconds >= 0, got {args.overhead}")
    summary = summarize(args.dir, overhead_seconds=args.overhead)
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    for key, value in summary.items():
        if key not in ("per_episode", "runs", "skipped"):
            print(f"{key}: {value}")
    for run_id, group in summary["runs"].items():
        started = f", started {group['started']}" if group["started"] else ""
        print(f"run {run_id}{started}: {group['successes']}/{group['episodes']} successful "
              f"({group['files'][0]} .. {group['files'][-1]})")
    for skipped in summary["skipped"]:
        print(f"skipped: {skipped['path']}: {skipped['reason']}")
    return 0
