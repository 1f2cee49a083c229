"""The browser console against hostile or broken input: static paths, the token, odd numbers, bad clocks,
deep JSON, a failing stage, a port in use, bad command-line values.

HTTP probes go over a raw socket so that the request line reaches the server
exactly as written (aiohttp's client would normalise ``..`` and ``//``). The
consoles use a detector that never finds a hand (or one that fails on purpose):
these tests are about the server and the loop, not about detection.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import shutil
import socket
import threading
import time
from importlib import resources
from pathlib import Path

import aiohttp
import cv2
import numpy as np
import pytest
from conftest import wait_until

from manyhands.errors import UserError
from manyhands.perception.types import CameraFrame, LandmarkFrame
from manyhands.web import controller as controller_module
from manyhands.web.controller import ConsoleConfig
from manyhands.web.fakecam import CHROMIUM_FLAGS, find_chromium
from manyhands.web.protocol import (
    BadMessage,
    bounded,
    decode_jpeg,
    encode_frame,
    nests_deeper,
    parse_frame,
    parse_text,
)
from manyhands.web.server import ServerOptions, WebConsole
from manyhands.web.source import BrowserCameraSource
from manyhands.web.static_files import StaticFiles

SECRET = "SECRET-MARKER-3f9c"  # the content of the file outside the static folder
JPEG = cv2.imencode(".jpg", np.full((480, 640, 3), 90, np.uint8))[1].tobytes()


class ClockDetector:
    """Never finds a hand; records the timestamps it was given and, optionally, fails its first calls."""

    def __init__(self, hand: str = "any", fail_first: int = 0):
        self.timestamps: list[float] = []
        self.fail_first = fail_first

    def detect(self, frame: CameraFrame) -> LandmarkFrame:
        """No hand; raises for the first ``fail_first`` frames."""
        if self.fail_first > 0:
            self.fail_first -= 1
            raise RuntimeError("simulated detector crash")
        self.timestamps.append(frame.timestamp)
        return LandmarkFrame.missing(frame.timestamp, frame.index, frame.size)


async def _raw_get(port: int, target: str, headers: str = "") -> tuple[int, bytes]:
    """GET ``target`` exactly as written; the status code and the body (0 if the server hung up)."""
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(f"GET {target} HTTP/1.1\r\nHost: 127.0.0.1\r\n{headers}Connection: close\r\n\r\n"
                 .encode("latin-1", "backslashreplace"))
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    head, _, body = data.partition(b"\r\n\r\n")
    status = int(head.split(b" ")[1]) if head.startswith(b"HTTP/") else 0
    return status, body


@pytest.fixture(scope="module")
def static_copy(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the static folder with traps: links out of it, a hidden file; a secret file beside it."""
    base = tmp_path_factory.mktemp("web")
    (base / "secret.txt").write_text(SECRET)
    (base / "outside").mkdir()
    (base / "outside" / "secret.txt").write_text(SECRET)
    static = base / "static"
    with resources.as_file(resources.files("manyhands.web") / "static") as package_static:
        shutil.copytree(package_static, static)
    (static / "link.txt").symlink_to(base / "secret.txt")  # a file link out of the folder
    (static / "linkdir").symlink_to(base / "outside", target_is_directory=True)  # a folder link out of it
    (static / "vendor" / "up.txt").symlink_to("../../secret.txt")  # relative, two levels up
    (static / ".hidden").write_text(SECRET)
    (static / "swapped.js").write_text("// served until it is swapped for a link\n")
    return static


@pytest.fixture(scope="module")
def console(static_copy: Path):
    """One console for the probes (its static folder: the copy with traps); ``made``: its detectors."""
    made: list[ClockDetector] = []

    def factory(hand: str) -> ClockDetector:
        made.append(ClockDetector(hand))
        return made[-1]

    web = WebConsole(static_copy.parent / "demos", ConsoleConfig(), ServerOptions(port=0, static_dir=static_copy),
                     detector_factory=factory).start_in_thread()
    web.made = made
    yield web
    web.stop_thread()


# ------------------------------------------------------------------ static files


