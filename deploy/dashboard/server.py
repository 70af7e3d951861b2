"""The live page's server: one port, the static page over HTTP and its websocket at ``/ws``.

It runs its own asyncio loop in a daemon thread, so the control loop never
waits for it. Every ``1 / stream_hz`` s it turns the latest state into JSON
once and hands it to each page; a page that has not taken the previous one
yet gets only the newest (stale states are dropped, never queued).

Who may connect:

- The websocket's ``Origin`` must be the page's own origin (``http://`` and
  the ``Host`` the browser asked for), so another site open in the same
  browser cannot talk to the car. Bound to loopback, ``Host`` must name
  loopback too, so a DNS name rebound to 127.0.0.1 cannot either.
- Watching needs nothing more; every control message carries the token
  (:mod:`echodrive.deploy.dashboard.protocol`), which the page reads from
  its URL's fragment (``#token=...``, never sent in a request).
- A refused message is counted by reason and shown on the page; the
  connection and the loop go on.

The ``websockets`` package (the ``web`` extra) is imported when a server is
created, never by the runtime otherwise.
"""

from __future__ import annotations

import asyncio
import collections
import ipaddress
import json
import logging
import threading
from importlib import resources
from urllib.parse import urlsplit

from echodrive.deploy.dashboard.protocol import Refused, parse_request
from echodrive.errors import ConfigError, EchodriveError

log = logging.getLogger(__name__)

EXTRA = "web"
STREAM_HZ = 20.0  # [Hz] state updates to each page (the issue asks for at least 10)
MAX_FRAME_BYTES = 64 * 1024  # [bytes] larger websocket frames close the connection
START_TIMEOUT_S = 10.0  # [s]
STATIC = {
    "/": ("index.html", "text/html; charset=utf-8"),
    "/app.js": ("app.js", "text/javascript; charset=utf-8"),
    "/style.css": ("style.css", "text/css; charset=utf-8"),
}
LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})


