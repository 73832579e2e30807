"""Who may use a studio served beyond loopback: an access token, and a proxy that checks it.

viser (1.1) has no authentication hook: its websocket server answers every page request and
every websocket, and whoever holds the websocket can pause, reset, re-weight, upload, save and
download. So when ``app.py --host`` is not a loopback address (or ``--token`` is given), the
studio is served in two parts (:func:`open_front`):

- viser listens on ``127.0.0.1`` on a free port of its own, which no other machine reaches;
- an authenticating reverse proxy (:class:`AuthProxy`) listens on ``--host:--port``. A request
  carries the token in the URL (``/?token=...``, the URL printed at the start), in the cookie
  that the first such page sets (``HttpOnly``, ``SameSite=Strict``, so a reload works and
  another site's page cannot use it) or as ``Authorization: Bearer ...``; the comparison takes
  constant time (:func:`hmac.compare_digest`). Without the right token the page and the
  websocket get HTTP 403 before viser sees them. Page requests (viser's static client files)
  are fetched from viser and returned; an accepted websocket is relayed message by message
  both ways, binary, with its close code and reason.

Why this design. A proxy in front leaves viser unmodified: nothing of ours depends on viser's
private request handler (``process_request`` inside ``WebsockServer._background_worker``,
replaced on every viser release), and viser's own tests keep covering viser. Why the
``websockets`` package and not aiohttp: it is what viser itself serves with (already installed,
no new dependency), its server parses the HTTP request and runs ``process_request`` before any
handshake (the place for a 403), and relaying whole messages lets the proxy refuse, at the
front door, what a browser never sends: text frames, frames over :data:`MAX_CLIENT_MESSAGE`,
bytes that are not a viser message, GUI updates of anything but a control's ``value``
(viser would assign any attribute of its handle state, its callbacks included), and uploads
declared larger than the studio takes (viser buffers a whole upload before the studio can
refuse it). Such a client is closed with a reason, which viser's page shows; the server and
the training go on. Streaming costs one copy per message on the event loop of the proxy's
thread: ``benchmarks/auth_stream.py`` measures it against direct.

Every connection (address, accepted or refused, why) and every control action
(:func:`log_action`) goes to the logger ``studio.access``; :func:`configure_access_log` sends
it to the console and to the run folder's ``access.log``. Values a browser cannot produce from
the controls (out of range, not finite, not an option) are refused by :func:`check_number` and
:func:`check_choice`, called first in the panels' callbacks.
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import io
import ipaddress
import logging
import math
import os
import secrets
import sys
import threading
from dataclasses import dataclass
from http import HTTPStatus
from pathlib import Path
from typing import Any, Callable, Mapping
from urllib.parse import parse_qs, quote, unquote, urlsplit

from studio.runfolder import RunFolder

ACCESS_LOG = logging.getLogger("studio.access")
TOKEN_ENV = "NDS_STUDIO_TOKEN"
"""Environment variable with the access token (``--token`` wins over it)."""
TOKEN_PARAM = "token"
MAX_CLIENT_MESSAGE = 4 * 1024 * 1024
"""Largest websocket message taken from a client: viser's page sends uploads in 512 KiB parts
and everything else in a few hundred bytes."""
logging.getLogger("studio.access.websockets").setLevel(logging.WARNING)  # not every handshake
EXPOSED = ("pause, reset and re-weight the training", "upload archives into the uploads folder",
           "save and resume run folders", "download the mesh and the shader")


# ================================================================== tokens (pure)
def is_loopback(host: str) -> bool:
    """Whether ``host`` (an address or ``localhost``) reaches this machine only."""
    if host.strip("[]").lower() in ("localhost", "localhost."):
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to an interface others reach


def choose_token(host: str, token: str | None, no_token: bool, env: Mapping[str, str]) -> str | None:
    """The access token for serving on ``host``: None serves without one.

    ``no_token`` turns it off; otherwise ``token``, else ``env[TOKEN_ENV]`` (both needed on any
    host when given), else a random one beyond loopback and none on loopback.
    """
    if no_token:
        return None
    given = token if token is not None else env.get(TOKEN_ENV) or None
    if given is not None:
        if not given.strip() or any(c.isspace() for c in given):
            raise ValueError("the access token must be non-empty and without spaces")
        return given
    return None if is_loopback(host) else secrets.token_urlsafe(24)


def cookie_name(port: int) -> str:
    """One cookie per port: a browser sends a host's cookies to all of its ports."""
    return f"nds_studio_token_{port}"


