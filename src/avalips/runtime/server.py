"""The live server: PCM in over a WebSocket, viseme weights out as the streamer emits them.

One port serves both the WebSocket route ``/ws`` and, over plain HTTP, the browser viewer
(``/``), its scripts and the avatar file (``/avatar.glb``). Before a connection becomes a
session it passes the Host rule (loopback names and the bound address, any Host only when
the server has a token), the connection caps (in all and per client address), the token
(an ``Authorization: Bearer`` header, the viewer's cookie, or the ``start`` message) and
the start deadline; only then does it take one of ``max_sessions`` slots.

Each session owns one stream of an :class:`avalips.runtime.inference.BatchedStreamer` on a compute
lane (a :class:`_Lane`). The session's reader queues the audio it receives; each tick of
the lane takes from every stream the audio it is due by audio time (live streams what keeps
them at real time, whatever the load; then files and floods within a budget of compute
time), analyses it, steps all the networks in one batched call and hands each session its
frames. A session that runs more than ``max_ahead_s`` ahead of real time is closed. The
protocol, the limits and the close codes are in docs/server.md; the numbers below are their
defaults.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import ctypes
import functools
import gc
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
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from urllib.parse import unquote, urlsplit

import numpy as np

from avalips.core.errors import AvalipsError, require
from avalips.core.timebase import FPS, LOOKAHEAD_MS
from avalips.runtime import inference

log = logging.getLogger("avalips.server")

WS_PATH = "/ws"
AUTH_PATH = "/auth"  # 200 when the request carries the token (or none is needed), else 401
TOKEN_COOKIE = "avalips_token"  # the viewer's cookie (set in the page, never in a URL)
FORMATS = {"f32le": np.dtype("<f4"), "s16le": np.dtype("<i2")}
OUTPUTS = ("json", "binary")
MIN_SAMPLE_RATE = 8_000
MAX_SAMPLE_RATE = 96_000
FRAME_HEADER = struct.Struct("<If")  # binary frame: uint32 index, float32 time_s, then K float32
MAX_CONTROL_CHARS = 4096  # a text (control) message; a start header is ~150 bytes
MAX_PATH_CHARS = 1024  # an HTTP request path
LOOPBACK_NAMES = ("localhost", "127.0.0.1", "::1")
BACKLOG = 32  # the listen queue; asyncio accepts up to this many at once, before any check
FD_RESERVE = 32  # file descriptors kept for everything but connections (files, the model)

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
CLOSE_IDLE = 4004  # nothing received for idle_timeout seconds, or no start in start_timeout
CLOSE_SLOW_READER = 4005  # the client stopped reading its frames
CLOSE_TOO_FAR_AHEAD = 4006  # audio more than max_ahead_s ahead of real time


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
    start_timeout: float = 10.0  # seconds for the HTTP request, then for the start message
    # (not less: a browser page busy rendering in software took 5 s to see its socket open)
    send_timeout: float = 5.0  # seconds a full send queue may stay full (client not reading)
    send_queue: int = 512  # frames queued per session before its audio is no longer read
    max_ahead_s: float = 60.0  # how far a session's audio may run ahead of real time
    max_connections: int = 1024  # open TCP connections (also kept under the fd limit)
    max_connections_per_address: int = 256  # open TCP connections from one client address
    workers: int = 0  # compute threads (0: compute on the event loop, fastest under the GIL)
    close_timeout: float = 2.0  # seconds to wait for a closing handshake before dropping
    allowed_origins: list[str] = field(default_factory=list)  # besides this server's own
    allowed_hosts: list[str] = field(default_factory=list)  # Host names besides loopback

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
        if self.max_connections < 1:
            raise AvalipsError(f"--max-connections {self.max_connections}: must be at least 1")
        if self.max_connections_per_address < 1:
            raise AvalipsError(
                f"--max-connections-per-address {self.max_connections_per_address}:"
                " must be at least 1"
            )
        for name in ("idle_timeout", "start_timeout", "send_timeout", "max_ahead_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
                flag = "--" + name.removesuffix("_s").replace("_", "-")
                raise AvalipsError(f"{flag} {value}: must be a positive number of seconds")
        if self.workers < 0:
            raise AvalipsError(f"--workers {self.workers}: must be 0 or more")


class _SessionError(Exception):
    """Ends a session with a close code and a one-line reason."""

    def __init__(self, code: int, reason: str) -> None:
        super().__init__(reason)
        self.code, self.reason = code, _close_reason(reason)


def _close_reason(reason: str) -> str:
    """``reason`` cut to the 123 UTF-8 bytes a close frame holds (a client's text in a repr
    can be non-ASCII, and websockets refuses a longer reason)."""
    data = reason.encode("utf-8", "replace")
    return reason if len(data) <= 123 else data[:120].decode("utf-8", "ignore") + "..."


StreamerFactory = Callable[[int], object]  # sample_rate -> object with push/flush/shapes


class _Feed:
    """One stream's queued audio in a lane, and how far its serving runs ahead of real time."""

    __slots__ = ("rate", "handle", "chunks", "queued", "served", "t0", "deliver", "flushing")

    def __init__(self, rate: int, handle, deliver, now: float) -> None:
        self.rate, self.handle, self.deliver = rate, handle, deliver
        self.chunks: collections.deque[np.ndarray] = collections.deque()
        self.queued = 0  # samples waiting
        self.served = 0  # samples handed to the streamer
        self.t0 = now  # real time of sample 0 (moved up so no stream banks credit)
        self.flushing = None  # the future of an end waiting for the queue to empty

    def take(self, n: int) -> np.ndarray:
        parts, got = [], 0
        while self.chunks and got < n:
            c = self.chunks.popleft()
            if got + len(c) > n:
                c, rest = c[: n - got], c[n - got :]
                self.chunks.appendleft(rest)
            parts.append(c)
            got += len(c)
        self.queued -= got
        self.served += got
        return parts[0] if len(parts) == 1 else np.concatenate(parts)


