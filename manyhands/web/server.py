"""The browser console's web server (aiohttp): the two pages, their websockets, the token check.

Routes (every one needs the run's token, from ``?token=`` or the cookie the
first page load sets):

* ``/camera``, ``/operator``: the pages; ``/static/...`` their scripts and three.js;
* ``/ws/camera``: frames in (one camera at a time; a second one is told "busy");
* ``/ws/operator``: scene, state and camera image out, commands in (one operator at a time);
* ``/api/stats``: counters and latencies as JSON (for tests and the benchmark).

The event loop never does pipeline work: a frame is checked and handed to the
:class:`~manyhands.web.source.BrowserCameraSource` (decoding happens on the
pipeline's thread), and the pipeline posts its state back with
``call_soon_threadsafe``. Each page gets only the newest state, so a slow page
skips states instead of queueing them.

The token check, the pages and static files and the listening are
:class:`~manyhands.web.guarded.GuardedServer`'s, which ``manyhands deploy --console``
shares. What a client sends is bounded: static paths are looked up in a table of the
static folder's own files (:mod:`manyhands.web.static_files`), never joined onto
a filesystem path; text messages are bounded in size and depth before they are
parsed; a frame whose capture time is far from the server's clock is dropped
(``clock_dropped``); the numbers a page reports are finite and in range, or
dropped (``bad_messages``).
"""

from __future__ import annotations

import asyncio
import json
import logging
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from pathlib import Path
from typing import Any

from aiohttp import WSMsgType, web

from manyhands.web.controller import ConsoleConfig, ConsoleController, relocate_choices
from manyhands.web.guarded import GuardedServer, ServerOptions
from manyhands.web.protocol import (
    MAX_FRAME_BYTES,
    BadMessage,
    bounded,
    capture_time_ok,
    parse_frame,
    parse_text,
)
from manyhands.web.source import BrowserCameraSource

__all__ = ["Hub", "ServerOptions", "WebConsole"]
log = logging.getLogger(__name__)
SWITCH_INTERVAL_S = 0.001
OPERATOR_MAX_MSG = 1024 * 1024  # aiohttp closes a socket over this; our own 4 KiB check drops smaller ones
# The ranges a page's own figures must be in (else the message is dropped): ms, per second, counters.
MAX_RTT_MS, MAX_PAGE_FPS, MAX_COUNT = 60_000.0, 1_000.0, 1e12


class Hub:
    """Event-loop state: the connected pages, the newest scene and state, the counters."""

    def __init__(self) -> None:
        self.camera: web.WebSocketResponse | None = None
        self.operator: web.WebSocketResponse | None = None
        self.scene: dict | None = None
        self.state: tuple[dict, bytes | None] | None = None
        self.state_event = asyncio.Event()
        self.arrivals: deque[float] = deque(maxlen=120)
        self.counts = {"frames": 0, "bad_messages": 0, "rate_dropped": 0, "clock_dropped": 0, "busy_refused": 0,
                       "token_refused": 0, "static_refused": 0, "camera_connects": 0}
        self.notices: deque[dict] = deque(maxlen=8)  # warnings for the operator page, sent before the next state
        self.operator_fps = 0.0  # states the operator page received per second (it reports it)
        self.operator_paint_fps = 0.0  # and how often it drew them
        self.camera_rtt_ms: float | None = None
        self.camera_page: dict[str, Any] = {}  # the camera page's own counters (frames sent, skipped)
        self.error: str | None = None
        self._tokens, self._last_refill = 0.0, time.monotonic()

    def camera_fps(self) -> float:
        """Frames per second received over the last ~second and a half."""
        now = time.monotonic()
        recent = [t for t in self.arrivals if now - t < 1.5]
        if len(recent) < 2:
            return 0.0
        return (len(recent) - 1) / max(recent[-1] - recent[0], 1e-6)

    def post(self, kind: str, payload: dict, jpeg: bytes | None) -> None:
        """Take a message from the pipeline (runs on the event loop)."""
        if kind == "scene":
            self.scene = payload
            self.state = None
        elif kind == "error":
            self.error = payload.get("message")
            self.state = ({"type": "error", "message": self.error}, None)
        elif kind == "warning":  # queued, not the newest-only state: the next state must not hide it
            self.notices.append({"type": "warning", "message": payload.get("message")})
        else:
            self.state = (payload, jpeg)
            camera, seq = self.camera, payload.get("seq")
            if seq is not None and camera is not None and not camera.closed:
                # The camera page shows the round trip: its frame came back as a simulated state.
                asyncio.ensure_future(_send_quietly(camera, {"type": "ack", "seq": seq,
                                                             "latency_ms": payload.get("latency_ms")}))
        self.state_event.set()

    def accept_rate(self, max_fps: float) -> bool:
        """Whether a frame arriving now is within the rate bound (a token bucket: bursts of up to a second)."""
        now = time.monotonic()
        self._tokens = min(max_fps, self._tokens + (now - self._last_refill) * max_fps)
        self._last_refill = now
        if self._tokens < 1.0:
            return False
        self._tokens -= 1.0
        return True