PATH_TRICKS = [
    "/static//etc/passwd",  # an absolute part: joinpath used to drop the static root
    "/static/%2Fetc/passwd",  # the same, its slash encoded
    "/static/%2F{secret}",  # an absolute path to a file that exists
    "/static/..%2F..%2Fserver.py",  # encoded slashes around dot segments
    "/static/..%2Fsecret.txt",
    "/static/%2e%2e/%2e%2e/server.py",  # encoded dots
    "/static/%2e%2e/secret.txt",
    "/static/..\\secret.txt",  # a backslash (a separator on Windows)
    "/static/..%5Csecret.txt",  # and encoded
    "/static/%5C..%5C..%5Csecret.txt",
    "/static/vendor/../../secret.txt",  # dot segments the router sees
    "/static/vendor/..%2F..%2Fsecret.txt",
    "/static/./camera.js/../../secret.txt",
    "/static/link.txt",  # a symlink in the folder that points outside
    "/static/linkdir/secret.txt",  # a symlinked folder that points outside
    "/static/vendor/up.txt",
    "/static/.hidden",  # hidden names
    "/static/vendor/.%2e/.%2e/secret.txt",
    "/static/camera.js%00",  # NUL
    "/static/camera.js%00.png",
    "/static/%00/etc/passwd",
    "/static/C:%5Csecret.txt",  # a drive
    "/static/~/secret.txt",
    "/static/" + "a/" * 3000 + "secret.txt",  # very long: over the file-name limit once joined
    "/static/" + "b" * 20000,  # longer than aiohttp's request line limit
    "/static/",
    "/static/vendor",  # a folder, not a file
]


def test_static_files_come_only_from_inside_the_static_folder(console: WebConsole, static_copy: Path) -> None:
    token = console.options.token
    secret_path = str(static_copy.parent / "secret.txt").lstrip("/")
    server_source = (Path(__file__).parents[1] / "manyhands" / "web" / "server.py").read_bytes()

    async def scenario():
        results = {}
        for trick in PATH_TRICKS:
            target = trick.format(secret=secret_path)
            results[trick] = await _raw_get(console.port, f"{target}?token={token}")
        good = {name: await _raw_get(console.port, f"/static/{name}?token={token}")
                for name in ("camera.js", "style.css", "vendor/three/VERSION", "%63amera.js")}
        return results, good

    results, good = asyncio.run(scenario())
    for trick, (status, body) in results.items():
        assert status in (400, 403, 404, 414, 431), (trick[:80], status)
        assert SECRET.encode() not in body and b"root:" not in body and b"class WebConsole" not in body, trick[:80]
    assert console.stats()["static_refused"] >= len(PATH_TRICKS) - 2  # all but the ones aiohttp refuses itself
    # The real files still serve, with their content.
    assert good["camera.js"] == (200, (static_copy / "camera.js").read_bytes())
    assert good["%63amera.js"][0] == 200  # an encoded ordinary letter is that letter
    assert good["style.css"][0] == 200 and good["vendor/three/VERSION"][0] == 200
    assert server_source not in (body for _, body in results.values())


def test_a_file_swapped_for_a_link_after_start_is_refused(console: WebConsole, static_copy: Path) -> None:
    token = console.options.token
    assert asyncio.run(_raw_get(console.port, f"/static/swapped.js?token={token}"))[0] == 200
    (static_copy / "swapped.js").unlink()
    (static_copy / "swapped.js").symlink_to(static_copy.parent / "secret.txt")
    status, body = asyncio.run(_raw_get(console.port, f"/static/swapped.js?token={token}"))
    assert status == 404 and SECRET.encode() not in body


def test_the_static_table_holds_only_plain_files_inside(static_copy: Path) -> None:
    files = StaticFiles(static_copy)
    assert {"camera.js", "operator.html", "vendor/three/three.module.min.js"} <= set(files.files)
    assert not {"link.txt", "linkdir/secret.txt", "vendor/up.txt", ".hidden"} & set(files.files)
    assert all(files.root in p.resolve().parents for p in files.files.values())
    assert files.lookup("/etc/passwd") is None and files.lookup("vendor/../camera.js") is None
    assert files.lookup("camera.js\\..\\..\\secret.txt") is None and files.lookup("x" * 10_000) is None
    assert files.content_type("camera.js") == "text/javascript"


