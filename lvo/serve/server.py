"""``lvo-serve``'s server: WebSocket sessions and the live view over one aiohttp application.

Routes:

* ``GET /session``: the WebSocket of a session (:mod:`lvo.serve.protocol`);
* ``GET /``, ``/view.js``, ``/view.css``: the live view (:mod:`lvo.serve.view`);
* ``GET /api/sessions``: every open and recently closed session as the view draws it;
* ``GET /api/sessions/<id>/frame.jpg``: a session's latest frame with its keypoints;
* ``GET /api/health``: whether the server is up, how many sessions are open.

Security and limits: the server binds to 127.0.0.1 unless told otherwise and refuses to listen
beyond the loopback without a shared token (:func:`check_bind`).  With a token every route needs
it, as ``Authorization: Bearer TOKEN`` (clients) or HTTP Basic with the token as the password
(a browser asks for it).  A WebSocket handshake from a web page of another origin is refused
(403).  Sessions, frame size, message size, control-message size, queue length, frames per
session and idle time are bounded (:class:`~lvo.serve.session.Limits`).  A refused message gets an
``error`` reply; a message over ``max_message_bytes`` closes its session with 1009 (the
WebSocket library stops reading it at its header); neither touches other sessions.

Stopping: on SIGTERM or SIGINT the server stops listening, tells every open session that it is
stopping, finishes each with the frames it has received (the client gets its ``result``) within
``shutdown_grace_s``, closes the connections (1001) and returns.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import hmac
import ipaddress
import itertools
import logging
import secrets
import signal
from collections import OrderedDict
from dataclasses import dataclass, field
from urllib.parse import urlsplit

from aiohttp import WSMsgType, web

from . import protocol as P
from .inference import share_predictor
from .session import BACKPRESSURE, Limits, Session
from .view import PAGE_HTML, VIEW_CSS, VIEW_JS

logger = logging.getLogger(__name__)

__all__ = ["ServeOptions", "LvoServer", "check_bind", "is_loopback", "read_token", "run_server"]

MIN_TOKEN_CHARS = 16
_CSP = "default-src 'self'; img-src 'self' data: blob:; style-src 'self'; script-src 'self'; frame-ancestors 'none'"


@dataclass
class ServeOptions:
    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    limits: Limits = field(default_factory=Limits)
    backpressure: str = "block"
    shutdown_grace_s: float = 30.0
    history: int = 16  # closed sessions the live view keeps
    batch: str = "auto"  # share the networks: "auto", "on" (batch across sessions), "off" (a lock)
    heartbeat_s: float = 20.0


def is_loopback(host: str) -> bool:
    """True for ``localhost`` and loopback addresses (127.0.0.0/8, ::1)."""
    if host.strip().lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind(host: str, token: str | None) -> None:
    """Refuse to listen beyond the loopback without a token (InputError naming ``--host``)."""
    from ..errors import InputError

    if not is_loopback(host) and token is None:
        raise InputError(
            f"listening on {host} (beyond localhost) needs a shared token: give --token-file FILE", "--host"
        )


def read_token(path) -> str:
    """The shared token: the file's text without surrounding whitespace, at least
    :data:`MIN_TOKEN_CHARS` characters (InputError naming the file otherwise)."""
    import os
    from pathlib import Path

    from ..errors import InputError

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError("token file not found", p) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"token file unreadable ({exc.__class__.__name__})", p) from None
    token = text.strip()
    if len(token) < MIN_TOKEN_CHARS or any(c.isspace() for c in token):
        raise InputError(
            f"the token must be one word of at least {MIN_TOKEN_CHARS} characters "
            "(e.g. python -c 'import secrets; print(secrets.token_urlsafe(32))')",
            p,
        )
    try:
        if os.stat(p).st_mode & 0o077:
            logger.warning("%s: the token file is readable by other users (chmod 600 it)", p)
    except OSError:
        pass
    return token


def _same_origin(origin: str, host: str | None) -> bool:
    try:
        return urlsplit(origin).netloc.lower() == (host or "").lower()
    except ValueError:
        return False


class LvoServer:
    """The server's state: open sessions, recently closed ones, the shared networks."""

    def __init__(self, predictor, config=None, options: ServeOptions | None = None):
        from ..pipeline import load_run_config

        self.options = options or ServeOptions()
        if self.options.backpressure not in BACKPRESSURE:
            raise ValueError(f"backpressure must be one of {BACKPRESSURE}")
        check_bind(self.options.host, self.options.token)
        self.config = config if config is not None else load_run_config()
        self.predictor = share_predictor(predictor, self.options.batch)
        self.sessions: dict[str, Session] = {}
        self.history: OrderedDict[str, Session] = OrderedDict()
        self._sockets: dict[str, web.WebSocketResponse] = {}
        self._handlers: set[asyncio.Task] = set()
        self._slots = 0
        self._ids = itertools.count(1)
        self.stopping = False
        self.runner: web.AppRunner | None = None
        self.site: web.TCPSite | None = None
        self.port: int | None = None

    # ------------------------------------------------------------------ the application
    def app(self) -> web.Application:
        app = web.Application(middlewares=[self._auth], client_max_size=64 << 10)
        app.router.add_get(P.SESSION_PATH, self._session)
        app.router.add_get("/", self._page)
        app.router.add_get("/view.js", self._asset(VIEW_JS, "application/javascript"))
        app.router.add_get("/view.css", self._asset(VIEW_CSS, "text/css"))
        app.router.add_get("/api/sessions", self._api_sessions)
        app.router.add_get("/api/sessions/{sid}/frame.jpg", self._api_frame)
        app.router.add_get("/api/health", self._api_health)
        return app

    def _authorized(self, request: web.Request) -> bool:
        token = self.options.token
        if token is None:
            return True
        auth = request.headers.get("Authorization", "")
        scheme, _, value = auth.partition(" ")
        given = None
        if scheme.lower() == "bearer":
            given = value.strip()
        elif scheme.lower() == "basic":
            try:
                given = base64.b64decode(value.strip(), validate=True).decode("utf-8").partition(":")[2]
            except (binascii.Error, UnicodeDecodeError, ValueError):
                given = None
        return given is not None and hmac.compare_digest(given.encode(), token.encode())

    @web.middleware
    async def _auth(self, request: web.Request, handler):
        if not self._authorized(request):
            logger.warning("refused %s %s from %s: no or wrong token", request.method, request.path, request.remote)
            return web.json_response(
                P.ProtocolError(P.E_UNAUTHORIZED, "a valid token is required").to_message(),
                status=401,
                headers={"WWW-Authenticate": 'Basic realm="lvo", charset="UTF-8"'},
            )
        resp = await handler(request)
        if not resp.prepared:
            resp.headers.setdefault("X-Content-Type-Options", "nosniff")
            resp.headers.setdefault("Cache-Control", "no-store")
        return resp

    async def _page(self, request: web.Request) -> web.Response:
        return web.Response(text=PAGE_HTML, content_type="text/html", headers={"Content-Security-Policy": _CSP})

    @staticmethod
    def _asset(text: str, content_type: str):
        async def handler(request: web.Request) -> web.Response:
            return web.Response(text=text, content_type=content_type)

        return handler

    def _all_sessions(self) -> list[Session]:
        return sorted([*self.sessions.values(), *self.history.values()], key=lambda s: s.started, reverse=True)

    async def _api_sessions(self, request: web.Request) -> web.Response:
        views = [s.view() for s in self._all_sessions()]
        return web.Response(
            text=P.dumps({"sessions": views, "server": self._health()}), content_type="application/json"
        )

    async def _api_frame(self, request: web.Request) -> web.Response:
        sid = request.match_info["sid"]
        s = self.sessions.get(sid) or self.history.get(sid)
        if s is None:
            raise web.HTTPNotFound(text="no such session")
        data = await asyncio.get_running_loop().run_in_executor(None, s.frame_jpeg)
        if data is None:
            raise web.HTTPNotFound(text="no frame yet")
        return web.Response(body=data, content_type="image/jpeg")

    def _health(self) -> dict:
        shared = self.predictor.stats() if self.predictor is not None else None
        return {
            "ok": not self.stopping,
            "sessions": len(self.sessions),
            "connections": self._slots,
            "max_sessions": self.options.limits.max_sessions,
            "backpressure": self.options.backpressure,
            "networks": shared,
            "protocol": P.PROTOCOL,
        }

    async def _api_health(self, request: web.Request) -> web.Response:
        return web.Response(text=P.dumps(self._health()), content_type="application/json")

    # ------------------------------------------------------------------ a session
    async def _session(self, request: web.Request) -> web.StreamResponse:
        origin = request.headers.get("Origin")
        if origin is not None and not _same_origin(origin, request.host):
            return web.json_response(
                P.ProtocolError(P.E_UNAUTHORIZED, "cross-origin sessions are refused").to_message(), status=403
            )
        limits = self.options.limits
        if self.stopping:
            return web.json_response(P.ProtocolError(P.E_SHUTDOWN, "the server is stopping").to_message(), status=503)
        if self._slots >= limits.max_sessions:
            return web.json_response(
                P.ProtocolError(
                    P.E_SERVER_FULL, f"the server has {limits.max_sessions} sessions open; try again later"
                ).to_message(),
                status=503,
            )
        self._slots += 1
        task = asyncio.current_task()
        if task is not None:
            self._handlers.add(task)
        try:
            ws = web.WebSocketResponse(
                max_msg_size=limits.max_message_bytes, heartbeat=self.options.heartbeat_s, compress=False
            )
            await ws.prepare(request)
            await self._run_session(ws, request)
            return ws
        finally:
            self._slots -= 1
            if task is not None:
                self._handlers.discard(task)

    async def _run_session(self, ws: web.WebSocketResponse, request: web.Request) -> None:
        limits = self.options.limits
        lock = asyncio.Lock()

        async def send(msg) -> None:
            if ws.closed:
                return
            text = msg if isinstance(msg, str) else P.dumps(msg)
            async with lock:
                try:
                    await ws.send_str(text)
                except (ConnectionError, RuntimeError) as exc:
                    logger.debug("send failed: %s", exc)

        async def refuse(exc: P.ProtocolError) -> None:
            await send(exc.to_message())
            if exc.fatal:
                code = P.CLOSE_TRY_AGAIN if exc.code == P.E_SERVER_FULL else P.CLOSE_POLICY
                await ws.close(code=code, message=exc.code.encode())

        session: Session | None = None
        remote = str(request.remote or "")
        try:
            while not ws.closed:
                try:
                    msg = await ws.receive(timeout=limits.idle_timeout_s)
                except TimeoutError:
                    await refuse(
                        P.ProtocolError("idle", f"nothing received for {limits.idle_timeout_s:g} s", fatal=True)
                    )
                    break
                if msg.type in (WSMsgType.CLOSE, WSMsgType.CLOSING, WSMsgType.CLOSED):
                    break
                if msg.type == WSMsgType.ERROR:  # e.g. a message over max_message_bytes: closed with 1009
                    sid = session.id if session else "-"
                    if getattr(msg.data, "code", None) == P.CLOSE_TOO_BIG:
                        logger.warning(
                            "session %s: a message over the %d-byte limit: closed (1009): %s",
                            sid,
                            limits.max_message_bytes,
                            msg.data,
                        )
                    else:
                        logger.warning("session %s: connection error: %s", sid, msg.data)
                    break
                try:
                    if msg.type == WSMsgType.TEXT:
                        session = await self._control(msg.data, session, send, ws, remote)
                    elif msg.type == WSMsgType.BINARY:
                        if session is None:
                            raise P.ProtocolError(P.E_NOT_OPEN, "open the session before sending frames")
                        await session.offer_frame(P.unpack_frame(msg.data))
                except P.ProtocolError as exc:
                    if session is not None and exc.code not in (P.E_MALFORMED, P.E_UNKNOWN_TYPE):
                        session.refused += 1
                    await refuse(exc)
        except asyncio.CancelledError:
            raise
        except Exception:
            logger.exception("session %s: unexpected failure", session.id if session else "-")
        finally:
            if session is not None:
                self._release(session)
            if not ws.closed:
                await ws.close(code=P.CLOSE_GOING_AWAY if self.stopping else P.CLOSE_NORMAL)

    async def _control(self, text: str, session: Session | None, send, ws, remote: str) -> Session | None:
        limits = self.options.limits
        if len(text) > limits.max_control_bytes:
            raise P.ProtocolError(
                P.E_MALFORMED,
                f"control message of {len(text)} characters; at most {limits.max_control_bytes} are accepted",
            )
        msg = P.loads(text)
        kind = msg["type"]
        if kind not in ("open", "finish", "figures"):
            raise P.ProtocolError(P.E_UNKNOWN_TYPE, f"unknown message type {kind!r}")
        if kind == "open":
            if session is not None:
                raise P.ProtocolError(P.E_ALREADY_OPEN, "the session is already open")
            if msg.get("protocol") != P.PROTOCOL:
                raise P.ProtocolError(
                    P.E_VERSION,
                    f"this server speaks protocol {P.PROTOCOL}, the client {msg.get('protocol')!r}",
                    fatal=True,
                )
            intr = P.camera_from_wire(msg.get("camera"), limits.max_side)
            name = msg.get("name", "stream")
            if (
                not isinstance(name, str)
                or not name
                or len(name) > 80
                or not name.isprintable()
                or any(c in name for c in "/\\")
            ):
                raise P.ProtocolError(
                    P.E_MALFORMED, "name: a printable string of 1 to 80 characters without slashes", fatal=True
                )
            if self.stopping:
                raise P.ProtocolError(P.E_SHUTDOWN, "the server is stopping", fatal=True)
            sid = f"{next(self._ids)}-{secrets.token_hex(3)}"

            async def close() -> None:
                if not ws.closed:
                    await ws.close(code=P.CLOSE_POLICY, message=P.E_RUN_FAILED.encode())

            session = Session(
                sid, name, intr, self.predictor, self.config, limits, self.options.backpressure, send, remote, close
            )
            self.sessions[sid] = session
            self._sockets[sid] = ws
            await send(
                {
                    "type": "ready",
                    "session": sid,
                    "protocol": P.PROTOCOL,
                    "limits": limits.to_wire(),
                    "backpressure": self.options.backpressure,
                    "networks": self.predictor is not None,
                    "window": self.predictor.n_frames if self.predictor is not None else 0,
                }
            )
            session.start()
            logger.info("session %s (%s) opened from %s, %dx%d", sid, name, remote, intr.width, intr.height)
            return session
        if session is None:
            raise P.ProtocolError(P.E_NOT_OPEN, f"'{kind}' before 'open'")
        if kind == "finish":
            await session.finish()
        elif kind == "figures":
            figs = msg.get("figures")
            if not isinstance(figs, dict):
                raise P.ProtocolError(P.E_MALFORMED, "figures: an object expected")
            session.client_figures = figs
        return session

    def _release(self, session: Session) -> None:
        """A session's connection is gone: free it, keep its view for a while."""
        gone = session.state in ("open", "finishing")
        session.close("disconnected" if gone and not self.stopping else ("closed" if gone else None))
        self.sessions.pop(session.id, None)
        self._sockets.pop(session.id, None)
        self.history[session.id] = session
        while len(self.history) > self.options.history:
            self.history.popitem(last=False)
        logger.info("session %s (%s): %s", session.id, session.name, session.state)

    # ------------------------------------------------------------------ start and stop
    async def start(self) -> int:
        """Listen; returns the port (the one chosen when ``options.port`` is 0)."""
        self.runner = web.AppRunner(self.app(), handle_signals=False, access_log=None)
        await self.runner.setup()
        self.site = web.TCPSite(self.runner, self.options.host, self.options.port, shutdown_timeout=1.0)
        await self.site.start()
        server = getattr(self.site, "_server", None)
        sockets = getattr(server, "sockets", None) or []
        self.port = int(sockets[0].getsockname()[1]) if sockets else int(self.options.port)
        return self.port

    async def stop(self) -> None:
        """Stop listening, finish the open sessions with what they have received, close."""
        if self.stopping:
            return
        self.stopping = True
        logger.info("stopping: %d open session(s)", len(self.sessions))
        if self.site is not None:
            await self.site.stop()
        sessions = list(self.sessions.values())
        for s in sessions:
            await s.shutdown()
        waits = [asyncio.ensure_future(s.result_sent.wait()) for s in sessions if s.state == "finishing"]
        if waits:
            done, pending = await asyncio.wait(waits, timeout=self.options.shutdown_grace_s)
            for w in pending:
                w.cancel()
            if pending:
                logger.warning(
                    "%d session(s) not finished within %.0f s: closed", len(pending), self.options.shutdown_grace_s
                )
        for ws in list(self._sockets.values()):
            if not ws.closed:
                await ws.close(code=P.CLOSE_GOING_AWAY, message=b"server stopping")
        if self._handlers:
            await asyncio.wait(list(self._handlers), timeout=5.0)
        if self.runner is not None:
            await self.runner.cleanup()
        if self.predictor is not None:
            self.predictor.close()


def run_server(server: LvoServer, announce=print) -> int:
    """Run ``server`` until SIGTERM or SIGINT; 0 after a clean stop."""

    async def main() -> None:
        port = await server.start()
        host = server.options.host
        shown = f"[{host}]" if ":" in host else host
        announce(
            f"lvo-serve listening on http://{shown}:{port}/ (live view); sessions at ws://{shown}:{port}"
            f"{P.SESSION_PATH}"
        )
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, stop.set)
        try:
            await stop.wait()
        finally:
            for sig in (signal.SIGTERM, signal.SIGINT):
                loop.remove_signal_handler(sig)
            await server.stop()
        announce("lvo-serve stopped")

    asyncio.run(main())
    return 0
