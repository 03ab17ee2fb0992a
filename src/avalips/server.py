"""The live server: PCM in over a WebSocket, viseme weights out as the streamer emits them.

One port serves both the WebSocket route ``/ws`` and, over plain HTTP, the browser viewer
(``/``), its scripts and the avatar file (``/avatar.glb``). Each WebSocket session owns one
:class:`avalips.inference.Streamer`; its compute runs in a thread pool, one push at a time
per session, so a session streaming faster than real time queues behind the others instead
of stalling the event loop. The protocol, the binary frame layout and the close codes are
in docs/server.md; the numbers below are their defaults.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import functools
import hmac
import importlib.resources
import ipaddress
import itertools
import json
import logging
import math
import mimetypes
import os
import signal
import struct
import sys
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import parse_qs, urlsplit

import numpy as np

from avalips.errors import AvalipsError, require
from avalips.timebase import FPS, LOOKAHEAD_MS

log = logging.getLogger("avalips.server")

WS_PATH = "/ws"
FORMATS = {"f32le": np.dtype("<f4"), "s16le": np.dtype("<i2")}
OUTPUTS = ("json", "binary")
MIN_SAMPLE_RATE = 8_000
MAX_SAMPLE_RATE = 96_000
FRAME_HEADER = struct.Struct("<If")  # binary frame: uint32 index, float32 time_s, then K float32

# Close codes (RFC 6455 ones, then ours from 4000; docs/server.md lists them).
CLOSE_NORMAL = 1000
CLOSE_GOING_AWAY = 1001  # server shutting down
CLOSE_UNSUPPORTED = 1003  # audio bytes that are not whole samples, or NaN/inf samples
CLOSE_POLICY = 1008  # missing or wrong token
CLOSE_TOO_BIG = 1009  # a message over max_message_bytes (sent by websockets itself)
CLOSE_INTERNAL = 1011  # the streamer failed
CLOSE_TRY_LATER = 1013  # max_sessions reached
CLOSE_BAD_MESSAGE = 4000  # text that is not a valid JSON control message
CLOSE_AUDIO_BEFORE_START = 4001  # binary audio before the start message
CLOSE_BAD_SAMPLE_RATE = 4002  # sample_rate missing or outside [MIN, MAX]
CLOSE_BAD_FORMAT = 4003  # format or output not one of FORMATS / OUTPUTS
CLOSE_IDLE = 4004  # nothing received for idle_timeout seconds
CLOSE_SLOW_READER = 4005  # the client stopped reading its frames


@dataclass
class ServerConfig:
    """Everything ``avalips serve`` can set; the defaults are the documented limits."""

    host: str = "127.0.0.1"
    port: int = 8765
    token: str | None = None
    model: str = "default"
    avatar: str = "default"
    max_sessions: int = 200
    max_message_bytes: int = 1 << 20  # 1 MiB: ~16 s of 16 kHz float32
    idle_timeout: float = 30.0  # seconds without a message before the session is closed
    send_timeout: float = 5.0  # seconds a full send queue may stay full (client not reading)
    send_queue: int = 512  # frames queued per session before the sender is waited on
    workers: int = 0  # compute threads (0: the CPU count, at most 8)
    close_timeout: float = 2.0  # seconds to wait for a closing handshake before dropping
    allowed_origins: list[str] = field(default_factory=list)  # besides this server's own

    def check(self) -> None:
        """Refuse settings that would expose the server or cannot work."""
        if not _is_loopback(self.host) and not self.token:
            raise AvalipsError(
                f"--host {self.host}: binding beyond loopback needs --token (clients must send it)"
            )
        if not 0 <= self.port <= 65535:
            raise AvalipsError(f"--port {self.port}: must be 0..65535")
        if self.max_sessions < 1:
            raise AvalipsError(f"--max-sessions {self.max_sessions}: must be at least 1")
        if self.idle_timeout <= 0:
            raise AvalipsError(f"--idle-timeout {self.idle_timeout}: must be positive")
        if self.workers < 0:
            raise AvalipsError(f"--workers {self.workers}: must be 0 or more")


class _SessionError(Exception):
    """Ends a session with a close code and a one-line reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, reason[:120]  # a close reason holds 123 bytes