class _Lane:
    """One compute lane serving many sessions' streams, a tick at a time, by audio time.

    Sessions queue audio with :meth:`feed` (never waiting) and get their frames through the
    ``deliver(frames, exc)`` callback they opened the stream with, on the event loop. Each
    tick serves, in this order:

    1. every *live* stream (what it has sent runs less than ``LIVE_LEAD_S`` ahead of real
       time, the time since its start: a microphone, a paced TTS) the audio it needs to be
       ``TARGET_LEAD_S`` ahead of real time, whatever the load;
    2. every other stream behind that mark (a file, a flood), least far ahead in what it has
       sent first, while the tick's budget lasts;
    3. with what is left of the budget, at most ``SPARE_S``, the streams that still have
       audio queued, least far ahead in what they were served first.

    A stream gets at most ``SLICE_S`` in steps 2 and 3 (a tick's engine calls are its
    longest slice's frames); a live one all it needs in step 1 (at most ``MAX_CREDIT_S`` +
    ``TARGET_LEAD_S``), so that it keeps up when ticks take longer than a slice. The budget
    is the audio the last ticks computed in ``TICK_TIME_S``, so ticks stay short on a loaded
    machine and a flooder waits, however much it has queued;
    ticks follow each other while audio is queued. A stream that sent nothing for a while
    is owed at most ``MAX_CREDIT_S``. A stream that fails ends only its own session; a
    failed batched step fails the sessions of that tick. ``factory`` set: one streamer per
    session instead.

    ``threaded`` False (the default): ticks run on the event loop itself, scheduled with
    ``call_soon``, so audio that arrives during one loop pass shares a tick and no GIL
    handoff is paid. True: on a thread of their own, results handed back with one
    ``call_soon_threadsafe`` per tick.
    """

    TARGET_LEAD_S = 0.1
    LIVE_LEAD_S = 0.5
    SLICE_S = 0.08
    SPARE_S = 0.4
    TICK_TIME_S = 0.005
    MAX_CREDIT_S = 0.5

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
        self._jobs: list = []  # (kind, key, arg, future): open, flush, close
        self._feeds: dict[int, _Feed] = {}
        self._wake = threading.Condition()  # guards _jobs and the feeds' queues
        self._stopping = False
        self._scheduled = False
        self._fed = False  # audio was queued since the compute thread last looked
        self._cost = 0.0  # compute seconds per second of audio served (running mean)
        self.sessions = 0  # sessions assigned (for picking the least loaded lane)
        self._thread = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name="avalips-compute", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------ the event loop's side

    def open(self, key: int, rate: int, deliver) -> asyncio.Future:
        """Open stream ``key``; resolves to (shapes, lookahead_ms)."""
        return self._job("open", key, (rate, deliver))

    def feed(self, key: int, samples: np.ndarray) -> None:
        with self._wake:
            feed = self._feeds.get(key)
            if feed is None or not len(samples):
                return
            feed.chunks.append(samples)
            feed.queued += len(samples)
            self._fed = True
            self._kick()

    def queued(self, key: int) -> int:
        """Samples of stream ``key`` not yet handed to its streamer."""
        feed = self._feeds.get(key)
        return 0 if feed is None else feed.queued

    def flush(self, key: int) -> asyncio.Future:
        """End stream ``key`` once its queued audio is in; resolves to its last frames."""
        return self._job("flush", key)

    def close(self, key: int) -> None:
        """Drop stream ``key`` and whatever it has queued."""
        with self._wake:
            self._jobs.append(("close", key, None, None))
            self._kick()

    def stop(self) -> None:
        with self._wake:
            self._stopping = True
            self._wake.notify()

    def _job(self, kind: str, key: int, arg=None) -> asyncio.Future:
        future = self._loop.create_future()
        with self._wake:
            self._jobs.append((kind, key, arg, future))
            self._kick()
        return future

    def _kick(self) -> None:  # with self._wake held
        if self._thread is not None:
            self._wake.notify()
        elif not self._scheduled and not self._stopping:
            self._scheduled = True
            self._loop.call_soon(self._run_inline)

    def _run_inline(self) -> None:
        self._scheduled = False
        results, more = self._tick()
        _resolve(results)
        if more:
            with self._wake:
                self._kick()

    # ------------------------------------------------------------ the compute side

    def _run(self) -> None:
        more = False
        while True:
            with self._wake:
                while not (more or self._jobs or self._fed or self._stopping):
                    self._wake.wait()
                if self._stopping:
                    return
                self._fed = False
            results, more = self._tick()
            try:
                self._loop.call_soon_threadsafe(_resolve, results)
            except RuntimeError:  # the loop is closed: nobody waits any more
                return

    def _tick(self) -> tuple[list, bool]:
        """One tick; returns the callbacks for the loop and whether audio is still queued."""
        results: list = []  # (callable, args) to run on the event loop
        with self._wake:
            jobs, self._jobs = self._jobs, []
        for kind, key, arg, future in jobs:
            feed = self._feeds.get(key)
            if kind == "flush" and feed is not None:
                feed.flushing = future  # once its queued audio is in
                continue
            if kind == "close" and feed is not None and feed.flushing is not None:
                results.append((_settle, (feed.flushing, None, [])))
            results.append(self._answer(future, key, getattr(self, "_" + kind), arg))
        with self._wake:
            plan = self._plan(time.monotonic())
        frames: dict[int, list] = {}
        failed: dict[int, Exception] = {}
        t0 = time.perf_counter()
        for key, samples in plan:
            try:
                got = self._push(key, samples)
            except Exception as exc:
                failed[key] = exc
            else:
                frames.setdefault(key, []).extend(got)
        if self._batched is not None and len(failed) < len(plan):
            try:
                out = self._batched.step()
            except Exception as exc:
                failed.update({key: exc for key, _ in plan})
            else:
                bids = {feed.handle: key for key, feed in self._feeds.items()}
                for bid, got in out.items():
                    frames.setdefault(bids[bid], []).extend(got)
        audio_s = sum(len(x) / self._feeds[key].rate for key, x in plan if key in self._feeds)
        if audio_s > 0:
            self._cost = 0.8 * self._cost + 0.2 * (time.perf_counter() - t0) / audio_s
        for key, exc in failed.items():
            feed = self._feeds.get(key)
            if feed is not None:
                results.append((feed.deliver, ([], exc)))
                if feed.flushing is not None:
                    results.append((_settle, (feed.flushing, exc, None)))
            self._drop(key)
        for key in dict.fromkeys(key for key, _ in plan):  # a key may be served twice
            if key in self._feeds:
                results.append((self._feeds[key].deliver, (frames.get(key, []), None)))
        for key in [k for k, f in self._feeds.items() if f.flushing is not None and not f.queued]:
            results.append(self._answer(self._feeds[key].flushing, key, self._flush))
        with self._wake:
            more = any(f.queued for f in self._feeds.values()) or bool(self._jobs)
        return results, more

    def _answer(self, future, key: int, job, *args) -> tuple:
        """The callback that settles ``future`` with ``job(key, *args)``'s value, or with its
        exception (the stream is dropped then)."""
        try:
            value = job(key, *args)
        except Exception as exc:
            self._drop(key)
            return _settle, (future, exc, None)
        return _settle, (future, None, value)

    def _plan(self, now: float) -> list[tuple[int, np.ndarray]]:
        """What each stream is served this tick (with self._wake held): see the class doc."""
        plan, live, bulk, ahead = [], [], [], []
        for key, feed in self._feeds.items():
            if not feed.queued:
                continue
            elapsed = now - feed.t0
            if feed.served / feed.rate - elapsed < -self.MAX_CREDIT_S:
                feed.t0 = now - feed.served / feed.rate - self.MAX_CREDIT_S
                elapsed = now - feed.t0
            sent_lead = (feed.served + feed.queued) / feed.rate - elapsed
            (live if sent_lead < self.LIVE_LEAD_S else bulk).append((sent_lead, key, feed))
        budget = self.TICK_TIME_S / self._cost if self._cost > 0 else self.SPARE_S

        def serve(key, feed, seconds) -> float:
            x = feed.take(int(seconds * feed.rate))
            plan.append((key, x))
            return len(x) / feed.rate

        for step, (_, key, feed) in itertools.chain(
            zip(itertools.repeat(1), live), zip(itertools.repeat(2), sorted(bulk))
        ):
            if step == 2 and budget * feed.rate < 1:
                break
            need = self.TARGET_LEAD_S - (feed.served / feed.rate - (now - feed.t0))
            if step == 2:  # a live stream gets all it needs: capped, it could never catch up
                need = min(need, self.SLICE_S, budget)  # once ticks took longer than a slice
            if need * feed.rate >= 1:
                budget -= serve(key, feed, need)
        for key, feed in self._feeds.items():
            if feed.queued:
                ahead.append((feed.served / feed.rate - (now - feed.t0), key, feed))
        budget = min(budget, self.SPARE_S)
        for _, key, feed in sorted(ahead):
            if budget * feed.rate < 1:
                break
            budget -= serve(key, feed, min(self.SLICE_S, budget))
        return plan

    def _open(self, key: int, arg):
        rate, deliver = arg
        if self._batched is None:
            streamer = self._factory(rate)
            info = shape_names(streamer), getattr(streamer, "lookahead_ms", LOOKAHEAD_MS)
        else:
            streamer, info = self._batched.open(rate), self._info
        with self._wake:
            self._feeds[key] = _Feed(rate, streamer, deliver, time.monotonic())
        return info

    def _push(self, key: int, samples) -> list:
        handle = self._feeds[key].handle
        if self._batched is None:
            return handle.push(samples)
        self._batched.push(handle, samples)
        return []  # the tick's step gives the frames

    def _flush(self, key: int) -> list:
        feed = self._feeds[key]
        frames = feed.handle.flush() if self._batched is None else self._batched.flush(feed.handle)
        with self._wake:
            del self._feeds[key]
        return frames

    def _close(self, key: int, _=None) -> None:
        self._drop(key)

    def _drop(self, key: int) -> None:
        with self._wake:
            feed = self._feeds.pop(key, None)
        if feed is not None and self._batched is not None:
            with contextlib.suppress(Exception):
                self._batched.close(feed.handle)


