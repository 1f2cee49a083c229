"""``manyhands deploy --console``: the operator's e-stop page and the deploy's live state, on the token-guarded server.

Routes (every one needs the run's token, as for ``manyhands serve``: see
:mod:`manyhands.web.guarded`):

* ``/deploy``: the page (``static/deploy.html``): a big STOP button, Space and Escape
  stop too; the episode, step, phase and safety events as they happen;
* ``/ws/deploy``: the page's websocket;
* ``/api/state``: the newest state and the console's counters as JSON.

Server -> page, text (JSON): ``{"type": "state", ...}`` (the newest state the deploy
published, at most :data:`STATE_HZ` times a second; a slow page skips states, it never
queues them), ``{"type": "estop", "reason": ...}`` once the stop has run,
``{"type": "busy"}`` to a page over :data:`MAX_PAGES`.
Page -> server: ``{"type": "estop"}``. Every message goes through
:func:`~manyhands.web.protocol.parse_text` (size, depth, no NaN); anything else
(another type, binary, broken JSON) is counted in ``bad_messages``, logged and
dropped, and the socket lives on: a page that misbehaves cannot take the stop away
from the pages that work.

Several pages may watch at once (a laptop and a phone by the robot) and any of them
stops. The stop itself is the caller's ``on_estop(source)`` (``manyhands deploy``
passes its :class:`~manyhands.real.safety.EStop`'s trigger), run off the event loop
so a driver that hangs cannot freeze the pages; the e-stop is one-way: nothing on this
page starts the robot again.
"""

from __future__ import annotations

import asyncio
import json
import logging
import time
from collections.abc import Callable
from typing import Any

from aiohttp import WSMsgType, web

from manyhands.web.guarded import GuardedServer, ServerOptions, loggable
from manyhands.web.protocol import BadMessage, parse_text

log = logging.getLogger(__name__)
STATE_HZ = 20.0  # states sent to each page per second, at most (the deploy publishes at its control rate)
MAX_PAGES = 8
PAGE_MAX_MSG = 1024 * 1024  # aiohttp closes a socket over this (the page reconnects); parse_text drops over 4 KiB


class DeployConsole(GuardedServer):
    """The e-stop page of one ``manyhands deploy`` run; see the module docstring."""

    command = "manyhands deploy"
    index_page = "deploy"
    port_flag = host_flag = "--console"

    def __init__(self, on_estop: Callable[[str], None], options: ServerOptions | None = None) -> None:
        super().__init__(options)
        self.on_estop = on_estop
        self.counts.update(bad_messages=0, estops=0, busy_refused=0, page_connects=0)
        self.pages: set[web.WebSocketResponse] = set()
        self.estops: list[dict[str, Any]] = []  # each stop request: monotonic time, the page's address
        self._state: dict[str, Any] = {"type": "state", "phase": "starting"}
        self._version = 0
        self._stopped: str | None = None  # the reason, once on_estop returned

    # ------------------------------------------------------------------ the deploy's side
    def publish(self, state: dict[str, Any]) -> None:
        """Hand over the deploy's newest state (JSON-ready; any thread): pages get the newest only."""
        self._state = {**state, "type": "state"}  # one reference swap: atomic under the GIL
        self._version += 1

    @property
    def state(self) -> dict[str, Any]:
        """The newest state published."""
        return self._state

    # ------------------------------------------------------------------ routes
    def add_routes(self, app: web.Application) -> None:
        """The page, its websocket and the state API."""
        app.router.add_get("/deploy", self.page_route("deploy.html"))
        app.router.add_get("/ws/deploy", self._ws_page)
        app.router.add_get("/api/state", self._api_state)

    async def stopping(self) -> None:
        """Close the pages' sockets."""
        for ws in list(self.pages):
            if not ws.closed:
                await ws.close(code=1001, message=b"deploy ended")

    async def _api_state(self, request: web.Request) -> web.Response:
        body = {"state": self._state, "stopped": self._stopped, "pages": len(self.pages), **self.counts}
        return web.json_response(body, dumps=lambda v: json.dumps(v, default=_plain))

    async def _ws_page(self, request: web.Request) -> web.WebSocketResponse:
        ws = web.WebSocketResponse(max_msg_size=PAGE_MAX_MSG, heartbeat=5.0, compress=False)
        await ws.prepare(request)
        if len(self.pages) >= MAX_PAGES:
            self.counts["busy_refused"] += 1
            await ws.send_json({"type": "busy", "message": f"busy: {MAX_PAGES} pages are open on this deploy"})
            await ws.close(code=4409, message=b"busy")
            return ws
        self.pages.add(ws)
        self.counts["page_connects"] += 1
        log.info("deploy page connected from %s", request.remote)
        sender = asyncio.create_task(self._send_states(ws))
        try:
            async for msg in ws:
                if msg.type == WSMsgType.ERROR:  # the connection failed (not the page's message)
                    log.info("deploy page socket error: %s", ws.exception())
                    continue
                try:
                    if msg.type != WSMsgType.TEXT:
                        raise BadMessage(f"unexpected websocket message of type {msg.type!r}")
                    message = parse_text(msg.data)
                    if message["type"] != "estop":
                        raise BadMessage(f"unknown message type {loggable(str(message['type']))}")
                except BadMessage as exc:
                    self.counts["bad_messages"] += 1
                    log.warning("dropped a deploy page message: %s", exc)
                    continue
                await self._estop(request)
        finally:
            sender.cancel()
            self.pages.discard(ws)
        return ws

    async def _estop(self, request: web.Request) -> None:
        """Run the stop (off the loop), then tell every page."""
        source = f"web console ({request.remote})"
        self.counts["estops"] += 1
        self.estops.append({"t": time.monotonic(), "from": request.remote})
        log.warning("e-stop from the deploy page at %s", request.remote)
        try:
            await asyncio.get_running_loop().run_in_executor(None, self.on_estop, source)
        except Exception:  # a stop that raised is still reported; the deploy logs what its robot said
            log.exception("the e-stop callback raised")
        self._stopped = self._stopped or source
        for page in list(self.pages):
            await _send_quietly(page, {"type": "estop", "reason": self._stopped})

    async def _send_states(self, ws: web.WebSocketResponse) -> None:
        sent = -1
        try:
            while not ws.closed:
                if self._version != sent:
                    sent = self._version
                    await ws.send_str(json.dumps({**self._state, "stopped_by_page": self._stopped}, default=_plain))
                await asyncio.sleep(1.0 / STATE_HZ)
        except (ConnectionError, RuntimeError):  # the page went away mid-send
            pass


def _plain(value: Any) -> Any:
    """A numpy value as a list or number (anything else as its text): a state must never stop the sender."""
    return value.tolist() if hasattr(value, "tolist") else str(value)


async def _send_quietly(ws: web.WebSocketResponse, message: dict) -> None:
    # A page that closed between the check and the send is no error.
    try:
        await ws.send_json(message)
    except (ConnectionError, RuntimeError):
        pass