StreamerFactory = Callable[[int], object]  # sample_rate -> object with push/flush/shapes


def default_streamer_factory(model: str = "default", avatar: str = "default") -> StreamerFactory:
    """A factory of Streamers for one model and avatar, loaded now (errors surface at start).

    inference caches the loaded runtime per configuration, so each session's Streamer
    costs only its own stream state.
    """
    from avalips import inference

    inference.Streamer(sample_rate=16_000, model=model, avatar=avatar)
    return functools.partial(_make_streamer, model, avatar)


def _make_streamer(model: str, avatar: str, sample_rate: int):
    from avalips import inference

    return inference.Streamer(sample_rate=sample_rate, model=model, avatar=avatar)


def shape_names(streamer) -> list[str]:
    return [str(s) for s in streamer.shapes]


class Server:
    """The running server. ``async with Server(cfg) as srv:`` then ``srv.port``, ``srv.url``.

    ``factory(sample_rate)`` makes one streamer per session (default: the configured model
    and avatar through :func:`default_streamer_factory`).
    """

    def __init__(self, config: ServerConfig, factory: StreamerFactory | None = None) -> None:
        config.check()
        self.config = config
        self._factory = factory
        self._server = None
        self._pool: ThreadPoolExecutor | None = None
        self._sessions: set = set()
        self._ids = itertools.count(1)
        self.closes: collections.Counter[int] = collections.Counter()  # close codes sent
        self._avatar_path = resolve_avatar_file(config.avatar)
        self.port = config.port
        self.shapes: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> Server:
        ws_server = require("websockets.asyncio.server", "serve")
        workers = self.config.workers or min(8, os.cpu_count() or 1)
        self._pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="avalips-stream")
        loop = asyncio.get_running_loop()
        if self._factory is None:
            self._factory = await loop.run_in_executor(
                self._pool, default_streamer_factory, self.config.model, self.config.avatar
            )
        probe = await loop.run_in_executor(self._pool, self._factory, 16_000)
        self.shapes = shape_names(probe)
        try:
            self._server = await ws_server.serve(
                self._session,
                self.config.host,
                self.config.port,
                process_request=self._process_request,
                max_size=self.config.max_message_bytes,
                max_queue=4,
                close_timeout=self.config.close_timeout,
                ping_interval=20,
                ping_timeout=20,
                server_header=None,
                logger=logging.getLogger("avalips.server.websockets"),
            )
        except OSError as exc:
            where = f"--host {self.config.host} --port {self.config.port}"
            raise AvalipsError(f"{where}: cannot listen ({exc.strerror})") from None
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def close(self) -> None:
        """Stop listening, close every session with 1001, wait for them, stop the threads."""
        if self._server is not None:
            self._server.close(close_connections=False)
            await asyncio.gather(
                *(
                    self._close_ws(ws, CLOSE_GOING_AWAY, "server shutting down")
                    for ws in self._sessions
                )
            )
            await self._server.wait_closed()
        if self._pool is not None:
            self._pool.shutdown(wait=False, cancel_futures=True)

    async def __aenter__(self) -> Server:
        return await self.start()

    async def __aexit__(self, *exc) -> None:
        await self.close()

    @property
    def url(self) -> str:
        host = self.config.host
        if ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/"

    @property
    def sessions(self) -> int:
        return len(self._sessions)

    # ------------------------------------------------------------------ HTTP

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        url = urlsplit(request.path)
        if url.path == WS_PATH:
            origin = request.headers.get("Origin")
            if origin is not None and not self._origin_ok(origin, request.headers.get("Host")):
                return connection.respond(403, f"origin {origin} not allowed\n")
            return None  # go on with the WebSocket handshake
        if url.path == "/avatar.glb" and not self._token_ok(
            parse_qs(url.query).get("token", [""])[0]
        ):
            return connection.respond(403, "token required\n")
        found = self._http_file(url.path)
        if found is None:
            return connection.respond(404, f"not found: {url.path}\n")
        body, ctype = found
        headers = Headers(
            [
                ("Content-Type", ctype),
                ("Content-Length", str(len(body))),
                ("Cache-Control", "no-cache"),
                ("X-Content-Type-Options", "nosniff"),
                ("Connection", "close"),
            ]
        )
        return Response(200, "OK", headers, body)

    def _http_file(self, path: str) -> tuple[bytes, str] | None:
        if path == "/avatar.glb":
            if self._avatar_path is None:
                return None
            file = self._avatar_path
        else:
            file = _web_file(path)
            if file is None:
                return None
        return file.read_bytes(), _content_type(file)

    def _origin_ok(self, origin: str, host: str | None) -> bool:
        if origin in self.config.allowed_origins or "*" in self.config.allowed_origins:
            return True
        netloc = urlsplit(origin).netloc
        if host and netloc == host:
            return True  # the viewer page this server served
        own = {f"localhost:{self.port}", f"127.0.0.1:{self.port}", f"[::1]:{self.port}"}
        return _is_loopback(self.config.host) and netloc in own

    def _token_ok(self, token) -> bool:
        if not self.config.token:
            return True
        return isinstance(token, str) and hmac.compare_digest(
            token.encode(), self.config.token.encode()
        )

    # ------------------------------------------------------------------ WebSocket sessions

    async def _session(self, ws) -> None:
        sid = next(self._ids)
        peer = ws.remote_address
        if len(self._sessions) >= self.config.max_sessions:
            self.closes[CLOSE_TRY_LATER] += 1
            await ws.close(CLOSE_TRY_LATER, f"server full ({self.config.max_sessions} sessions)")
            return
        self._sessions.add(ws)
        session = _Session(self, ws, sid)
        try:
            await session.run()
            log.info("session %d from %s: done, %d frames", sid, peer, session.frames_sent)
        except _SessionError as exc:
            log.info("session %d from %s: closed %d (%s)", sid, peer, exc.code, exc.reason)
            self.closes[exc.code] += 1
            await self._close_ws(ws, exc.code, exc.reason)
        except Exception as exc:  # a bug or a streamer failure: this session only
            if type(exc).__module__.startswith("websockets"):
                sent = getattr(exc, "sent", None)
                if sent is not None:
                    self.closes[sent.code] += 1
                log.info("session %d from %s: connection closed (%s)", sid, peer, exc)
            else:
                log.exception("session %d from %s: internal error", sid, peer)
                self.closes[CLOSE_INTERNAL] += 1
                await self._close_ws(ws, CLOSE_INTERNAL, f"internal error: {type(exc).__name__}")
        finally:
            await session.stop_sender()
            self._sessions.discard(ws)

    async def _close_ws(self, ws, code: int, reason: str) -> None:
        """Close with ``code``; drop the TCP connection if a client that never reads blocks it."""
        try:
            await asyncio.wait_for(ws.close(code, reason), self.config.close_timeout)
        except (asyncio.TimeoutError, OSError):
            ws.transport.abort()

    async def compute(self, fn, *args):
        """Streamer work in the pool: the loop keeps serving the other sessions meanwhile;
        each session has at most one push in flight, so the pool's FIFO makes them take turns."""
        return await asyncio.get_running_loop().run_in_executor(self._pool, fn, *args)