def _settle(future, exc, value) -> None:
    if future is None or future.done():
        return  # a close, or the session went away meanwhile
    if exc is not None:
        future.set_exception(exc)
    else:
        future.set_result(value)


def _resolve(results: list) -> None:
    for fn, args in results:
        fn(*args)


def _load_batched(model: str, avatar: str, n: int):
    """``n`` BatchedStreamers and a probe Streamer of one model and avatar (loaded once)."""
    probe = inference.Streamer(sample_rate=16_000, model=model, avatar=avatar)
    return [inference.BatchedStreamer(model=model, avatar=avatar) for _ in range(n)], probe


def shape_names(streamer) -> list[str]:
    return [str(s) for s in streamer.shapes]


class _Connections:
    """The open TCP connections by client address, under two caps.

    A connection is *waiting* until its session takes a slot (an HTTP request, a handshake,
    a socket that has not sent its ``start``). A new connection over a cap closes the oldest
    waiting one (of its own address for the per-address cap, of the address with the most
    waiting for the total), so a flood of idle sockets cannot lock out the next client; it
    is refused only when every connection in the way is a session.
    """

    def __init__(self, total: int, per_address: int) -> None:
        self.total, self.per_address = total, per_address
        self._addr: dict = {}  # connection -> address, oldest first
        self._waiting: dict = {}  # connection -> address, oldest first
        self._count: collections.Counter[str] = collections.Counter()
        self._waiting_count: collections.Counter[str] = collections.Counter()
        self.evicted = self.refused = 0
        self._warned = -math.inf

    def __len__(self) -> int:
        return len(self._addr)

    def admit(self, conn, addr: str) -> bool:
        victim, full = None, False
        if self._count[addr] >= self.per_address:
            full = True
            victim = next((c for c, a in self._waiting.items() if a == addr), None)
        elif len(self._addr) >= self.total:
            full = True
            if self._waiting_count:
                busiest = max(self._waiting_count, key=self._waiting_count.__getitem__)
                victim = next(c for c, a in self._waiting.items() if a == busiest)
        if full:
            self._warn(addr)
            if victim is None:
                self.refused += 1
                return False
            self.evicted += 1
            self.lost(victim)
            victim.transport.abort()
        self._addr[conn] = self._waiting[conn] = addr
        self._count[addr] += 1
        self._waiting_count[addr] += 1
        return True

    def started(self, conn) -> None:
        addr = self._waiting.pop(conn, None)
        if addr is not None:
            self._uncount(self._waiting_count, addr)

    def lost(self, conn) -> None:
        self.started(conn)
        addr = self._addr.pop(conn, None)
        if addr is not None:
            self._uncount(self._count, addr)

    @staticmethod
    def _uncount(counter: collections.Counter, addr: str) -> None:
        counter[addr] -= 1
        if counter[addr] <= 0:
            del counter[addr]

    def _warn(self, addr: str) -> None:
        now = time.monotonic()
        if now - self._warned >= 10:  # one line per 10 s however hard the flood
            self._warned = now
            log.warning(
                "connection cap: %d open (cap %d), %d from %s (cap %d); so far %d waiting"
                " connections closed, %d refused",
                len(self._addr),
                self.total,
                self._count[addr],
                addr,
                self.per_address,
                self.evicted,
                self.refused,
            )


