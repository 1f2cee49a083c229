"""The browser console (``manyhands serve``): protocol checks, token, busy, malformed and disconnect handling,
the pipeline fed over a websocket, and end to end in headless Chromium with a fake camera.

The unit tests talk to a real server on an ephemeral localhost port with aiohttp's
client. The ``browser`` tests drive the system Chromium through Playwright; its
fake camera plays a clip of the drawn open hand MediaPipe detects, so the whole
pipeline (detection, calibration, fitting, confidence PD, recorder) runs on
frames the browser captured. They skip when Chromium or Playwright is missing.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import time
from pathlib import Path

import aiohttp
import cv2
import numpy as np
import pytest
from conftest import wait_until

from manyhands.data.recording import read_episode
from manyhands.perception.drawn_hand import draw_open_hand, open_hand_landmarks
from manyhands.perception.types import CameraFrame, LandmarkFrame
from manyhands.web.controller import ConsoleConfig, make_detector
from manyhands.web.fakecam import PlainChromium, find_chromium, hand_clip, launch_chromium, shrink_png
from manyhands.web.protocol import (
    FRAME_HEADER,
    MAX_FRAME_BYTES,
    BadMessage,
    decode_jpeg,
    encode_frame,
    parse_frame,
    parse_text,
    scene_description,
)
from manyhands.web.server import ServerOptions, WebConsole
from manyhands.web.source import BrowserCameraSource


def _jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    return cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]), [cv2.IMWRITE_JPEG_QUALITY, quality])[1].tobytes()


def _hand_jpegs(n: int = 30) -> list[bytes]:
    return [_jpeg(draw_open_hand(open_hand_landmarks((320 + 6 * np.sin(2 * np.pi * i / n), 420)), seed=i)[0])
            for i in range(n)]


class NoHandDetector:
    """Stands in for MediaPipe where a test is about the server, not detection: never finds a hand."""

    def __init__(self, hand: str = "any"):
        self.hand = hand
        self.frames = 0

    def detect(self, frame: CameraFrame) -> LandmarkFrame:
        """No hand, ever."""
        self.frames += 1
        return LandmarkFrame.missing(frame.timestamp, frame.index, frame.size)


@pytest.fixture
def console(tmp_path: Path):
    """A console on an ephemeral port whose detector never finds a hand."""
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: NoHandDetector(hand)).start_in_thread()
    yield web
    web.stop_thread()


# ------------------------------------------------------------------ protocol


def test_frame_messages_round_trip_and_bad_ones_are_refused() -> None:
    jpeg = _jpeg(np.full((480, 640, 3), 90, np.uint8))
    message = parse_frame(encode_frame(7, 1234.5, 640, 480, jpeg))
    assert (message.seq, message.capture_ms, message.width, message.height) == (7, 1234.5, 640, 480)
    assert decode_jpeg(message).shape == (480, 640, 3)
    bad = {
        "short": b"MHF1",
        "magic": b"XXXX" + encode_frame(1, 0.0, 640, 480, jpeg)[4:],
        "size": encode_frame(1, 0.0, 8, 8, jpeg),
        "not a jpeg": encode_frame(1, 0.0, 640, 480, b"\x89PNG" + bytes(100)),
        "nan time": encode_frame(1, float("nan"), 640, 480, jpeg),
        "oversized": encode_frame(1, 0.0, 640, 480, b"\xff\xd8" + bytes(MAX_FRAME_BYTES)),
    }
    for name, data in bad.items():
        with pytest.raises(BadMessage):
            parse_frame(data)
        assert name
    with pytest.raises(BadMessage, match="header says"):
        decode_jpeg(parse_frame(encode_frame(1, 0.0, 320, 240, jpeg)))
    with pytest.raises(BadMessage, match="does not decode"):
        decode_jpeg(parse_frame(encode_frame(1, 0.0, 640, 480, b"\xff\xd8" + bytes(500))))
    for text in ("not json", "[1, 2]", '{"no": "type"}', '{"type": "' + "x" * 5000 + '"}'):
        with pytest.raises(BadMessage):
            parse_text(text)
    assert parse_text('{"type": "ping", "t": 1}')["t"] == 1
    assert FRAME_HEADER.size == 20


def test_scene_description_covers_the_visible_geoms() -> None:
    import gymnasium as gym

    import manyhands  # noqa: F401
    from manyhands.hand.shape import HandShape

    env = gym.make("manyhands/Relocate-v0", object="tomato_soup_can", hand="customized",
                   hand_kwargs={"shape": HandShape()})
    model = env.unwrapped.model
    scene = scene_description(model)
    visible = int(np.sum((model.geom_group <= 2) & (model.geom_rgba[:, 3] > 0)))
    assert len(scene["geoms"]) == visible > 10
    assert {g["type"] for g in scene["geoms"]} >= {"plane", "capsule", "box"}
    assert all(0 <= g["body"] < scene["nbody"] for g in scene["geoms"])
    assert len(scene["camera"]["pos"]) == 3
    env.close()


# ------------------------------------------------------------------ the source


def test_source_keeps_the_newest_frame_and_holds_still_when_the_camera_goes() -> None:
    source = BrowserCameraSource(fps=30).open()
    jpeg = _jpeg(np.full((480, 640, 3), 60, np.uint8))
    source.set_connected(True)
    for seq in (1, 2, 3):
        source.push(parse_frame(encode_frame(seq, source.clock_origin_ms + seq, 640, 480, jpeg)))
    frame = source.read()
    assert isinstance(frame, CameraFrame) and source.current.seq == 3 and source.stats.dropped_stale == 2
    source.push(parse_frame(encode_frame(4, source.clock_origin_ms + 4, 640, 480, b"\xff\xd8" + bytes(64))))
    source.push(parse_frame(encode_frame(5, source.clock_origin_ms + 5, 640, 480, jpeg)))
    assert source.read().index == 2  # the undecodable frame 4 was replaced by 5 before the read
    source.set_connected(False)  # the camera went: one "no hand" frame, then read() blocks
    held = source.read()
    assert isinstance(held, LandmarkFrame) and not held.valid and source.current is None
    source.wake()  # a command arrived: one more, so the loop can handle it
    assert isinstance(source.read(), LandmarkFrame)
    source.finish()
    assert source.read() is None


# ------------------------------------------------------------------ the server


async def _get(url: str, **kwargs) -> tuple[int, str, dict]:
    async with aiohttp.ClientSession() as http, http.get(url, allow_redirects=False, **kwargs) as response:
        return response.status, await response.text(), {c.key: c.value for c in response.cookies.values()}


def test_requests_without_the_token_are_refused(console: WebConsole) -> None:
    base = f"http://127.0.0.1:{console.port}"
    token = console.options.token

    async def scenario():
        assert (await _get(f"{base}/camera"))[0] == 403
        assert (await _get(f"{base}/operator?token=wrong{token}"))[0] == 403
        assert (await _get(f"{base}/static/camera.js"))[0] == 403
        assert (await _get(f"{base}/api/stats"))[0] == 403
        status, html, cookies = await _get(f"{base}/camera?token={token}")
        assert status == 200 and "camera.js" in html and cookies.get("manyhands_token") == token
        # Later requests carry the cookie, not the token.
        assert (await _get(f"{base}/static/camera.js", cookies={"manyhands_token": token}))[0] == 200
        assert (await _get(f"{base}/static/../server.py?token={token}"))[0] in (403, 404)
        async with aiohttp.ClientSession() as http:
            with pytest.raises(aiohttp.WSServerHandshakeError) as refused:
                await http.ws_connect(f"{base}/ws/camera?token=nope")
            assert refused.value.status == 403

    asyncio.run(scenario())
    assert console.stats()["token_refused"] >= 5


def test_second_camera_is_busy_and_bad_messages_do_not_stop_the_loop(console: WebConsole) -> None:
    url = f"ws://127.0.0.1:{console.port}/ws/camera?token={console.options.token}"
    jpeg = _jpeg(np.full((480, 640, 3), 80, np.uint8))

    async def scenario():
        async with aiohttp.ClientSession() as http:
            first = await http.ws_connect(url)
            assert (await first.receive_json())["type"] == "welcome"
            second = await http.ws_connect(url)
            busy = await second.receive_json()
            assert busy["type"] == "busy" and "another camera" in busy["message"]
            closed = await second.receive()
            assert closed.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED) and second.close_code == 4409
            for junk in (b"garbage", bytes(64), encode_frame(1, 0, 640, 480, b"\xff\xd8" + bytes(3_000_000)),
                         encode_frame(2, 0, 99_99, 480, jpeg)):
                await first.send_bytes(junk)
            await first.send_str("{not json")
            await first.send_str('{"type": "ping", "t": 5}')
            pong = await first.receive_json()
            assert pong["type"] == "pong" and pong["t"] == 5
            now = time.time() * 1000
            for seq in range(3):
                await first.send_bytes(encode_frame(10 + seq, now, 640, 480, jpeg))
                await asyncio.sleep(0.05)
            await asyncio.sleep(0.5)
            await first.close()

    asyncio.run(scenario())
    stats = console.stats()
    assert stats["bad_messages"] == 5 and stats["busy_refused"] == 1
    assert stats["frames"] == 3 and console.controller.alive  # the loop kept going
    assert wait_until(lambda: console.controller.source.stats.used >= 1)
    assert wait_until(lambda: not console.stats()["camera_connected"])


def test_an_unknown_command_from_the_operator_page_is_dropped(console: WebConsole) -> None:
    url = f"ws://127.0.0.1:{console.port}/ws/operator?token={console.options.token}"

    async def scenario():
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(url)
            scene = await ws.receive_json()
            assert scene["type"] == "scene" and scene["geoms"]
            await ws.send_str('{"type": "command", "command": "explode"}')
            await ws.send_str('{"type": "configure", "task": "juggle"}')
            await ws.send_str('{"type": "stats", "fps": 12, "paint_fps": 7}')
            await asyncio.sleep(0.3)
            second = await http.ws_connect(url)
            assert (await second.receive_json())["type"] == "busy"
            await ws.close()

    asyncio.run(scenario())
    stats = console.stats()
    assert stats["bad_messages"] == 2 and stats["operator_fps"] == 12 and stats["operator_paint_fps"] == 7
    assert console.controller.alive


def test_the_operator_page_switches_the_task_even_while_calibrating(console: WebConsole) -> None:
    url = f"ws://127.0.0.1:{console.port}/ws/operator?token={console.options.token}"

    async def scenario():
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(url)
            first = await ws.receive_json()
            await ws.send_json({"type": "configure", "task": "door", "object": None, "hand": "Left"})
            while True:  # the scene is rebuilt for the new task
                message = await asyncio.wait_for(ws.receive_json(), 20)
                if message["type"] == "scene":
                    break
            await ws.close()
            return first, message

    first, second = asyncio.run(scenario())
    assert second["geoms"] != first["geoms"]
    assert console.controller.config.to_dict() == {"task": "door", "object": None, "hand": "Left"}
    assert console.controller.alive and console.stats()["mode"] == "calibrating"


def test_the_operator_page_offers_objects_added_from_meshes(tmp_path: Path, monkeypatch) -> None:
    trimesh = pytest.importorskip("trimesh", reason="objects from meshes: pip install 'manyhands[objects]'")
    pytest.importorskip("coacd", reason="objects from meshes: pip install 'manyhands[objects]'")
    from manyhands.sim.mesh_objects import build_mesh_object
    from manyhands.sim.object_library import save_object

    monkeypatch.setenv("MANYHANDS_HOME", str(tmp_path / "home"))
    trimesh.creation.box((0.1, 0.05, 0.08)).export(tmp_path / "box.stl")
    save_object(build_mesh_object(tmp_path / "box.stl", "meat_box", mass=0.37))
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: NoHandDetector(hand)).start_in_thread()
    url = f"ws://127.0.0.1:{web.port}/ws/operator?token={web.options.token}"

    async def scenario():
        async with aiohttp.ClientSession() as http:
            ws = await http.ws_connect(url)
            while (message := await asyncio.wait_for(ws.receive_json(), 20))["type"] != "choices":
                pass
            await ws.send_json({"type": "configure", "task": "relocate", "object": "no_such_thing", "hand": "any"})
            await ws.send_json({"type": "configure", "task": "relocate", "object": "meat_box", "hand": "any"})
            for _ in range(200):
                if web.controller.config.object == "meat_box":
                    break
                await asyncio.sleep(0.05)
            await ws.close()
            return message

    try:
        choices = asyncio.run(scenario())
        assert choices["objects"][:3] == ["tomato_soup_can", "potted_meat_can", "mustard_bottle"]
        assert "meat_box" in choices["objects"]
        assert web.controller.config.to_dict() == {"task": "relocate", "object": "meat_box", "hand": "any"}
        assert web.stats()["bad_messages"] >= 1  # the unknown object was dropped, and the socket lived on
    finally:
        web.stop_thread()


def test_the_certificate_is_made_once_and_loads(tmp_path: Path) -> None:
    from manyhands.web.tls import ensure_certificate, server_ssl_context

    cert, key = ensure_certificate(tmp_path, addresses=["192.0.2.7"])
    assert server_ssl_context(cert, key) is not None
    assert (key.stat().st_mode & 0o077) == 0  # the key is the owner's only
    first = cert.read_bytes()
    assert ensure_certificate(tmp_path, addresses=["192.0.2.7"])[0].read_bytes() == first  # cached
    assert ensure_certificate(tmp_path, addresses=["192.0.2.8"])[0].read_bytes() != first  # a new address


def test_serve_is_a_command() -> None:
    from manyhands.cli.main import build_parser

    args = build_parser().parse_args(["serve", "--task", "relocate", "--object", "tomato_soup_can", "--port", "0"])
    assert args.host == "127.0.0.1" and args.port == 0 and args.func.__name__ == "_serve"


# ------------------------------------------------------------------ the pipeline, fed from Python


def test_frames_over_the_websocket_drive_the_pipeline_and_record(tmp_path: Path, hand_model: Path) -> None:
    """Calibrate, record and save, lose the camera mid-episode and come back, and stop with one running."""
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: make_detector(hand_model, hand)).start_in_thread()
    base = f"127.0.0.1:{web.port}"
    token = web.options.token
    jpegs = _hand_jpegs()

    def mode() -> str:
        return web.stats()["mode"]

    async def stream(http, seconds: float, until=None) -> None:
        ws = await http.ws_connect(f"ws://{base}/ws/camera?token={token}")
        end, seq = time.monotonic() + seconds, 0
        while time.monotonic() < end and not (until and until()):
            await ws.send_bytes(encode_frame(seq, time.time() * 1000, 640, 480, jpegs[seq % len(jpegs)]))
            seq += 1
            await asyncio.sleep(1 / 30)
        await ws.close()

    async def command(operator, name: str) -> None:
        await operator.send_json({"type": "command", "command": name})

    async def scenario():
        async with aiohttp.ClientSession() as http:
            operator = await http.ws_connect(f"ws://{base}/ws/operator?token={token}")
            await stream(http, 40, until=lambda: mode() == "ready")
            assert mode() == "ready" and web.controller.calibration is not None, web.stats()
            camera = asyncio.create_task(stream(http, 30, until=lambda: len(web.controller.results) >= 1))
            await asyncio.sleep(0.5)
            await command(operator, "start")
            assert await asyncio.to_thread(wait_until, lambda: mode() == "recording", 10), web.stats()
            await asyncio.sleep(1.5)
            await command(operator, "save")
            await camera
            # Second episode: the camera goes away mid-episode; the hand holds still; it comes back.
            camera = asyncio.create_task(stream(http, 3))
            await asyncio.sleep(0.3)
            await command(operator, "start")
            await camera
            assert await asyncio.to_thread(wait_until, lambda: web.controller.source.stats.hold_frames >= 1, 10), \
                web.stats()
            assert mode() == "recording", web.stats()  # paused, not ended
            await stream(http, 1.0)  # reconnects into the same run
            stats = web.stats()
            assert stats["camera_connects"] == 4 and stats["mode"] == "recording", stats
            await command(operator, "discard")
            assert await asyncio.to_thread(wait_until, lambda: len(web.controller.results) >= 2, 10), web.stats()
            # Third: stopped while recording; nothing recorded is lost.
            camera = asyncio.create_task(stream(http, 2))
            await asyncio.sleep(0.3)
            await command(operator, "start")
            await camera
            await operator.close()

    try:
        asyncio.run(scenario())
    finally:
        web.stop_thread()
    results = web.controller.results
    assert len(results) == 3, results
    saved = read_episode(results[0]["path"])
    assert len(saved) == results[0]["steps"] > 20 and np.mean(saved["confidence"]) > 0.5, (
        len(saved), results[0], float(np.mean(saved["confidence"])))
    assert saved.metadata.extra["source"] == "BrowserCameraSource"
    assert results[1]["path"] is None  # discarded, by choice
    last = read_episode(results[2]["path"])  # saved when the server stopped
    assert len(last) == results[2]["steps"] > 0
    assert (tmp_path / "demos" / "calibration.json").is_file()
    latency = web.stats()["capture_to_sim_ms"]["recording"]
    assert latency["n"] > 10 and latency["median_ms"] < 500, latency


# ------------------------------------------------------------------ a real browser

CHROMIUM = find_chromium()
browser = pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: run scripts/install_chromium.sh")


@pytest.mark.browser
@browser
def test_end_to_end_in_chromium(tmp_path: Path, hand_model: Path) -> None:
    """The camera page streams a fake camera, the operator page shows it, its buttons record an episode."""
    sync_api = pytest.importorskip("playwright.sync_api")
    clip = hand_clip(tmp_path / "hand.y4m")
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: make_detector(hand_model, hand)).start_in_thread()
    shots = Path(os.environ.get("MANYHANDS_WEB_SCREENSHOTS", tmp_path))
    try:
        with sync_api.sync_playwright() as playwright:
            chromium = launch_chromium(playwright, clip, CHROMIUM)
            # Separate contexts: two windows, as on a phone and a laptop.
            camera = chromium.new_context(viewport={"width": 480, "height": 560}).new_page()
            operator = chromium.new_context(viewport={"width": 1100, "height": 640}).new_page()
            camera.goto(web.url("camera"))
            operator.goto(web.url("operator"))
            assert camera.wait_for_function("window.cameraStats.state === 'connected'", timeout=20_000)
            assert wait_until(lambda: web.stats()["frames"] > 10)
            # Frames arrived and the pipeline calibrated on them.
            operator.wait_for_function("document.getElementById('mode').textContent === 'READY'", timeout=90_000)
            page = operator.evaluate("window.operatorStats")
            assert page["webgl"] and page["geoms"] > 10 and page["states"] > 0 and page["images"] > 0
            assert page["renders"] > 0  # the 3D view drew the scene
            assert page["lastState"]["landmarks"] is not None and len(page["lastState"]["poses"]) > 7 * 10
            operator.click("#start")
            operator.wait_for_function("document.getElementById('mode').textContent === 'RECORDING'",
                                       timeout=10_000)
            operator.wait_for_function("window.operatorStats.lastState.status.elapsed > 1.0", timeout=30_000)
            camera.wait_for_function("window.cameraStats.rttMs !== null && window.cameraStats.acked > 5")
            shots.mkdir(parents=True, exist_ok=True)
            operator.screenshot(path=str(shots / "operator.png"))
            camera.screenshot(path=str(shots / "camera.png"))
            operator.keyboard.press("w")  # save, by key
            operator.wait_for_function("document.getElementById('episodes').textContent === '1'", timeout=15_000)
            # A second camera is told it is busy; a wrong token is refused.
            other = chromium.new_context().new_page()
            other.goto(web.url("camera"))
            other.wait_for_function("window.cameraStats.state === 'busy'", timeout=15_000)
            assert "another camera" in other.text_content("#message")
            refused = chromium.new_context().new_page().goto(web.url("camera").replace("token=", "token=x"))
            assert refused.status == 403
            chromium.close()
    finally:
        web.stop_thread()
    results = web.controller.results
    assert results and results[0]["path"]
    episode = read_episode(results[0]["path"])
    assert len(episode) == results[0]["steps"] > 10 and np.mean(episode["confidence"]) > 0.5
    stats = web.stats()
    assert stats["token_refused"] >= 1 and stats["busy_refused"] >= 1
    assert stats["capture_to_sim_ms"]["recording"]["n"] > 5
    if shots != tmp_path:  # screenshots for the docs: small palette PNGs
        for name in ("operator.png", "camera.png"):
            shrink_png(shots / name)
    shutil.rmtree(tmp_path / "demos", ignore_errors=True)


@pytest.mark.browser
@browser
def test_a_plain_browser_streams_and_draws_in_two_windows(tmp_path: Path, hand_model: Path) -> None:
    """The benchmark's browser (no automation attached): both pages run in windows of their own."""
    clip = hand_clip(tmp_path / "hand.y4m", frames=30)
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0),
                     detector_factory=lambda hand: make_detector(hand_model, hand)).start_in_thread()
    try:
        with PlainChromium(clip, [web.url("camera"), web.url("operator")], tmp_path / "profile", CHROMIUM) as browser:
            # A page in a background tab would be throttled to about 1 frame a second.
            assert wait_until(lambda: web.stats()["camera_fps"] > 20 and web.stats()["operator_paint_fps"] > 5, 60)
            # The camera page reports its own counters once a second.
            assert wait_until(lambda: web.stats()["camera_page"].get("sent", 0) > 20, 10)
        assert browser.process.poll() is not None  # stopped on leaving the block
    finally:
        web.stop_thread()
