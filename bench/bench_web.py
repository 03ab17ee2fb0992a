"""avalips-web in headless Chromium (issue 18): speed, streaming, glitches, size, cold start.

    .venv/bin/python bench/bench_web.py
    .venv/bin/python bench/bench_web.py --realtime [RUNS]   # only the glitch runs, RUNS times

Serves js/ and the shared speech clips from a temporary folder (``python -m http.server``)
and runs bench/web_bench.mjs's ``bench`` task in Debian's chromium. Prints one line
per figure:

- offline real-time factor: a whole clip in one ``push`` on the page's main thread (one
  core), 3 times, for the WebAssembly SIMD network and the plain-JS one; in CPU time (the
  renderer processes' utime + stime from /proc, 10 ms ticks) and in wall time (best of 3);
- the AudioWorklet's real-time factor: jfk at 48 kHz, 4 times over, rendered through an
  OfflineAudioContext (the worklet's audio thread, one core), render time against audio;
  then 16 times over: the difference is the worklet warm (each OfflineAudioContext gets a
  fresh worklet scope, whose code starts cold);
- real time: the AudioWorklet created in a running AudioContext at 48 kHz (it has played a
  second first: the count is the node's, its creation and its running), fed by a looping
  AudioBufferSource (128-sample render quanta) for LIVE_S seconds: Chromium's own underrun
  count (``AudioContext.playbackStats``: the audible glitches; headless Chromium plays into
  a null sink that keeps real time and counts them) by second, and each process() call's
  time (Date.now in the worklet: 1 ms steps) against the 2.67 ms quantum; the same for an
  empty worklet (the machine's floor) and the peers' worklets; ``--realtime RUNS`` runs only
  these, RUNS times (avalips-web and the empty worklet by turns), and prints the medians;
- streaming: the clip pushed in 128-sample render quanta at its own rate (and jfk at 48 kHz,
  a browser's usual rate); CPU ms per 40 ms frame over all pushes, the wall time of the push
  that completes a frame (features, network, post-processing), and quanta whose push took
  longer than the quantum's own duration (a real-time audio thread would have dropped out:
  a glitch; on a shared machine, mostly the process being descheduled);
- package size: code (index.js, worklet.js, lib/*.js) and model, raw and gzipped (level 9);
- cold start: import the module, fetch and parse the model, and push 48 kHz audio in
  quanta until the first frame comes out.

Peers, where installed (``npm install`` into bench/.peers/web, as bench/run_all installs the
other peers; skipped with a line saying why when npm cannot): ``@met4citizen/headaudio``
through its own AudioWorklet on the same clip the same way (CPU time, its package size).
``wlipsync`` likewise, but its npm package ships no profile (uLipSync's MFCC templates are
made in Unity): it runs on uLipSync's default profile settings with made-up templates, for
its speed only. Their lip error beside avalips-web's (a calibrated wlipsync profile) is
bench/web_peers.py's.

The machine is shared: the load average is printed with the figures, and the Python
streamer's median compute per frame is measured right after for a same-load reference.
"""

from __future__ import annotations

import gzip
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import soundfile as sf

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared"))
SPEECH = SHARED / "data" / "speech"
JS = ROOT / "js"
CLIPS = ("jfk", "english", "arctic_a0009")
LIVE_RATE = 48000  # a browser's usual AudioContext rate: 128 samples are 2.67 ms
LIVE_S = 20  # seconds of each real-time run


def _serve(www: Path) -> tuple[subprocess.Popen, str]:
    proc = subprocess.Popen(
        [sys.executable, "-u", "-m", "http.server", "0", "--bind", "127.0.0.1"],
        cwd=www,
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
    )
    port = int(proc.stdout.readline().split(" port ")[1].split()[0])
    return proc, f"http://127.0.0.1:{port}/"