def _connection_class(owner: Server):
    """websockets' ServerConnection, counted by ``owner`` from the moment of accept()."""
    from websockets.asyncio.server import ServerConnection

    class _Connection(ServerConnection):
        avalips_authed = False  # the handshake carried the token (header or cookie)

        def connection_made(self, transport) -> None:
            super().connection_made(transport)
            peer = transport.get_extra_info("peername")
            addr = str(peer[0]) if isinstance(peer, tuple) and peer else "?"
            if not owner._conns.admit(self, addr):
                transport.abort()
                return
            sock = transport.get_extra_info("socket")
            if sock is not None:
                # a client that stops reading then fills 256 KiB here, not the kernel's
                # several autotuned MB per socket
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 256 * 1024)

        def connection_lost(self, exc) -> None:
            owner._conns.lost(self)
            super().connection_lost(exc)
            session = getattr(self, "avalips_session", None)
            if session is not None:
                session.gone()

    return _Connection


def _fd_budget(limit: int) -> int:
    """``limit`` connections, fewer when the process's file descriptor limit needs it: each
    connection holds one, asyncio accepts a few listen queues' worth before any check, and
    the rest of the process needs some (accept() failing with EMFILE logs a traceback per
    try)."""
    try:
        import resource

        soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
    except (ImportError, OSError, ValueError):
        return limit
    if soft == resource.RLIM_INFINITY:
        return limit
    try:
        in_use = len(os.listdir("/proc/self/fd"))
    except OSError:
        in_use = 64
    budget = soft - in_use - 3 * BACKLOG - FD_RESERVE
    if budget < 8:
        raise AvalipsError(
            f"ulimit -n {soft}: too few file descriptors for a server (need at least"
            f" {in_use + 3 * BACKLOG + FD_RESERVE + 8})"
        )
    return min(limit, budget)


