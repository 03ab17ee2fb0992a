"""``avalips serve`` under attack, on loopback: flooders, idle sockets, clients that never read.

Three scenarios (issue 16), each against a fresh ``avalips serve`` in its own process:

``flood``   first the live client alone (the baseline: what this machine gives it now),
            then --flooders clients (default 20) send 1 MiB messages of speech as fast as the
            server takes them (reconnecting when it closes them), while one live client
            streams 16 kHz speech in 20 ms chunks paced at real time. Prints the share of the
            live client's frames within --deadline-ms (150) of real time, its p50/p99/max
            latency (from sending the chunk that completed a frame's 130 ms lookahead to the
            frame's arrival, as bench_server.py times it), the flooders' audio served and the
            close codes they got.
``idle``    the server under ``ulimit -n 256``; 300 TCP connections that never send a byte,
            held --hold seconds; meanwhile ``GET /`` is timed every 0.5 s. Prints its p50 and
            max time, how many sockets stayed open, and the server log's lines and tracebacks.
``readers`` the server's RSS (from /proc) after one ordinary session, then with 100 clients
            that stream three 1 MiB messages each and never read a frame, and after they
            have gone. Prints the three and the difference from before.

    .venv/bin/python bench/bench_flood.py [flood|idle|readers|all] [--seconds 20]

Bounded in time (about 50 s + 15 s + 25 s with the defaults); loopback only.
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import json
import os
import resource
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_server import RATE, cpu_seconds, load_speech, session  # noqa: E402

MIB = 1 << 20


def start_server(*extra: str, nofile: int | None = None, log=None) -> tuple[subprocess.Popen, str]:
    """``avalips serve`` on a free loopback port; returns the process and its WebSocket URL."""
    cmd = [sys.executable, "-m", "avalips", "serve", "--port", "0", *extra]

    def limit() -> None:
        if nofile is not None:
            hard = resource.getrlimit(resource.RLIMIT_NOFILE)[1]
            resource.setrlimit(resource.RLIMIT_NOFILE, (nofile, hard))

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=log or subprocess.DEVNULL, text=True,
        preexec_fn=limit, env=env,
    )  # fmt: skip
    line = proc.stdout.readline()
    if "WebSocket " not in line:
        proc.kill()
        raise SystemExit(f"avalips serve did not start: {line!r}")
    return proc, line.split("WebSocket ")[1].split()[0]


def stop_server(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()


def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


# ---------------------------------------------------------------------- flood


async def flooder(url: str, block: bytes, stop: float, stats: dict) -> None:
    """Send ``block`` (1 MiB of float32 PCM) again and again; read and drop the frames."""
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    while time.monotonic() < stop:
        try:
            async with connect(url, max_size=None, open_timeout=10) as ws:
                await ws.send(
                    json.dumps({"type": "start", "sample_rate": RATE, "output": "binary"})
                )
                await ws.recv()

                async def drain() -> None:
                    async for msg in ws:
                        if isinstance(msg, bytes):
                            stats["frames"] += 1

                reader = asyncio.create_task(drain())
                try:
                    while time.monotonic() < stop:
                        await ws.send(block)
                        stats["mib"] += 1
                finally:
                    reader.cancel()
        except ConnectionClosed as exc:
            stats["closes"][exc.rcvd.code if exc.rcvd else None] += 1
        except (OSError, TimeoutError) as exc:
            stats["closes"][type(exc).__name__] += 1
            await asyncio.sleep(0.1)


async def flood_run(url: str, speech: np.ndarray, n: int, seconds: float) -> tuple:
    block = np.resize(speech, MIB // 4).astype("<f4").tobytes()
    stats = {"frames": 0, "mib": 0, "closes": collections.Counter()}
    warm = 2.0  # the flood is under way before the live client starts
    stop = time.monotonic() + warm + seconds + 1.0
    floods = [asyncio.create_task(flooder(url, block, stop, stats)) for _ in range(n)]
    await asyncio.sleep(warm)
    live = speech[: int(seconds * RATE)]
    lat, frames = await session(url, live, time.monotonic())
    await asyncio.gather(*floods, return_exceptions=True)
    return lat, frames, stats


def scenario_flood(args, speech: np.ndarray) -> None:
    if args.flooders and not args.no_baseline:  # the same client alone, on this machine now
        flooders, args.flooders = args.flooders, 0
        scenario_flood(args, speech)
        args.flooders = flooders
    with tempfile.TemporaryFile("w+") as log:
        proc, url = start_server("--model", args.model, log=log)
        try:
            c0, s0, w0 = cpu_seconds(), cpu_seconds(proc.pid), time.monotonic()
            lat, frames, stats = asyncio.run(flood_run(url, speech, args.flooders, args.seconds))
            wall = time.monotonic() - w0
            cpu_server = (cpu_seconds(proc.pid) - s0) / wall * 100
            cpu_client = (cpu_seconds() - c0) / wall * 100
        finally:
            stop_server(proc)
        log.seek(0)
        text = log.read()
    ms = lat * 1000
    on_time = float((ms <= args.deadline_ms).mean() * 100) if len(ms) else 0.0
    p50, p99 = np.percentile(ms, [50, 99]) if len(ms) else (np.nan, np.nan)
    served_s = stats["frames"] / 25
    closes = ", ".join(f"{k}: {v}" for k, v in sorted(stats["closes"].items(), key=str)) or "none"
    what = f"{args.flooders} flooders (1 MiB messages) + 1" if args.flooders else "baseline: one"
    print(
        f"flood: {what} live client, {args.seconds:g} s:"
        f" live frames within {args.deadline_ms:g} ms {on_time:.2f} % ({len(ms)} timed of"
        f" {frames})",
        flush=True,
    )
    print(f"flood: live latency p50 {p50:.1f} ms  p99 {p99:.1f} ms  max {ms.max():.1f} ms")
    if not args.flooders:
        print(f"flood: baseline CPU server {cpu_server:.0f} %  load {os.getloadavg()[0]:.1f}")
        return
    print(
        f"flood: flooders sent {stats['mib']} MiB, were served {served_s:.0f} s of audio"
        f" ({served_s / (wall * max(1, args.flooders)):.1f}x real time each); closes {closes}"
    )
    print(
        f"flood: CPU server {cpu_server:.0f} %  load generator {cpu_client:.0f} %"
        f"  load {os.getloadavg()[0]:.1f}  ({os.cpu_count()} CPUs)"
        f"  server log {text.count('Traceback')} tracebacks"
    )
    if args.verbose:
        print(text[-3000:])


# ---------------------------------------------------------------------- idle sockets


def time_get(port: int) -> tuple[float, int]:
    t0 = time.monotonic()
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nConnection: close\r\n\r\n")
        reply = b""
        while chunk := s.recv(65536):
            reply += chunk
    return time.monotonic() - t0, int(reply.split(b" ", 2)[1])


def scenario_idle(args) -> None:
    with tempfile.TemporaryFile("w+") as log:
        proc, url = start_server("--model", "tiny-random", nofile=256, log=log)
        port = int(url.rsplit(":", 1)[1].split("/")[0])
        try:
            socks, failed = [], 0
            for _ in range(args.idle):
                try:
                    socks.append(socket.create_connection(("127.0.0.1", port), timeout=2))
                except OSError:
                    failed += 1
            times, statuses = [], collections.Counter()
            t_end = time.monotonic() + args.hold
            while time.monotonic() < t_end:
                took, status = time_get(port)
                times.append(took * 1000)
                statuses[status] += 1
                time.sleep(0.5)
            alive = 0
            for s in socks:
                s.setblocking(False)
                try:
                    s.recv(1)  # b"": closed by the server (nothing is ever sent to them)
                except BlockingIOError:
                    alive += 1  # still open, nothing to read
                except OSError:
                    pass
                s.close()
        finally:
            stop_server(proc)
        log.seek(0)
        text = log.read()
    lines = text.splitlines()
    if args.verbose:
        print(text[-3000:])
    print(
        f"idle: ulimit -n 256, {args.idle} idle sockets ({failed} failed to connect,"
        f" {alive} still open after {args.hold:g} s)"
    )
    print(
        f"idle: GET / p50 {np.median(times):.1f} ms  max {max(times):.1f} ms"
        f"  ({len(times)} requests, status {dict(statuses)})"
    )
    print(
        f"idle: server log {len(lines)} lines, {len(text)} bytes,"
        f" {text.count('Traceback')} tracebacks,"
        f" {text.count('out of system resource')} 'out of system resource'"
    )


# ---------------------------------------------------------------------- non-readers


async def non_reader(url: str, block: bytes, messages: int, gone: asyncio.Event) -> str:
    from websockets.asyncio.client import connect
    from websockets.exceptions import ConnectionClosed

    try:
        async with connect(url, max_size=None, max_queue=1) as ws:
            await ws.send(json.dumps({"type": "start", "sample_rate": RATE}))
            for _ in range(messages):
                await ws.send(block)
            await gone.wait()  # never read a frame
            ws.transport.abort()
        return "left"
    except ConnectionClosed as exc:
        return str(exc.rcvd.code if exc.rcvd else None)
    except OSError as exc:
        return type(exc).__name__


async def readers_run(url: str, pid: int, speech: np.ndarray, n: int, hold: float) -> tuple:
    block = np.resize(speech, MIB // 4).astype("<f4").tobytes()
    gone = asyncio.Event()
    tasks = [asyncio.create_task(non_reader(url, block, 3, gone)) for _ in range(n)]
    peak, t_end = 0.0, time.monotonic() + hold
    while time.monotonic() < t_end:
        peak = max(peak, rss_mb(pid))
        await asyncio.sleep(0.2)
    gone.set()
    results = collections.Counter(await asyncio.gather(*tasks))
    return peak, results


def scenario_readers(args, speech: np.ndarray) -> None:
    proc, url = start_server("--model", args.model)
    try:
        lat, _ = asyncio.run(session(url, speech[: 2 * RATE], time.monotonic()))
        time.sleep(2)
        before = rss_mb(proc.pid)
        peak, results = asyncio.run(readers_run(url, proc.pid, speech, args.readers, args.hold))
        time.sleep(3)  # the sessions end, the server trims its heap a second later
        after = rss_mb(proc.pid)
    finally:
        stop_server(proc)
    print(
        f"readers: {args.readers} clients sent 3 MiB each and never read ({dict(results)}):"
        f" server RSS before {before:.0f} MB  peak {peak:.0f} MB  after {after:.0f} MB"
        f"  (after - before {after - before:+.0f} MB)"
    )


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "scenario", nargs="?", default="all", choices=["flood", "idle", "readers", "all"]
    )
    ap.add_argument("--seconds", type=float, default=20.0, help="the live client's audio")
    ap.add_argument("--flooders", type=int, default=20)
    ap.add_argument("--deadline-ms", type=float, default=150.0)
    ap.add_argument("--idle", type=int, default=300, help="idle sockets")
    ap.add_argument("--readers", type=int, default=100, help="clients that never read")
    ap.add_argument("--hold", type=float, default=10.0, help="seconds the sockets stay")
    ap.add_argument("--model", default="default")
    ap.add_argument("--verbose", action="store_true", help="print the end of the server log")
    ap.add_argument("--no-baseline", action="store_true", help="skip the live client alone")
    args = ap.parse_args()
    speech = load_speech()
    if args.scenario in ("flood", "all"):
        scenario_flood(args, speech)
    if args.scenario in ("idle", "all"):
        scenario_idle(args)
    if args.scenario in ("readers", "all"):
        scenario_readers(args, speech)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
