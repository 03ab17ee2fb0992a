"""A small client for ``avalips serve``: stream PCM, get viseme weight frames back.

>>> import avalips.runtime.client
>>> with avalips.runtime.client.connect("ws://127.0.0.1:8765/ws") as c:
...     for frame in c.stream(chunks, sample_rate=16000):   # float32 or int16 arrays
...         frame.index, frame.time_s, dict(zip(c.shapes, frame.weights))

Sending runs in a thread while frames are read, so a long stream never fills the
server's send queue. The protocol is in docs/server.md.
"""

from __future__ import annotations

import json
import math
import threading
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass

import numpy as np

from avalips.core.errors import AvalipsError, require

FRAME_HEADER_BYTES = 8  # uint32 index, float32 time_s (little-endian), then K float32 weights
AHEAD_MARGIN_S = 5.0  # a fast sender stays this far inside the server's max_ahead_s


@dataclass
class Frame:
    """One frame from the server: ``weights [K]`` in the order of ``Client.shapes``."""

    index: int
    time_s: float
    weights: np.ndarray


class Client:
    """A connection to the server; make one with :func:`connect`."""

    def __init__(self, ws, *, output: str) -> None:
        self._ws = ws
        self._output = output
        self.shapes: list[str] = []
        self.fps: int | None = None
        self.lookahead_ms: int | None = None
        self.max_ahead_s: float | None = None  # the server closes a stream run further ahead

    # ----------------------------------------------------------------- one utterance

    def start(self, sample_rate: int, format: str = "f32le") -> None:
        """Begin an utterance: send the header and wait for ``ready`` (sets ``shapes``)."""
        header = {
            "type": "start",
            "sample_rate": int(sample_rate),
            "format": format,
            "output": self._output,
        }
        self._ws.send(json.dumps(header))
        ready = self._next_control()
        if ready.get("type") != "ready":
            raise AvalipsError(f"server: expected 'ready', got {ready!r}")
        self.shapes, self.fps, self.lookahead_ms = (
            ready["shapes"],
            ready["fps"],
            ready["lookahead_ms"],
        )
        self.max_ahead_s = ready.get("max_ahead_s")
        self._format = format

    def send(self, pcm) -> None:
        """Send one chunk: float32 array (f32le), int16 array (s16le) or raw bytes."""
        self._ws.send(_to_bytes(pcm, self._format))

    def end(self) -> None:
        """Ask the server to flush: the last frames then ``end`` come back to :meth:`frames`."""
        self._ws.send(json.dumps({"type": "end"}))

    def frames(self) -> Iterator[Frame]:
        """Frames as they arrive, until the server's ``end`` for this utterance."""
        while True:
            msg = self._recv()
            if isinstance(msg, bytes):
                yield _binary_frame(msg)
                continue
            obj = json.loads(msg)
            if obj.get("type") == "frame":
                yield Frame(obj["index"], obj["time_s"], np.asarray(obj["weights"], np.float32))
            elif obj.get("type") == "end":
                return

    def stream(
        self,
        chunks: Iterable,
        sample_rate: int,
        *,
        format: str | None = None,
        realtime: bool = False,
    ) -> Iterator[Frame]:
        """Send every chunk (then ``end``) while yielding the frames as they come back.

        ``format`` defaults from the first chunk's dtype (int16 → s16le, else f32le);
        ``realtime`` paces sending at the audio's own speed, as a live source would.
        Otherwise sending runs ahead of real time, but never within ``AHEAD_MARGIN_S`` of
        the server's ``max_ahead_s`` (past it the server closes the stream with 4006).
        """
        it = iter(chunks)
        first = next(it, None)
        if first is None:
            return
        if format is None:
            format = "s16le" if np.asarray(first).dtype == np.int16 else "f32le"
        self.start(sample_rate, format)
        failure: list[BaseException] = []

        limit = max(0.0, (self.max_ahead_s or math.inf) - AHEAD_MARGIN_S)

        def send_all() -> None:
            t0, sent = time.monotonic(), 0
            try:
                for chunk in _chain(first, it):
                    data = _to_bytes(chunk, format)
                    n = len(data) // (4 if format == "f32le" else 2)
                    if realtime:  # this chunk leaves when its first sample is due
                        wait = t0 + sent / sample_rate - time.monotonic()
                    else:  # ... or when it no longer takes the stream past ``limit``
                        wait = t0 + (sent + n) / sample_rate - limit - time.monotonic()
                    if wait > 0:
                        time.sleep(wait)
                    self._ws.send(data)
                    sent += n
                self.end()
            except BaseException as exc:  # surfaced to the reader below
                failure.append(exc)

        sender = threading.Thread(target=send_all, name="avalips-client-send", daemon=True)
        sender.start()
        try:
            yield from self.frames()
        finally:
            sender.join(timeout=5)
        if failure and not isinstance(failure[0], GeneratorExit):
            raise failure[0]

    # ----------------------------------------------------------------- plumbing

    def close(self) -> None:
        self._ws.close()

    def __enter__(self) -> Client:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _next_control(self) -> dict:
        msg = self._recv()
        if isinstance(msg, bytes):
            raise AvalipsError("server: a binary frame before 'ready'")
        return json.loads(msg)

    def _recv(self):
        exceptions = require("websockets.exceptions", "serve")
        try:
            return self._ws.recv()
        except exceptions.ConnectionClosed as exc:
            rcvd = exc.rcvd
            if rcvd is None:
                raise AvalipsError("server: connection lost") from None
            raise AvalipsError(f"server closed the stream: {rcvd.code} {rcvd.reason}") from None