def token_cookie(port: int, token: str) -> str:
    """The ``Set-Cookie`` value that carries the token after the first visit."""
    return f"{cookie_name(port)}={quote(token, safe='')}; Path=/; HttpOnly; SameSite=Strict"


def request_token(path: str, headers: Mapping[str, str], port: int) -> tuple[str | None, str]:
    """(token, where it came from: "url", "cookie", "header" or "none") of a request."""
    values = parse_qs(urlsplit(path).query).get(TOKEN_PARAM)
    if values:
        return values[0], "url"
    for part in headers.get("Cookie", "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == cookie_name(port):
            return unquote(value), "cookie"
    scheme, _, value = headers.get("Authorization", "").partition(" ")
    if scheme.lower() == "bearer" and value.strip():
        return value.strip(), "header"
    return None, "none"


def token_matches(given: str | None, token: str) -> bool:
    """Constant-time comparison (the time does not tell how much of a guess was right)."""
    return given is not None and hmac.compare_digest(given.encode(), token.encode())


def same_origin(headers: Mapping[str, str]) -> bool:
    """A websocket opened by a page of this server (or by a non-browser client, no Origin)."""
    origin = headers.get("Origin")
    return origin is None or urlsplit(origin).netloc.lower() == headers.get("Host", "").lower()


def client_message_problem(raw: bytes | str, max_upload_bytes: int) -> tuple[int, str] | None:
    """(close code, reason) for a client message that viser's page never sends; None if fine.

    ``raw`` is one websocket message from the browser: a msgpack map with a ``type``.
    """
    import msgspec

    if isinstance(raw, str):
        return 1003, "the studio takes binary viser messages only"
    try:
        msg = msgspec.msgpack.decode(raw)
    except msgspec.DecodeError:
        return 1007, "malformed message (not msgpack)"
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        return 1007, "malformed message (no message type)"
    if msg["type"] == "GuiUpdateMessage":
        updates = msg.get("updates")
        if not isinstance(updates, dict) or set(updates) != {"value"}:
            return 1008, "a control update may change its value only"
    if msg["type"] == "ViewerCameraMessage" and not _camera_ok(msg):
        return 1007, "malformed camera (numbers out of range)"
    if msg["type"] == "FileTransferStartUpload":
        size = msg.get("size_bytes")
        if not isinstance(size, int) or size < 0:
            return 1007, "malformed upload (no size)"
        if size > max_upload_bytes:
            return 1009, f"upload of {size / 1e6:.0f} MB refused: the studio takes at most {max_upload_bytes / 1e6:.0f} MB"
    return None


def _camera_ok(msg: dict) -> bool:
    """A viewer camera as viser's page sends it: finite pose, a field of view, a sane size."""
    try:
        numbers = [float(x) for k in ("wxyz", "position", "look_at", "up_direction") for x in msg[k]]
        fov, w, h = (float(msg[k]) for k in ("fov", "image_width", "image_height"))
    except (KeyError, TypeError, ValueError):
        return False
    # a hidden canvas has 0 pixels: refused are the numbers no canvas has
    return all(math.isfinite(x) for x in numbers) and 0.0 < fov < math.pi and 0 <= w <= 65536 and 0 <= h <= 65536


# ================================================================== the access log
def peer(address: Any) -> str:
    """"host:port" of a socket address (IPv4 or IPv6 tuple)."""
    if isinstance(address, tuple) and len(address) >= 2:
        return f"{address[0]}:{address[1]}"
    return str(address)


class _RunFolderLog(logging.Handler):
    """Appends to ``run_dir/access.log`` whenever the run folder exists (the studio creates it
    at its first checkpoint; lines before that reach the console only)."""

    def __init__(self, run_dir: Path) -> None:
        super().__init__()
        self.path = RunFolder(run_dir).path(RunFolder.ACCESS_LOG)

    def emit(self, record: logging.LogRecord) -> None:
        if not self.path.parent.is_dir():
            return
        try:
            with open(self.path, "a") as f:
                f.write(self.format(record) + "\n")
        except OSError:
            self.handleError(record)


def configure_access_log(run_dir: Path | None) -> None:
    """Console and run-folder output of ``studio.access`` (``app.py`` calls it once)."""
    fmt = logging.Formatter("%(asctime)s access: %(message)s", "%Y-%m-%d %H:%M:%S")
    ACCESS_LOG.setLevel(logging.INFO)
    ACCESS_LOG.handlers = [h for h in ACCESS_LOG.handlers if not getattr(h, "_studio", False)]
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stdout)]
    if run_dir is not None:
        handlers.append(_RunFolderLog(run_dir))
    for h in handlers:
        h.setFormatter(fmt)
        h._studio = True  # type: ignore[attr-defined]
        ACCESS_LOG.addHandler(h)