class Server:
    """The running server. ``async with Server(cfg) as srv:`` then ``srv.port``, ``srv.url``.

    ``factory(sample_rate)`` makes one streamer per session (default: the configured model
    and avatar, batched across sessions).
    """

    def __init__(self, config: ServerConfig, factory: StreamerFactory | None = None) -> None:
        config.check()
        self.config = config
        self._factory = factory
        self._server = None
        self._lanes: list[_Lane] = []
        self._sessions: set = set()  # connections holding a session slot
        self._open: set = set()  # connections past the handshake (sessions or not yet)
        self._ids = itertools.count(1)
        self._keys = itertools.count(1)  # stream keys, unique across lanes
        self.closes: collections.Counter[int] = collections.Counter()  # close codes sent
        self._avatar_path = resolve_avatar_file(config.avatar)
        self.port = config.port
        self.shapes: list[str] = []
        self.max_connections = _fd_budget(config.max_connections)
        self._conns = _Connections(self.max_connections, config.max_connections_per_address)
        self._trim_handle = None
        self._trimmed = -math.inf

    TRIM_EVERY_S = 10.0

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
                create_connection=_connection_class(self),
                max_size=self.config.max_message_bytes,
                max_queue=1,  # one message read ahead: the session's own queue holds audio
                compression=None,  # PCM and weights barely compress; deflate cost ~10 % CPU
                open_timeout=self.config.start_timeout,
                close_timeout=self.config.close_timeout,
                ping_interval=20,
                ping_timeout=20,
                server_header=None,
                backlog=BACKLOG,
                logger=logging.getLogger("avalips.server.websockets"),
            )
        except OSError as exc:
            where = f"--host {self.config.host} --port {self.config.port}"
            raise AvalipsError(f"{where}: cannot listen ({exc.strerror})") from None
        self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def close(self) -> None:
        """Stop listening, close every connection with 1001, wait for them, stop the lanes."""
        if self._server is not None:
            self._server.close(close_connections=False)
            await asyncio.gather(
                *(self._close_ws(ws, CLOSE_GOING_AWAY, "server shutting down") for ws in self._open)
            )
            await self._server.wait_closed()
        for lane in self._lanes:
            lane.stop()
        if self._trim_handle is not None:
            self._trim_handle.cancel()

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

    @property
    def connections(self) -> int:
        """Open TCP connections (sessions, HTTP requests, sockets not yet started)."""
        return len(self._conns)

    # ------------------------------------------------------------------ HTTP

    def _process_request(self, connection, request):
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        def refuse(status: int, text: str, *extra):
            response = connection.respond(status, text + "\n")
            for name, value in extra:
                response.headers[name] = value
            return response

        raw = request.path
        if len(raw) > MAX_PATH_CHARS:
            return refuse(414, f"path longer than {MAX_PATH_CHARS} characters")
        if any(ord(c) < 0x20 or c == "\x7f" for c in raw):
            return refuse(400, "control character in the path")
        headers = {}
        for name in ("Host", "Origin", "Authorization"):
            values = request.headers.get_all(name)
            if len(values) > 1:
                return refuse(400, f"more than one {name} header")
            headers[name] = values[0] if values else None
        host = headers["Host"]
        if not self._host_ok(host) and not self.config.token:
            # DNS rebinding: a page at evil.example whose name now resolves to 127.0.0.1
            # reaches this server with its own name in Host (and a matching Origin)
            return refuse(403, f"Host {host!r} not allowed (serve --allow-host NAME, or --token)")
        try:
            path = urlsplit(raw).path
        except ValueError:
            return refuse(400, "malformed path")
        token = _bearer(headers["Authorization"]) or _cookie(request.headers, TOKEN_COOKIE)
        connection.avalips_authed = authed = self._token_ok(token)
        if path == WS_PATH:
            origin = headers["Origin"]
            if origin is not None and not self._origin_ok(origin, host):
                return refuse(403, f"origin {origin} not allowed")
            if token is not None and not authed:
                return refuse(401, "wrong token", ("WWW-Authenticate", "Bearer"))
            return None  # go on with the WebSocket handshake
        if path == AUTH_PATH:
            if authed:
                return refuse(200, "ok", ("Cache-Control", "no-store"))
            return refuse(401, "token required", ("WWW-Authenticate", "Bearer"))
        if path == "/avatar.glb" and not authed:
            return refuse(401, "token required", ("WWW-Authenticate", "Bearer"))
        found = self._http_file(path)
        if found is None:
            return refuse(404, f"not found: {path[:200]}")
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
        try:
            return file.read_bytes(), _content_type(file)
        except OSError:
            return None

    def _host_ok(self, host: str | None) -> bool:
        """Host names a loopback name, the bound address or an --allow-host name."""
        if not host:
            return False
        name = host.lower()
        if name.startswith("["):  # [::1]:8765
            name = name[1 : name.find("]")] if "]" in name else ""
        elif name.count(":") == 1:
            name = name.split(":")[0]
        allowed = {*LOOPBACK_NAMES, *(h.lower() for h in self.config.allowed_hosts)}
        bound = self.config.host.lower()
        if bound not in ("", "0.0.0.0", "::"):
            allowed.add(bound)
        return name in allowed

    def _origin_ok(self, origin: str, host: str | None) -> bool:
        if origin in self.config.allowed_origins or "*" in self.config.allowed_origins:
            return True
        try:
            netloc = urlsplit(origin).netloc
        except ValueError:
            return False
        if host and netloc.lower() == host.lower():
            return True  # the viewer page this server served (its Host passed the rule)
        own = {f"localhost:{self.port}", f"127.0.0.1:{self.port}", f"[::1]:{self.port}"}
        return _is_loopback(self.config.host) and netloc in own

    def _token_ok(self, token) -> bool:
        if not self.config.token:
            return True
        if not isinstance(token, str):
            return False
        # surrogatepass: a JSON string may hold a lone surrogate, which plain UTF-8 refuses
        return hmac.compare_digest(
            token.encode("utf-8", "surrogatepass"),
            self.config.token.encode("utf-8", "surrogatepass"),
        )

    # ------------------------------------------------------------------ WebSocket sessions

    async def _session(self, ws) -> None:
        sid = next(self._ids)
        peer = ws.remote_address
        self._open.add(ws)
        session = None
        try:
            first = await self._first_message(ws)
            if first is None:
                return
            if len(self._sessions) >= self.config.max_sessions:
                raise _SessionError(
                    CLOSE_TRY_LATER, f"server full ({self.config.max_sessions} sessions)"
                )
            self._sessions.add(ws)
            self._conns.started(ws)
            session = _Session(self, ws, sid)
            await session.run(first)
            log.info("session %d from %s: done, %d frames", sid, peer, session.frames_sent)
        except _SessionError as exc:
            log.info("session %d from %s: closed %d (%s)", sid, peer, exc.code, exc.reason)
            self.closes[exc.code] += 1
            await self._close_ws(ws, exc.code, exc.reason)
        except asyncio.CancelledError:
            if session is None or session.failed is None:
                raise
            asyncio.current_task().uncancel()
            await self._internal_error(ws, sid, peer, session.failed)
        except Exception as exc:  # a bug or a streamer failure: this session only
            if type(exc).__module__.startswith("websockets"):
                sent = getattr(exc, "sent", None)
                if sent is not None:
                    self.closes[sent.code] += 1
                log.info("session %d from %s: connection closed (%s)", sid, peer, exc)
            else:
                await self._internal_error(ws, sid, peer, exc)
        finally:
            if session is not None:
                session.release()
                await session.stop_sender()
            self._sessions.discard(ws)
            self._open.discard(ws)
            self._trim_soon()

    async def _internal_error(self, ws, sid, peer, exc: BaseException) -> None:
        log.error("session %d from %s: internal error", sid, peer, exc_info=exc)
        self.closes[CLOSE_INTERNAL] += 1
        await self._close_ws(ws, CLOSE_INTERNAL, f"internal error: {type(exc).__name__}")

    async def _first_message(self, ws) -> dict | None:
        """The connection's ``start`` (token checked), before it may take a session slot."""
        from websockets.exceptions import ConnectionClosedOK

        limit = self.config.start_timeout
        try:
            # from the handshake on, not from accept(): a browser may open its TCP connection
            # well before it uses it (the request itself has start_timeout too, open_timeout)
            async with asyncio.timeout(limit):
                message = await ws.recv()
        except TimeoutError:
            raise _SessionError(CLOSE_IDLE, f"no start message within {limit:g} s") from None
        except ConnectionClosedOK:
            return None
        if isinstance(message, bytes):
            raise _SessionError(CLOSE_AUDIO_BEFORE_START, "binary audio before the start message")
        msg = _parse_control(message)
        if msg["type"] == "end":
            raise _SessionError(CLOSE_BAD_MESSAGE, "end before the start message")
        if msg["type"] != "start":
            raise _SessionError(CLOSE_BAD_MESSAGE, f"unknown message type {msg['type']!r}")
        if not getattr(ws, "avalips_authed", False) and not self._token_ok(msg.get("token")):
            raise _SessionError(CLOSE_POLICY, "missing or wrong token")
        return msg

    async def _close_ws(self, ws, code: int, reason: str) -> None:
        """Close with ``code``; drop the TCP connection if a client that never reads blocks it."""
        try:
            await asyncio.wait_for(ws.close(code, reason), self.config.close_timeout)
        except (asyncio.TimeoutError, OSError):
            ws.transport.abort()

    def lane(self) -> _Lane:
        """The compute lane with the fewest sessions."""
        return min(self._lanes, key=lambda lane: lane.sessions)

    def _trim_soon(self) -> None:
        """Hand freed memory back to the OS a moment after sessions end (at most every
        TRIM_EVERY_S): closed connections sit in reference cycles with their buffers until
        a full collection, and glibc keeps a freed heap; a server stayed 100 MB above its
        baseline after 100 clients that sent 3 MiB each had gone, +6 MB with this."""
        if self._trim_handle is None:
            loop = asyncio.get_running_loop()
            wait = max(1.0, self._trimmed + self.TRIM_EVERY_S - time.monotonic())
            self._trim_handle = loop.call_later(wait, self._trim)

    def _trim(self) -> None:
        self._trim_handle = None
        self._trimmed = time.monotonic()
        gc.collect()
        _malloc_trim()


