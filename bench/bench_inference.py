"""Inference speed (issue 5): offline real-time factor, streaming compute, latency, streams.

    .venv/bin/python bench/bench_inference.py [--threads 1] [--seconds 60]

Prints one line per figure. Model: the trained default when it is installed and of the
DESIGN size, else a random checkpoint of the DESIGN size (``ModelConfig()`` defaults) in a
temporary folder: the arithmetic is the same, only the weights differ. Audio: the first
``--seconds`` of ../shared/data/speech/speech_long.flac (16 kHz, so resampling is timed too).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared"))
LONG = SHARED / "data" / "speech" / "speech_long.flac"


def _design_model(tmp: Path):
    import numpy as np

    from avalips.network.checkpoint import (
        DEFAULT_MODEL_DIR,
        ModelConfig,
        expected_tensors,
        load_checkpoint,
        save_checkpoint,
        tiny_random,
    )

    if (DEFAULT_MODEL_DIR / "config.json").is_file():
        ckpt = load_checkpoint("default")
        # the DESIGN network, with or without the per-stream stage in front (it runs as part
        # of the step, so its cost is measured with the rest)
        bare = dataclasses.replace(ckpt.config, stream_norm=None)
        if bare == ModelConfig(n_classes=ckpt.config.n_classes):
            stage = " with its per-stream normalisation" if ckpt.config.stream_norm else ""
            return ckpt, f"default (trained){stage}"
    cfg = ModelConfig()
    rng = np.random.default_rng(0)
    tensors = {}
    for name, shape in expected_tensors(cfg).items():
        if name.endswith("running_var") or (name.startswith("bn.") and name.endswith("weight")):
            t = rng.uniform(0.5, 1.5, shape)
        elif name.endswith("running_mean"):
            t = rng.normal(0.0, 0.2, shape)
        else:
            fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else cfg.lstm_hidden
            t = rng.uniform(-1, 1, shape) / math.sqrt(fan_in)
        tensors[name] = t.astype(np.float32)
    tiny = tiny_random()
    ckpt = save_checkpoint(
        tmp / "design",
        cfg,
        tensors,
        viseme_map=tiny.viseme_map,
        feature_mean=tiny.feature_mean,
        feature_std=tiny.feature_std,
    )
    return ckpt, "random DESIGN-size (4x256 conv, LSTM 256; the default is another network)"


def _worker_cpu() -> float:
    """CPU seconds used so far by avalips's feature worker process (0 where none runs)."""
    from avalips.runtime import parallel

    worker = parallel._WORKER
    if worker is None or not worker._proc.is_alive():
        return 0.0
    try:
        fields = Path(f"/proc/{worker._proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")  # utime + stime


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1, help="BLAS threads (before numpy loads)")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--max-streams", type=int, default=1000)
    ap.add_argument("--model", help="a model name or folder (default: the DESIGN-size default)")
    args = ap.parse_args()
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ[var] = str(args.threads)

    import numpy as np
    import soundfile as sf

    from avalips.runtime.inference import BatchedStreamer, Streamer, animate

    tmp = Path(tempfile.mkdtemp(prefix="avalips-bench-"))
    if args.model:
        from avalips.network.checkpoint import load_checkpoint

        ckpt, label = load_checkpoint(args.model), args.model
    else:
        ckpt, label = _design_model(tmp)
    print(f"model: {label}, sha256 {ckpt.sha256[:12]}; BLAS threads: {args.threads}")
    x, rate = sf.read(LONG, dtype="float32", frames=int(args.seconds * 16000))
    clip = tmp / "clip.flac"
    sf.write(clip, x, rate)
    dur = len(x) / rate
    kw = {"model": ckpt, "avatar": None}

    animate(clip, **kw)  # warm: imports, soxr, caches, the feature worker process
    wall, cpu = [], []
    for _ in range(3):
        t0, c0 = time.perf_counter(), time.process_time() + _worker_cpu()
        anim = animate(clip, **kw)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() + _worker_cpu() - c0)
    print(
        f"offline end to end ({dur:.0f} s at {rate} Hz, {anim.n_frames} frames): "
        f"wall {min(wall) * 1000:.0f} ms = {dur / min(wall):.0f}x real time (target >= 500x), "
        f"CPU {min(cpu) * 1000:.0f} ms on {os.cpu_count()} cores (this process and the "
        "feature worker)"
    )

    hop = rate // 25
    for chunk_ms in (20, 40):
        s = Streamer(rate, **kw)
        step = rate * chunk_ms // 1000
        wall, cpu, acc_w, acc_c = [], [], 0.0, 0.0
        for i in range(0, len(x) - step, step):
            t0, c0 = time.perf_counter(), time.thread_time()
            frames = s.push(x[i : i + step])
            acc_w += time.perf_counter() - t0
            acc_c += time.thread_time() - c0
            if frames:  # pushes that emit nothing count towards the next frame
                wall += [acc_w / len(frames)] * len(frames)
                cpu += [acc_c / len(frames)] * len(frames)
                acc_w = acc_c = 0.0
        s.flush()
        for what, v in (("CPU", cpu), ("wall", wall)):
            ms = np.asarray(v[25:]) * 1000  # after the first second (warm caches)
            med, p99 = np.median(ms), np.percentile(ms, 99)
            print(
                f"streaming compute per 40 ms frame, {chunk_ms} ms chunks, 1 stream, {what} "
                f"(resample+features+network+post): median {med:.3f} ms ({40 / med:.0f}x real "
                f"time, target < 0.4 ms), p99 {p99:.3f} ms (target < 2 ms)"
            )
    lat = s.latency
    print(
        f"latency budget at {rate} Hz: lookahead {lat.lookahead_ms:.0f} ms + buffering "
        f"{lat.buffering_ms:.1f} ms (resampler delay) + compute {lat.compute_ms:.2f} ms = "
        f"{lat.total_ms:.1f} ms (+ up to one chunk of waiting for the lookahead to arrive)"
    )

    sustained, n = 0, 50
    ticks = 25  # one second of audio per stream
    while n <= args.max_streams:
        bs = BatchedStreamer(rate, **kw)
        ids = [bs.open() for _ in range(n)]
        offsets = np.random.default_rng(n).integers(0, len(x) - hop * (ticks + 100), n)
        for k, sid in enumerate(ids):  # fill the lookahead first
            bs.push(sid, x[offsets[k] : offsets[k] + 100 * hop])
        bs.step()
        t0, c0 = time.perf_counter(), time.thread_time()
        for j in range(ticks):
            for k, sid in enumerate(ids):
                a = offsets[k] + (100 + j) * hop
                bs.push(sid, x[a : a + hop])
            bs.step()
        per_tick = (time.perf_counter() - t0) / ticks * 1000
        cpu_tick = (time.thread_time() - c0) / ticks * 1000
        ok = cpu_tick < 40.0  # CPU time: the machine may be shared; wall shown beside it
        print(
            f"  {n} streams: CPU {cpu_tick:.1f} ms (wall {per_tick:.1f} ms) per 40 ms tick "
            f"({'real time' if ok else 'too slow'})"
        )
        if not ok:
            break
        sustained = n
        n = int(n * 1.5) if n >= 100 else n + 50
    print(
        f"batched streams sustained in real time on one core (CPU time): {sustained} "
        "(target >= 100)"
    )


if __name__ == "__main__":
    sys.exit(main())