class WebConsole(GuardedServer):
    """The server and the pipeline of one ``manyhands serve`` run."""

    command = "manyhands serve"
    index_page = "operator"

    def __init__(self, out_dir: Path, config: ConsoleConfig | None = None, options: ServerOptions | None = None,
                 detector_factory=None, seed: int = 0, session_config=None):
        super().__init__(options)
        self.out_dir = Path(out_dir)
        self.source = BrowserCameraSource(fps=self.options.camera_fps)
        self.hub: Hub | None = None
        self.controller = ConsoleController(self.source, self.out_dir, config or ConsoleConfig(), self._post,
                                            detector_factory or _default_detector, seed, session_config)

    # ------------------------------------------------------------------ running
    def _post(self, kind: str, payload: dict, jpeg: bytes | None) -> None:
        # Called from the pipeline thread; a loop already closed (shutdown) just drops the message.
        loop, hub = self.loop, self.hub
        if loop is None or hub is None or loop.is_closed():
            return
        try:
            loop.call_soon_threadsafe(hub.post, kind, payload, jpeg)
        except RuntimeError:
            pass

    def add_routes(self, app: web.Application) -> None:
        """The two pages, their websockets and the stats."""
        app.router.add_get("/camera", self.page_route("camera.html"))
        app.router.add_get("/operator", self.page_route("operator.html"))
        app.router.add_get("/ws/camera", self._ws_camera)
        app.router.add_get("/ws/operator", self._ws_operator)
        app.router.add_get("/api/stats", self._stats)

    def on_loop(self) -> None:
        """The hub lives on the event loop; the token and static counters are its counters."""
        self.hub = Hub()
        self.counts = self.hub.counts

    async def serve(self, ready: threading.Event | None = None, on_listening: Callable[[], None] | None = None) -> None:
        """Listen until :meth:`request_stop` (or cancellation), then shut the pipeline down cleanly.

        Raises UserError (one line) if the address cannot be listened on: the port in use, no such address.
        """
        # The event loop (receiving frames) and the pipeline thread share the GIL: with Python's
        # default 5 ms switch interval a frame can wait that long for the other thread.
        # The interval is process-wide: the caller's value is put back when the server stops.
        previous_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(previous_interval, SWITCH_INTERVAL_S))
        try:
            await super().serve(ready, on_listening)
        finally:
            sys.setswitchinterval(previous_interval)

    async def started(self) -> None:
        """Start the pipeline once the port is ours."""
        self.controller.start()

    async def stopping(self) -> None:
        """The pipeline first (it saves the episode in progress), then the sockets."""
        await asyncio.get_running_loop().run_in_executor(None, self.controller.stop)
        for ws in (self.hub.camera, self.hub.operator):
            if ws is not None and not ws.closed:
                await ws.close(code=1001, message=b"server stopped")

    async def _stats(self, request: web.Request) -> web.Response:
        return web.json_response(self.stats())

    @property
    def mode(self) -> str:
        """The session's mode now (calibrating, ready, recording, saved, discarded), cheaply."""
        session = self.controller.session
        return session._status.mode if session is not None else "starting"

    def stats(self) -> dict[str, Any]:
        """Counters, rates and latencies so far."""
        hub, controller = self.hub, self.controller
        session = controller.session
        return {
            **hub.counts,
            "camera_connected": hub.camera is not None,
            "operator_connected": hub.operator is not None,
            "camera_fps": hub.camera_fps(),
            "operator_fps": hub.operator_fps,
            "operator_paint_fps": hub.operator_paint_fps,
            "camera_rtt_ms": hub.camera_rtt_ms,
            "camera_page": hub.camera_page,
            "source": controller.source.stats.__dict__,
            "published": controller.sink.published,
            "capture_to_sim_ms": controller.sink.latency.summary(),
            "stages_ms": session.timer.summary() if session is not None else {},
            "mode": self.mode,
            "calibrated": controller.calibration is not None,
            "config": controller.config.to_dict(),
            "episodes": controller.results,
            "error": controller.error,
            "pipeline": controller.health(),
        }

    # ------------------------------------------------------------------ websockets
    async def _ws_camera(self, request: web.Request) -> web.WebSocketResponse:
        hub = self.hub
        # Oversized frames are dropped by our own check below; aiohttp's limit is only a backstop.
        # No permessage-deflate: JPEGs do not compress, and deflating 30 of them a second costs both ends CPU.
        ws = web.WebSocketResponse(max_msg_size=4 * MAX_FRAME_BYTES, heartbeat=10.0, compress=False)
        await ws.prepare(request)
        if hub.camera is not None:
            hub.counts["busy_refused"] += 1
            await ws.send_json({"type": "busy", "message": "busy: another camera is already streaming to this "
                                                           "console; close it first"})
            await ws.close(code=4409, message=b"busy")
            return ws
        hub.camera = ws
        hub.counts["camera_connects"] += 1
        self.source.set_connected(True)
        log.info("camera connected from %s", request.remote)
        await ws.send_json({"type": "welcome", "server": time.time() * 1000.0})
        try:
            async for msg in ws:
                try:
                    if msg.type == WSMsgType.BINARY:
                        now_ms = time.time() * 1000.0
                        frame = parse_frame(msg.data, received_ms=now_ms)
                        if not capture_time_ok(frame.capture_ms, now_ms):
                            # Not a clock estimate; the frame is dropped (its time would skew the latency).
                            hub.counts["clock_dropped"] += 1
                            if hub.counts["clock_dropped"] in (1, 10, 100) or hub.counts["clock_dropped"] % 1000 == 0:
                                log.warning("dropped camera frame(s) whose capture time is %.3g ms from the "
                                            "server's clock (%d so far)", frame.capture_ms - now_ms,
                                            hub.counts["clock_dropped"])
                            continue
                        if not hub.accept_rate(self.options.max_fps):
                            hub.counts["rate_dropped"] += 1
                            continue
                        hub.counts["frames"] += 1
                        hub.arrivals.append(time.monotonic())
                        self.source.push(frame)
                    elif msg.type == WSMsgType.TEXT:
                        await self._camera_message(ws, parse_text(msg.data))
                    elif msg.type == WSMsgType.ERROR:  # the connection failed: not the page's message
                        log.info("camera socket error: %s", ws.exception())
                    else:
                        raise BadMessage(f"unexpected websocket message of type {msg.type!r}")
                except BadMessage as exc:
                    hub.counts["bad_messages"] += 1
                    log.warning("dropped a camera message: %s", exc)
        finally:
            hub.camera = None
            self.source.set_connected(False)
            log.info("camera disconnected")
        return ws

    async def _camera_message(self, ws: web.WebSocketResponse, message: dict[str, Any]) -> None:
        """Answer a ping, or store the page's own figures (each bounded: a bad one drops the message)."""
        hub, kind = self.hub, message["type"]
        if kind == "ping":
            t = bounded(message.get("t"), -1e15, 1e15)  # a page clock in ms, echoed back
            if t is None:
                raise BadMessage("ping without a finite time")
            await ws.send_json({"type": "pong", "t": t, "server": time.time() * 1000.0})
        elif kind == "rtt":
            rtt = bounded(message.get("ms"), 0.0, MAX_RTT_MS)
            if rtt is None:
                raise BadMessage(f"rtt outside 0..{MAX_RTT_MS:.0f} ms")
            hub.camera_rtt_ms = rtt
            page: dict[str, Any] = {k: v for k in ("sent", "skipped")
                                    if (v := bounded(message.get(k), 0, MAX_COUNT)) is not None}
            if message.get("grab") in ("track", "video"):
                page["grab"] = message["grab"]
            hub.camera_page = page

    async def _ws_operator(self, request: web.Request) -> web.WebSocketResponse:
        hub = self.hub
        ws = web.WebSocketResponse(max_msg_size=OPERATOR_MAX_MSG, heartbeat=10.0, compress=False)
        await ws.prepare(request)
        if hub.operator is not None:
            hub.counts["busy_refused"] += 1
            await ws.send_json({"type": "busy", "message": "busy: another operator page is open on this console"})
            await ws.close(code=4409, message=b"busy")
            return ws
        hub.operator = ws
        sender = asyncio.create_task(self._send_states(ws))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:  # the connection failed (not the page's message): it ends here
                    log.info("operator socket error: %s", ws.exception())
                    continue
                try:
                    if msg.type != WSMsgType.TEXT:
                        raise BadMessage(f"unexpected websocket message of type {msg.type!r}")
                    self._operator_message(parse_text(msg.data))
                except (BadMessage, ValueError) as exc:
                    hub.counts["bad_messages"] += 1
                    log.warning("dropped an operator message: %s", exc)
        finally:
            sender.cancel()
            hub.operator = None
        return ws

    def _operator_message(self, message: dict[str, Any]) -> None:
        kind = message["type"]
        if kind == "command":
            self.controller.command(str(message.get("command")))
        elif kind == "configure":
            obj = message.get("object")
            if obj is not None and not isinstance(obj, str):  # a name or none; it is echoed in every state
                raise BadMessage("configure: the object is not a name")
            self.controller.configure(ConsoleConfig(task=str(message.get("task")), object=obj,
                                                    hand=str(message.get("hand", "any"))))
        elif kind == "stats":
            fps, paint = (bounded(message.get(k), 0.0, MAX_PAGE_FPS) for k in ("fps", "paint_fps"))
            if fps is None or (paint is None and "paint_fps" in message):
                raise BadMessage(f"stats outside 0..{MAX_PAGE_FPS:.0f} per second")
            self.hub.operator_fps = fps
            if paint is not None:
                self.hub.operator_paint_fps = paint
        else:
            raise BadMessage(f"unknown operator message type {kind!r}")

    async def _send_states(self, ws: web.WebSocketResponse) -> None:
        try:
            await self._send_states_until_closed(ws)
        except (ConnectionError, RuntimeError):  # the page went away mid-send
            pass

    async def _send_states_until_closed(self, ws: web.WebSocketResponse) -> None:
        hub = self.hub
        sent_scene = None
        last_camera: tuple | None = None
        choices_sent = False
        while not ws.closed:
            try:
                await asyncio.wait_for(hub.state_event.wait(), timeout=0.5)
            except TimeoutError:
                pass
            hub.state_event.clear()
            if hub.scene is not None and hub.scene is not sent_scene:
                sent_scene = hub.scene
                await ws.send_str(json.dumps(hub.scene))
                if not choices_sent:  # the page lists the task's own objects; added ones come after its scene
                    choices_sent = True
                    await ws.send_json({"type": "choices", "objects": list(relocate_choices())})
            while hub.notices:
                await ws.send_json(hub.notices.popleft())
            camera = (hub.camera is not None, round(hub.camera_fps(), 1), hub.camera_rtt_ms)
            if camera != last_camera:  # also while the pipeline waits for a camera and posts nothing
                last_camera = camera
                await ws.send_json({"type": "camera", "connected": camera[0], "fps": camera[1], "rtt_ms": camera[2]})
            state, hub.state = hub.state, None
            if state is None:
                continue
            payload, jpeg = state
            payload = {**payload, "camera_connected": camera[0], "camera_fps": camera[1], "has_image": jpeg is not None}
            await ws.send_str(json.dumps(payload))
            if jpeg is not None:
                await ws.send_bytes(jpeg)


async def _send_quietly(ws: web.WebSocketResponse, message: dict) -> None:
    # A page that closed between the check and the send is no error.
    try:
        await ws.send_json(message)
    except (ConnectionError, RuntimeError):
        pass


def _default_detector(hand: str):
    from manyhands.web.controller import make_detector

    return make_detector(None, hand)