def _sizes() -> None:
    code = [JS / "index.js", JS / "worklet.js", *sorted((JS / "lib").glob("*.js"))]
    model = JS / "models" / "default.avalips.bin"
    raw_code = b"".join(p.read_bytes() for p in code)
    raw_model = model.read_bytes()
    gz = lambda b: len(gzip.compress(b, 9))  # noqa: E731
    total, total_gz = len(raw_code) + len(raw_model), gz(raw_code) + gz(raw_model)
    print(f"package code: {len(raw_code) / 1e3:.1f} KB ({gz(raw_code) / 1e3:.1f} KB gzipped)")
    print(f"package model: {len(raw_model) / 1e6:.2f} MB ({gz(raw_model) / 1e6:.2f} MB gzipped)")
    print(
        f"package size (code + model): {total / 1e6:.2f} MB (target <= 6 MB), "
        f"{total_gz / 1e6:.2f} MB gzipped (target <= 3 MB)"
    )


def x_first(path: Path) -> np.ndarray:
    x, sr = sf.read(path, dtype="float32", always_2d=True)
    assert sr == 16000, f"{path}: expected 16 kHz"
    return x.mean(axis=1, dtype=np.float32)


PEERS = ROOT / "bench" / ".peers" / "web"
WEB_PEERS = {"headaudio": "@met4citizen/headaudio@0.1.0", "wlipsync": "wlipsync@1.3.1"}


def _peers() -> dict[str, Path | None]:
    """The browser peers' package folders, installed with npm on first use (all in one
    install: a later ``npm install --no-save`` prunes what an earlier one added); None for
    one npm could not install."""
    folders = {n: PEERS / "node_modules" / s.rsplit("@", 1)[0] for n, s in WEB_PEERS.items()}
    if not all(p.is_dir() for p in folders.values()):
        PEERS.mkdir(parents=True, exist_ok=True)
        run = subprocess.run(
            ["npm", "install", "--silent", "--no-audit", "--no-fund", "--no-save"]
            + list(WEB_PEERS.values()),
            cwd=PEERS,
            capture_output=True,
            text=True,
            timeout=300,
        )
        if run.returncode:
            print(f"browser peers: npm install failed ({run.stderr.strip()[-200:]})")
    return {n: (p if p.is_dir() else None) for n, p in folders.items()}


def _python_reference(seconds: float = 11.0) -> float:
    """Median compute per frame of the Python Streamer (numpy engine) at 16 kHz in 20 ms
    chunks, now: the same machine load as the browser figures."""
    from avalips.runtime.inference import Streamer

    x, sr = sf.read(SPEECH / "jfk.wav", dtype="float32")
    s = Streamer(sample_rate=sr)
    per = []
    step = sr // 50
    for i in range(0, len(x), step):
        t = time.perf_counter()
        frames = s.push(x[i : i + step])
        if frames:
            per.append((time.perf_counter() - t) / len(frames))
    return float(np.median(per)) * 1000


def _browser(task: str, peers: dict[str, Path | None], extra_env: dict) -> tuple[dict, str]:
    """Run web_bench.mjs's `task` over a temporary static folder (js/, the clips, the peers);
    returns its result.json and its stderr."""
    with tempfile.TemporaryDirectory() as tmp:
        www = Path(tmp) / "www"
        (www / "clips").mkdir(parents=True)
        (www / "js").symlink_to(JS, target_is_directory=True)
        (www / "page.html").write_text(
            '<!doctype html><meta charset=utf-8><link rel="icon" href="data:,"><title>b</title>'
        )
        import soxr

        for name in CLIPS:
            x, sr = sf.read(SPEECH / f"{name}.wav", dtype="float32", always_2d=True)
            x = x.mean(axis=1, dtype=np.float32)
            x.astype("<f4").tofile(www / "clips" / f"{name}.f32")
            (www / "clips" / f"{name}.json").write_text(json.dumps({"sr": sr}))
        # the first clip as a microphone at 48 kHz would deliver it
        live = soxr.resample(x_first(SPEECH / f"{CLIPS[0]}.wav"), 16000, LIVE_RATE)
        live.astype("<f4").tofile(www / "clips" / f"{CLIPS[0]}@48k.f32")
        (www / "clips" / f"{CLIPS[0]}@48k.json").write_text(json.dumps({"sr": LIVE_RATE}))
        (www / "peers").mkdir()
        for name, pkg in peers.items():
            if pkg is not None:
                (www / "peers" / name).symlink_to(pkg, target_is_directory=True)
        server, url = _serve(www)
        try:
            run = subprocess.run(
                ["node", str(ROOT / "bench" / "web_bench.mjs"), url, task, tmp],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=1800,
                env={
                    **os.environ,
                    "CLIPS": json.dumps([*CLIPS, f"{CLIPS[0]}@48k"]),
                    "LIVE_CLIP": f"{CLIPS[0]}@48k",
                    "LIVE_S": str(LIVE_S),
                    "HEADAUDIO": "1" if peers.get("headaudio") else "",
                    "WLIPSYNC": "1" if peers.get("wlipsync") else "",
                    **extra_env,
                },
            )
            result = json.loads((Path(tmp) / "result.json").read_text())
        finally:
            server.terminate()
            server.wait(timeout=10)
    if run.returncode and not result["errors"]:
        result["errors"].append(f"exit {run.returncode}")
    return result, run.stderr