@functools.cache
def _libc():
    try:
        libc = ctypes.CDLL(None)
        return libc if hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


def _malloc_trim() -> None:
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


class _Session:
    """One client with a slot: streams, flushes on ``end``, may ``start`` again."""

    ROOM_S = 0.5  # audio queued in the lane before the next message is read

    def __init__(self, server: Server, ws, sid: int) -> None:
        self.server, self.ws, self.sid = server, ws, sid
        self.cfg = server.config
        self.out: collections.deque = collections.deque()  # encoded messages to send
        self._out_ready = asyncio.Event()
        self._progress = asyncio.Event()  # frames came, or a message went out
        self.sender: asyncio.Task | None = None
        self.task = asyncio.current_task()
        self.lane = server.lane()
        self.lane.sessions += 1
        self.stream: int | None = None  # the open stream's key in the lane
        self.dtype = None
        self.rate = 0
        self.output = "json"
        self.frames_sent = 0
        self.received = 0  # samples of this utterance
        self.t_start = 0.0
        self.failed: BaseException | None = None
        self.lost = False  # the TCP connection is gone
        ws.avalips_session = self

    async def run(self, first: dict) -> None:
        self.sender = asyncio.create_task(self._send_loop())
        await self._start(first)
        while True:
            message = await self._recv()
            if message is None:
                return  # the client closed
            if isinstance(message, bytes):
                await self._audio(message)
                continue
            msg = _parse_control(message)
            if msg["type"] == "start":
                await self._start(msg)
            elif msg["type"] == "end":
                if self.stream is None:
                    raise _SessionError(CLOSE_BAD_MESSAGE, "end before the start message")
                key, self.stream = self.stream, None
                frames = await self.lane.flush(key)
                self._emit(frames)
                self._put(json.dumps({"type": "end", "frames": self.frames_sent}))
            else:
                raise _SessionError(CLOSE_BAD_MESSAGE, f"unknown message type {msg['type']!r}")

    async def _recv(self):
        from websockets.exceptions import ConnectionClosedOK

        if self.lost:
            return None
        try:
            async with asyncio.timeout(self.cfg.idle_timeout):
                message = await self.ws.recv()
            return None if self.lost else message  # not what was buffered before it left
        except TimeoutError:
            raise _SessionError(CLOSE_IDLE, f"idle for {self.cfg.idle_timeout:g} s") from None
        except ConnectionClosedOK:
            return None

    async def _start(self, msg: dict) -> None:
        if self.stream is not None:
            raise _SessionError(CLOSE_BAD_MESSAGE, "start while streaming: send end first")
        rate, fmt, output = _check_start(msg)
        key = next(self.server._keys)
        self.stream = key  # set before awaiting: a session ending meanwhile closes it
        shapes, lookahead_ms = await self.lane.open(key, rate, self._deliver)
        self.dtype, self.rate, self.output, self.frames_sent = FORMATS[fmt], rate, output, 0
        self.received, self.t_start = 0, time.monotonic()
        self._put(
            json.dumps(
                {
                    "type": "ready",
                    "session": self.sid,
                    "shapes": shapes,
                    "fps": FPS,
                    "lookahead_ms": lookahead_ms,
                    "sample_rate": rate,
                    "format": fmt,
                    "output": output,
                    "max_message_bytes": self.cfg.max_message_bytes,
                    "max_ahead_s": self.cfg.max_ahead_s,
                }
            )
        )

    async def _audio(self, message: bytes) -> None:
        if self.stream is None:
            raise _SessionError(CLOSE_AUDIO_BEFORE_START, "binary audio before the start message")
        samples = self._decode(message)
        ahead = (self.received + len(samples)) / self.rate - (time.monotonic() - self.t_start)
        if ahead > self.cfg.max_ahead_s:
            raise _SessionError(
                CLOSE_TOO_FAR_AHEAD,
                f"audio {ahead:.1f} s ahead of real time (at most {self.cfg.max_ahead_s:g} s)",
            )
        await self._room()
        if self.lost:
            return  # the next recv() ends the session; its audio need not be computed
        self.received += len(samples)
        self.lane.feed(self.stream, samples)

    async def _room(self) -> None:
        """Wait until the lane has taken most of this session's audio and the client reads
        its frames; 4005 when the send queue stays full for send_timeout. Not reading the
        socket meanwhile is what makes a fast sender wait (TCP flow control)."""
        room = int(self.ROOM_S * self.rate)
        full_since = None
        while not self.lost:
            if self.sender.done():
                self.sender.result()  # re-raise why the sender stopped (connection lost)
            full = len(self.out) >= self.cfg.send_queue
            if not full and self.lane.queued(self.stream) < room:
                return
            timeout = None
            if full:
                now = time.monotonic()
                full_since = full_since or now
                timeout = full_since + self.cfg.send_timeout - now
                if timeout <= 0:
                    raise _SessionError(
                        CLOSE_SLOW_READER,
                        f"client not reading: {self.cfg.send_queue} frames unsent for "
                        f"{self.cfg.send_timeout:g} s",
                    )
            else:
                full_since = None
            self._progress.clear()
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(timeout):
                    await self._progress.wait()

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

    def gone(self) -> None:
        """The connection is lost: stop computing this session's queued audio now (a
        client that sent a lot and left would keep the lane busy for minutes)."""
        self.lost = True
        if self.stream is not None:
            self.lane.close(self.stream)
            self.stream = None
        self._progress.set()

    def _deliver(self, frames, exc) -> None:
        """The lane's callback: this tick's frames (or why the stream failed)."""
        if exc is not None:
            if self.failed is None:
                self.failed = exc
                if self.task is not None and not self.task.done():
                    self.task.cancel()
            return
        self._emit(frames)
        self._progress.set()

    def _emit(self, frames) -> None:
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
            self._put(msg)
            self.frames_sent += 1

    def _put(self, msg) -> None:
        self.out.append(msg)
        self._out_ready.set()

    async def _send_loop(self) -> None:
        try:
            while True:
                while not self.out:
                    self._out_ready.clear()
                    await self._out_ready.wait()
                await self.ws.send(self.out.popleft())
                self._progress.set()
        finally:
            self._progress.set()  # a reader waiting for room learns the sender stopped

    def release(self) -> None:
        """Close this session's open stream, if any, and leave the lane."""
        if self.stream is not None:
            self.lane.close(self.stream)
            self.stream = None
        self.lane.sessions -= 1

    async def stop_sender(self) -> None:
        """Let queued frames go out (briefly) after a normal end, then stop the sender."""
        if self.sender is None:
            return
        if not self.sender.done() and self.ws.state.name == "OPEN":
            deadline = time.monotonic() + self.cfg.send_timeout
            while self.out and not self.sender.done() and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
        self.sender.cancel()
        with contextlib.suppress(BaseException):
            await self.sender
        self.out.clear()