def test_every_route_needs_the_token_and_odd_paths_are_not_found(console: WebConsole,
                                                                caplog: pytest.LogCaptureFixture) -> None:
    token = console.options.token
    routes = ["/", "/camera", "/operator", "/static/camera.js", "/static//etc/passwd", "/api/stats", "/ws/camera",
              "/ws/operator", "/nowhere", "/camera%0Aforged%20log%20line"]

    async def scenario():
        refused = {route: await _raw_get(console.port, route) for route in routes}
        odd_tokens = {t: await _raw_get(console.port, f"/api/stats?token={t}")
                      for t in ("", "%00", "%C3%A9" * 50, token[:-1], token + "x", "x" * 5000)}
        wrong_cookie = await _raw_get(console.port, "/api/stats", headers="Cookie: manyhands_token=nope\r\n")
        odd = {p: await _raw_get(console.port, f"{p}?token={token}")
               for p in ("/camera/../../etc/passwd", "/operator%2F..%2F..%2Fetc%2Fpasswd",
                         "/api/stats/..%2F..%2Fetc%2Fpasswd", "/ws/camera/..%2F..", "/api/stats%00", "//etc/passwd")}
        cookie_ok = await _raw_get(console.port, "/api/stats", headers=f"Cookie: manyhands_token={token}\r\n")
        return refused, odd_tokens, wrong_cookie, odd, cookie_ok

    with caplog.at_level(logging.WARNING, logger="manyhands.web.server"):
        refused, odd_tokens, wrong_cookie, odd, cookie_ok = asyncio.run(scenario())
    for route, (status, body) in {**refused, **odd_tokens, "cookie": wrong_cookie}.items():
        assert status == 403 and b"missing or wrong token" in body, (route[:40], status)
    for path, (status, body) in odd.items():
        assert status in (400, 404), (path, status)
        assert b"root:" not in body
    assert cookie_ok[0] == 200 and json.loads(cookie_ok[1])["token_refused"] >= len(routes)
    # A refused path is logged on one line, escaped: a client cannot forge log lines.
    forged = [r.getMessage() for r in caplog.records if "forged" in r.getMessage()]
    assert forged and all("\n" not in line for line in forged)


def test_beyond_localhost_the_token_is_still_required(tmp_path: Path) -> None:
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(host="0.0.0.0", port=0),
                     detector_factory=lambda hand: ClockDetector(hand)).start_in_thread()
    try:
        assert asyncio.run(_raw_get(web.port, "/api/stats"))[0] == 403
        assert asyncio.run(_raw_get(web.port, "/camera?token=guess"))[0] == 403
        assert asyncio.run(_raw_get(web.port, f"/api/stats?token={web.options.token}"))[0] == 200
        assert len(web.options.token) >= 24  # 18 random bytes
    finally:
        web.stop_thread()


# ------------------------------------------------------------------ client numbers and JSON


def test_text_messages_are_bounded_before_they_are_parsed() -> None:
    for text in ("[" * 100_000, "[" * 2000, "{" * 3000, '{"type": "x", "a": ' + "[" * 9 + "]" * 9 + "}",
                 '{"type": "rtt", "ms": NaN}', '{"type": "rtt", "ms": Infinity}', '{"type": "rtt", "ms": -Infinity}'):
        with pytest.raises(BadMessage):
            parse_text(text)
    # Brackets inside strings are not nesting; nor are escaped quotes the end of a string.
    assert parse_text('{"type": "ping", "t": 1, "s": "' + "[" * 50 + '"}')["t"] == 1
    assert parse_text('{"type": "ping", "s": "\\"[[[[[[[[[[[[\\"", "a": [[1]]}')["a"] == [[1]]
    assert not nests_deeper('{"a": [[1]]}', 3) and nests_deeper('{"a": [[1]]}', 2) and nests_deeper("[" * 9, 8)
    assert not nests_deeper('["[[[[[[[[[[", "\\\\", "]"]', 1)  # an escaped backslash ends before the quote
    assert parse_text('{"type": "x", "a": ' + "[" * 7 + "]" * 7 + "}")["type"] == "x"


