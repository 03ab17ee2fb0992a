"""The live server: PCM in over a WebSocket, viseme weights out as the streamer emits them.

One port serves both the WebSocket route ``/ws`` and, over plain HTTP, the browser viewer
(``/``), its scripts and the avatar file (``/avatar.glb``). Each WebSocket session owns one
stream of an :class:`avalips.inference.BatchedStreamer` on a compute thread (a
:class:`_Lane`): each tick of that thread takes the one pending message of every session
that has one, analyses them, and steps all their networks in one batched call, then hands
the frames back to the event loop in one wake-up. A session has at most one message in
flight, so a session streaming faster than real time takes turns with the others instead of
stalling them. The protocol, the binary frame layout and the close codes are in
docs/server.md; the numbers below are their defaults.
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
import signal
import struct
import sys
import threading
import time
from collections.abc import Callable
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
    workers: int = 0  # compute threads (0: compute on the event loop, fastest under the GIL)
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


class _Lane:
    """One compute lane serving many sessions' streams, a tick at a time.

    The event loop queues jobs (``open``, ``push``, ``flush``, ``close``; each session has at
    most one in flight) and awaits their futures. Each tick runs every queued job, then, in
    batched mode, one :meth:`BatchedStreamer.step` for all the streams pushed, and resolves
    the tick's futures. A push is fed at most ``SLICE_S`` of audio per tick (the rest waits
    for the next ticks), so one session's huge message cannot hold up the others' frames.
    A job that raises fails only its own session (its stream is dropped); a failed batched
    step fails the sessions of that tick. ``factory`` set: one streamer per session
    instead, run one by one.

    ``threaded`` False (the default): ticks run on the event loop itself, scheduled with
    ``call_soon`` when a job arrives, so the jobs that arrive during one loop pass share a
    tick, and no GIL handoff or cross-thread wake-up is paid per message. True: on a thread
    of their own, results handed back with one ``call_soon_threadsafe`` per tick.
    """

    SLICE_S = 0.2

    def __init__(
        self,
        loop,
        batched=None,
        factory: StreamerFactory | None = None,
        info=None,
        *,
        threaded: bool = False,
    ):
        self._loop, self._batched, self._factory = loop, batched, factory
        self._info = info  # (shapes, lookahead_ms) of the batched streams
        self._jobs: list = []
        self._wake = threading.Condition()
        self._streams: dict[int, object] = {}  # key -> Streamer, or BatchedStreamer id
        self._rates: dict[int, int] = {}
        self._carry: dict[int, list] = {}  # frames not yet handed to their session
        self._stopping = False
        self._scheduled = False
        self.sessions = 0  # sessions assigned (for picking the least loaded lane)
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="avalips-compute", daemon=True)
            self._thread.start()

    def call(self, kind: str, key: int, arg=None) -> asyncio.Future:
        future = self._loop.create_future()
        self.submit(kind, key, arg, future)
        return future

    def submit(self, kind: str, key: int, arg=None, future=None) -> None:
        self._queue([(kind, key, arg, future)])

    def _queue(self, jobs: list, first: bool = False) -> None:
        if self._thread is None:
            self._jobs = jobs + self._jobs if first else self._jobs + jobs
            if not self._scheduled and not self._stopping:
                self._scheduled = True
                self._loop.call_soon(self._run_inline)
            return
        with self._wake:
            self._jobs = jobs + self._jobs if first else self._jobs + jobs
            self._wake.notify()

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify()

    def _run_inline(self) -> None:
        self._scheduled = False
        jobs, self._jobs = self._jobs, []
        _resolve(self._tick(jobs))

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._jobs and not self._stopping:
                    self._wake.wait()
                if not self._jobs:
                    return
                jobs, self._jobs = self._jobs, []
            results = self._tick(jobs)
            try:
                self._loop.call_soon_threadsafe(_resolve, results)
            except RuntimeError:  # the loop is closed: nobody waits any more
                return

    def _tick(self, jobs: list) -> list:
        """Run ``jobs``; returns ``[future, exception, value]`` of those that are done."""
        results, pushed, later = [], {}, []
        for kind, key, arg, future in jobs:
            rest = None
            if kind == "push" and key in self._rates:
                n = int(self.SLICE_S * self._rates[key])
                if len(arg) > n:
                    arg, rest = arg[:n], arg[n:]
            try:
                value = getattr(self, "_" + kind)(key, arg)
            except Exception as exc:
                self._drop(key)
                results.append([future, exc, None])
                continue
            if kind != "push":
                results.append([future, None, value])
                continue
            self._carry.setdefault(key, []).extend(value)
            pushed[key] = (future, rest)
        if pushed and self._batched is not None:
            try:
                out = self._batched.step()
            except Exception as exc:
                for key, (future, _) in pushed.items():
                    self._drop(key)
                    results.append([future, exc, None])
                pushed = {}
            else:
                keys = {bid: key for key, bid in self._streams.items()}
                for bid, frames in out.items():
                    self._carry.setdefault(keys[bid], []).extend(frames)
        for key, (future, rest) in pushed.items():
            if rest is None:
                results.append([future, None, self._carry.pop(key, [])])
            else:  # frames so far stay in _carry
                later.append(("push", key, rest, future))
        if later:
            self._queue(later, first=True)
        return results

    def _open(self, key: int, rate: int):
        self._rates[key] = rate
        if self._batched is None:
            streamer = self._factory(rate)
            self._streams[key] = streamer
            return shape_names(streamer), getattr(streamer, "lookahead_ms", LOOKAHEAD_MS)
        self._streams[key] = self._batched.open(rate)
        return self._info

    def _push(self, key: int, samples):
        if self._batched is None:
            return self._streams[key].push(samples)
        self._batched.push(self._streams[key], samples)
        return []  # the tick's step gives the frames

    def _flush(self, key: int, _=None):
        stream = self._streams[key]
        if self._batched is None:
            frames = stream.flush()
        else:
            frames = self._batched.flush(stream)  # and closes it
        frames = self._carry.pop(key, []) + frames
        del self._streams[key], self._rates[key]
        return frames

    def _close(self, key: int, _=None) -> None:
        self._drop(key)

    def _drop(self, key: int) -> None:
        stream = self._streams.pop(key, None)
        self._carry.pop(key, None)
        self._rates.pop(key, None)
        if stream is not None and self._batched is not None:
            with contextlib.suppress(Exception):
                self._batched.close(stream)


def _resolve(results: list) -> None:
    for future, exc, value in results:
        if future is None or future.done():
            continue  # a close, or the session went away meanwhile
        if exc is not None:
            future.set_exception(exc)
        else:
            future.set_result(value)


def _load_batched(model: str, avatar: str, n: int):
    """``n`` BatchedStreamers and a probe Streamer of one model and avatar (loaded once)."""
    from avalips import inference

    probe = inference.Streamer(sample_rate=16_000, model=model, avatar=avatar)
    return [inference.BatchedStreamer(model=model, avatar=avatar) for _ in range(n)], probe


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
        self._lanes: list[_Lane] = []
        self._sessions: set = set()
        self._ids = itertools.count(1)
        self._keys = itertools.count(1)  # stream keys, unique across lanes
        self.closes: collections.Counter[int] = collections.Counter()  # close codes sent
        self._avatar_path = resolve_avatar_file(config.avatar)
        self.port = config.port
        self.shapes: list[str] = []

    # ------------------------------------------------------------------ lifecycle

    async def start(self) -> Server:
        ws_server = require("websockets.asyncio.server", "serve")
        threaded = self.config.workers > 0
        workers = max(1, min(self.config.workers, 8))
        loop = asyncio.get_running_loop()
        if self._factory is None:
            batches, probe = await asyncio.to_thread(
                _load_batched, self.config.model, self.config.avatar, workers
            )
            info = (shape_names(probe), getattr(probe, "lookahead_ms", LOOKAHEAD_MS))
            self._lanes = [_Lane(loop, batched=b, info=info, threaded=threaded) for b in batches]
        else:
            probe = await asyncio.to_thread(self._factory, 16_000)
            self._lanes = [
                _Lane(loop, factory=self._factory, threaded=threaded) for _ in range(workers)
            ]
        self.shapes = shape_names(probe)
        try:
            self._server = await ws_server.serve(
                self._session,
                self.config.host,
                self.config.port,
                process_request=self._process_request,
                max_size=self.config.max_message_bytes,
                max_queue=4,
                compression=None,  # PCM and weights barely compress; deflate cost ~10 % CPU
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
        for lane in self._lanes:
            lane.stop()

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
            session.release()
            await session.stop_sender()
            self._sessions.discard(ws)

    async def _close_ws(self, ws, code: int, reason: str) -> None:
        """Close with ``code``; drop the TCP connection if a client that never reads blocks it."""
        try:
            await asyncio.wait_for(ws.close(code, reason), self.config.close_timeout)
        except (asyncio.TimeoutError, OSError):
            ws.transport.abort()

    def lane(self) -> _Lane:
        """The compute lane with the fewest sessions."""
        return min(self._lanes, key=lambda lane: lane.sessions)


class _Session:
    """One client: waits for ``start``, streams, flushes on ``end``, may ``start`` again."""

    def __init__(self, server: Server, ws, sid: int) -> None:
        self.server, self.ws, self.sid = server, ws, sid
        self.cfg = server.config
        self.queue: asyncio.Queue = asyncio.Queue(maxsize=self.cfg.send_queue)
        self.sender: asyncio.Task | None = None
        self.lane = server.lane()
        self.lane.sessions += 1
        self.stream: int | None = None  # the open stream's key in the lane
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
                if self.stream is None:
                    raise _SessionError(
                        CLOSE_AUDIO_BEFORE_START, "binary audio before the start message"
                    )
                samples = self._decode(message)
                frames = await self.lane.call("push", self.stream, samples)
                await self._emit(frames)
                continue
            msg = _parse_control(message)
            if msg["type"] == "start":
                await self._start(msg)
            elif msg["type"] == "end":
                if self.stream is None:
                    raise _SessionError(CLOSE_BAD_MESSAGE, "end before the start message")
                key, self.stream = self.stream, None
                frames = await self.lane.call("flush", key)
                await self._emit(frames)
                await self._put(json.dumps({"type": "end", "frames": self.frames_sent}))
            else:
                raise _SessionError(CLOSE_BAD_MESSAGE, f"unknown message type {msg['type']!r}")

    async def _recv(self):
        from websockets.exceptions import ConnectionClosedOK

        try:
            async with asyncio.timeout(self.cfg.idle_timeout):
                return await self.ws.recv()
        except TimeoutError:
            raise _SessionError(CLOSE_IDLE, f"idle for {self.cfg.idle_timeout:g} s") from None
        except ConnectionClosedOK:
            return None

    async def _start(self, msg: dict) -> None:
        if self.stream is not None:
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
        key = next(self.server._keys)
        self.stream = key  # set before awaiting: a session ending meanwhile closes it
        shapes, lookahead_ms = await self.lane.call("open", key, int(rate))
        self.dtype, self.output, self.frames_sent = FORMATS[fmt], output, 0
        await self._put(
            json.dumps(
                {
                    "type": "ready",
                    "session": self.sid,
                    "shapes": shapes,
                    "fps": FPS,
                    "lookahead_ms": lookahead_ms,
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
        if not self.queue.full():
            self.queue.put_nowait(msg)
            return
        try:
            async with asyncio.timeout(self.cfg.send_timeout):
                await self.queue.put(msg)
        except TimeoutError:
            raise _SessionError(
                CLOSE_SLOW_READER,
                f"client not reading: {self.cfg.send_queue} frames unsent for "
                f"{self.cfg.send_timeout:g} s",
            ) from None

    async def _send_loop(self) -> None:
        while True:
            msg = await self.queue.get()
            await self.ws.send(msg)

    def release(self) -> None:
        """Close this session's open stream, if any, and leave the lane."""
        if self.stream is not None:
            self.lane.submit("close", self.stream)
            self.stream = None
        self.lane.sessions -= 1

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
