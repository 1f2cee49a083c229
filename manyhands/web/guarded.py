"""The token-guarded aiohttp server every console runs on: the token check, the pages and static files, listening.

:class:`GuardedServer` is the part ``manyhands serve`` (:class:`~manyhands.web.server.WebConsole`)
and ``manyhands deploy --console`` (:class:`~manyhands.web.deploy_console.DeployConsole`)
share; a subclass adds its routes (:meth:`GuardedServer.add_routes`) and what starts and
stops with it (:meth:`~GuardedServer.on_loop`, :meth:`~GuardedServer.started`,
:meth:`~GuardedServer.stopping`).

* Every route needs the run's token, from ``?token=`` or the cookie the first page
  load sets (compared in constant time), on every address, loopback included: another
  program or web page on the same machine can reach localhost too.
* Static paths are looked up in a table of the static folder's own files
  (:mod:`manyhands.web.static_files`), never joined onto a filesystem path.
* Beyond loopback the server speaks https with a cached self-signed certificate
  (:func:`listen_options`): the token then never crosses a network in the clear.
* A refused path goes into the log escaped and cut short (:func:`loggable`).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import hmac
import ipaddress
import logging
import secrets
import ssl
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Self

from aiohttp import web

from manyhands.errors import UserError
from manyhands.web.static_files import StaticFiles

log = logging.getLogger(__name__)
COOKIE = "manyhands_token"
STATIC = resources.files("manyhands.web") / "static"
MAX_LOGGED_PATH = 120  # characters of a refused path that go into the log line
ANY_ADDRESS = ("0.0.0.0", "::")


@dataclass
class ServerOptions:
    """How a console listens and what it bounds."""

    host: str = "127.0.0.1"
    port: int = 8765
    token: str = field(default_factory=lambda: secrets.token_urlsafe(18))
    ssl_context: ssl.SSLContext | None = None
    max_fps: float = 60.0  # frames arriving faster than this are dropped (manyhands serve)
    camera_fps: float = 30.0  # the rate the pipeline assumes (manyhands serve)
    static_dir: Path | None = None  # where the pages and scripts are (default: the package's static folder)


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (localhost, 127.x, ::1)."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def listen_options(host: str, port: int) -> tuple[ServerOptions, list[str]]:
    """ServerOptions for an address (https with the cached certificate beyond loopback) and the hosts to print."""
    from manyhands.web.tls import ensure_certificate, local_addresses, server_ssl_context

    options = ServerOptions(host=host, port=port)
    lan = [] if is_loopback(host) else (local_addresses() if host in ANY_ADDRESS else [host])
    if not is_loopback(host):
        # Browsers grant the camera only to https pages (or localhost), and the token must not
        # cross a network in the clear: a self-signed certificate, cached.
        cert, key = ensure_certificate(addresses=lan)
        options.ssl_context = server_ssl_context(cert, key)
    return options, lan or ["127.0.0.1" if host in ANY_ADDRESS else host]


class GuardedServer:
    """An aiohttp server whose every route needs the token; see the module docstring.

    Subclasses set :attr:`command` (named in the refusal), :attr:`index_page` (where ``/``
    leads) and add their routes in :meth:`add_routes`.
    """

    command = "manyhands"
    index_page = ""
    port_flag, host_flag = "--port", "--host"  # named in the one line for an address it cannot listen on

    def __init__(self, options: ServerOptions | None = None) -> None:
        self.options = options or ServerOptions()
        self._resources = contextlib.ExitStack()  # holds the static folder where the package is not on disk
        static_dir = self.options.static_dir or self._resources.enter_context(resources.as_file(STATIC))
        self.static = StaticFiles(static_dir)  # resolved and listed once, here
        self.counts: dict[str, int] = {"token_refused": 0, "static_refused": 0}
        self.loop: asyncio.AbstractEventLoop | None = None
        self._runner: web.AppRunner | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self.port = self.options.port

    # ------------------------------------------------------------------ addresses
    @property
    def scheme(self) -> str:
        """http or https."""
        return "https" if self.options.ssl_context is not None else "http"

    def url(self, page: str, host: str | None = None, token: bool = True) -> str:
        """The address of a page (with the token)."""
        host = host or ("127.0.0.1" if self.options.host in ANY_ADDRESS else self.options.host)
        if ":" in host and not host.startswith("["):  # an IPv6 address goes in brackets in a URL
            host = f"[{host}]"
        query = f"?token={self.options.token}" if token else ""
        return f"{self.scheme}://{host}:{self.port}/{page}{query}"

    # ------------------------------------------------------------------ what a subclass adds
    def add_routes(self, app: web.Application) -> None:
        """Add the subclass's pages, sockets and APIs (``/`` and ``/static/...`` are there already)."""

    def on_loop(self) -> None:
        """Called on the event loop before the app is made (state that lives on the loop)."""

    async def started(self) -> None:
        """Called once listening, before the caller is told."""

    async def stopping(self) -> None:
        """Called when asked to stop, before the sockets close."""

    # ------------------------------------------------------------------ running
    def make_app(self) -> web.Application:
        """The aiohttp application (the token check, ``/``, the static files and the subclass's routes)."""
        app = web.Application(middlewares=[self._token_middleware], client_max_size=64 * 1024)
        app.router.add_get("/", self._index)
        app.router.add_get("/static/{path:.+}", self._static)
        self.add_routes(app)
        return app

    async def serve(self, ready: threading.Event | None = None, on_listening: Callable[[], None] | None = None) -> None:
        """Listen until :meth:`request_stop` (or cancellation), then shut down cleanly.

        Raises UserError (one line) if the address cannot be listened on: the port in use, no such address.
        """
        self.loop = asyncio.get_running_loop()
        self._stop = asyncio.Event()
        self.on_loop()
        self._runner = web.AppRunner(self.make_app(), handle_signals=False, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.options.host, self.options.port, ssl_context=self.options.ssl_context)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise listen_error(exc, self.options.host, self.options.port, self.port_flag, self.host_flag) from exc
        if self.options.port == 0:  # an ephemeral port (tests): read back which one
            self.port = site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]
        try:
            await self.started()
            if on_listening is not None:
                on_listening()
            if ready is not None:
                ready.set()
            await self._stop.wait()
        finally:
            await self.stopping()
            await self._runner.cleanup()
            self._resources.close()

    def request_stop(self) -> None:
        """Ask :meth:`serve` to stop (thread-safe)."""
        if self.loop is not None and self._stop is not None and not self.loop.is_closed():
            self.loop.call_soon_threadsafe(self._stop.set)

    def start_in_thread(self, timeout: float = 30.0) -> Self:
        """Serve from a background thread; returns once listening (a port in use raises its UserError here)."""
        ready = threading.Event()
        failed: list[BaseException] = []

        def run() -> None:
            try:
                asyncio.run(self.serve(ready))
            except BaseException as exc:  # handed to the caller below (a port in use, say)
                if ready.is_set():
                    log.exception("the %s console stopped", self.command)
                failed.append(exc)
                ready.set()

        self._thread = threading.Thread(target=run, name="manyhands-web", daemon=True)
        self._thread.start()
        if not ready.wait(timeout):
            raise RuntimeError("the web console did not start")
        if failed:
            raise failed[0]
        return self

    def stop_thread(self, timeout: float = 60.0) -> None:
        """Stop a server started with :meth:`start_in_thread` and wait for it."""
        self.request_stop()
        if self._thread is not None:
            self._thread.join(timeout)

    # ------------------------------------------------------------------ http
    def _token_ok(self, request: web.Request) -> bool:
        given = request.query.get("token") or request.cookies.get(COOKIE) or ""
        return hmac.compare_digest(given.encode(), self.options.token.encode())

    @web.middleware
    async def _token_middleware(self, request: web.Request, handler):
        if not self._token_ok(request):
            self.counts["token_refused"] += 1
            log.warning("refused %s %s: missing or wrong token", request.remote, loggable(request.path))
            return web.Response(status=403, text=f"manyhands: missing or wrong token; open the address "
                                                 f"`{self.command}` printed (it carries the token).\n")
        response = await handler(request)
        if request.query.get("token") and isinstance(response, web.Response):
            # Later requests (scripts, websockets) carry the token as a cookie, not in every URL.
            response.set_cookie(COOKIE, self.options.token, httponly=True, samesite="Strict",
                                secure=self.options.ssl_context is not None)
        return response

    async def _index(self, request: web.Request) -> web.Response:
        raise web.HTTPFound(f"/{self.index_page}?token={self.options.token}")

    def page_route(self, name: str):
        """A handler serving the static folder's page ``name``."""
        async def handler(request: web.Request) -> web.Response:
            """The page, never cached (it is small, and a stale one would speak an old protocol)."""
            html = self.static.read(name)
            if html is None:
                raise web.HTTPNotFound()
            return web.Response(body=html, content_type="text/html", charset="utf-8",
                                headers={"Cache-Control": "no-store"})
        return handler

    async def _static(self, request: web.Request) -> web.Response:
        requested = request.match_info["path"]
        body = self.static.read(requested)  # a lookup among the folder's own files, never a path join
        if body is None:
            self.counts["static_refused"] += 1
            log.warning("no static file %s (asked by %s)", loggable(requested), request.remote)
            raise web.HTTPNotFound()
        # The page scripts change with the package; only the pinned three.js may be cached.
        cache = "max-age=86400" if requested.startswith("vendor/") else "no-cache"
        return web.Response(body=body, content_type=self.static.content_type(requested),
                            headers={"Cache-Control": cache, "X-Content-Type-Options": "nosniff"})


def loggable(text: str) -> str:
    """A client's text for a log line: escaped (no newlines or control characters) and cut short."""
    shown = ascii(text[:MAX_LOGGED_PATH])
    return shown if len(text) <= MAX_LOGGED_PATH else f"{shown}... ({len(text)} characters)"


def listen_error(exc: OSError, host: str, port: int, port_flag: str = "--port", host_flag: str = "--host") -> UserError:
    """The one line for an address a console cannot listen on (naming the flags that choose it)."""
    if exc.errno == errno.EADDRINUSE:
        return UserError(f"port {port} is in use on {host}; pass {port_flag} with another one (0 picks a free one)")
    if exc.errno in (errno.EACCES, errno.EPERM):
        return UserError(f"not allowed to listen on port {port} of {host} (ports below 1024 need privileges); "
                         f"pass {port_flag} 1024 or higher")
    if exc.errno == errno.EADDRNOTAVAIL:
        return UserError(f"cannot listen on {host}: it is not an address of this machine; pass {host_flag} "
                         "127.0.0.1, 0.0.0.0 or one of its addresses")
    return UserError(f"cannot listen on {host} port {port}: {exc.strerror or exc}")
