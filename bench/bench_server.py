"""Load test of ``avalips serve``: N concurrent loopback sessions streaming speech in real time.

Starts the server in its own process, then for N = 1, 2, 4, ... opens N sessions that each
send 16 kHz speech (speech_long.flac, each from its own offset) in 20 ms chunks paced at
real time, and time every frame (a level is tried up to --tries times: on a shared machine
another process's burst can stall one try). A frame's latency runs from the moment the chunk that
completed its 130 ms lookahead was sent to the frame's arrival (so it holds the server's
resampler hold-back, compute, queueing and transport, not the lookahead itself). A level is
sustained when every frame of every session arrives within the deadline.

    .venv/bin/python bench/bench_server.py [--seconds 6] [--deadline-ms 150] [--max 256] [--min 1]

Prints one line per level (with the server's and this load generator's CPU use, read from
/proc, so a saturated client can be told from a saturated server) and the figures:
sustained sessions, p50/p99 latency.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared"))
RATE = 16_000
CHUNK = 320  # 20 ms
LOOKAHEAD_S = 0.130
FPS = 25


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU time of process ``pid`` (default: this one), from /proc."""
    if pid is None:
        t = os.times()
        return t.user + t.system
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def load_speech() -> np.ndarray:
    from avalips.core.audio import load_audio

    return load_audio(SHARED / "data" / "speech" / "speech_long.flac", sample_rate=RATE)


async def session(url: str, audio: np.ndarray, start_at: float):
    """One paced stream; returns per-frame latencies (s) of the frames emitted while streaming."""
    from websockets.asyncio.client import connect

    async with connect(url, max_size=None) as ws:
        await ws.send(json.dumps({"type": "start", "sample_rate": RATE, "output": "binary"}))
        json.loads(await ws.recv())
        n_chunks = len(audio) // CHUNK
        sent_at = np.full(n_chunks, np.nan)
        arrivals: list[tuple[int, float]] = []

        async def reader():
            while True:
                msg = await ws.recv()
                if not isinstance(msg, bytes):
                    return
                arrivals.append((int(np.frombuffer(msg[:4], "<u4")[0]), time.monotonic()))

        task = asyncio.create_task(reader())
        await asyncio.sleep(max(0.0, start_at - time.monotonic()))
        t0 = time.monotonic()
        for k in range(n_chunks):
            await asyncio.sleep(max(0.0, t0 + k * CHUNK / RATE - time.monotonic()))
            sent_at[k] = time.monotonic()
            await ws.send(audio[k * CHUNK : (k + 1) * CHUNK].tobytes())
        await ws.send(json.dumps({"type": "end"}))
        await task
    latencies = []
    for index, arrived in arrivals:
        need = (index / FPS + LOOKAHEAD_S) * RATE  # samples this frame's window needs
        k = int(np.ceil(need / CHUNK)) - 1  # the chunk that completes it
        if k < n_chunks:  # frames after the last chunk come with the flush: not timed
            latencies.append(arrived - sent_at[k])
    return np.array(latencies), len(arrivals)


async def level(url: str, speech: np.ndarray, n: int, seconds: float, rng) -> tuple:
    length = int(seconds * RATE)
    starts = rng.integers(0, len(speech) - length, size=n)
    t_start = time.monotonic() + 0.5
    # stagger the sessions over one chunk so their sends do not all land on the same tick
    jobs = [
        session(url, speech[s : s + length], t_start + i * CHUNK / RATE / n)
        for i, s in enumerate(starts)
    ]
    results = await asyncio.gather(*jobs, return_exceptions=True)
    failed = [r for r in results if isinstance(r, BaseException)]
    lat = np.concatenate([r[0] for r in results if not isinstance(r, BaseException)] or [[]])
    return lat, failed


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0, help="audio per session per level")
    ap.add_argument("--deadline-ms", type=float, default=150.0, help="on time: within this")
    ap.add_argument("--max", type=int, default=256, help="largest N to try")
    ap.add_argument("--tries", type=int, default=3, help="a level passes if one try does")
    ap.add_argument("--model", default="default")
    ap.add_argument("--workers", type=int, default=0, help="server compute threads (0: default)")
    ap.add_argument("--min", type=int, default=1, help="first N to try")
    args = ap.parse_args()

    speech = load_speech()
    cmd = [sys.executable, "-m", "avalips", "serve", "--port", "0", "--model", args.model]
    cmd += ["--max-sessions", str(args.max + 8)]
    if args.workers:
        cmd += ["--workers", str(args.workers)]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = server.stdout.readline()
        url = line.split("WebSocket ")[1].split()[0]
        rng = np.random.default_rng(0)
        sustained, best = 0, None
        n = args.min
        while n <= args.max:
            for _ in range(args.tries):
                c0, s0, w0 = cpu_seconds(), cpu_seconds(server.pid), time.monotonic()
                lat, failed = asyncio.run(level(url, speech, n, args.seconds, rng))
                wall = time.monotonic() - w0
                cpu_client = (cpu_seconds() - c0) / wall * 100
                cpu_server = (cpu_seconds(server.pid) - s0) / wall * 100
                ms = lat * 1000
                on_time = float((ms <= args.deadline_ms).mean() * 100) if len(ms) else 0.0
                p50, p99 = np.percentile(ms, [50, 99]) if len(ms) else (np.nan, np.nan)
                print(
                    f"sessions {n:4d}: frames on time {on_time:6.2f} %  latency p50 {p50:6.1f} ms"
                    f"  p99 {p99:6.1f} ms  max {ms.max() if len(ms) else np.nan:7.1f} ms"
                    f"  failed sessions {len(failed)}  CPU server {cpu_server:3.0f} %"
                    f" client {cpu_client:3.0f} %  load {os.getloadavg()[0]:.1f}",
                    flush=True,
                )
                ok = not failed and on_time == 100.0
                if ok:
                    break
            if not ok:
                break
            sustained, best = n, (p50, p99)
            n *= 2
        print(
            f"sustained sessions: {sustained} (every frame within {args.deadline_ms:g} ms, "
            f"16 kHz speech paced in 20 ms chunks, {os.cpu_count()} CPUs)"
        )
        if best is not None:
            print(f"latency p50: {best[0]:.1f} ms at {sustained} sessions")
            print(f"latency p99: {best[1]:.1f} ms at {sustained} sessions")
            print(
                f"latency to speech p50: {best[0] + LOOKAHEAD_S * 1000:.1f} ms "
                "(with the 130 ms lookahead)"
            )
    finally:
        server.terminate()
        server.wait(timeout=15)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