def test_client_numbers_are_bounded() -> None:
    for bad in (float("nan"), math.inf, -math.inf, 1e300, -1.0, True, "5", None, [1], 2**2000):
        assert bounded(bad, 0.0, 1000.0) is None, bad
    assert bounded(12, 0.0, 1000.0) == 12.0 and bounded(0.5, 0.0, 1.0) == 0.5


def test_odd_values_and_deep_json_on_both_sockets_are_dropped_and_the_sockets_live_on(console: WebConsole) -> None:
    base, token = f"ws://127.0.0.1:{console.port}", console.options.token
    before = console.stats()["bad_messages"]

    async def scenario():
        async with aiohttp.ClientSession() as http:
            camera = await http.ws_connect(f"{base}/ws/camera?token={token}")
            assert (await camera.receive_json())["type"] == "welcome"
            operator = await http.ws_connect(f"{base}/ws/operator?token={token}")
            await camera.send_json({"type": "rtt", "ms": 42.5, "sent": 10, "skipped": 1, "grab": "track"})
            bad_camera = ["[" * 100_000, "[" * 2000, '{"type": "rtt", "ms": NaN}',
                          json.dumps({"type": "rtt", "ms": 1e300, "sent": 5}), json.dumps({"type": "rtt", "ms": -3}),
                          json.dumps({"type": "rtt", "ms": "12"}), json.dumps({"type": "ping", "t": "soon"}),
                          '{"type": "ping", "t": Infinity}']
            for text in bad_camera:
                await camera.send_str(text)
            await camera.send_json({"type": "rtt", "ms": 7, "sent": -5, "skipped": 1e300, "grab": "x" * 100})
            await camera.send_json({"type": "ping", "t": 5})
            pong = await asyncio.wait_for(camera.receive_json(), 10)
            await operator.send_json({"type": "stats", "fps": 12, "paint_fps": 7})
            bad_operator = ["[" * 100_000, "[" * 2000, json.dumps({"type": "stats", "fps": 1e300}),
                            json.dumps({"type": "stats", "fps": 10, "paint_fps": -1}),
                            json.dumps({"type": "stats", "fps": True}), '{"type": "stats", "fps": NaN}',
                            json.dumps({"type": "configure", "task": "door", "object": [[1]]}),
                            json.dumps({"type": "configure", "task": "../../etc", "object": None}),
                            json.dumps({"type": "command", "command": ["start"]})]
            for text in bad_operator:
                await operator.send_str(text)
            await operator.send_bytes(b"\x00" * 10)
            await asyncio.sleep(0.5)
            alive = (not camera.closed, not operator.closed)
            await operator.send_json({"type": "stats", "fps": 20, "paint_fps": 9})  # still heard
            await asyncio.sleep(0.3)
            await camera.close()
            await operator.close()
            return pong, alive, len(bad_camera) + len(bad_operator) + 1

    pong, alive, n_bad = asyncio.run(scenario())
    stats = console.stats()
    assert pong["type"] == "pong" and pong["t"] == 5 and alive == (True, True)
    assert stats["bad_messages"] - before == n_bad, stats
    assert stats["camera_rtt_ms"] == 7.0 and stats["camera_page"] == {}  # the last rtt: its bad counters dropped
    assert stats["operator_fps"] == 20 and stats["operator_paint_fps"] == 9
    assert console.controller.alive and console.controller.config.task == "relocate"