class _Session:
    """One client: waits for ``start``, streams, flushes on ``end``, may ``start`` again."""

    def __init__(self, server: Server, ws, sid: int) -> None:
        self.server, self.ws, self.sid = server, ws, sid
        self.cfg = server.config
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=self.cfg.send_queue)
        self.sender: asyncio.Task | None = None
        self.streamer = None
        self.dtype = None
        self.output = "json"
        self.frames_sent = 0

    async def run(self) -> None:
        self.sender = asyncio.create_task(self._send_loop())
        while True:
            message = await self._recv()
            if message is None:
                return  # the client closed
            if isinstance(message, bytes):
                if self.streamer is None:
                    raise _SessionError(
                        CLOSE_AUDIO_BEFORE_START, "binary audio before the start message"
                    )
                samples = self._decode(message)
                frames = await self.server.compute(self.streamer.push, samples)
                await self._emit(frames)
                continue
            msg = _parse_control(message)
            if msg["type"] == "start":
                await self._start(msg)
            elif msg["type"] == "end":
                if self.streamer is None:
                    raise _SessionError(CLOSE_BAD_MESSAGE, "end before the start message")
                frames = await self.server.compute(self.streamer.flush)
                await self._emit(frames)
                await self._put(json.dumps({"type": "end", "frames": self.frames_sent}))
                self.streamer = None
            else:
                raise _SessionError(CLOSE_BAD_MESSAGE, f"unknown message type {msg['type']!r}")

    async def _recv(self):
        from websockets.exceptions import ConnectionClosedOK

        try:
            return await asyncio.wait_for(self.ws.recv(), self.cfg.idle_timeout)
        except asyncio.TimeoutError:
            raise _SessionError(CLOSE_IDLE, f"idle for {self.cfg.idle_timeout:g} s") from None
        except ConnectionClosedOK:
            return None

    async def _start(self, msg: dict) -> None:
        if self.streamer is not None:
            raise _SessionError(CLOSE_BAD_MESSAGE, "start while streaming: send end first")
        if not self.server._token_ok(msg.get("token")):
            raise _SessionError(CLOSE_POLICY, "missing or wrong token")
        rate = msg.get("sample_rate")
        if (
            isinstance(rate, bool)
            or not isinstance(rate, (int, float))
            or rate != int(rate)
            or not MIN_SAMPLE_RATE <= rate <= MAX_SAMPLE_RATE
        ):
            raise _SessionError(
                CLOSE_BAD_SAMPLE_RATE,
                f"sample_rate {rate!r}: need a whole number {MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE}",
            )
        fmt = msg.get("format", "f32le")
        if fmt not in FORMATS:
            raise _SessionError(CLOSE_BAD_FORMAT, f"format {fmt!r}: need one of {list(FORMATS)}")
        output = msg.get("output", "json")
        if output not in OUTPUTS:
            raise _SessionError(CLOSE_BAD_FORMAT, f"output {output!r}: need one of {list(OUTPUTS)}")
        self.streamer = await self.server.compute(self.server._factory, int(rate))
        self.dtype, self.output, self.frames_sent = FORMATS[fmt], output, 0
        shapes = shape_names(self.streamer)
        await self._put(
            json.dumps(
                {
                    "type": "ready",
                    "session": self.sid,
                    "shapes": shapes,
                    "fps": FPS,
                    "lookahead_ms": getattr(self.streamer, "lookahead_ms", LOOKAHEAD_MS),
                    "sample_rate": int(rate),
                    "format": fmt,
                    "output": output,
                    "max_message_bytes": self.cfg.max_message_bytes,
                }
            )
        )

    def _decode(self, message: bytes) -> np.ndarray:
        if len(message) % self.dtype.itemsize:
            raise _SessionError(
                CLOSE_UNSUPPORTED,
                f"{len(message)} bytes is not a whole number of {self.dtype.itemsize}-byte samples",
            )
        x = np.frombuffer(message, dtype=self.dtype)
        if x.dtype.kind == "i":
            return x.astype(np.float32) / 32768.0
        x = x.astype(np.float32)
        if not np.isfinite(x).all():
            raise _SessionError(CLOSE_UNSUPPORTED, "NaN or infinite samples (is it really f32le?)")
        return x

    async def _emit(self, frames) -> None:
        for f in frames:
            weights = np.asarray(f.weights, dtype=np.float32)
            if self.output == "binary":
                msg = (
                    FRAME_HEADER.pack(int(f.index), float(f.time_s))
                    + weights.astype("<f4").tobytes()
                )
            else:
                msg = json.dumps(
                    {
                        "type": "frame",
                        "index": int(f.index),
                        "time_s": round(float(f.time_s), 6),
                        "weights": [round(float(w), 5) for w in weights],
                    }
                )
            await self._put(msg)
            self.frames_sent += 1

    async def _put(self, msg) -> None:
        if self.sender is not None and self.sender.done():
            self.sender.result()  # re-raise why the sender stopped (connection lost)
        try:
            await asyncio.wait_for(self.queue.put(msg), self.cfg.send_timeout)
        except asyncio.TimeoutError:
            raise _SessionError(
                CLOSE_SLOW_READER,
                f"client not reading: {self.cfg.send_queue} frames unsent for "
                f"{self.cfg.send_timeout:g} s",
            ) from None

    async def _send_loop(self) -> None:
        while True:
            msg = await self.queue.get()
            await self.ws.send(msg)

    async def stop_sender(self) -> None:
        """Let queued frames go out (briefly) after a normal end, then stop the sender."""
        if self.sender is None:
            return
        if not self.sender.done() and self.ws.state.name == "OPEN":
            deadline = time.monotonic() + self.cfg.send_timeout
            while not self.queue.empty() and not self.sender.done() and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        self.sender.cancel()
        with contextlib.suppress(BaseException):
            await self.sender


