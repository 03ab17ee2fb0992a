"""avalips.runtime.client against an in-process server (the stand-in streamer of test_server)."""

from __future__ import annotations

import numpy as np
import pytest
import soundfile as sf

import avalips.runtime.client
from avalips.core.errors import AvalipsError
from test_server import START, StandIn, reference, running, ws_url


@pytest.fixture(scope="module")
def jfk(speech_dir):
    x, sr = sf.read(speech_dir / "jfk.wav", dtype="float32")
    return x[: sr * 2]


@pytest.mark.parametrize("output", ["binary", "json"])
def test_stream_yields_the_streamers_frames(jfk, output):
    want = reference(jfk, 16000)
    with running() as srv, avalips.runtime.client.connect(ws_url(srv), output=output) as c:
        got = list(c.stream((jfk[i : i + 512] for i in range(0, len(jfk), 512)), 16000))
        assert c.shapes == StandIn(16000).shapes and (c.fps, c.lookahead_ms) == (25, 130)
        # a second utterance on the same connection, int16 this time
        pcm16 = np.round(jfk * 32767).astype(np.int16)
        again = list(c.stream([pcm16[:8000], pcm16[8000:16000]], 16000))
    assert [f.index for f in got] == list(range(50))
    np.testing.assert_allclose([f.time_s for f in got], np.arange(50) / 25, atol=1e-6)
    np.testing.assert_allclose(
        np.stack([f.weights for f in got]), [f.weights for f in want], atol=1e-5
    )
    want16 = reference(pcm16[:16000] / 32768.0, 16000)
    assert len(again) == 25
    np.testing.assert_allclose(
        np.stack([f.weights for f in again]), [f.weights for f in want16], atol=1e-5
    )


def test_long_stream_does_not_stall_on_a_small_server_queue(jfk):
    """Sending runs beside reading: 20 s of audio through an 8-frame send queue."""
    long = np.tile(jfk, 10)
    with (
        running(send_queue=8, send_timeout=2.0) as srv,
        avalips.runtime.client.connect(ws_url(srv)) as c,
    ):
        n = sum(1 for _ in c.stream([long[i : i + 1600] for i in range(0, len(long), 1600)], 16000))
    assert n == 500


def test_realtime_pacing_takes_the_audio_duration(jfk):
    import time

    with running() as srv, avalips.runtime.client.connect(ws_url(srv)) as c:
        t0 = time.monotonic()
        frames = list(
            c.stream([jfk[i : i + 320] for i in range(0, 8000, 320)], 16000, realtime=True)
        )
        took = time.monotonic() - t0
    assert len(frames) == 13 and took >= 0.45  # 0.5 s of audio sent at its own speed


def test_errors_are_one_line(jfk):
    with pytest.raises(AvalipsError, match="cannot connect"):
        avalips.runtime.client.connect("ws://127.0.0.1:9/ws", timeout=2)
    with running(token="t") as srv:
        with avalips.runtime.client.connect(ws_url(srv)) as c:
            with pytest.raises(AvalipsError, match="1008 missing or wrong token"):
                list(c.stream([jfk[:1600]], 16000))
        with pytest.raises(AvalipsError, match="handshake failed.*401"):
            avalips.runtime.client.connect(ws_url(srv), token="wrong")
        with pytest.raises(AvalipsError, match="token: must be"):
            avalips.runtime.client.connect(ws_url(srv), token="t\r\nX-Evil: 1")
    with running() as srv, avalips.runtime.client.connect(ws_url(srv)) as c:
        with pytest.raises(AvalipsError, match="4002"):
            list(c.stream([jfk[:1600]], 1000))
    assert START  # the header the tests share


def test_token_goes_in_a_header_not_the_url_or_the_start_message(jfk, monkeypatch):
    """The server sees the token in the handshake's Authorization header, and in no
    control message."""
    from avalips.runtime import server as srvmod

    headers, controls = [], []

    def bearer(value, real=srvmod._bearer):
        headers.append(value)
        return real(value)

    def parse(message, real=srvmod._parse_control):
        controls.append(message)
        return real(message)

    monkeypatch.setattr(srvmod, "_bearer", bearer)
    monkeypatch.setattr(srvmod, "_parse_control", parse)
    with running(token="t0k") as srv:
        with avalips.runtime.client.connect(ws_url(srv), token="t0k") as c:
            assert len(list(c.stream([jfk[:16000]], 16000))) == 25
    assert headers == ["Bearer t0k"]
    assert len(controls) == 2 and not any("t0k" in m for m in controls)  # start, end


def test_a_fast_stream_is_paced_within_the_servers_max_ahead(jfk):
    """Without ``realtime`` the client sends ahead of real time, but stays AHEAD_MARGIN_S
    inside ``max_ahead_s`` (the server would close it with 4006): 4 s of audio against a
    server that allows 6 s, i.e. at most 1 s ahead."""
    long = np.tile(jfk, 2)
    with running(max_ahead_s=6.0) as srv, avalips.runtime.client.connect(ws_url(srv)) as c:
        frames = list(c.stream([long[i : i + 1600] for i in range(0, len(long), 1600)], 16000))
        assert c.max_ahead_s == 6.0
        assert srv.closes[4006] == 0
    assert len(frames) == 100
