"""``manyhands envs`` (list, render) and the throughput benchmark's output."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from manyhands.cli.main import main

ROOT = Path(__file__).resolve().parents[1]
needs_gl = pytest.mark.skipif(
    os.environ.get("MUJOCO_GL") not in ("egl", "osmesa") and "DISPLAY" in os.environ,
    reason="offscreen rendering needs MUJOCO_GL=egl (set by the CLI when there is no display)",
)


def test_envs_list(capsys):
    assert main(["envs", "list"]) == 0
    out = capsys.readouterr().out
    for env_id in ("manyhands/Relocate-v0", "manyhands/FlipMug-v0", "manyhands/OpenDoor-v0"):
        assert env_id in out
    assert "potted_meat_can" in out and "hand=" in out
    assert main(["envs", "list", "--json", "--all"]) == 0
    data = json.loads(capsys.readouterr().out)
    relocate = next(e for e in data["envs"] if e["id"] == "manyhands/Relocate-v0")
    # The paper's three training objects, then the novel (evaluation-only) ones of the sim2real work.
    from manyhands.sim.objects import NOVEL_OBJECTS

    assert relocate["kwargs"]["object"]["values"] == ["tomato_soup_can", "potted_meat_can", "mustard_bottle",
                                                      *NOVEL_OBJECTS]
    assert "object_density_scale" in data["common_kwargs"]


@needs_gl
def test_envs_render_png_and_mp4(tmp_path):
    import imageio.v2 as imageio

    png = tmp_path / "door.png"
    assert main(["envs", "render", "OpenDoor-v0", "--hand", "customized", "--seed", "2", "--out", str(png),
                 "--width", "96", "--height", "72"]) == 0
    image = imageio.imread(png)
    assert image.shape == (72, 96, 3) and image.std() > 5
    mp4 = tmp_path / "relocate.mp4"
    assert main(["envs", "render", "manyhands/Relocate-v0", "--object", "potted_meat_can", "--hand", "customized",
                 "--seed", "1", "--out", str(mp4), "--steps", "6", "--width", "96", "--height", "72"]) == 0
    assert mp4.stat().st_size > 1000
    assert main(["envs", "render", "FlipMug-v0", "--out", str(tmp_path / "x.gif")]) == 2  # .png or .mp4 only


def test_throughput_benchmark_prints_json():
    out = subprocess.run(
        [sys.executable, str(ROOT / "benchmarks" / "env_throughput.py"), "--json", "--steps", "30", "--chunks", "2", "--rounds", "1"],
        capture_output=True, text=True, check=True, timeout=300,
    ).stdout
    result = json.loads(out)
    for key in ("manyhands_steps_per_s", "gymnasium_robotics_steps_per_s", "ratio_vs_gymnasium_robotics"):
        assert result[key] > 0
    assert result["frame_skip"] == 5