def _realtime_line(kind: str, r: dict) -> str:
    label = {
        "avalips": "avalips-web",
        "empty": "an empty AudioWorklet (the floor)",
        "headaudio": "peer @met4citizen/headaudio",
        "wlipsync": "peer wlipsync",
    }[kind]
    line = (
        f"real time, {label} (AudioContext {r['sampleRate']} Hz, {r['clip']} looping, "
        f"{r['seconds']} s, load {r['load']:.1f}): {r['underrunEvents']} underruns "
        f"(Chromium's playbackStats: {r['underrunS'] * 1000:.0f} ms of "
        f"{r['totalS']:.1f} s played; by second {r['underrunsBySecond']}, seen at (s, n) "
        f"{r['underrunsSeenAt']}); node created in {r['createMs']:.0f} ms; audio clock "
        f"{r['audioS']:.2f} s in {r['wallS']:.2f} s wall; latency base "
        f"{r['baseLatency'] * 1000:.1f} ms, output {r['outputLatency'] * 1000:.1f} ms"
    )
    q = r.get("worklet")
    if q:
        over3 = sum(q["hist"][3:])
        first = q["firstMs"]
        line += (
            f"; process() calls: {q['quanta']}, {q['over']} over the "
            f"{128 / r['sampleRate'] * 1000:.2f} ms quantum ({over3} took >= 3 ms), "
            f"longest {q['maxMs']:.1f} ms, {q['totalMs'] / max(q['quanta'], 1) * 1000:.0f} us "
            f"mean; ms histogram {q['hist']}; build {q['buildMs']:.1f} ms, the "
            f"first {len(first)} calls {sum(first):.1f} ms (longest {max(first, default=0):.1f})"
        )
    return line


def realtime(reps: int) -> int:
    """Only the real-time runs, `reps` times over (avalips-web and the empty worklet by turns,
    each in a fresh AudioContext: a cold worklet every time); the median underruns of each."""
    load0 = os.getloadavg()
    result, stderr = _browser("realtime", {}, {"REPS": str(reps)})
    if result["errors"]:
        print(f"bench_web: browser run failed: {result['errors']} {stderr[-2000:]}")
        return 1
    runs = result["realtimeRuns"]
    for i, run in enumerate(runs):
        for kind, r in run.items():
            print(f"run {i + 1}: {_realtime_line(kind, r)}")
    for kind in runs[0]:
        n = [run[kind]["underrunEvents"] for run in runs]
        loads = [run[kind]["load"] for run in runs]
        print(
            f"{kind}: underruns in {reps} runs {n}, median {float(np.median(n)):g} "
            f"(load {min(loads):.1f}-{max(loads):.1f})"
        )
    print(f"load average at the start {load0[0]:.1f} (5 min {load0[1]:.1f}), {os.cpu_count()} CPUs")
    return 0


