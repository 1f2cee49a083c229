"""Browser console speed on localhost: frames received, capture-to-simulation latency, operator page rate.

Runs ``manyhands serve``'s :class:`~manyhands.web.server.WebConsole` with the real
pipeline (MediaPipe, calibration, fitting, confidence PD, recorder) and one headless
Chromium, with nothing attached to it, whose fake camera plays a clip of the drawn
open hand at 30 fps: one window is the camera page, which streams it, the other
the operator page, which shows the scene. (The tests drive the pages with Playwright;
here it would cost the server's process the decoding of every websocket frame,
which Playwright forwards to its client.) After calibration it records episodes
(starting one whenever one ends) and measures, over ``--seconds`` of recording:

* ``fps_received``: camera frames the server received per second;
* ``capture_to_sim_ms``: from a frame's capture in the browser (the video frame's
  capture time, on the server's clock) to the end of the simulation steps that
  use it, median and p95, split into ``capture_to_server`` (browser JPEG encoding
  and the socket), ``queued`` (waiting while the pipeline finishes the previous
  frame) and ``pipeline`` (decode, detection, fitting, control and simulation);
* ``operator_updates_per_s``: states the operator page received per second, and
  ``operator_paints_per_s``: how often it drew them (with software WebGL, as here,
  it draws at most 12 times a second).

Floors (issue 7): fps_received >= 25, capture-to-sim p95 <= 60 ms.

    python benchmarks/browser_latency.py --json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np

FLOOR_FPS, FLOOR_P95_MS = 25.0, 60.0


def _percentiles(values: list[float]) -> dict[str, float]:
    if not values:
        return {"median_ms": float("nan"), "p95_ms": float("nan"), "n": 0}
    return {"median_ms": float(np.median(values)), "p95_ms": float(np.percentile(values, 95)), "n": len(values)}


def run(seconds: float, warmup: float, model: Path, work: Path, grab: str = "track") -> dict:
    """Run the measurement; returns the result dict."""
    from manyhands.web.controller import ConsoleConfig, make_detector
    from manyhands.web.fakecam import PlainChromium, find_chromium, hand_clip
    from manyhands.web.server import ServerOptions, WebConsole

    if find_chromium() is None:
        raise SystemExit("no Chromium: run scripts/install_chromium.sh")
    clip = hand_clip(work / "hand.y4m")
    web = WebConsole(work / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: make_detector(model, hand)).start_in_thread()
    latency = web.controller.sink.latency

    def keep_recording() -> None:
        """Start an episode whenever one has ended (the horizon is 6.25 s), as the operator page's Start does."""
        if web.mode in ("ready", "saved"):
            web.controller.command("start")

    def wait(until: float) -> None:
        while time.monotonic() < until:
            keep_recording()
            time.sleep(0.2)

    camera_url = web.url("camera") + ("&grab=video" if grab == "video" else "")
    try:
        with PlainChromium(clip, [camera_url, web.url("operator")], work / "profile"):
            deadline = time.monotonic() + 120
            while web.mode != "ready":  # calibrated on the clip's open hand
                if time.monotonic() > deadline:
                    raise SystemExit(f"the console did not calibrate: {web.stats()}")
                time.sleep(0.2)
            wait(time.monotonic() + warmup)
            for key in list(latency.samples):  # measure from here on
                latency.samples[key].clear()
            frames0, t0 = web.stats()["frames"], time.monotonic()
            wait(t0 + seconds)
            stats = web.stats()
            elapsed = time.monotonic() - t0
    finally:
        web.stop_thread()
    rec = {k.split("/", 1)[1] if "/" in k else "total": list(v) for k, v in latency.samples.items()
           if k.startswith("recording")}
    total = _percentiles(rec.get("total", []))
    fps = (stats["frames"] - frames0) / elapsed
    return {
        "seconds": elapsed,
        "fps_received": fps,
        "capture_to_sim_ms": total,
        "capture_to_sim_parts_ms": {k: _percentiles(v) for k, v in rec.items() if k != "total"},
        "operator_updates_per_s": stats["operator_fps"],
        "operator_paints_per_s": stats["operator_paint_fps"],
        "stages_ms": stats["stages_ms"],
        "source": stats["source"],
        "camera_page": {**stats["camera_page"], "rtt_ms": stats["camera_rtt_ms"]},
        "episodes": len(stats["episodes"]),
        "floors": {"fps_received": FLOOR_FPS, "capture_to_sim_p95_ms": FLOOR_P95_MS},
        "passed": {"fps_received": fps >= FLOOR_FPS, "capture_to_sim_p95_ms": total["p95_ms"] <= FLOOR_P95_MS},
        "machine": {"cpus": os.cpu_count(), "load_average_1min": os.getloadavg()[0]},
    }


def main(argv: list[str] | None = None) -> int:
    """Command line: run and print the result."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured recording time")
    parser.add_argument("--warmup", type=float, default=2.0, help="recording time before measuring")
    parser.add_argument("--hand-model", type=Path, help="hand_landmarker.task (default: built from the wheel)")
    parser.add_argument("--grab", choices=("track", "video"), default="track",
                        help="how the camera page takes frames: from the track (Chrome) or the video element")
    parser.add_argument("--json", action="store_true", help="print JSON only")
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="manyhands-browser-bench-") as tmp:
        work = Path(tmp)
        model = args.hand_model
        if model is None:
            from manyhands.perception.hand_model_file import fetch_hand_model

            wheel = os.environ.get("MANYHANDS_MEDIAPIPE_WHEEL")
            model, _ = fetch_hand_model(work / "model", source="wheel", wheel=Path(wheel) if wheel else None)
        result = run(args.seconds, args.warmup, model, work, args.grab)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        c = result["capture_to_sim_ms"]
        print(f"received {result['fps_received']:.1f} fps; capture to sim median {c['median_ms']:.1f} ms, "
              f"p95 {c['p95_ms']:.1f} ms; operator page {result['operator_updates_per_s']:.1f} updates/s")
    return 0 if all(result["passed"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
