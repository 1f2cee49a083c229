"""Per-frame latency of the teleoperation loop, split by stage, on one core; prints JSON.

Two runs of the real live loop (:class:`manyhands.teleop.session.TeleopSession`):

* ``video``: a 720p video this script makes (a drawn open hand that MediaPipe
  detects, held still for calibration, then moving), read by the video source
  (decoded on the loop's thread, not ahead in the background),
  detected by MediaPipe, then fitting, confidence PD and simulation, and the
  operator view composed headless;
* ``operator``: the scripted operator (landmarks straight from the synthetic
  detector), for the stages after detection on real task motion.

Stages: detection, fitting (pose fit + wrist pose + confidence), control_sim (the
control steps of one 40 ms frame, with the recorder), view (composed with the
env's default "fast" render quality); ``after_detection`` = fitting + control_sim
of each frame; ``pipeline`` = all but camera and view.
Each run has a process of its own (a live loop is one or the other); peak memory
is the larger of the two. Floors (issue 4): pipeline p95 <= 30 ms; stages after
detection <= 5 ms; peak memory <= 1.5 GB.

    MUJOCO_GL=egl python benchmarks/teleop_latency.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import gymnasium as gym
import imageio.v2 as imageio
import numpy as np

import manyhands  # noqa: F401
from manyhands.hand.shape import HandShape
from manyhands.perception.drawn_hand import draw_open_hand, open_hand_landmarks


def make_hand_video(path: Path, frames: int, still: int, size=(1280, 720), fps: float = 25.0) -> Path:
    """A video of a drawn open hand: ``still`` frames held still, then a slow circle."""
    with imageio.get_writer(str(path), fps=fps, macro_block_size=1, quality=8) as writer:
        for i in range(frames):
            phase = max(0, i - still) / fps
            centre = (640 + 60 * np.sin(phase), 620 - 30 * (1 - np.cos(phase)))
            pts = open_hand_landmarks(centre, scale=1.5)
            image, _ = draw_open_hand(pts, seed=i, size=size)
            writer.append_data(image)
    return path


class ComposeOnlySink:
    """A headless "window": the view is composed (and timed) but neither shown nor encoded.

    A video encoder's threads would compete for the two cores with the stages
    being timed; showing a frame is the window's cost, which the budget excludes.
    """

    def show(self, image):
        """Drop the frame; no keys."""
        return

    def close(self) -> None:
        """Nothing to release."""


def run_video(episodes: int, hand_model: Path | None, workdir: Path) -> dict:
    """The loop on a 720p video through MediaPipe."""
    from manyhands.perception.detector import make_detector
    from manyhands.perception.hand_model_file import fetch_hand_model
    from manyhands.perception.sources.opencv import VideoFileSource
    from manyhands.teleop.session import TeleopSession

    env = gym.make("manyhands/Relocate-v0", object="tomato_soup_can", hand="customized",
                   hand_kwargs={"shape": HandShape()}, render_mode="rgb_array")
    steps = env.unwrapped.horizon * env.unwrapped.control_dt
    video = make_hand_video(workdir / "hand_720p.mp4", frames=80 + int(episodes * steps * 25) + 10, still=80)
    model = hand_model or fetch_hand_model(source="wheel",
                                           wheel=os.environ.get("MANYHANDS_MEDIAPIPE_WHEEL") or None)[0]
    detector = make_detector(model, hand="any")
    # One decoder thread: the file decodes inside read(), as a camera delivers frames; FFmpeg's
    # frame threads would otherwise decode ahead on both cores while the stages are timed.
    source = VideoFileSource(video, decode_threads=1)
    session = TeleopSession(env, source, detector=detector, out_dir=workdir / "video",
                            sink=ComposeOnlySink(), env_id="manyhands/Relocate-v0")
    session.calibrate()
    for k in range(episodes):
        session.run_episode(seed=k)
    session.close()
    return session.timer.summary()


def run_operator(episodes: int, workdir: Path) -> dict:
    """The loop on the scripted operator (no detector)."""
    from manyhands.teleop.operator import ScriptedOperator
    from manyhands.teleop.session import TeleopSession

    shape = HandShape.random(0)
    env = gym.make("manyhands/Relocate-v0", object="tomato_soup_can", hand="customized",
                   hand_kwargs={"shape": shape})
    session = TeleopSession(env, ScriptedOperator("relocate", shape, seed=0), out_dir=workdir / "operator",
                            env_id="manyhands/Relocate-v0")
    session.calibrate()
    for k in range(episodes):
        session.run_episode(seed=k)
    session.close()
    return session.timer.summary()


def run_in_child(run: str, args: argparse.Namespace) -> dict:
    """One run in a fresh process: its summary and that process's peak memory.

    A live loop is either kind, never both; run after the video run in the same
    process, the operator run's control steps took half as long again (median).
    """
    command = [sys.executable, __file__, "--only", run, "--episodes", str(args.episodes)]
    if args.hand_model is not None:
        command += ["--hand-model", str(args.hand_model)]
    done = subprocess.run(command, check=True, capture_output=True, text=True)
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    """Run both benchmarks (each in its own process) and print the JSON report."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=2)
    parser.add_argument("--hand-model", type=Path)
    parser.add_argument("--json", action="store_true", help="print only the JSON")
    parser.add_argument("--only", choices=("video", "operator"), help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.only:
        with tempfile.TemporaryDirectory() as tmp:
            if args.only == "video":
                summary = run_video(args.episodes, args.hand_model, Path(tmp))
            else:
                summary = run_operator(args.episodes, Path(tmp))
        summary["peak_memory_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
        print(json.dumps(summary))
        return
    video = run_in_child("video", args)
    operator = run_in_child("operator", args)
    peak_mb = max(video.pop("peak_memory_mb"), operator.pop("peak_memory_mb"))
    report = {
        "video_720p": video,
        "scripted_operator": operator,
        "pipeline_p95_ms": video["pipeline"]["p95_ms"],
        # Per frame, fitting + control + simulation, on both runs; the larger p95 counts.
        "after_detection_p95_ms": max(video["after_detection"]["p95_ms"], operator["after_detection"]["p95_ms"]),
        "peak_memory_mb": round(peak_mb, 1),
        "floors": {"pipeline_p95_ms": 30.0, "after_detection_p95_ms": 5.0, "peak_memory_mb": 1536.0},
    }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
