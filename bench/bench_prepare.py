"""End-to-end speed of `avalips prepare` on real GRID clips.

Decode + detect/track + 68-point fit + features + forced alignment + record write, with a
process pool of ``--workers`` (default 2, this machine's cores), on ``--clips`` clips of
../shared/data/grid (default 40) linked into a temporary GRID layout: wall-clock frames/s,
and CPU-time frames/s (what the same number of free cores would do; the machine is shared).
Also the CPU time per stage on one core. Prints one figure per line.

    OMP_NUM_THREADS=1 .venv/bin/python bench/bench_prepare.py [--clips 40] [--workers 2]
"""

from __future__ import annotations

import argparse
import os
import resource
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

from avalips.core.audio import features, load_audio  # noqa: E402
from avalips.training.align import get_aligner  # noqa: E402
from avalips.training.corpus import load_corpus  # noqa: E402
from avalips.training.landmarks import track_video  # noqa: E402
from avalips.training.prepare import prepare_corpus  # noqa: E402

GRID = Path(__file__).resolve().parents[2] / "shared" / "data" / "grid"
FULL_GRID_FRAMES = 2_500_000  # 34 speakers × ~1 000 utterances × 75 frames
TARGET_FPS = 100


def _link_corpus(root: Path, n: int) -> int:
    utts = load_corpus(GRID)[:: max(len(load_corpus(GRID)) // n, 1)][:n]
    for u in utts:
        for sub, src in (
            ("s1", u.video),
            ("alignments/s1", GRID / "alignments/s1" / f"{u.id}.align"),
        ):
            (root / sub).mkdir(parents=True, exist_ok=True)
            (root / sub / src.name).symlink_to(src)
    return len(utts)


def _cpu() -> float:
    """CPU seconds of this process and its finished children (the pool's workers)."""
    me = resource.getrusage(resource.RUSAGE_SELF)
    kids = resource.getrusage(resource.RUSAGE_CHILDREN)
    return me.ru_utime + me.ru_stime + kids.ru_utime + kids.ru_stime


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=40)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        corpus, out = Path(tmp) / "grid", Path(tmp) / "out"
        n = _link_corpus(corpus, args.clips)
        t0 = time.perf_counter()
        c0 = _cpu()
        rows = prepare_corpus(corpus, out, workers=args.workers, progress=False)
        wall = time.perf_counter() - t0
        cpu = _cpu() - c0
        frames = sum(r["frames"] for r in rows if r["status"] == "ok")
        fps = frames / wall
        print(f"clips: {n} ({sum(r['status'] == 'ok' for r in rows)} ok), frames: {frames}")
        print(
            f"end to end, {args.workers} workers: {wall:.1f} s wall, {fps:.0f} frames/s"
            f" ({fps / TARGET_FPS:.2f}x the {TARGET_FPS} frames/s target; pool start included)"
        )
        hours = FULL_GRID_FRAMES / fps / 3600
        print(f"projected full GRID ({FULL_GRID_FRAMES / 1e6:.1f} M frames): {hours:.1f} h")
        # the machine is shared: CPU seconds say what two uncontended cores would do
        cpu_fps = args.workers * frames / cpu
        print(
            f"CPU time: {cpu:.1f} s ({1000 * cpu / frames:.2f} ms/frame, workers and parent),"
            f" i.e. {cpu_fps:.0f} frames/s on {args.workers} free cores"
            f" ({cpu_fps / TARGET_FPS:.2f}x target), full GRID in"
            f" {FULL_GRID_FRAMES / cpu_fps / 3600:.1f} h"
        )

        # per stage, one core, on the first 8 clips (warm models)
        utts = load_corpus(corpus)[:8]
        track_video(utts[0].video)
        aligner = get_aligner("pocketsphinx")
        stage = {"decode+detect/track+fit": 0.0, "audio load+features": 0.0, "alignment": 0.0}
        nfr = 0
        for u in utts:  # CPU time of this process: contention does not inflate it
            t = time.process_time()
            tr = track_video(u.video)
            stage["decode+detect/track+fit"] += time.process_time() - t
            t = time.process_time()
            x = load_audio(u.audio)
            features(x)
            stage["audio load+features"] += time.process_time() - t
            t = time.process_time()
            aligner.align(x, u.transcript, u.words)
            stage["alignment"] += time.process_time() - t
            nfr += tr.n_frames
        total = sum(stage.values())
        for name, s in stage.items():
            print(f"one core, {name}: {1000 * s / nfr:.2f} ms/frame CPU ({100 * s / total:.0f} %)")
        print(f"one core, all stages: {nfr / total:.0f} frames/s of CPU time")
        print(f"cpu count: {os.cpu_count()}, load average (1 min): {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