def test_capture_times_far_from_the_server_clock_are_dropped_and_the_detector_keeps_its_own_clock(
        console: WebConsole) -> None:
    url = f"ws://127.0.0.1:{console.port}/ws/camera?token={console.options.token}"
    assert wait_until(lambda: console.stats()["mode"] == "calibrating")
    before = console.stats()
    used_before = console.controller.source.stats.used

    async def scenario():
        async with aiohttp.ClientSession() as http:
            camera = await http.ws_connect(url)
            await camera.receive_json()
            now = time.time() * 1000
            for seq, t in enumerate((1e300, -1e300, 0.0, now + 20_000, now - 120_000, float("nan"))):
                await camera.send_bytes(encode_frame(seq, t, 640, 480, JPEG))
            await asyncio.sleep(0.3)
            sent_at = []
            for seq in range(10):
                # In the window, but 30 s old: the detector must not see the page's clock.
                await camera.send_bytes(encode_frame(100 + seq, time.time() * 1000 - 30_000, 640, 480, JPEG))
                sent_at.append(time.monotonic())
                await asyncio.sleep(0.06)
            await asyncio.sleep(0.5)
            await camera.close()
            return sent_at

    sent_at = asyncio.run(scenario())
    stats = console.stats()
    assert stats["clock_dropped"] - before["clock_dropped"] == 5
    assert stats["bad_messages"] - before["bad_messages"] == 1  # NaN is no time at all
    assert stats["frames"] - before["frames"] == 10
    assert wait_until(lambda: console.controller.source.stats.used - used_before >= 5)
    detector = console.made[-1]
    stamps = np.array(detector.timestamps)
    assert np.all(np.diff(stamps) > 0)  # strictly increasing
    # Server clock at receipt: seconds since the source started, as the frames arrived (not 30 s earlier).
    expected = sent_at[-1] - console.controller.source._mono_origin
    assert abs(stamps[-1] - expected) < 2.0, (stamps[-1], expected)
    assert console.controller.alive and stats["pipeline"]["restarts"] == 0


def test_the_source_stamps_frames_with_its_own_clock_whatever_the_capture_time() -> None:
    source = BrowserCameraSource(fps=30).open()
    source.set_connected(True)
    stamps = []
    for capture in (1e300, -1e300, 0.0, source.clock_origin_ms + 5):
        source.push(parse_frame(encode_frame(1, capture, 640, 480, JPEG)))
        stamps.append(source.read().timestamp)
    assert all(0 <= s < 60 for s in stamps) and np.all(np.diff(stamps) > 0)
    source.finish()


def test_a_jpeg_that_declares_a_huge_image_is_refused_before_decoding() -> None:
    bomb = bytearray(JPEG)
    sof = next(i for i in range(2, len(bomb) - 1) if bomb[i] == 0xFF and bomb[i + 1] == 0xC0)
    bomb[sof + 5:sof + 9] = (30000).to_bytes(2, "big") * 2  # height, width: 2.7 GB once decoded
    message = parse_frame(encode_frame(1, 0.0, 640, 480, bytes(bomb)))
    start = time.perf_counter()
    with pytest.raises(BadMessage, match="JPEG is 30000x30000, header says 640x480"):
        decode_jpeg(message)
    assert time.perf_counter() - start < 0.05
    assert decode_jpeg(parse_frame(encode_frame(1, 0.0, 640, 480, JPEG))).shape == (480, 640, 3)


# ------------------------------------------------------------------ a failing stage


def _operator_messages_until(ws, predicate, timeout: float):
    async def collect():
        seen = []
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            try:
                msg = await asyncio.wait_for(ws.receive(), max(end - time.monotonic(), 0.01))
            except TimeoutError:
                break
            if msg.type == aiohttp.WSMsgType.TEXT:
                seen.append(json.loads(msg.data))
                if predicate(seen[-1]):
                    break
        return seen
    return collect()


async def _stream(http, url: str, seconds: float) -> None:
    camera = await http.ws_connect(url)
    await camera.receive_json()
    end, seq = time.monotonic() + seconds, 0
    with contextlib.suppress(ConnectionError, aiohttp.ClientError):  # the server stopped first
        while time.monotonic() < end and not camera.closed:
            await camera.send_bytes(encode_frame(seq, time.time() * 1000, 640, 480, JPEG))
            seq += 1
            await asyncio.sleep(1 / 30)
    await camera.close()


