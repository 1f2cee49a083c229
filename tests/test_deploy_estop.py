"""The emergency stop of ``manyhands deploy`` end to end on the twin: the web console's STOP, the terminal's keys, SIGINT.

Each path must reach the robot within a control step; what goes out after it must be the
stop (the arm's emergency stop, the hand's zero torque and servo off), and the episode
file must say why the episode ended. The console alone: tests/test_deploy_console.py.
"""

from __future__ import annotations

import asyncio
import json
import os
import pty
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import aiohttp
import numpy as np
import pytest

pytest.importorskip("torch", reason="a deploy loads a policy: pip install 'manyhands[learn]'")
pytest.importorskip("open3d", reason="a deploy estimates the object's pose: pip install 'manyhands[real]'")

from conftest import wait_until
from test_deploy import make_run  # a run folder with an untrained xarm6_allegro policy

from manyhands.cli.main import main
from manyhands.data.recording import read_episode
from manyhands.real import deploy as dep
from manyhands.web import deploy_console
from manyhands.web.deploy_console import DeployConsole

REPO = Path(__file__).resolve().parents[1]
STEPS = 400  # far more than the tests let run: the stop ends the episode


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> Path:
    return make_run(tmp_path_factory.mktemp("console") / "run")


def _after(sent, t: float, kind: str | None = None) -> list:
    return [s for s in sent if s.t > t and (kind is None or s.kind == kind)]


def assert_stopped_at_once(twin, t_stop: float, episode) -> None:
    """What reached the twin after ``t_stop``, and what the episode file says."""
    sent = list(twin.sent)
    stops = _after(sent, t_stop, "arm_stop")
    assert stops, "the arm's emergency stop never came"
    t_arm_stop = stops[0].t
    assert t_arm_stop - t_stop < 0.1  # the stop reached the arm within 100 ms (4 control periods)
    # At most the one arm command that had passed the check when the stop came; none after the stop.
    assert len(_after(sent, t_stop, "arm_q")) <= 1
    assert not _after(sent, t_arm_stop, "arm_q")
    servo_off = _after(sent, t_stop, "hand_servo")
    assert servo_off and servo_off[-1].values == (0.0,)
    assert not any(any(s.values) for s in _after(sent, servo_off[-1].t, "hand_pwm"))  # no torque after off
    # The episode stopped within one control step of the stop and says why.
    assert episode.complete and not episode.success
    info = episode.final_info["deploy"]
    assert info["stopped_at_step"] == episode.n_steps < STEPS
    assert int(np.sum(episode["stamp"] > t_stop)) <= 1
    assert any(e["kind"] == "stop" for e in info["safety_event_log"])


class _Kept:
    """Patches that keep the deploy's twin and console for the test."""

    def __init__(self, monkeypatch) -> None:
        self.twins, self.consoles = [], []
        kept = self

        class KeptTwin(dep.TwinHardware):
            def __init__(self, *a, **k):
                super().__init__(*a, **k)
                kept.twins.append(self)

        class KeptConsole(DeployConsole):
            def __init__(self, *a, **k):
                super().__init__(*a, **k)
                kept.consoles.append(self)

        monkeypatch.setattr(dep, "TwinHardware", KeptTwin)
        monkeypatch.setattr(deploy_console, "DeployConsole", KeptConsole)


def test_stop_on_the_web_console_stops_the_deploy_within_a_step(run, tmp_path, monkeypatch, capsys):
    kept = _Kept(monkeypatch)
    seen: dict = {}

    async def operator() -> None:
        assert wait_until(lambda: kept.consoles and kept.consoles[0].port, 60)
        console = kept.consoles[0]
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(f"ws://127.0.0.1:{console.port}/ws/deploy?token={console.options.token}")
            states = []
            while True:  # the page's feed: wait until the policy has run a few steps
                state = json.loads((await asyncio.wait_for(ws.receive(), 60)).data)
                states.append(state)
                if state.get("phase") == "running" and (state.get("step") or 0) >= 10:
                    break
            seen["t_stop"] = time.monotonic()
            await ws.send_json({"type": "estop"})
            while True:
                message = json.loads((await asyncio.wait_for(ws.receive(), 10)).data)
                if message["type"] == "estop":
                    seen["ack"] = message
                    break
            seen["states"] = states
            await ws.close()

    thread = threading.Thread(target=lambda: asyncio.run(operator()), daemon=True)
    thread.start()
    out = tmp_path / "out"
    code = main(["deploy", str(run), "--robot", "twin", "--steps", str(STEPS), "--console", "0", "--no-view",
                 "--no-keyboard", "--out", str(out)])
    thread.join(30)
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "t_stop" in seen
    assert err[-1].startswith("manyhands: error: episode 0 stopped by the safety layer: e-stop: web console (127.0.0.1)")
    assert "e-stop page http://127.0.0.1:" in "\n".join(err) and "token=" in "\n".join(err)
    assert seen["ack"]["reason"] == "web console (127.0.0.1)"
    steps = [s["step"] for s in seen["states"] if s.get("phase") == "running"]
    assert steps == sorted(steps) and seen["states"][-1]["robot"] == "twin" and seen["states"][-1]["episode"] == 0
    episode = read_episode(next(out.glob("episode_*.h5")))
    assert episode.final_info["deploy"]["stopped"] == "e-stop: web console (127.0.0.1)"
    assert_stopped_at_once(kept.twins[0].scene.twin, seen["t_stop"], episode)
    console = kept.consoles[0]
    assert console.counts["estops"] == 1 and console.state["phase"] == "stopped"


CHILD = """
import sys
from manyhands.cli.main import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("how", ["sigint", "keyboard"])
def test_sigint_and_the_terminal_keys_stop_the_deploy(run, tmp_path, how):
    """A real terminal (a pty) for the keys; SIGINT to the process. The console only tells when it runs."""
    out = tmp_path / "out"
    args = [sys.executable, "-c", CHILD, "deploy", str(run), "--robot", "twin", "--steps", str(STEPS),
            "--console", "0", "--no-view", "--out", str(out)]
    master, slave = pty.openpty()
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.Popen(args, stdin=slave, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    os.close(slave)
    try:
        line = ""
        while "e-stop page" not in line:
            line = proc.stderr.readline()
            assert line, "the deploy ended before its console started"
        url = line.split("e-stop page ", 1)[1].strip().replace("/deploy?", "/api/state?")

        async def state() -> dict:
            async with aiohttp.ClientSession() as http, http.get(url) as response:
                return (await response.json())["state"]

        def running() -> bool:
            now = asyncio.run(state())
            return now["phase"] == "running" and now["step"] >= 10

        assert wait_until(running, 90)
        if how == "sigint":
            proc.send_signal(signal.SIGINT)
        else:
            os.write(master, b" ")
        _, stderr = proc.communicate(timeout=60)
    finally:
        proc.kill()
        os.close(master)
    cause = "e-stop: SIGINT" if how == "sigint" else "e-stop: keyboard"
    assert proc.returncode == 2
    assert stderr.strip().splitlines()[-1].startswith(f"manyhands: error: episode 0 stopped by the safety layer: {cause}")
    assert "Traceback" not in stderr
    episode = read_episode(next(out.glob("episode_*.h5")))
    info = episode.final_info["deploy"]
    assert info["stopped"] == cause and info["stopped_at_step"] == episode.n_steps < STEPS