def _parse_control(message: str) -> dict:
    try:
        msg = json.loads(message)
    except ValueError:
        raise _SessionError(CLOSE_BAD_MESSAGE, "malformed JSON in a text message") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise _SessionError(CLOSE_BAD_MESSAGE, 'a text message must be a JSON object with "type"')
    return msg


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def _web_root() -> Path:
    return Path(str(importlib.resources.files("avalips") / "web"))


def _web_file(path: str) -> Path | None:
    """The file under web/ for an URL path, never outside it."""
    rel = "index.html" if path in ("/", "") else path.lstrip("/")
    root = _web_root().resolve()
    file = (root / rel).resolve()
    if root not in file.parents or not file.is_file():
        return None
    return file


def _content_type(file: Path) -> str:
    known = {
        ".js": "text/javascript; charset=utf-8",
        ".mjs": "text/javascript; charset=utf-8",
        ".html": "text/html; charset=utf-8",
        ".glb": "model/gltf-binary",
        ".json": "application/json",
    }
    ctype = known.get(file.suffix.lower()) or mimetypes.guess_type(file.name)[0]
    return ctype or "application/octet-stream"


def resolve_avatar_file(avatar: str) -> Path | None:
    """The .glb the viewer loads for ``--avatar`` (a path, or a name under data/avatars/)."""
    path = Path(avatar)
    if path.suffix.lower() == ".glb":
        if not path.is_file():
            raise AvalipsError(f"--avatar {avatar}: no such file")
        return path
    if path.exists():
        return None  # an OBJ folder or .gltf: the model can use it, the viewer page cannot
    packaged = Path(
        str(importlib.resources.files("avalips") / "data" / "avatars" / f"{avatar}.glb")
    )
    return packaged if packaged.is_file() else None