def _who(event: Any) -> str:
    client = getattr(event, "client", None)
    return f"client {client.client_id}" if client is not None else "server"


def log_action(event: Any, action: str) -> None:
    """One line per control action of a browser (``event``: viser's GuiEvent; the studio's own
    assignments to a handle, ``event.client`` None, are no action and not logged)."""
    if getattr(event, "client", None) is not None:
        ACCESS_LOG.info("%s: %s", _who(event), action)


def _refuse(view: Any, event: Any, handle: Any, restore: Any, why: str) -> bool:
    ACCESS_LOG.warning("%s: refused %s = %r (%s)", _who(event), handle.label, handle.value, why)
    view.notify(getattr(event, "client", None), f"{handle.label}: value refused", why, color="red")
    handle.value = restore  # the other browsers were sent the refused value: put it back everywhere
    return False


def check_number(view: Any, event: Any, handle: Any, lo: float, hi: float, restore: float) -> bool:
    """True when ``handle.value`` is a finite number in [lo, hi] or was set by the studio itself
    (``event.client`` None); otherwise tells the client, puts ``restore`` back and returns
    False. Call first in a number or slider callback."""
    v = handle.value
    if getattr(event, "client", None) is None:
        return True
    if isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and lo <= v <= hi:
        return True
    return _refuse(view, event, handle, restore, f"{v!r} is not a number in [{lo:g}, {hi:g}]")


def check_choice(view: Any, event: Any, handle: Any, restore: str) -> bool:
    """True when a dropdown's value is one of its options (else as :func:`check_number`)."""
    if getattr(event, "client", None) is None or handle.value in tuple(handle.options):
        return True
    return _refuse(view, event, handle, restore, f"{handle.value!r} is not one of the options")


# ================================================================== the proxy
@dataclass
class _Upstream:
    host: str
    port: int


