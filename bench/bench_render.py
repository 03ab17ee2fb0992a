"""Rendering speed at 512x512 on the shipped avatar: frames/s without and with H.264 encoding.

Target (issue 4): 25 frames/s or faster on this CPU (Mesa llvmpipe). Weights are a speech-like
stream (a few visemes active per frame). Run: .venv/bin/python bench/bench_render.py
"""

from __future__ import annotations

import os

# numpy's BLAS threads fight llvmpipe's on a small machine (NOTES.md); set before numpy loads.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

from avalips.avatar import load_avatar  # noqa: E402
from avalips.core.timebase import FPS  # noqa: E402
from avalips.runtime.render import Renderer, write_video  # noqa: E402


def speech_like(names: list[str], n: int, seed: int = 0) -> np.ndarray:
    """[n, K] weights: a smooth walk between random two-viseme mixes, 3 per second."""
    rng = np.random.default_rng(seed)
    keys = np.zeros((n // 8 + 2, len(names)), np.float32)
    for row in keys:
        a, b = rng.choice(len(names), 2, replace=False)
        row[a], row[b] = rng.uniform(0.3, 0.8), rng.uniform(0.0, 0.3)
    t = np.arange(n) / 8
    i = t.astype(int)
    f = (t - i)[:, None].astype(np.float32)
    return keys[i] * (1 - f) + keys[i + 1] * f


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--avatar", default="default")
    p.add_argument("--size", type=int, default=512)
    p.add_argument("--frames", type=int, default=250)
    args = p.parse_args()
    avatar = load_avatar(args.avatar)
    names = [n for n in avatar.target_names if n.startswith("viseme_")]
    weights = speech_like(names, args.frames)
    verts = sum(len(m.positions) for m in avatar.meshes)
    tris = sum(len(m.faces) for m in avatar.meshes)
    print(f"avatar {avatar.name}: {len(avatar.meshes)} meshes, {verts} vertices, {tris} triangles")
    for samples in (0, 4):
        with Renderer(avatar, size=args.size, samples=samples) as r:
            for _ in r.render_sequence(names, weights[:10]):
                pass  # warm-up: shader compile, first buffer uploads
            t0 = time.perf_counter()
            for _ in r.render_sequence(names, weights):
                pass
            render_fps = args.frames / (time.perf_counter() - t0)
            with tempfile.TemporaryDirectory() as tmp:
                t0 = time.perf_counter()
                write_video(Path(tmp) / "bench.mp4", r.render_sequence(names, weights))
                encode_fps = args.frames / (time.perf_counter() - t0)
        label = f"{args.size}x{args.size}, MSAA {samples}x"
        print(
            f"render {label}: {render_fps:.1f} frames/s ({render_fps / FPS:.2f}x the 25 fps target)"
        )
        print(
            f"render + H.264 encode {label}: {encode_fps:.1f} frames/s "
            f"({encode_fps / FPS:.2f}x the 25 fps target)"
        )


if __name__ == "__main__":
    main()