def _check_start(msg: dict) -> tuple[int, str, str]:
    """(sample rate, format, output) of a start message; its close code otherwise."""
    rate = msg.get("sample_rate")
    if isinstance(rate, float) and rate.is_integer():  # False for inf and NaN
        rate = int(rate)
    if isinstance(rate, bool) or not isinstance(rate, int):
        raise _SessionError(
            CLOSE_BAD_SAMPLE_RATE,
            f"sample_rate {rate!r}: need a whole number {MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE}",
        )
    if not MIN_SAMPLE_RATE <= rate <= MAX_SAMPLE_RATE:
        raise _SessionError(
            CLOSE_BAD_SAMPLE_RATE,
            f"sample_rate {rate}: need a whole number {MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE}",
        )
    fmt = msg.get("format", "f32le")
    if not isinstance(fmt, str) or fmt not in FORMATS:
        raise _SessionError(CLOSE_BAD_FORMAT, f"format {fmt!r:.40}: need one of {list(FORMATS)}")
    output = msg.get("output", "json")
    if not isinstance(output, str) or output not in OUTPUTS:
        raise _SessionError(CLOSE_BAD_FORMAT, f"output {output!r:.40}: need one of {list(OUTPUTS)}")
    return rate, fmt, output


def _parse_control(message: str) -> dict:
    if len(message) > MAX_CONTROL_CHARS:
        raise _SessionError(
            CLOSE_BAD_MESSAGE, f"a text message over {MAX_CONTROL_CHARS} characters"
        )
    try:
        msg = json.loads(message)
    except (ValueError, RecursionError):
        raise _SessionError(CLOSE_BAD_MESSAGE, "malformed JSON in a text message") from None
    if not isinstance(msg, dict) or not isinstance(msg.get("type"), str):
        raise _SessionError(CLOSE_BAD_MESSAGE, 'a text message must be a JSON object with "type"')
    return msg