def test_a_detector_that_fails_is_restarted_and_the_page_is_told(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(controller_module, "RESTART_BACKOFF_S", (0.05, 0.2))
    made: list[ClockDetector] = []

    def factory(hand):
        made.append(ClockDetector(hand, fail_first=1 if not made else 0))
        return made[-1]

    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0), detector_factory=factory)
    web.start_in_thread()
    base, token = f"ws://127.0.0.1:{web.port}", web.options.token

    async def scenario():
        async with aiohttp.ClientSession() as http:
            operator = await http.ws_connect(f"{base}/ws/operator?token={token}")
            camera = asyncio.create_task(_stream(http, f"{base}/ws/camera?token={token}", 6))
            seen = await _operator_messages_until(
                operator, lambda m: m.get("type") == "state" and m.get("warning"), 15)
            camera.cancel()
            await operator.close()
            return seen

    try:
        seen = asyncio.run(scenario())
        stats = web.stats()
    finally:
        web.stop_thread()
    warnings = [m for m in seen if m["type"] == "warning"]
    assert warnings and "detection failed (RuntimeError: simulated detector crash)" in warnings[0]["message"]
    assert any(m["type"] == "state" and "restarted" in (m.get("warning") or "") for m in seen)
    assert len(made) == 2 and made[1].timestamps  # a fresh detector took over and saw frames
    assert stats["pipeline"]["restarts"] == 1 and stats["pipeline"]["error"] is None
    assert "simulated detector crash" in stats["pipeline"]["failures"][0]
    assert stats["error"] is None and stats["pipeline"]["alive"]


def test_a_stage_that_keeps_failing_stops_and_a_command_tries_again(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(controller_module, "RESTART_BACKOFF_S", (0.01, 0.02))
    monkeypatch.setattr(controller_module, "RESTART_LIMIT", 2)
    made: list[ClockDetector] = []

    def factory(hand):
        made.append(ClockDetector(hand, fail_first=10**9 if len(made) < 3 else 0))
        return made[-1]

    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0), detector_factory=factory)
    web.start_in_thread()
    base, token = f"ws://127.0.0.1:{web.port}", web.options.token

    async def scenario():
        async with aiohttp.ClientSession() as http:
            operator = await http.ws_connect(f"{base}/ws/operator?token={token}")
            camera = asyncio.create_task(_stream(http, f"{base}/ws/camera?token={token}", 20))
            seen = await _operator_messages_until(operator, lambda m: m.get("type") == "error", 15)
            await asyncio.to_thread(wait_until, lambda: not web.controller.alive, 5)
            stopped = (web.controller.alive, web.stats()["pipeline"]["restarts"])
            await operator.send_json({"type": "command", "command": "recalibrate"})
            back = await asyncio.to_thread(wait_until, lambda: len(made) == 4 and made[3].timestamps, 15)
            camera.cancel()
            await operator.close()
            return seen, stopped, back

    try:
        seen, stopped, back = asyncio.run(scenario())
        stats = web.stats()
    finally:
        web.stop_thread()
    errors = [m for m in seen if m["type"] == "error"]
    assert errors and "gave up after 2 restarts" in errors[0]["message"], seen[-3:]
    assert stopped == (False, 2)
    assert back and stats["pipeline"]["alive"] and stats["error"] is None


def test_a_detector_that_cannot_be_made_is_reported_as_such(tmp_path: Path, monkeypatch) -> None:
    monkeypatch.setattr(controller_module, "RESTART_BACKOFF_S", (0.01, 0.02))
    calls: list[str] = []

    def factory(hand):
        calls.append(hand)
        if len(calls) == 1:
            raise FileNotFoundError("no hand model at /nowhere/hand_landmarker.task")
        return ClockDetector(hand)

    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0), detector_factory=factory)
    web.start_in_thread()
    try:
        assert wait_until(lambda: len(calls) == 2 and web.stats()["mode"] == "calibrating", 15)
        health = web.stats()["pipeline"]
    finally:
        web.stop_thread()
    assert health["restarts"] == 1 and health["alive"]
    assert health["failures"] == [
        "starting the detector failed (FileNotFoundError: no hand model at /nowhere/hand_landmarker.task)"]


# ------------------------------------------------------------------ listening and the command line