def main() -> int:
    if len(sys.argv) > 1:
        if sys.argv[1] != "--realtime" or len(sys.argv) > 3:
            print("usage: bench_web.py [--realtime [RUNS]]", file=sys.stderr)
            return 2
        return realtime(int(sys.argv[2]) if len(sys.argv) == 3 else 5)
    _sizes()
    peers = _peers()
    load = os.getloadavg()[0]
    result, stderr = _browser("bench", peers, {})
    if result["errors"]:
        print(f"bench_web: browser run failed: {result['errors']} {stderr[-2000:]}")
        return 1
    for key, r in result["clips"].items():
        name, kind = key.split(":")
        print(
            f"offline {name} ({r['seconds']:.1f} s, {kind}): "
            f"{r['seconds'] / r['offlineCpuS']:.1f}x real time in CPU time "
            f"({r['seconds'] * 1000 / r['offlineMs']:.1f}x in wall time; target >= 50x)"
        )
    for key, r in result["clips"].items():
        name, kind = key.split(":")
        print(
            f"streaming {name} ({kind}, 128-sample quanta): "
            f"{r['streamCpuS'] * 1000 / r['frames']:.2f} ms CPU per 40 ms frame (all pushes), "
            f"wall {r['frameMedianMs']:.2f} ms median for the push completing a frame, "
            f"p99 {r['frameP99Ms']:.2f} (target <= 1 ms); {r['quantaOver']} of {r['quanta']} "
            f"quanta over their {r['quantumBudgetMs']:.2f} ms (glitches), "
            f"longest {r['quantumMaxMs']:.2f} ms"
        )
    w = result["worklet"]
    print(
        f"AudioWorklet (OfflineAudioContext, {w['clip']} x4, {w['seconds']:.1f} s): "
        f"{w['seconds'] / w['cpuS']:.1f}x real time in CPU time "
        f"({w['seconds'] * 1000 / w['renderMs']:.1f}x wall), {w['frames']} frames; "
        f"{w['over']} of {w['quanta']} quanta over their budget, longest {w['maxMs']:.2f} ms"
    )
    wl = result["workletLong"]
    warm = (wl["seconds"] - w["seconds"]) / max(wl["cpuS"] - w["cpuS"], 0.01)
    print(
        f"AudioWorklet, 4x longer ({wl['seconds']:.0f} s): {wl['seconds'] / wl['cpuS']:.1f}x real "
        f"time in CPU time ({wl['seconds'] * 1000 / wl['renderMs']:.1f}x wall); the extra "
        f"{wl['seconds'] - w['seconds']:.0f} s alone (the worklet's code compiled and warm): "
        f"{warm:.1f}x in CPU time"
    )
    e = result["emptyWorklet"]
    print(
        f"floor: an empty AudioWorklet the same way: {e['seconds'] / max(e['cpuS'], 0.01):.1f}x "
        f"real time in CPU time ({e['seconds'] * 1000 / e['renderMs']:.1f}x wall): the "
        f"browser's own cost per render quantum"
    )
    h = result.get("headaudio")
    if h:
        size = sum(
            p.stat().st_size
            for p in (peers["headaudio"] / "dist").iterdir()
            if p.suffix in (".mjs", ".bin")
        )
        print(
            f"peer @met4citizen/headaudio 0.1.0 (its AudioWorklet, {h['clip']} x4, "
            f"{h['seconds']:.1f} s): {h['seconds'] / h['cpuS']:.1f}x real time in CPU time "
            f"({h['seconds'] * 1000 / h['renderMs']:.1f}x wall), {h['visemes']} viseme events; "
            f"dist size {size / 1e3:.1f} KB (minified worklet + node + model)"
        )
    w = result.get("wlipsync")
    if w:
        size = (peers["wlipsync"] / "dist" / "wlipsync-single.js").stat().st_size
        print(
            f"peer wlipsync 1.3.1 (its AudioWorklet, {w['clip']} x4, {w['seconds']:.1f} s; "
            f"uLipSync's default profile settings, made-up templates: speed only): "
            f"{w['seconds'] / w['cpuS']:.1f}x real time in CPU time "
            f"({w['seconds'] * 1000 / w['renderMs']:.1f}x wall), {w['messages']} results; "
            f"wlipsync-single.js {size / 1e3:.1f} KB (worklet and WebAssembly inlined) + a profile"
        )
    for kind, r in result["realtime"].items():
        print(_realtime_line(kind, r))
    c = result["cold"]
    print(
        f"cold start: import + fetch + parse model {c['loadMs']:.0f} ms, first frame "
        f"{c['firstFrameMs']:.0f} ms later (the first 130 ms + one hop of audio), "
        f"{c['totalMs']:.0f} ms in all"
    )
    ref = _python_reference()
    print(
        f"same-load reference: Python Streamer (numpy engine) {ref:.2f} ms per frame; "
        f"load average {load:.1f} on {os.cpu_count()} CPUs at the start"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
