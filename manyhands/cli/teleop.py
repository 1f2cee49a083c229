"""``manyhands teleop | operator | replay | study``: collect, replay and summarize demonstrations."""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from manyhands.errors import UserError

TASKS = ("relocate", "flip", "door")


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the teleoperation commands."""
    p = subparsers.add_parser("teleop", help="teleoperate the customized hand from a camera or stream")
    p.add_argument("--source", required=True,
                   help="webcam[:N] | video:PATH | record3d | realsense | keypoints:PATH | operator")
    _task_args(p)
    p.add_argument("--out", type=Path, required=True, help="folder for the episode files (and view.mp4)")
    p.add_argument("--headless", action="store_true", help="no window: write the operator view to OUT/view.mp4")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="first scene seed (and the scripted operator's)")
    p.add_argument("--hand-model", type=Path, help="a MediaPipe hand_landmarker.task (default: the cached one)")
    p.add_argument("--motion-scale", type=float, default=1.0)
    p.add_argument("--operator-hand", choices=("any", "Right", "Left"), default="any",
                   help="which of the operator's hands to follow (a left hand is mirrored)")
    p.set_defaults(func=_teleop)

    p = subparsers.add_parser("operator", help="the scripted operator collects demos through the teleop pipeline")
    _task_args(p)
    p.add_argument("--episodes", type=int, default=10)
    p.add_argument("--seed", type=int, default=0, help="operator shape and first scene seed")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--video", action="store_true", help="also write the operator view of the first episode")
    p.add_argument("--no-noise", action="store_true", help="a perfect detector (no noise or dropouts)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    p.set_defaults(func=_operator)

    p = subparsers.add_parser("replay", help="re-render a recorded episode from its simulator states")
    p.add_argument("file", type=Path)
    p.add_argument("--out", type=Path, required=True, help="an .mp4 file")
    p.add_argument("--camera", default="operator")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(func=_replay)

    p = subparsers.add_parser("study", help="operator-study metrics of recorded episodes")
    sub = p.add_subparsers(dest="study_command", required=True)
    q = sub.add_parser("summarize", help="stage success, completion times and demos per hour of a folder")
    q.add_argument("dir", type=Path)
    q.add_argument("--overhead", type=float, default=0.0, help="seconds of reset/setup per episode")
    q.add_argument("--json", action="store_true")
    q.set_defaults(func=_summarize)


def _task_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", choices=TASKS, required=True)
    p.add_argument("--object", help="relocate: tomato_soup_can | potted_meat_can | mustard_bottle")
    p.add_argument("--hand", default="customized",
                   help="customized (the operator's own hand, no retargeting) or a specified hand "
                        "(allegro, svh, adroit, ...: online retargeting, the paper's baseline)")


def _make_env(task: str, object_name: str | None, shape, render: bool, hand: str = "customized"):
    import gymnasium as gym

    import manyhands  # noqa: F401  (registers the envs)
    from manyhands.teleop.tasks import env_id_and_kwargs

    env_id, kwargs = env_id_and_kwargs(task, object_name)
    hand_kwargs = {"shape": shape} if hand == "customized" else {}
    env = gym.make(env_id, hand=hand, hand_kwargs=hand_kwargs, **kwargs,
                   render_mode="rgb_array" if render else None)
    kwargs = {**kwargs, "hand": hand}
    return env, env_id, kwargs


def _calibrated_session(args: argparse.Namespace, source, detector=None, sink=None, config=None, render=True):
    """Calibrate, then a session in a scene holding the robot hand built from the calibrated shape.

    The scene needs a hand before anyone is calibrated, so calibration runs in a
    scene built for the average hand; the customized hand of the episodes is
    then built from the shape the calibration measured (the paper's "on the fly").
    """
    from manyhands.hand.shape import HandShape
    from manyhands.teleop.session import TeleopSession

    env, env_id, kwargs = _make_env(args.task, args.object, HandShape(), render=render, hand=args.hand)
    probe = TeleopSession(env, source, detector=detector, sink=sink, config=config, env_id=env_id, env_kwargs=kwargs)
    calibration = probe.calibrate()
    env.close()
    env, env_id, kwargs = _make_env(args.task, args.object, calibration.shape, render=render, hand=args.hand)
    session = TeleopSession(env, source, detector=detector, out_dir=args.out, sink=sink, config=config,
                            calibration=calibration, env_id=env_id, env_kwargs=kwargs)
    calibration.save(args.out / "calibration.json")
    return session


def _operator(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from manyhands.hand.shape import HandShape
    from manyhands.perception.synthetic import DetectorNoise
    from manyhands.teleop.operator import OperatorConfig, ScriptedOperator
    from manyhands.teleop.study import summarize
    from manyhands.teleop.view import VideoSink

    shape = HandShape.random(args.seed)  # the synthetic operator's own hand
    config = OperatorConfig(noise=DetectorNoise.none() if args.no_noise else DetectorNoise())
    operator = ScriptedOperator(args.task, shape, seed=args.seed, config=config)
    args.out.mkdir(parents=True, exist_ok=True)
    sink = VideoSink(args.out / "operator_view.mp4") if args.video else None
    start = time.perf_counter()
    session = _calibrated_session(args, operator, sink=sink, render=args.video)
    for k in tqdm(range(args.episodes), desc=f"{args.task} demos", disable=None):
        session.run_episode(seed=args.seed + k)
        if k == 0 and sink is not None:
            sink.close()
            session.sink = None
    wall = time.perf_counter() - start
    session.close()
    summary = summarize(args.out)
    summary.update({
        "task": args.task, "env_id": session.env_id, "env_kwargs": session.env_kwargs, "hand": args.hand,
        "wall_seconds": wall,
        "latency": session.timer.summary(),
        "calibration_seconds": session.calibration.frames / operator.fps,
        "calibrated_hand_length_mm": 1000 * session.calibration.shape.rest_skeleton().hand_length,
        "operator_hand_length_mm": 1000 * shape.rest_skeleton().hand_length,
    })
    summary.pop("per_episode")
    (args.out / "summary.json").write_text(json.dumps(summary, indent=2))
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['successes']}/{summary['episodes']} successful ({100 * summary['success_rate']:.0f} %), "
              f"{summary['demos_per_hour']:.0f} demos per hour of operator time")
    return 0


def _teleop(args: argparse.Namespace) -> int:
    from manyhands.hand.shape import HandShape
    from manyhands.perception.sources import open_source
    from manyhands.teleop.session import SessionConfig
    from manyhands.teleop.view import OperatorWindow, VideoSink

    args.out.mkdir(parents=True, exist_ok=True)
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
    sink = VideoSink(args.out / "view.mp4") if args.headless else OperatorWindow()
    config = SessionConfig(auto_start=args.headless, motion_scale=args.motion_scale)
    session = _calibrated_session(args, source, detector, sink, config)
    results = []
    for k in range(args.episodes):
        if not args.headless and session.wait_for_start() == "quit":
            break
        results.append(session.run_episode(seed=args.seed + k).to_dict())
    session.close()
    print(json.dumps({"episodes": len(results), "successes": sum(r["success"] for r in results),
                      "results": results}, indent=2))
    return 0


def _replay(args: argparse.Namespace) -> int:
    import gymnasium as gym
    import imageio.v2 as imageio
    import mujoco
    import numpy as np

    import manyhands  # noqa: F401
    from manyhands.data.recording import read_episode
    from manyhands.hand.shape import HandShape

    episode = read_episode(args.file)
    meta = episode.metadata
    kwargs = dict(meta.env_kwargs)
    if meta.betas is not None and kwargs.get("hand", "customized") == "customized":
        kwargs.update(hand="customized", hand_kwargs={"shape": HandShape(meta.betas)})
    env = gym.make(meta.task, **kwargs, render_mode="rgb_array", render_camera=args.camera,
                   render_width=args.width, render_height=args.height)
    raw = env.unwrapped
    env.reset(seed=meta.seed if meta.seed is not None and meta.seed >= 0 else None)
    states = episode["state"]
    if states.shape[1] != mujoco.mj_stateSize(raw.model, meta.state_spec):
        raise UserError(f"{args.file}: its states do not fit the rebuilt scene ({meta.task})")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    fps = max(1, round(1.0 / meta.timestep)) if meta.timestep else 40
    with imageio.get_writer(str(args.out), fps=fps, macro_block_size=1) as writer:
        for state in states:
            mujoco.mj_setState(raw.model, raw.data, np.ascontiguousarray(state), meta.state_spec)
            mujoco.mj_forward(raw.model, raw.data)
            writer.append_data(raw.render())
    env.close()
    print(json.dumps({"file": str(args.file), "frames": len(states), "video": str(args.out),
                      "success": episode.success}))
    return 0


def _summarize(args: argparse.Namespace) -> int:
    from manyhands.teleop.study import summarize

    summary = summarize(args.dir, overhead_seconds=args.overhead)
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        for key, value in summary.items():
            if key != "per_episode":
                print(f"{key}: {value}")
    return 0