# ---------------------------------------------------------------------- the command


async def _serve_until_signal(config: ServerConfig) -> None:
    stop = asyncio.get_running_loop().create_future()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, lambda s=sig: stop.done() or stop.set_result(s))
    async with Server(config) as srv:
        ws_url = srv.url.replace("http://", "ws://") + WS_PATH.lstrip("/")
        print(f"avalips serve: viewer {srv.url}  WebSocket {ws_url}", flush=True)
        if srv._avatar_path is None:
            print(f"avalips serve: --avatar {config.avatar} is not a .glb: viewer has no avatar")
        sig = await stop
        print(
            f"avalips serve: {signal.Signals(sig).name}, closing {srv.sessions} sessions",
            flush=True,
        )


def cli_serve(args) -> int:
    """``avalips serve``: run until SIGINT or SIGTERM, then close every session cleanly."""
    require("websockets", "serve")
    logging.basicConfig(level=logging.INFO, format="avalips serve: %(message)s", stream=sys.stderr)
    logging.getLogger("avalips.server.websockets").setLevel(logging.WARNING)
    config = ServerConfig(
        host=args.host,
        port=args.port,
        token=args.token,
        model=args.model,
        avatar=args.avatar,
        max_sessions=args.max_sessions,
    )
    for name in ("idle_timeout", "workers", "max_message_bytes"):
        if getattr(args, name, None) is not None:
            setattr(config, name, getattr(args, name))
    config.allowed_origins = list(getattr(args, "allow_origin", None) or [])
    if not math.isfinite(config.idle_timeout):
        raise AvalipsError(f"--idle-timeout {config.idle_timeout}: must be finite")
    asyncio.run(_serve_until_signal(config))
    return 0