def connect(
    url: str = "ws://127.0.0.1:8765/ws",
    *,
    token: str | None = None,
    output: str = "binary",
    timeout: float = 10.0,
) -> Client:
    """Open a session with ``avalips serve`` at ``url``; use as a context manager.

    ``token`` (the server's ``--token``) goes in an ``Authorization: Bearer`` header of the
    handshake, never in the URL; a wrong one fails the handshake (HTTP 401).
    """
    if output not in ("json", "binary"):
        raise AvalipsError(f"output {output!r}: must be 'json' or 'binary'")
    if token is not None and (not token or any(c in token for c in "\r\n")):
        raise AvalipsError("token: must be a non-empty string on one line")
    sync_client = require("websockets.sync.client", "serve")
    headers = {"Authorization": f"Bearer {token}"} if token else None
    try:
        ws = sync_client.connect(
            url, open_timeout=timeout, max_size=None, close_timeout=2, additional_headers=headers
        )
        ws.__enter__()  # the Client is the context manager (websockets >= 17 warns otherwise)
    except (OSError, TimeoutError) as exc:
        raise AvalipsError(f"{url}: cannot connect ({exc})") from None
    except Exception as exc:  # websockets' handshake errors (wrong path, refused origin, ...)
        raise AvalipsError(f"{url}: handshake failed ({exc})") from None
    return Client(ws, output=output)


def _binary_frame(msg: bytes) -> Frame:
    index = int(np.frombuffer(msg[:4], dtype="<u4")[0])
    time_s = round(float(np.frombuffer(msg[4:FRAME_HEADER_BYTES], dtype="<f4")[0]), 6)
    weights = np.frombuffer(msg[FRAME_HEADER_BYTES:], dtype="<f4").astype(np.float32)
    return Frame(index, time_s, weights)


def _to_bytes(pcm, format: str) -> bytes:
    if isinstance(pcm, (bytes, bytearray, memoryview)):
        return bytes(pcm)
    a = np.asarray(pcm)
    if a.ndim != 1:
        raise AvalipsError(f"audio chunk: expected mono 1-D samples, got shape {a.shape}")
    if format == "s16le":
        if a.dtype != np.int16:
            a = np.clip(np.round(a.astype(np.float64) * 32768.0), -32768, 32767)
        return a.astype("<i2").tobytes()
    if a.dtype == np.int16:
        a = a / 32768.0
    return a.astype("<f4").tobytes()


def _chain(first, rest):
    yield first
    yield from rest