def _bearer(value: str | None) -> str | None:
    if value is None:
        return None
    scheme, _, token = value.partition(" ")
    return token.strip() if scheme.lower() == "bearer" else None


def _cookie(headers, name: str) -> str | None:
    """The value of cookie ``name`` (percent-decoded) in the Cookie headers, if any."""
    for line in headers.get_all("Cookie"):
        for part in line.split(";"):
            key, sep, value = part.strip().partition("=")
            if sep and key == name:
                return unquote(value.strip().strip('"'))
    return None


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
    try:  # a NUL byte, a name too long: the OS refuses it, the client gets a 404
        file = (root / rel).resolve()
        if root not in file.parents or not file.is_file():
            return None
    except (OSError, ValueError):
        return None
    return file


def _content_type(file: Path) -> str:
    known = {
        ".js": "text/javascript; charset=utf-8",
        ".mjs": "text/javascript; charset=utf-8",
        ".html": "text/html; charset=utf-8",
        ".css": "text/css; charset=utf-8",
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
        if config.token:
            print("avalips serve: the viewer asks for the token once (kept in a cookie)")
        if srv._avatar_path is None:
            print(f"avalips serve: --avatar {config.avatar} is not a .glb: viewer has no avatar")
        sig = await stop
        print(
            f"avalips serve: {signal.Signals(sig).name}, closing {srv.sessions} sessions",
            flush=True,
        )


# ServerConfig's fields that `avalips serve` options of the same name set (when given)
_SERVE_OPTIONS = (
    "host", "port", "token", "model", "avatar", "max_sessions", "idle_timeout", "workers",
    "max_message_bytes", "max_connections",
)  # fmt: skip


def cli_serve(args) -> int:
    """``avalips serve``: run until SIGINT or SIGTERM, then close every session cleanly."""
    require("websockets", "serve")
    logging.basicConfig(level=logging.INFO, format="avalips serve: %(message)s", stream=sys.stderr)
    logging.getLogger("avalips.server.websockets").setLevel(logging.WARNING)
    given = {name: getattr(args, name, None) for name in _SERVE_OPTIONS}
    config = ServerConfig(**{name: v for name, v in given.items() if v is not None})
    config.allowed_origins = list(getattr(args, "allow_origin", None) or [])
    config.allowed_hosts = list(getattr(args, "allow_host", None) or [])
    asyncio.run(_serve_until_signal(config))
    return 0