def parse_web_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` -> (host, port); the host is loopback unless given."""
    host, _, port_text = text.rpartition(":")
    host = host.strip("[]") or "127.0.0.1"
    try:
        port = int(port_text)
    except ValueError:
        raise ConfigError(f"--web {text}: not [HOST:]PORT (e.g. 8080 or 0.0.0.0:8080)") from None
    if not 0 <= port <= 65535:
        raise ConfigError(f"--web {text}: port {port} is outside 0..65535")
    return host, port


def is_loopback(host: str) -> bool:
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def websockets_modules():
    try:
        from websockets.asyncio.server import serve
        from websockets.datastructures import Headers
        from websockets.exceptions import ConnectionClosed
        from websockets.http11 import Response
    except ImportError as exc:
        raise EchodriveError(
            f"the live page needs the websockets package ({exc}): pip install 'echodrive[{EXTRA}]'"
        ) from None
    return serve, Headers, Response, ConnectionClosed


class DashboardServer:
    """Serves the page for a :class:`~echodrive.deploy.dashboard.live.LiveState`.

    Args:
        live: the loop's published state and the page's controls.
        host, port: where to listen (port 0: any free port, see :attr:`port`).
        token: what every control message must carry.
        stream_hz: state updates per second to each page.
    """

    def __init__(self, live, host: str, port: int, token: str, *, stream_hz: float = STREAM_HZ):
        self._ws = websockets_modules()
        self.live = live
        self.host = host
        self.port = port
        self.token = token
        self.loopback = is_loopback(host)
        self._period_s = 1.0 / stream_hz
        self.refused: collections.Counter[str] = collections.Counter()
        self.accepted = 0
        self._pages: dict[object, list] = {}  # connection -> [latest JSON, asyncio.Event]
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Future | None = None
        self._thread = threading.Thread(target=self._run, name="dashboard", daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/#token={self.token}"

    def start(self) -> None:
        """Listen; raises ConfigError if the address cannot be bound."""
        self._thread.start()
        if not self._ready.wait(START_TIMEOUT_S):
            raise ConfigError(f"--web {self.host}:{self.port}: the server did not start")
        if self._error is not None:
            raise ConfigError(f"--web {self.host}:{self.port}: {self._error}") from None

    def close(self) -> None:
        """Stop serving and close every page's connection; safe to call twice."""
        loop, stop = self._loop, self._stop
        if loop is not None and stop is not None and not loop.is_closed():
            loop.call_soon_threadsafe(lambda: stop.done() or stop.set_result(None))
        if self._thread.is_alive():
            self._thread.join(timeout=5.0)

    def __enter__(self) -> DashboardServer:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the server thread ---------------------------------------------------------------

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # reported by start(), or logged if it comes later
            self._error = exc
            if self._ready.is_set():
                log.error("the live page's server stopped: %s", exc)
            self._ready.set()

    async def _main(self) -> None:
        serve = self._ws[0]
        self._loop = asyncio.get_running_loop()
        self._stop = self._loop.create_future()
        async with serve(self._page, self.host, self.port, process_request=self._http,
                         max_size=MAX_FRAME_BYTES, compression=None,
                         server_header="echodrive") as server:  # fmt: skip
            self.port = server.sockets[0].getsockname()[1]
            self._ready.set()
            streamer = asyncio.create_task(self._stream())
            await self._stop
            streamer.cancel()

    def _http(self, connection, request):
        """Static files, and the websocket's origin and host checks; None lets it upgrade."""
        _, Headers, Response, _ = self._ws
        hosts, origins = request.headers.get_all("Host"), request.headers.get_all("Origin")
        if len(hosts) != 1 or len(origins) > 1:
            self.refused["header"] += 1
            return connection.respond(400, "one Host and at most one Origin\n")
        host = hosts[0]
        hostname = urlsplit(f"//{host}").hostname or ""
        if self.loopback and hostname not in LOOPBACK_NAMES:
            self.refused["host"] += 1
            return connection.respond(403, "bound to loopback: open the page as localhost\n")
        path = request.path.split("?")[0]
        if path == "/ws":
            if origins != [f"http://{host}"]:
                self.refused["origin"] += 1
                return connection.respond(403, "websocket origin is not this page's\n")
            return None
        if path == "/favicon.ico":
            return Response(204, "No Content", Headers())  # the page has no icon
        if path not in STATIC:
            return connection.respond(404, "not found\n")
        name, kind = STATIC[path]
        body = resources.files("echodrive.deploy.dashboard").joinpath("static", name).read_bytes()
        headers = Headers([("Content-Type", kind), ("Content-Length", str(len(body))),
                           ("Cache-Control", "no-store"), ("X-Content-Type-Options", "nosniff"),
                           ("Content-Security-Policy", "default-src 'self'; connect-src 'self'"),
                           ("Referrer-Policy", "no-referrer")])  # fmt: skip
        return Response(200, "OK", headers, body)

    async def _page(self, connection) -> None:
        """One page: its state stream out, its control messages in."""
        ConnectionClosed = self._ws[3]
        slot = [None, asyncio.Event()]
        self._pages[connection] = slot
        sender = asyncio.create_task(self._send(connection, slot))
        last_seq = -1
        try:
            await connection.send(json.dumps({"type": "about", **self.live.about()}))
            async for raw in connection:
                try:
                    last_seq, request = parse_request(raw, self.token, last_seq)
                except Refused as refused:
                    self.refused[refused.reason] += 1
                    continue
                self.accepted += 1
                self.live.controls.request(request)
        except ConnectionClosed:
            pass
        finally:
            del self._pages[connection]
            sender.cancel()
            self.live.controls.page_lost()

    async def _send(self, connection, slot: list) -> None:
        ConnectionClosed = self._ws[3]
        try:
            while True:
                await slot[1].wait()
                slot[1].clear()
                await connection.send(slot[0])  # meanwhile newer states replace slot[0]
        except ConnectionClosed:
            pass

    async def _stream(self) -> None:
        while True:
            await asyncio.sleep(self._period_s)
            if not self._pages:
                continue
            try:
                state = self.live.snapshot()
            except Exception:  # a bug here must not end the stream for good
                log.exception("the live page's state could not be built")
                continue
            state["page"] = {"refused": dict(self.refused), "accepted": self.accepted,
                             "pages": len(self._pages), "loopback": self.loopback}  # fmt: skip
            text = json.dumps(state)
            for slot in self._pages.values():
                slot[0] = text
                slot[1].set()


__all__ = ["DashboardServer", "is_loopback", "parse_web_address", "websockets_modules"]
