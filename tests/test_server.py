"""avalips.runtime.server: the protocol, the limits and close codes, bad clients and load.

Most tests run the server in-process with a stand-in streamer (``StandIn``) so that what
is checked is the server: frames must equal what the streamer itself returns for the same
audio, bad input must get its documented close code while a good session goes on.
The real model behind the server is checked by test_real_streamer_through_server.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import json
import logging
import math
import os
import socket
import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest
import soundfile as sf

from avalips.core.errors import AvalipsError
from avalips.runtime.server import Server, ServerConfig

ws_sync = pytest.importorskip("websockets.sync.client")
ws_async = pytest.importorskip("websockets.asyncio.client")
from websockets.exceptions import ConnectionClosed  # noqa: E402


class StandIn:
    """The Streamer contract in miniature: frame ``t`` once audio up to ``t/25 + 0.13`` s is in.

    Weights: the RMS of the frame's 40 ms times (1, 1/2, 1/4, ...), so they follow the audio.
    """

    def __init__(self, sample_rate: int, k: int = 3, fail_after: int | None = None) -> None:
        self.sr, self.k, self.fail_after = sample_rate, k, fail_after
        self.shapes = [f"viseme_{i}" for i in range(k)]
        self.x = np.zeros(0, np.float32)
        self.next = 0
        self.pushes = 0

    def _frame(self, t: int) -> srvmod_frame:
        a, b = round(t * self.sr / 25), round((t + 1) * self.sr / 25)
        seg = self.x[a:b]
        rms = float(np.sqrt(np.mean(seg.astype(np.float64) ** 2))) if len(seg) else 0.0
        return srvmod_frame(t, t / 25, (rms * 0.5 ** np.arange(self.k)).astype(np.float32))

    def push(self, chunk):
        self.pushes += 1
        if self.fail_after is not None and self.pushes > self.fail_after:
            raise RuntimeError("stand-in streamer failure")
        self.x = np.concatenate([self.x, np.asarray(chunk, np.float32)])
        out = []
        while (self.next / 25 + 0.13) * self.sr <= len(self.x):
            out.append(self._frame(self.next))
            self.next += 1
        return out

    def flush(self):
        out = []
        while self.next < math.ceil(len(self.x) * 25 / self.sr):
            out.append(self._frame(self.next))
            self.next += 1
        return out


class srvmod_frame:  # noqa: N801 - the shape of inference.Frame
    def __init__(self, index, time_s, weights):
        self.index, self.time_s, self.weights = index, time_s, weights


@contextlib.contextmanager
def running(factory=StandIn, **settings):
    """A Server on a free loopback port, its event loop in a thread (factory None: the real
    Streamer of ``model`` and ``avatar``)."""
    loop = asyncio.new_event_loop()
    thread = threading.Thread(target=loop.run_forever, daemon=True)
    thread.start()
    settings.setdefault("port", 0)
    settings.setdefault("close_timeout", 1.0)
    srv = Server(ServerConfig(**settings), factory)
    asyncio.run_coroutine_threadsafe(srv.start(), loop).result(30)
    try:
        yield srv
    finally:
        asyncio.run_coroutine_threadsafe(srv.close(), loop).result(30)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(5)


def ws_url(srv) -> str:
    return f"ws://127.0.0.1:{srv.port}/ws"


@pytest.fixture(scope="module")
def jfk(speech_dir):
    x, sr = sf.read(speech_dir / "jfk.wav", dtype="float32")
    assert sr == 16000
    return x[: sr * 3]  # 3 s are enough for the protocol


def chunks(x, n):
    return [x[i : i + n] for i in range(0, len(x), n)]


def reference(x, sr, factory=StandIn):
    s = factory(sr)
    frames = []
    for c in chunks(x, 320):
        frames += s.push(c)
    return frames + s.flush()


def stream_sync(url, x, sr, *, output="json", fmt="f32le", chunk=320, token=None, headers=None):
    """Send everything, then read: returns (ready, frames, end) decoded."""
    with ws_sync.connect(url, max_size=None, additional_headers=headers) as ws:
        start = {"type": "start", "sample_rate": sr, "format": fmt, "output": output}
        if token is not None:
            start["token"] = token
        ws.send(json.dumps(start))
        ready = json.loads(ws.recv(timeout=10))
        for c in chunks(x, chunk):
            ws.send(c.astype("<f4").tobytes() if fmt == "f32le" else c.astype("<i2").tobytes())
        ws.send(json.dumps({"type": "end"}))
        frames = []
        while True:
            msg = ws.recv(timeout=10)
            if isinstance(msg, bytes):
                i, t = np.frombuffer(msg[:4], "<u4")[0], np.frombuffer(msg[4:8], "<f4")[0]
                frames.append((int(i), float(t), np.frombuffer(msg[8:], "<f4")))
                continue
            obj = json.loads(msg)
            if obj["type"] == "end":
                return ready, frames, obj
            frames.append((obj["index"], obj["time_s"], np.asarray(obj["weights"], np.float32)))


def close_code_of(url, *messages, read_first=False):
    """Send ``messages`` (text or bytes) and return the close code the server answers with."""
    with ws_sync.connect(url, max_size=None) as ws:
        if read_first:
            ws.send(messages[0])
            ws.recv(timeout=10)
            messages = messages[1:]
        try:
            for m in messages:
                ws.send(m)
            while True:
                ws.recv(timeout=10)
        except ConnectionClosed as exc:
            return exc.rcvd.code if exc.rcvd else None, exc.rcvd.reason if exc.rcvd else ""


@pytest.fixture()
def quiet_log(caplog):
    """The log ``avalips serve`` writes (ours from INFO, websockets' from WARNING, the rest
    from INFO): after the test, no record may carry a traceback or be an error."""
    caplog.set_level(logging.INFO)
    caplog.set_level(logging.WARNING, logger="avalips.server.websockets")
    yield caplog
    bad = [
        f"{r.name} {r.levelname}: {r.getMessage()}"
        for r in caplog.records
        if r.exc_info or r.levelno >= logging.ERROR or "Traceback" in r.getMessage()
    ]
    assert not bad, bad


def raw_http(port: int, request: bytes, source: str = "127.0.0.1") -> bytes:
    """Send ``request`` bytes as they are (no client library fixing them up); the reply."""
    with socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0)) as s:
        s.sendall(request)
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    return reply


def status_of(reply: bytes) -> int:
    return int(reply.split(b" ", 2)[1])


def handshake_as(port: int, host: str, origin: str | None = None, headers=()):
    """A WebSocket handshake sent to 127.0.0.1:``port`` whose Host (and Origin) are those of
    another name: what a page at that name sends once its DNS points at this machine."""
    from websockets.client import ClientProtocol
    from websockets.typing import Origin
    from websockets.uri import parse_uri

    proto = ClientProtocol(parse_uri(f"ws://{host}/ws"), origin=Origin(origin) if origin else None)
    request = proto.connect()
    for name, value in headers:
        request.headers[name] = value
    proto.send_request(request)
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(b"".join(proto.data_to_send()))
        while proto.state.name == "CONNECTING" and proto.handshake_exc is None:
            data = sock.recv(65536)
            if not data:
                break
            proto.receive_data(data)
    return proto.handshake_exc is None and proto.state.name == "OPEN", proto.handshake_exc


# ------------------------------------------------------------------------ the protocol


@pytest.mark.parametrize("output", ["json", "binary"])
def test_frames_equal_the_streamers_own(jfk, output):
    ref = reference(jfk, 16000)
    assert len(ref) == math.ceil(len(jfk) * 25 / 16000) == 75
    with running() as srv:
        ready, frames, end = stream_sync(ws_url(srv), jfk, 16000, output=output)
    assert ready["type"] == "ready" and ready["shapes"] == ["viseme_0", "viseme_1", "viseme_2"]
    assert (ready["fps"], ready["lookahead_ms"], ready["sample_rate"]) == (25, 130, 16000)
    assert end == {"type": "end", "frames": 75}
    assert [f[0] for f in frames] == list(range(75))
    np.testing.assert_allclose([f[1] for f in frames], np.arange(75) / 25, atol=1e-6)
    got = np.stack([f[2] for f in frames])
    want = np.stack([f.weights for f in ref])
    np.testing.assert_allclose(got, want, atol=1e-5 if output == "json" else 0)
    assert got[:, 0].std() > 0.01  # the stand-in follows the audio: frames are not constant


def test_s16le_is_scaled_like_float(jfk):
    pcm16 = np.round(jfk * 32767).astype(np.int16)
    with running() as srv:
        _, frames, _ = stream_sync(ws_url(srv), pcm16, 16000, output="binary", fmt="s16le")
    want = np.stack([f.weights for f in reference(pcm16 / 32768.0, 16000)])
    np.testing.assert_allclose(np.stack([f[2] for f in frames]), want, atol=1e-6)


def test_frames_arrive_while_streaming_not_only_at_end(jfk):
    """Frame t must come back once t/25 + 0.13 s of audio is sent (streaming, not batch)."""
    with running() as srv, ws_sync.connect(ws_url(srv)) as ws:
        ws.send(json.dumps({"type": "start", "sample_rate": 16000, "output": "json"}))
        json.loads(ws.recv(timeout=10))
        ws.send(jfk[: int(16000 * (0.4 + 0.13))].astype("<f4").tobytes())  # frames 0..10
        got = [json.loads(ws.recv(timeout=10))["index"] for _ in range(11)]
        assert got == list(range(11))
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.3)  # frame 11 needs more audio


def test_a_session_can_stream_several_utterances(jfk):
    with running() as srv, ws_sync.connect(ws_url(srv)) as ws:
        for rate in (16000, 8000):
            ws.send(json.dumps({"type": "start", "sample_rate": rate}))
            assert json.loads(ws.recv(timeout=10))["sample_rate"] == rate
            ws.send(jfk[:rate].astype("<f4").tobytes())
            ws.send(json.dumps({"type": "end"}))
            msgs = [json.loads(ws.recv(timeout=10)) for _ in range(26)]
            assert [m["index"] for m in msgs[:25]] == list(range(25))  # indices restart
            assert msgs[25] == {"type": "end", "frames": 25}


# ------------------------------------------------------------------------ HTTP side


def get(url, **headers):
    try:
        request = urllib.request.Request(url, headers=headers)
        with urllib.request.urlopen(request, timeout=10) as r:
            return r.status, r.headers.get("Content-Type"), r.read()
    except urllib.error.HTTPError as exc:
        return exc.code, None, b""


def test_http_serves_the_viewer_its_scripts_and_the_avatar(tmp_path):
    glb = tmp_path / "face.glb"
    glb.write_bytes(b"glTF" + bytes(range(256)))
    with running(avatar=str(glb)) as srv:
        base = f"http://127.0.0.1:{srv.port}"
        status, ctype, body = get(base + "/")
        assert status == 200 and ctype.startswith("text/html") and b"importmap" in body
        for path in (
            "/viewer.js",
            "/stage.js",
            "/ui.js",
            "/avalips-client.js",
            "/capture-worklet.js",
        ):
            status, ctype, _ = get(base + path)
            assert (status, ctype.split(";")[0]) == (200, "text/javascript"), path
        status, ctype, body = get(base + "/viewer.css")
        assert (status, ctype.split(";")[0]) == (200, "text/css") and b"{" in body
        status, _, body = get(base + "/vendor/three/three.module.js")
        assert status == 200 and b"three.core.js" in body
        assert get(base + "/avatar.glb")[::2] == (200, glb.read_bytes())
        assert get(base + "/avatar.glb")[1] == "model/gltf-binary"
        assert get(base + "/nothing-here")[0] == 404
        assert get(base + "/../server.py")[0] == 404
        assert get(base + "/%2e%2e/server.py")[0] == 404


def test_token_guards_websocket_and_avatar(jfk, tmp_path, quiet_log):
    with pytest.raises(AvalipsError, match="needs --token"):
        Server(ServerConfig(host="0.0.0.0"), StandIn)
    glb = tmp_path / "face.glb"
    glb.write_bytes(b"glTF")
    with running(token="s3cret", avatar=str(glb)) as srv:
        base = f"http://127.0.0.1:{srv.port}"
        assert get(base + "/avatar.glb")[0] == 401
        assert get(base + "/avatar.glb?token=s3cret")[0] == 401  # never in a URL
        assert get(base + "/avatar.glb", Authorization="Bearer s3cret")[0] == 200
        assert get(base + "/avatar.glb", Cookie="x=1; avalips_token=s3cret")[0] == 200
        assert get(base + "/avatar.glb", Cookie="avalips_token=nope")[0] == 401
        assert get(base + "/auth")[0] == 401
        assert get(base + "/auth", Cookie="avalips_token=s3cret")[0] == 200
        assert get(base + "/")[0] == 200  # the page itself is public
        start = {"type": "start", "sample_rate": 16000}
        assert close_code_of(ws_url(srv), json.dumps(start))[0] == 1008
        assert close_code_of(ws_url(srv), json.dumps({**start, "token": "nope"}))[0] == 1008
        assert close_code_of(ws_url(srv), json.dumps({**start, "token": 7}))[0] == 1008
        lone = '{"type": "start", "sample_rate": 16000, "token": "\\ud800"}'  # was 1011
        assert close_code_of(ws_url(srv), lone)[0] == 1008
        _, frames, _ = stream_sync(ws_url(srv), jfk[:16000], 16000, token="s3cret")
        assert len(frames) == 25
        # the handshake may carry it instead: a header (Python), the viewer's cookie
        for header in ({"Authorization": "Bearer s3cret"}, {"Cookie": "avalips_token=s3cret"}):
            _, frames, _ = stream_sync(ws_url(srv), jfk[:16000], 16000, headers=header)
            assert len(frames) == 25
        with pytest.raises(Exception, match="401"):
            ws_sync.connect(ws_url(srv), additional_headers={"Authorization": "Bearer nope"})
    with running() as srv:  # no token configured: none needed
        assert get(f"http://127.0.0.1:{srv.port}/auth")[0] == 200


def test_foreign_origin_is_refused():
    with running() as srv:
        url = ws_url(srv)
        with pytest.raises(Exception, match="403"):
            ws_sync.connect(url, origin="http://evil.example")
        with ws_sync.connect(url, origin=f"http://127.0.0.1:{srv.port}"):
            pass
        with ws_sync.connect(url):  # no Origin: not a browser
            pass


def test_dns_rebinding_host_is_refused_on_http_and_websocket(tmp_path, quiet_log):
    """Issue 16 (4): a page at evil.example whose name resolves to 127.0.0.1 sends its own
    name as Host and Origin; loopback names and the bound address are the only Hosts."""
    glb = tmp_path / "face.glb"
    glb.write_bytes(b"glTF")
    with running(avatar=str(glb)) as srv:
        port = srv.port
        evil = f"evil.example:{port}"
        for path in ("/", "/avatar.glb", "/auth", "/viewer.js"):
            request = f"GET {path} HTTP/1.1\r\nHost: {evil}\r\nConnection: close\r\n\r\n"
            assert status_of(raw_http(port, request.encode())) == 403, path
        opened, exc = handshake_as(port, evil, origin=f"http://{evil}")
        assert not opened and "403" in str(exc)
        assert srv.sessions == 0
        for host in (f"localhost:{port}", f"127.0.0.1:{port}", f"[::1]:{port}", "LOCALHOST"):
            request = f"GET / HTTP/1.1\r\nHost: {host}\r\nConnection: close\r\n\r\n"
            assert status_of(raw_http(port, request.encode())) == 200, host
            assert handshake_as(port, host, origin=f"http://{host}")[0], host
        two = f"GET / HTTP/1.1\r\nHost: localhost\r\nHost: {evil}\r\n\r\n".encode()
        assert status_of(raw_http(port, two)) == 400
    with running(allowed_hosts=["avatar.lan"]) as srv:
        request = f"GET / HTTP/1.1\r\nHost: avatar.lan:{srv.port}\r\nConnection: close\r\n\r\n"
        assert status_of(raw_http(srv.port, request.encode())) == 200
    with running(token="s3cret", avatar=str(glb)) as srv:
        # with a token any Host may load the page (a LAN name, a proxy); what matters needs it
        port, evil = srv.port, f"evil.example:{srv.port}"
        get_page = f"GET / HTTP/1.1\r\nHost: {evil}\r\nConnection: close\r\n\r\n"
        assert status_of(raw_http(port, get_page.encode())) == 200
        get_glb = f"GET /avatar.glb HTTP/1.1\r\nHost: {evil}\r\nConnection: close\r\n\r\n"
        assert status_of(raw_http(port, get_glb.encode())) == 401
        with ws_sync.connect(
            ws_url(srv), additional_headers={"Origin": f"http://127.0.0.1:{port}"}
        ) as ws:
            ws.send(START)  # no token: the page's session is refused
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            assert closed.value.rcvd.code == 1008


@pytest.mark.parametrize(
    "path, code",
    [
        ("/" + "a" * 300, 404),  # longer than a file name may be (ENAMETOOLONG)
        ("/" + "a/" * 200 + "b", 404),
        ("/" + "a" * 2000, 414),
        ("/a\x00b.js", 400),  # a raw NUL byte in the request line
        ("/a%00b.js", 404),  # percent-encoded: a name, never decoded into a path
        ("//[oops/x", 400),  # urlsplit: invalid IPv6 URL
        ("/..%2f..%2fetc/passwd", 404),
    ],
)
def test_hostile_http_paths_are_4xx_without_traceback(path, code, quiet_log):
    with running() as srv:
        request = f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
        reply = raw_http(srv.port, request.encode("latin-1"))
        assert status_of(reply) == code, reply[:200]


UPGRADE = (
    "Upgrade: websocket\r\nConnection: Upgrade\r\nSec-WebSocket-Version: 13\r\n"
    "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
)
HOSTILE_HANDSHAKES = {
    "no key": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nUpgrade: websocket\r\n"
    "Connection: Upgrade\r\nSec-WebSocket-Version: 13\r\n\r\n",
    "bad key": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE.replace("dGhlIHNhbXBsZSBub25jZQ==", "%%%")
    + "\r\n",
    "version 12": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE.replace("Version: 13", "Version: 12")
    + "\r\n",
    "two keys": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE
    + "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n\r\n",
    "bad extensions": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE
    + "Sec-WebSocket-Extensions: ;;;=,\r\n\r\n",
    "bad protocols": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE
    + "Sec-WebSocket-Protocol: ,, ,\r\n\r\n",
    "upgrade to what": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n"
    + UPGRADE.replace("Upgrade: websocket", "Upgrade: h2c")
    + "\r\n",
    "POST": "POST /ws HTTP/1.1\r\nHost: 127.0.0.1\r\n" + UPGRADE + "\r\n",
    "HTTP/1.0": "GET / HTTP/1.0\r\n\r\n",
    "no Host": "GET / HTTP/1.1\r\nConnection: close\r\n\r\n",
    "latin-1 Host": "GET / HTTP/1.1\r\nHost: \xff\xfe:1\r\nConnection: close\r\n\r\n",
    "no colon": "GET / HTTP/1.1\r\nHost 127.0.0.1\r\n\r\n",
    "bad Origin": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nOrigin: http://[::1\r\n"
    + UPGRADE
    + "\r\n",
    "Bearer nothing": "GET /ws HTTP/1.1\r\nHost: 127.0.0.1\r\nAuthorization: Bearer\r\n"
    + UPGRADE
    + "\r\n",
    "odd cookie": "GET /auth HTTP/1.1\r\nHost: 127.0.0.1\r\nCookie: avalips_token=%ZZ%;;=\r\n"
    "Connection: close\r\n\r\n",
    "garbage": "\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03 TLS hello\r\n\r\n",
}


@pytest.mark.parametrize("token", [None, "T"])
def test_hostile_handshakes_get_no_500_and_no_traceback(token, quiet_log):
    """Malformed handshakes and requests: a 4xx, a dropped connection, or (where the bad
    part is one the server ignores, or the rule allows it) the usual answer; never a 500."""
    with running(token=token, start_timeout=0.5) as srv:
        for name, request in HOSTILE_HANDSHAKES.items():
            reply = raw_http(srv.port, request.encode("latin-1"))
            assert not reply or status_of(reply) < 500, (name, reply[:200])
            if token is None and "Host" in name:
                assert status_of(reply) == 403, name
        _, frames, _ = stream_sync(ws_url(srv), np.zeros(16000, np.float32), 16000, token=token)
        assert len(frames) == 25


# ------------------------------------------------------------------------ bad input


START = json.dumps({"type": "start", "sample_rate": 16000, "format": "f32le"})
BAD = {
    "malformed JSON": ([b"{not json".decode()], 4000),
    "JSON without type": (['{"sample_rate": 16000}'], 4000),
    "unknown type": (['{"type": "dance"}'], 4000),
    "binary before header": ([np.zeros(320, "<f4").tobytes()], 4001),
    "sample rate too low": (['{"type": "start", "sample_rate": 4000}'], 4002),
    "sample rate not a number": (['{"type": "start", "sample_rate": "16k"}'], 4002),
    "unknown format": (['{"type": "start", "sample_rate": 16000, "format": "f64le"}'], 4003),
    "unknown output": (['{"type": "start", "sample_rate": 16000, "output": "xml"}'], 4003),
    "half a sample": ([START, b"\x00" * 6], 1003),
    "NaN samples": ([START, np.full(320, np.nan, "<f4").tobytes()], 1003),
    "oversize frame": ([START, b"\x00" * (256 * 1024 + 4)], 1009),
    "end before start": (['{"type": "end"}'], 4000),
    "second start": ([START, START], 4000),
    # issue 16 (9): these gave 1011 and a logged traceback
    "sample rate Infinity": (['{"type": "start", "sample_rate": Infinity}'], 4002),
    "sample rate NaN": (['{"type": "start", "sample_rate": NaN}'], 4002),
    "sample rate 1e400": (['{"type": "start", "sample_rate": 1e400}'], 4002),
    "sample rate 16000.5": (['{"type": "start", "sample_rate": 16000.5}'], 4002),
    "sample rate true": (['{"type": "start", "sample_rate": true}'], 4002),
    "format a list": (['{"type": "start", "sample_rate": 16000, "format": ["f32le"]}'], 4003),
    "format a dict": (['{"type": "start", "sample_rate": 16000, "format": {"a": 1}}'], 4003),
    "output a list": (['{"type": "start", "sample_rate": 16000, "output": []}'], 4003),
    "100 000-deep JSON": (["[" * 100_000 + "]" * 100_000], 4000),
    "2 000-deep JSON": (['{"type": "start", "x": ' + "[" * 2000 + "]" * 2000 + "}"], 4000),
    "type a list": (['{"type": ["start"]}'], 4000),
    "non-ASCII format": (
        ['{"type": "start", "sample_rate": 16000, "format": "' + "é" * 200 + '"}'],
        4003,
    ),
}


def test_bad_input_gets_its_close_code_and_others_keep_streaming(jfk, quiet_log):
    with running(max_message_bytes=256 * 1024) as srv:
        url = ws_url(srv)
        result = {}
        good = threading.Thread(
            target=lambda: result.update(
                good=stream_sync(url, jfk, 16000, output="binary", chunk=160)
            )
        )
        good.start()
        for name, (messages, code) in BAD.items():
            got, reason = close_code_of(url, *messages)
            assert got == code, f"{name}: closed {got} ({reason}), expected {code}"
            assert reason or code == 1009, name  # each close says what was wrong
        good.join(60)
        assert len(result["good"][1]) == 75
        assert srv.closes[4000] >= 4 and srv.closes[1003] == 2 and srv.closes[1011] == 0
        _, frames, _ = stream_sync(url, jfk[:16000], 16000)  # still serving
        assert len(frames) == 25


def test_idle_client_is_closed_with_4004():
    with running(idle_timeout=0.3, start_timeout=0.3) as srv:
        code, reason = close_code_of(ws_url(srv), START, read_first=True)
        assert (code, reason) == (4004, "idle for 0.3 s")
        code, reason = close_code_of(ws_url(srv))  # connected, never started
        assert (code, reason) == (4004, "no start message within 0.3 s")


def test_streamer_failure_closes_that_session_only(jfk):
    def factory(rate):
        return StandIn(rate, fail_after=0)  # a tick may take all five chunks in one push

    with running(factory) as srv:
        code, _ = close_code_of(ws_url(srv), START, *[c.tobytes() for c in chunks(jfk, 320)[:5]])
        assert code == 1011
        with ws_sync.connect(ws_url(srv)) as ws:  # and the server takes new sessions
            ws.send(START)
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"


def _raw_ws(port: int, rcvbuf: int = 4096):
    """A WebSocket client over a plain socket that never reads (sans-I/O websockets)."""
    from websockets.client import ClientProtocol
    from websockets.uri import parse_uri

    sock = socket.socket()
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
    sock.connect(("127.0.0.1", port))
    proto = ClientProtocol(parse_uri(f"ws://127.0.0.1:{port}/ws"))
    proto.send_request(proto.connect())
    sock.sendall(b"".join(proto.data_to_send()))
    while proto.handshake_exc is None and proto.state.name == "CONNECTING":
        proto.receive_data(sock.recv(4096))
    assert proto.state.name == "OPEN"
    return sock, proto


def test_client_that_never_reads_is_dropped_and_others_are_served(jfk):
    """Wide frames fill the socket fast; the bounded queue then closes the reader-less client."""

    def wide(rate):
        return StandIn(rate, k=2000)

    with running(wide, send_queue=8, send_timeout=0.5) as srv:
        sock, proto = _raw_ws(srv.port)
        proto.send_text(START.encode())
        # 36 s: 900 frames of ~16 KB, more than the kernel's socket buffers take in
        audio = np.tile(jfk, 12).astype("<f4").tobytes()
        t0 = time.monotonic()
        try:
            for i in range(0, len(audio), 6400):
                proto.send_binary(audio[i : i + 6400])
                sock.sendall(b"".join(proto.data_to_send()))
                if srv.closes[4005]:
                    break
        except OSError:
            pass  # the server dropped us: that's the point
        deadline = time.monotonic() + 10
        while not srv.closes[4005] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.closes[4005] == 1, f"never dropped ({time.monotonic() - t0:.1f} s)"
        _, frames, _ = stream_sync(ws_url(srv), jfk[:16000], 16000)
        assert len(frames) == 25
        sock.close()
        deadline = time.monotonic() + 5
        while srv.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.sessions == 0


def test_disconnect_mid_stream_frees_the_session(jfk):
    with running() as srv:
        sock, proto = _raw_ws(srv.port, rcvbuf=1 << 16)
        proto.send_text(START.encode())
        proto.send_binary(jfk[:8000].astype("<f4").tobytes())
        sock.sendall(b"".join(proto.data_to_send()))
        time.sleep(0.2)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        sock.close()  # RST, no closing handshake
        deadline = time.monotonic() + 5
        while srv.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert srv.sessions == 0
        assert len(stream_sync(ws_url(srv), jfk[:16000], 16000)[1]) == 25


def test_a_client_that_sent_a_lot_and_left_is_not_computed_on(jfk):
    """Its queued audio is dropped when the connection goes: with a streamer this slow,
    computing the 30 s it sent would take ~20 s; the session ends at once."""

    class Slow(StandIn):
        def push(self, chunk):
            time.sleep(0.05)
            return super().push(chunk)

    with running(Slow) as srv:
        sock, proto = _raw_ws(srv.port, rcvbuf=1 << 16)
        proto.send_text(START.encode())
        for _ in range(3):
            proto.send_binary(np.tile(jfk, 4)[: 16000 * 10].astype("<f4").tobytes())
        sock.sendall(b"".join(proto.data_to_send()))
        assert _wait_for(lambda: srv.sessions == 1)
        time.sleep(0.3)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        sock.close()  # RST
        assert _wait_for(lambda: srv.sessions == 0, 5)
        assert _wait_for(lambda: not any(lane._feeds for lane in srv._lanes), 2)


# ------------------------------------------------------------------------ load


async def _one_session(url, x, sr):
    async with ws_async.connect(url) as ws:
        await ws.send(json.dumps({"type": "start", "sample_rate": sr, "output": "binary"}))
        assert json.loads(await ws.recv())["type"] == "ready"
        for c in chunks(x, 1600):
            await ws.send(c.astype("<f4").tobytes())
        await ws.send(json.dumps({"type": "end"}))
        n = 0
        while isinstance(msg := await ws.recv(), bytes):
            n += 1
        return n, json.loads(msg)


@pytest.mark.slow
def test_hundred_clients_at_once_are_all_served(jfk):
    with running() as srv:

        async def main():
            return await asyncio.gather(
                *(_one_session(ws_url(srv), jfk[:16000], 16000) for _ in range(100))
            )

        results = asyncio.run(main())
    assert results == [(25, {"type": "end", "frames": 25})] * 100


def test_sessions_beyond_the_limit_get_1013(jfk):
    with running(max_sessions=3) as srv, contextlib.ExitStack() as stack:
        held = [stack.enter_context(ws_sync.connect(ws_url(srv))) for _ in range(3)]
        for ws in held:
            ws.send(START)
            ws.recv(timeout=10)
        code, reason = close_code_of(ws_url(srv), START)
        assert code == 1013 and "3 sessions" in reason
        stack.close()
        deadline = time.monotonic() + 5
        while srv.sessions and time.monotonic() < deadline:
            time.sleep(0.05)
        assert len(stream_sync(ws_url(srv), jfk[:16000], 16000)[1]) == 25


# ------------------------------------------------------------------------ hostile clients


def _idle_sockets(port: int, n: int, source: str = "127.0.0.1", stack=None):
    """``n`` TCP connections that never send a byte."""
    socks = []
    for _ in range(n):
        s = socket.create_connection(("127.0.0.1", port), timeout=10, source_address=(source, 0))
        socks.append(stack.enter_context(s) if stack else s)
    return socks


def _wait_for(predicate, seconds: float = 10.0) -> bool:
    deadline = time.monotonic() + seconds
    while not predicate() and time.monotonic() < deadline:
        time.sleep(0.02)
    return predicate()


def test_unauthenticated_sockets_cannot_take_the_slots(jfk, quiet_log):
    """Issue 16 (5): 20 sockets that never send start (or send a wrong token) used to hold
    the 20 slots for 30 s, and the real client got 1013. A slot is taken only by a start
    that carries the token (or a handshake that did), within start_timeout."""
    with running(token="T", max_sessions=2, start_timeout=1.0) as srv, contextlib.ExitStack() as st:
        waiting = [st.enter_context(ws_sync.connect(ws_url(srv))) for _ in range(20)]
        for ws in waiting[:5]:
            ws.send(json.dumps({"type": "start", "sample_rate": 16000, "token": "wrong"}))
        _idle_sockets(srv.port, 10, stack=st)  # not even an HTTP request
        assert srv.sessions == 0
        # the real client is served at once, the slots are all free
        _, frames, _ = stream_sync(ws_url(srv), jfk[:16000], 16000, token="T")
        assert len(frames) == 25
        codes = []
        for ws in waiting:
            with pytest.raises(ConnectionClosed) as closed:
                ws.recv(timeout=10)
            codes.append(closed.value.rcvd.code)
        assert codes == [1008] * 5 + [4004] * 15
        assert _wait_for(lambda: srv.connections == 0)  # the silent TCP ones are dropped too
        # the slot count itself still holds for clients that did authenticate
        held = [st.enter_context(ws_sync.connect(ws_url(srv))) for _ in range(2)]
        for ws in held:
            ws.send(json.dumps({"type": "start", "sample_rate": 16000, "token": "T"}))
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"
        code, _ = close_code_of(
            ws_url(srv), json.dumps({"type": "start", "sample_rate": 8000, "token": "T"})
        )
        assert code == 1013


def test_connection_caps_close_the_oldest_waiting_socket_not_the_new_client(quiet_log):
    """Issue 16 (7): idle sockets beyond a cap close the oldest idle one (of that address,
    or of the busiest address for the total cap), so the next client is always let in;
    sessions are never closed for it."""
    cfg = {"max_connections": 12, "max_connections_per_address": 6, "start_timeout": 30.0}
    with running(**cfg) as srv, contextlib.ExitStack() as st:
        held = st.enter_context(ws_sync.connect(ws_url(srv)))
        held.send(START)
        assert json.loads(held.recv(timeout=10))["type"] == "ready"
        _idle_sockets(srv.port, 40, source="127.0.0.2", stack=st)
        assert _wait_for(lambda: srv._conns._count.get("127.0.0.2") == 6)
        _idle_sockets(srv.port, 10, source="127.0.0.3", stack=st)
        _idle_sockets(srv.port, 10, source="127.0.0.4", stack=st)
        assert _wait_for(lambda: srv.connections == 12)
        counts = dict(srv._conns._count)
        assert max(counts.values()) <= 6 and counts["127.0.0.1"] == 1, counts
        reply = raw_http(
            srv.port, b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
        )
        assert status_of(reply) == 200
        held.send(np.zeros(16000, "<f4").tobytes())  # the session was never a candidate
        assert isinstance(held.recv(timeout=10), str)
        assert srv.connections <= 12
        warnings = [r for r in quiet_log.records if "connection cap" in r.getMessage()]
        assert len(warnings) == 1  # one line however many were closed


def test_connection_cap_follows_the_file_descriptor_limit():
    import resource

    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    resource.setrlimit(resource.RLIMIT_NOFILE, (256, hard))
    try:
        srv = Server(ServerConfig(port=0), StandIn)
        in_use = len(os.listdir("/proc/self/fd"))
        assert srv.max_connections <= 256 - in_use - 32
        assert srv.max_connections > 256 - in_use - 3 * 32 - 32 - 4
        resource.setrlimit(resource.RLIMIT_NOFILE, (in_use + 40, hard))
        with pytest.raises(AvalipsError, match="ulimit -n"):
            Server(ServerConfig(port=0), StandIn)
    finally:
        resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))


@pytest.mark.slow
def test_300_idle_sockets_under_ulimit_256_leave_the_log_quiet_and_the_page_served(tmp_path):
    """Issue 16 (7): with ulimit -n 256, 300 idle sockets gave 9 269 'accept() out of
    system resource' tracebacks in 10 s and GET / waited 7 s. The cap stays under the fd
    limit: the log has one line for it, no traceback, and the page is served meanwhile
    (bench_flood.py idle times it)."""
    import resource
    import subprocess
    import sys

    def limit():
        resource.setrlimit(
            resource.RLIMIT_NOFILE, (256, resource.getrlimit(resource.RLIMIT_NOFILE)[1])
        )

    log = tmp_path / "serve.log"
    with open(log, "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "avalips", "serve", "--port", "0", "--model", "tiny-random"],
            stdout=subprocess.PIPE,
            stderr=err,
            text=True,
            preexec_fn=limit,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
        )
    try:
        port = int(proc.stdout.readline().split("WebSocket ")[1].split(":")[2].split("/")[0])
        with contextlib.ExitStack() as stack:
            _idle_sockets(port, 300, stack=stack)
            for _ in range(5):
                request = b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n"
                assert status_of(raw_http(port, request)) == 200
                time.sleep(0.5)
            ws = stack.enter_context(ws_sync.connect(f"ws://127.0.0.1:{port}/ws"))
            ws.send(START)
            assert json.loads(ws.recv(timeout=10))["type"] == "ready"
    finally:
        proc.terminate()
        proc.wait(timeout=15)
    text = log.read_text()
    assert "Traceback" not in text and "out of system resource" not in text, text[-2000:]
    assert text.count("connection cap") == 1, text[-2000:]


def test_a_session_too_far_ahead_of_real_time_is_closed_with_4006(jfk, quiet_log):
    with running(max_ahead_s=2.0) as srv:
        with ws_sync.connect(ws_url(srv)) as ws:
            ws.send(json.dumps({"type": "start", "sample_rate": 16000}))
            assert json.loads(ws.recv(timeout=10))["max_ahead_s"] == 2.0
            ws.send(jfk[:16000].tobytes())  # 1 s: fine
            ws.send(jfk[16000:40000].tobytes())  # 2.5 s in at t ~ 0: too far ahead
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=10)
        assert closed.value.rcvd.code == 4006 and "ahead of real time" in closed.value.rcvd.reason
        assert srv.closes[4006] == 1
        # audio sent no faster than real time is never too far ahead
        with ws_sync.connect(ws_url(srv)) as ws:
            ws.send(json.dumps({"type": "start", "sample_rate": 16000}))
            ws.recv(timeout=10)
            for c in chunks(jfk[:48000], 8000):
                ws.send(c.tobytes())
                time.sleep(0.5)
            ws.send('{"type": "end"}')
            msgs = [ws.recv(timeout=10) for _ in range(76)]
        assert json.loads(msgs[-1]) == {"type": "end", "frames": 75}


class _PlanFeed:
    def __init__(self, lane, key, queued_s, served_s, rate=16000):
        from avalips.runtime.server import _Feed

        feed = _Feed(rate, None, None, now=100.0)
        feed.chunks.append(np.zeros(int(queued_s * rate), np.float32))
        feed.queued = int(queued_s * rate)
        feed.served = int(served_s * rate)
        lane._feeds[key] = feed


def test_each_tick_serves_live_streams_first_and_floods_within_a_budget():
    """Issue 16 (6): every session got 0.2 s of audio per tick however small a live client's
    chunks were, so 20 flooders took 20 x 0.2 s per tick and a live client waited 10 s.
    Now, 10 s into the streams (slices S = 0.08 s, budget 0.4 s while no cost is known):"""
    from avalips.runtime.server import _Lane

    S = _Lane.SLICE_S
    assert (S, _Lane.SPARE_S, _Lane.TARGET_LEAD_S) == (0.08, 0.4, 0.1)  # the sums below
    lane = _Lane(loop=None, factory=StandIn)
    _PlanFeed(lane, 1, queued_s=0.02, served_s=9.98)  # live: sent up to real time
    for k in range(20):
        _PlanFeed(lane, 100 + k, queued_s=16.0, served_s=12.0 + k)  # floods, ahead
    _PlanFeed(lane, 2, queued_s=5.0, served_s=0.0)  # sent nothing for 10 s, then a file
    _PlanFeed(lane, 3, queued_s=5.0, served_s=10.05)  # a file, just at real time

    def served(now):
        out = collections.Counter()
        for key, x in lane._plan(now):
            out[key] += len(x) / 16000
        return {k: pytest.approx(v, abs=1e-4) for k, v in out.items()}

    # the live stream: all it sent. Behind TARGET_LEAD_S: the paused one (owed its 0.5 s of
    # credit, not 10 s) a slice, the file 0.05 s. The rest of the budget (0.25 s) in slices,
    # least ahead first: the paused one, the file, then floods 100 and 101
    assert served(110.0) == {1: 0.02, 2: 2 * S, 3: 0.05 + S, 100: S, 101: 0.25 - 3 * S}
    assert lane._feeds[2].t0 == pytest.approx(110.0 - _Lane.MAX_CREDIT_S)
    del lane._feeds[2], lane._feeds[3]

    def floods_short_by_10_ms():
        lane._feeds[1].chunks.append(np.zeros(320, np.float32))  # the live client's next 20 ms
        lane._feeds[1].queued = 320
        lane._feeds[1].served = int(9.98 * 16000)
        for k in range(20):
            lane._feeds[100 + k].served = int((10.0 + _Lane.TARGET_LEAD_S - 0.01) * 16000)

    # the last ticks computed 0.4 s of audio in TICK_TIME_S: live 20 ms, every flood its
    # 10 ms to real time (0.2 s), the spare (0.18 s) to the first floods
    lane._cost = _Lane.TICK_TIME_S / 0.4
    floods_short_by_10_ms()
    want = {1: 0.02, **{100 + k: 0.01 for k in range(20)}}
    want.update({100: 0.01 + S, 101: 0.01 + S, 102: 0.01 + 0.18 - 2 * S})
    assert served(110.0) == want
    # an overloaded machine: 0.02 s of audio per TICK_TIME_S. The live client still gets
    # its 20 ms; the floods wait
    lane._cost = _Lane.TICK_TIME_S / 0.02
    floods_short_by_10_ms()
    assert served(110.0) == {1: 0.02}


# ------------------------------------------------------------------------ the real streamer


@pytest.mark.parametrize(
    "chunk, workers",
    [(320, 0), (48000, 0), (320, 2)],
    ids=["20ms-on-loop", "one-3s-message-sliced", "20ms-two-threads"],
)
def test_real_streamer_through_server_equals_streamer(jfk, chunk, workers):
    """The packaged model and default avatar behind the server (batched across sessions, a
    big message fed in slices, or compute threads): same frames as a Streamer of its own."""
    from avalips.runtime.inference import Streamer

    direct = Streamer(sample_rate=16000, model="tiny-random", avatar="default")
    want = [f for c in chunks(jfk, 4000) for f in direct.push(c)] + direct.flush()
    with running(model="tiny-random", avatar="default", factory=None, workers=workers) as srv:
        ready, frames, end = stream_sync(ws_url(srv), jfk, 16000, output="binary", chunk=chunk)
        assert srv._avatar_path.name == "default.glb"
    assert ready["shapes"] == direct.shapes and ready["shapes"][0] == "viseme_sil"
    assert end["frames"] == len(want) == 75
    np.testing.assert_array_equal([f[0] for f in frames], [f.index for f in want])
    np.testing.assert_allclose(
        np.stack([f[2] for f in frames]), [f.weights for f in want], atol=1e-6
    )


def test_sigterm_closes_sessions_with_1001_and_exits_0(jfk):
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen(
        [sys.executable, "-m", "avalips", "serve", "--port", "0", "--model", "tiny-random"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    try:
        line = proc.stdout.readline()
        url = line.split("WebSocket ")[1].split()[0]
        with ws_sync.connect(url) as ws:
            ws.send(START)
            json.loads(ws.recv(timeout=10))
            ws.send(jfk[:8000].tobytes())  # mid-stream
            ws.recv(timeout=10)
            proc.send_signal(signal.SIGTERM)
            with pytest.raises(ConnectionClosed) as closed:
                while True:
                    ws.recv(timeout=10)
        assert closed.value.rcvd.code == 1001
        assert proc.wait(timeout=15) == 0
    finally:
        proc.kill()


def test_cli_refuses_public_bind_without_token():
    import subprocess
    import sys

    run = subprocess.run(
        [sys.executable, "-m", "avalips", "serve", "--host", "0.0.0.0", "--model", "tiny-random"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert run.returncode == 1 and "needs --token" in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--port", "70000"], "--port 70000"),
        (["--port", "-1"], "--port -1"),
        (["--max-sessions", "0"], "--max-sessions 0"),
        (["--idle-timeout", "-1"], "--idle-timeout -1"),
        (["--workers", "-1"], "--workers -1"),  # was a ThreadPoolExecutor traceback
    ],
)
def test_cli_bad_settings_are_one_line_before_serving(capsys, extra, named):
    from avalips.cli import main

    assert main(["serve", "--model", "tiny-random", *extra]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err


def test_a_flooding_session_does_not_starve_a_small_one(jfk):
    """Scheduling by audio time: 1 s of audio finishes long before a 36 s flood does."""
    flood = np.tile(jfk, 12)  # 36 s: within max_ahead_s (60 s)

    async def flooder(url, done):
        async with ws_async.connect(url) as ws:
            await ws.send(json.dumps({"type": "start", "sample_rate": 16000, "output": "binary"}))
            await ws.recv()

            async def send():
                for c in chunks(flood, 320):
                    await ws.send(c.tobytes())
                await ws.send('{"type": "end"}')

            task = asyncio.create_task(send())
            while isinstance(await ws.recv(), bytes):
                pass
            await task
            done.set()

    async def small(url, flood_done):
        await asyncio.sleep(0.3)  # the flood is well under way
        n, end = await _one_session(url, jfk[:16000], 16000)
        return n, flood_done.is_set()

    with running(model="tiny-random", avatar="default", factory=None) as srv:

        async def main():
            done = asyncio.Event()
            f = asyncio.create_task(flooder(ws_url(srv), done))
            result = await small(ws_url(srv), done)
            await f
            return result

        n, flood_finished_first = asyncio.run(main())
    assert n == 25 and not flood_finished_first


def test_concurrent_sessions_share_batched_ticks_and_each_equals_its_own_streamer(jfk):
    """Six sessions at once (two sample rates, different audio, chunks interleaved in the
    same ticks): each gets exactly its own Streamer's frames, none leaks into another."""
    import soxr

    from avalips.runtime.inference import Streamer

    x22 = soxr.resample(jfk, 16000, 22050).astype(np.float32)
    jobs = [(jfk[i * 4000 : i * 4000 + 24000], 16000) for i in range(3)]
    jobs += [(x22[i * 5000 : i * 5000 + 33075], 22050) for i in range(3)]

    async def one(url, x, sr, chunk):
        async with ws_async.connect(url) as ws:
            await ws.send(json.dumps({"type": "start", "sample_rate": sr, "output": "binary"}))
            await ws.recv()
            for c in chunks(x, chunk):
                await ws.send(c.tobytes())
                await asyncio.sleep(0)  # let the other sessions interleave
            await ws.send(json.dumps({"type": "end"}))
            frames = []
            while isinstance(msg := await ws.recv(), bytes):
                frames.append(np.frombuffer(msg[8:], "<f4"))
            return np.stack(frames)

    with running(model="tiny-random", avatar="default", factory=None) as srv:

        async def main():
            return await asyncio.gather(
                *(one(ws_url(srv), x, sr, 320 + 37 * i) for i, (x, sr) in enumerate(jobs))
            )

        got = asyncio.run(main())
    for (x, sr), frames in zip(jobs, got, strict=True):
        s = Streamer(sample_rate=sr, model="tiny-random", avatar="default")
        want = [f.weights for c in chunks(x, 1000) for f in s.push(c)] + [
            f.weights for f in s.flush()
        ]
        np.testing.assert_allclose(frames, want, atol=1e-5)