def test_a_port_in_use_is_one_clear_error(tmp_path: Path) -> None:
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=port),
                         detector_factory=lambda hand: ClockDetector(hand))
        with pytest.raises(UserError, match=f"port {port} is in use on 127.0.0.1; pass --port"):
            web.start_in_thread()
    assert not web.controller.alive


def test_serve_with_a_port_in_use_prints_one_line_and_exits_2(tmp_path: Path, monkeypatch, capsys) -> None:
    from manyhands.cli.main import main
    from manyhands.perception import hand_model_file

    monkeypatch.setattr(hand_model_file, "resolve_hand_model", lambda path: tmp_path / "model.task")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        code = main(["serve", "--port", str(port), "--no-qr", "--out", str(tmp_path / "demos")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2
    assert err[-1] == (f"manyhands: error: port {port} is in use on 127.0.0.1; pass --port with another one "
                       "(0 picks a free one)")
    assert not any("Traceback" in line for line in err)


@pytest.mark.parametrize("argv, message", [
    (["--port", "70000"], "port 70000 is outside 0..65535"),
    (["--port", "http"], "'http' is not a port number"),
    (["--port", "-1"], "port -1 is outside 0..65535"),
    (["--host", "bad host!"], "is not an IP address or a host name"),
    (["--host", ""], "is not an IP address or a host name"),
    (["--seed", "-3"], "seed -3 is negative"),
])
def test_bad_serve_arguments_are_one_line(argv, message, capsys) -> None:
    from manyhands.cli.main import main

    with pytest.raises(SystemExit) as exited:
        main(["serve", *argv])
    assert exited.value.code == 2
    assert message in capsys.readouterr().err.strip().splitlines()[-1]


def test_serve_refuses_a_file_as_the_output_folder(tmp_path: Path, capsys) -> None:
    from manyhands.cli.main import main

    (tmp_path / "demos").write_text("not a folder")
    assert main(["serve", "--out", str(tmp_path / "demos"), "--no-qr"]) == 2
    assert capsys.readouterr().err.strip() == f"manyhands: error: --out {tmp_path / 'demos'} is a file, not a folder"


def test_an_address_not_on_this_machine_is_one_clear_error(tmp_path: Path) -> None:
    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(host="192.0.2.1", port=0),
                     detector_factory=lambda hand: ClockDetector(hand))
    with pytest.raises(UserError, match="192.0.2.1"):
        web.start_in_thread()


# ------------------------------------------------------------------ the operator page shows it

CHROMIUM = find_chromium()


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: run scripts/install_chromium.sh")
def test_the_operator_page_shows_that_a_stage_was_restarted(tmp_path: Path, monkeypatch) -> None:
    sync_api = pytest.importorskip("playwright.sync_api")
    monkeypatch.setattr(controller_module, "RESTART_BACKOFF_S", (0.05, 0.2))
    made: list[ClockDetector] = []

    def factory(hand):
        made.append(ClockDetector(hand, fail_first=1 if not made else 0))
        return made[-1]

    web = WebConsole(tmp_path / "demos", ConsoleConfig(), ServerOptions(port=0), detector_factory=factory)
    web.start_in_thread()

    async def stream() -> None:
        async with aiohttp.ClientSession() as http:
            await _stream(http, f"ws://127.0.0.1:{web.port}/ws/camera?token={web.options.token}", 20)

    camera = threading.Thread(target=lambda: asyncio.run(stream()), daemon=True)
    try:
        with sync_api.sync_playwright() as playwright:
            chromium = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_FLAGS))
            page = chromium.new_page()
            page.goto(web.url("operator"))
            page.wait_for_function("window.operatorStats && window.operatorStats.geoms > 0", timeout=30_000)
            camera.start()
            page.wait_for_function("document.getElementById('alert').textContent.includes('restarted')",
                                   timeout=30_000)
            text = page.text_content("#alert")
            chromium.close()
    finally:
        web.stop_thread()
        camera.join(30)
    assert "detection failed (RuntimeError: simulated detector crash)" in text
    assert web.controller.restarts == 1 and len(made) == 2