class AuthProxy:
    """An authenticating reverse proxy in front of a viser server on this machine.

    Args:
        host, port: where to listen (a busy port moves to the next free one, as viser's does:
            read ``port`` after ``start()``).
        upstream_port: viser's port on 127.0.0.1.
        token: the access token every request must carry.
        max_upload_bytes: uploads declared larger are refused before viser buffers them.
    """

    def __init__(self, host: str, port: int, upstream_port: int, token: str,
                 max_upload_bytes: int = 512 * 1024 * 1024) -> None:
        self.host, self.port = host, port
        self.upstream = _Upstream("127.0.0.1", upstream_port)
        self.token = token
        self.max_upload_bytes = max_upload_bytes
        self.relayed = 0  # websocket connections relayed so far
        self._loop: asyncio.AbstractEventLoop | None = None
        self._stop: asyncio.Event | None = None
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None

    @property
    def url(self) -> str:
        """What to open: ``http://HOST:PORT/?token=...`` (0.0.0.0 shown as this machine's name)."""
        host = self.host
        if host in ("0.0.0.0", "", "::"):
            import socket

            host = socket.gethostname()
        if ":" in host and not host.startswith("["):
            host = f"[{host}]"
        return f"http://{host}:{self.port}/?{TOKEN_PARAM}={quote(self.token, safe='')}"

    def start(self) -> "AuthProxy":
        self._thread = threading.Thread(target=self._run, name="studio-auth-proxy", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            raise OSError(f"cannot listen on {self.host}:{self.port}: {self._error}")
        return self

    def stop(self) -> None:
        if self._loop is not None and self._stop is not None and self._thread is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._stop.set)
            self._thread.join(timeout=10)

    def __enter__(self) -> "AuthProxy":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    # ------------------------------------------------------------------ event loop
    def _run(self) -> None:
        self._loop = asyncio.new_event_loop()
        try:
            self._loop.run_until_complete(self._serve())
        except BaseException as e:  # noqa: BLE001 - reported by start()
            self._error = e
        finally:
            self._ready.set()
            self._loop.close()

    async def _serve(self) -> None:
        from websockets.asyncio.server import serve

        self._stop = asyncio.Event()
        last: OSError | None = None
        for port in range(self.port, self.port + 100):
            try:
                server = await serve(self._relay, self.host, port, process_request=self._check, compression=None,
                                     max_size=MAX_CLIENT_MESSAGE, select_subprotocol=_first_subprotocol,
                                     server_header=None, logger=logging.getLogger("studio.access.websockets"))
            except OSError as e:
                last = e
                continue
            self.port = server.sockets[0].getsockname()[1]
            break
        else:
            raise last or OSError("no free port")
        self._ready.set()
        async with server:
            await self._stop.wait()
            server.close(close_connections=True)

    # ------------------------------------------------------------------ requests
    async def _check(self, connection: Any, request: Any) -> Any:
        """websockets' ``process_request``: 403, a fetched page, or None (go on to the handshake)."""
        addr, headers = peer(connection.remote_address), request.headers
        given, source = request_token(request.path, headers, self.port)
        upgrade = headers.get("Upgrade", "").lower() == "websocket"
        what = "websocket" if upgrade else f"GET {urlsplit(request.path).path}"
        if not token_matches(given, self.token):
            why = "no token" if given is None else f"wrong token ({source})"
            ACCESS_LOG.warning("%s %s refused: %s", addr, what, why)
            return connection.respond(HTTPStatus.FORBIDDEN, "403 Forbidden: this studio needs its access token; open the "
                                      "URL printed at its start (http://HOST:PORT/?token=...)\n")
        if upgrade:
            if not same_origin(headers):
                ACCESS_LOG.warning("%s websocket refused: opened by a page of %s", addr, headers.get("Origin"))
                return connection.respond(HTTPStatus.FORBIDDEN, "403 Forbidden: cross-origin websocket\n")
            return None
        if urlsplit(request.path).path in ("", "/", "/index.html"):
            ACCESS_LOG.info("%s page accepted (token from the %s)", addr, source)
        return await self._fetch(request, set_cookie=source == "url")

    async def _fetch(self, request: Any, set_cookie: bool) -> Any:
        """The same GET from viser (its static client files), with the cookie when the token
        came in the URL."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        up = self.upstream
        lines = [f"GET {urlsplit(request.path).path or '/'} HTTP/1.1", f"Host: {up.host}:{up.port}", "Connection: close"]
        if "Accept-Encoding" in request.headers:
            lines.append(f"Accept-Encoding: {request.headers['Accept-Encoding']}")
        try:
            reader, writer = await asyncio.wait_for(asyncio.open_connection(up.host, up.port), 10)
            try:
                writer.write(("\r\n".join(lines) + "\r\n\r\n").encode())
                head = (await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 30)).decode("latin-1")
                status_line, *header_lines = head.split("\r\n")
                fields = [tuple(s.strip() for s in h.split(":", 1)) for h in header_lines if ":" in h]
                length = int(dict((k.lower(), v) for k, v in fields).get("content-length", 0))
                body = await asyncio.wait_for(reader.readexactly(length), 30)
            finally:
                writer.close()
        except (OSError, asyncio.TimeoutError, asyncio.IncompleteReadError, ValueError) as e:
            body = f"502 Bad Gateway: the studio's viser server did not answer ({type(e).__name__})\n".encode()
            return Response(HTTPStatus.BAD_GATEWAY, "Bad Gateway", Headers({"Content-Length": str(len(body))}), body)
        _, code, reason = (status_line.split(" ", 2) + [""])[:3]
        out = Headers()
        for k, v in fields:
            if k.lower() in ("content-type", "content-length", "content-encoding", "cache-control", "last-modified"):
                out[k] = v
        out["Referrer-Policy"] = "no-referrer"  # the token in the URL goes nowhere else
        if set_cookie:
            out["Set-Cookie"] = token_cookie(self.port, self.token)
        return Response(int(code), reason, out, body)

    # ------------------------------------------------------------------ websockets
    async def _relay(self, downstream: Any) -> None:
        """Relay one accepted websocket to viser and back until either side closes."""
        from websockets.asyncio.client import connect
        from websockets.exceptions import ConnectionClosed, InvalidHandshake

        addr = peer(downstream.remote_address)
        protocols = [downstream.subprotocol] if downstream.subprotocol else None
        try:
            upstream = await connect(f"ws://{self.upstream.host}:{self.upstream.port}", subprotocols=protocols,
                                     compression=None, max_size=None, open_timeout=10, ping_interval=None)
        except (OSError, InvalidHandshake, asyncio.TimeoutError) as e:
            ACCESS_LOG.error("%s websocket accepted, but viser did not answer (%s)", addr, e)
            await downstream.close(1011, "the studio's viser server did not answer")
            return
        self.relayed += 1
        ACCESS_LOG.info("%s websocket accepted", addr)
        refused: list[tuple[int, str]] = []

        async def down() -> None:  # viser -> browser: the stream, as it comes
            async for message in upstream:
                await downstream.send(message)

        async def up() -> None:  # browser -> viser: only what viser's page sends
            async for message in downstream:
                problem = client_message_problem(message, self.max_upload_bytes)
                if problem is not None:
                    refused.append(problem)
                    return
                await upstream.send(message)

        tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
        try:
            await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            if refused:
                code, reason = refused[0]
                ACCESS_LOG.warning("%s websocket closed: refused a message (%s)", addr, reason)
                await downstream.close(code, reason)
            elif upstream.close_code is not None and downstream.close_code is None:
                ACCESS_LOG.info("%s websocket closed by viser (%s %s)", addr, upstream.close_code, upstream.close_reason)
                await downstream.close(upstream.close_code, upstream.close_reason or "")
            else:
                ACCESS_LOG.info("%s websocket closed (%s)", addr, downstream.close_code)
            await upstream.close()
            try:
                await downstream.close()
            except ConnectionClosed:
                pass


def _first_subprotocol(connection: Any, offered: Any) -> Any:
    """viser's page offers one subprotocol, its version (``viser-vX.Y.Z``): hand it to viser,
    which refuses a mismatch itself."""
    return offered[0] if offered else None


# ================================================================== the studio's front door
class Front:
    """viser's server and, when a token is needed, the proxy in front of it (see the module doc).

    ``url`` is what to open; ``stop()`` stops the proxy (``Studio.stop`` stops viser).
    """

    def __init__(self, server: Any, proxy: AuthProxy | None, url: str) -> None:
        self.server, self.proxy, self.url = server, proxy, url

    def stop(self) -> None:
        if self.proxy is not None:
            self.proxy.stop()


def open_front(host: str, port: int, token: str | None, no_token: bool = False,
               env: Mapping[str, str] | None = None, warn: Callable[[str], None] | None = None) -> Front:
    """Serve viser on ``host:port``: directly on loopback or with ``--no-token``, behind an
    :class:`AuthProxy` with ``token`` (or :data:`TOKEN_ENV`, or a random one) otherwise."""
    import viser

    warn = warn or (lambda m: print(f"warning: {m}", file=sys.stderr, flush=True))
    secret = choose_token(host, token, no_token, os.environ if env is None else env)
    if secret is None:
        if not is_loopback(host):
            warn(f"--no-token: anyone who reaches {host}:{port} can " + ", ".join(EXPOSED)
                 + "; prefer an SSH tunnel (docs/remote.md)")
        server = viser.ViserServer(host=host, port=port, verbose=False)
        shown = "127.0.0.1" if host in ("0.0.0.0", "", "::") else host
        return Front(server, None, f"http://{shown}:{server.get_port()}")
    with contextlib.redirect_stdout(io.StringIO()):  # viser's banner would show its internal URL
        server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)  # only the proxy reaches it
    try:
        proxy = AuthProxy(host, port, server.get_port(), secret).start()
    except OSError:
        server.stop()
        raise
    return Front(server, proxy, proxy.url)
