"""The e-stop page of ``manyhands deploy --console`` alone: the token, bad messages, its errors, the page in Chromium.

Probed like ``manyhands serve``'s console (tests/test_web_security.py): every route needs
the token (here from the machine's own network address), bad messages are dropped and the
stop still works after them. The stop end to end on the twin: tests/test_deploy_estop.py.
"""

from __future__ import annotations

import asyncio
import json
import socket

import aiohttp
import numpy as np
import pytest

from manyhands.cli.main import main
from manyhands.web.deploy_console import DeployConsole
from manyhands.web.guarded import ServerOptions


@pytest.fixture
def console():
    stops: list[str] = []
    web = DeployConsole(stops.append, ServerOptions(port=0)).start_in_thread()
    web.stops = stops
    yield web
    web.stop_thread()


async def _raw_get(host: str, port: int, target: str) -> int:
    """GET ``target`` exactly as written; the status code (0 if the server hung up)."""
    reader, writer = await asyncio.open_connection(host, port)
    writer.write(f"GET {target} HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n".encode("latin-1"))
    await writer.drain()
    data = await asyncio.wait_for(reader.read(), 10)
    writer.close()
    return int(data.split(b" ")[1]) if data.startswith(b"HTTP/") else 0


def test_the_console_needs_the_token_beyond_localhost(tmp_path):
    """Listening on every address, a request from this machine's network address without the token is refused."""
    from manyhands.web.tls import local_addresses

    stops: list[str] = []
    web = DeployConsole(stops.append, ServerOptions(host="0.0.0.0", port=0)).start_in_thread()
    host = (local_addresses() or ["127.0.0.1"])[0]  # a non-loopback address where the machine has one
    token = web.options.token
    try:
        refused = {route: asyncio.run(_raw_get(host, web.port, route))
                   for route in ("/", "/deploy", "/api/state", "/ws/deploy", "/static/deploy.js",
                                 "/deploy?token=guess", f"/api/state?token={token[:-1]}")}
        allowed = {route: asyncio.run(_raw_get(host, web.port, f"{route}?token={token}"))
                   for route in ("/deploy", "/api/state", "/static/deploy.js")}
    finally:
        web.stop_thread()
    assert set(refused.values()) == {403}, refused
    assert set(allowed.values()) == {200}, allowed
    assert web.counts["token_refused"] == len(refused) and not stops


def test_bad_messages_are_dropped_and_the_stop_still_works(console):
    base = f"ws://127.0.0.1:{console.port}/ws/deploy?token={console.options.token}"
    bad = ["[" * 100_000, "[" * 2000, '{"type": "estop"', "[1, 2]", '{"type": 5}', '{"kind": "estop"}',
           '{"type": "ESTOP"}', '{"type": "start"}', '{"type": "estop", "x": NaN}', "estop"]

    async def scenario():
        async with aiohttp.ClientSession() as http:
            page = await http.ws_connect(base)
            other = await http.ws_connect(base)
            for text in bad:
                await page.send_str(text)
            await page.send_bytes(b'{"type": "estop"}')  # binary: not the protocol
            await asyncio.sleep(0.5)
            alive = not page.closed and not console.stops
            console.publish({"phase": "running", "episode": 0, "step": 7, "value": np.float32(1.5)})
            state = None
            while state is None or state.get("step") != 7:
                state = json.loads((await asyncio.wait_for(page.receive(), 5)).data)
            await page.send_json({"type": "estop"})
            acks = []
            for ws in (page, other):  # every page hears of the stop
                while True:
                    message = json.loads((await asyncio.wait_for(ws.receive(), 5)).data)
                    if message["type"] == "estop":
                        acks.append(message)
                        break
            await page.close()
            await other.close()
            return alive, state, acks

    alive, state, acks = asyncio.run(scenario())
    assert alive and state["value"] == 1.5 and state["type"] == "state"
    assert console.counts["bad_messages"] == len(bad) + 1
    assert console.stops == ["web console (127.0.0.1)"] and console.counts["estops"] == 1
    assert [a["reason"] for a in acks] == ["web console (127.0.0.1)"] * 2


def test_a_console_port_in_use_and_bad_addresses_are_one_line(tmp_path, capsys):
    run = tmp_path / "run"  # never read: the console starts (or fails) before the run is loaded
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["deploy", str(run), "--dry-run", "--console", str(port)]) == 2
    assert capsys.readouterr().err.strip().splitlines()[-1] == (
        f"manyhands: error: port {port} is in use on 127.0.0.1; pass --console with another one (0 picks a free one)")
    for bad, message in (("70000", "outside 0..65535"), ("host:", "not a port number"), (":80", "a host before"),
                         ("::1:80", "in brackets"), ("bad host!:80", "not an IP address")):
        with pytest.raises(SystemExit) as exited:
            main(["deploy", str(run), "--console", bad])
        assert exited.value.code == 2
        assert message in capsys.readouterr().err.strip().splitlines()[-1], bad


# ------------------------------------------------------------------ the page in a browser

CHROMIUM = None
try:
    from manyhands.web.fakecam import CHROMIUM_FLAGS, find_chromium

    CHROMIUM = find_chromium()
except ImportError:  # the web extra's helpers missing: the browser test skips below
    CHROMIUM_FLAGS = ()


@pytest.mark.browser
@pytest.mark.skipif(CHROMIUM is None, reason="no Chromium: run scripts/install_chromium.sh")
def test_space_on_the_page_stops_and_the_page_says_so(console):
    sync_api = pytest.importorskip("playwright.sync_api")
    console.publish({"phase": "running", "robot": "twin", "task": "relocate", "object": "tomato_soup_can",
                     "episode": 0, "episodes": 1, "step": 12, "steps": 200, "elapsed_s": 0.3, "slow": False,
                     "event_counts": {"velocity": 3}, "last_events": [{"t": 1.0, "kind": "velocity",
                                                                        "detail": "arm step limited"}]})
    with sync_api.sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=CHROMIUM, headless=True, args=list(CHROMIUM_FLAGS))
        page = chromium.new_page()
        page.goto(console.url("deploy"))
        page.wait_for_function("window.deployStats.connected && window.deployStats.states > 0", timeout=20_000)
        assert page.text_content("#step") == "12 of 200" and "velocity 3" in page.text_content("#counts")
        assert not page.is_disabled("#stop")
        page.keyboard.press("Space")
        page.wait_for_function("window.deployStats.stopped !== null", timeout=10_000)
        assert "STOPPED" in page.text_content("#banner") and page.is_disabled("#stop")
        chromium.close()
    assert console.stops == ["web console (127.0.0.1)"]
