"""Network compute: the numpy light engine beside the torch reference and onnxruntime.

One thread everywhere (OMP/OpenBLAS/MKL threads 1, torch.set_num_threads(1), onnxruntime
intra/inter-op 1), batch 1, a DESIGN-size model (4 conv layers × 256 channels, LSTM 256,
15 classes; random weights: the arithmetic does not depend on their values), or ``--model``'s
trained one, on the features of 60 s of real speech (../shared/data/speech/speech_long.flac,
repeated if shorter).

Prints per-frame streaming compute (median and p99 over every frame of the 60 s) and the
offline real-time factor (60 s of audio / compute time of the whole pass) for each.
Features are computed once beforehand; their cost is bench_audio's.

    .venv/bin/python bench/bench_engine.py [--repeats R] [--no-onnx] [--model NAME|DIR]
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
import warnings  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("AVALIPS_SHARED", ROOT.parent / "shared"))
SPEECH = SHARED / "data" / "speech" / "speech_long.flac"
SECONDS = 60.0


def _speech_features(seconds: float) -> np.ndarray:
    from avalips.core.audio import features, load_audio
    from avalips.core.timebase import SAMPLE_RATE

    x = load_audio(SPEECH)
    n = int(seconds * SAMPLE_RATE)
    x = np.tile(x, -(-n // len(x)))[:n]
    return features(x)


def _per_frame(step, frames: np.ndarray) -> np.ndarray:
    """Seconds of each call ``step(frame)`` over ``frames`` [T, 65] (after a warm-up)."""
    for row in frames[:50]:
        step(row)
    out = np.empty(len(frames))
    clock = time.perf_counter
    for i, row in enumerate(frames):
        t0 = clock()
        step(row)
        out[i] = clock() - t0
    return out


def _best_of(fn, repeats: int) -> tuple[float, float]:
    """Best wall and best CPU seconds of ``fn()`` over ``repeats`` runs (after one warm-up)."""
    fn()
    wall = cpu = float("inf")
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall = min(wall, time.perf_counter() - t0)
        cpu = min(cpu, time.process_time() - c0)
    return wall, cpu


def _report_step(label: str, times: np.ndarray) -> float:
    med, p99 = np.median(times) * 1e3, np.percentile(times, 99) * 1e3
    print(
        f"streaming step, {label}: median {med:.3f} ms/frame, p99 {p99:.3f} ms/frame "
        f"({40.0 / med:.0f}x real time at 40 ms/frame)"
    )
    return med


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=5, help="offline passes (best is kept)")
    ap.add_argument("--no-onnx", action="store_true", help="skip onnxruntime")
    ap.add_argument("--model", help="a model name or folder (default: DESIGN size, random)")
    args = ap.parse_args()

    import torch

    from avalips.network.checkpoint import (
        ModelConfig,
        load_checkpoint,
        save_checkpoint,
        tiny_random,
    )
    from avalips.network.engine import Engine
    from avalips.network.model import AvalipsNet

    torch.set_num_threads(1)
    torch.manual_seed(0)
    feats = _speech_features(SECONDS)
    n_frames = len(feats)
    tmp = Path(tempfile.mkdtemp(prefix="avalips-bench-"))
    if args.model:
        ckpt = load_checkpoint(args.model)
        net = AvalipsNet(ckpt.config).load_tensors(ckpt.tensors, args.model)
        label = f"{args.model}, sha256 {ckpt.sha256[:12]}"
    else:
        net = AvalipsNet(ModelConfig()).eval()
        ckpt = save_checkpoint(
            tmp / "design",
            net.cfg,
            net.state_tensors(),
            viseme_map=tiny_random().viseme_map,
            feature_mean=feats.mean(0),
            feature_std=feats.std(0) + 1e-3,
        )
        label = "DESIGN size, random weights"
    load = os.getloadavg()[0]
    print(f"machine: {os.cpu_count()} CPUs, load average {load:.1f} (other jobs inflate p99)")
    print(
        f"model: {label} ({sum(v.size for v in ckpt.tensors.values()) / 1e6:.2f} M "
        f"weights), {n_frames} frames = {SECONDS:.0f} s of speech, 1 thread, batch 1"
    )

    # --- streaming, one frame at a time
    engine = Engine(ckpt)
    state = [engine.init_state(1)]

    def np_step(row):
        _, state[0] = engine.step(row[None], state[0])

    med_np = _report_step("numpy engine", _per_frame(np_step, feats))

    mean = torch.from_numpy(ckpt.feature_mean)
    inv_std = torch.from_numpy(1.0 / ckpt.feature_std)
    t_state = [net.init_state(1)]

    def torch_step(row):
        x = (torch.from_numpy(row)[None] - mean) * inv_std
        _, t_state[0] = net.step(x, t_state[0])

    with torch.inference_mode():
        med_torch = _report_step("torch", _per_frame(torch_step, feats))
    print(f"streaming step, numpy vs torch: {med_torch / med_np:.2f}x faster")

    med_ort = None
    if not args.no_onnx:
        import onnxruntime as ort

        from avalips.network.onnx_export import export_onnx, state_names

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            path = export_onnx(ckpt, tmp / "design.onnx")
        so = ort.SessionOptions()
        so.intra_op_num_threads = so.inter_op_num_threads = 1
        sess = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        names = state_names(ckpt.config)
        o_state = [dict(zip(names, engine.init_state(1), strict=True))]

        def ort_step(row):
            out = sess.run(None, {"features": row[None], **o_state[0]})
            o_state[0] = dict(zip(names, out[1:], strict=True))

        med_ort = _report_step("onnxruntime", _per_frame(ort_step, feats))
        print(f"streaming step, numpy vs onnxruntime: {med_ort / med_np:.2f}x faster")

    # --- offline, the whole 60 s at once
    os.environ["AVALIPS_ENGINE_THREADS"] = "1"
    t_np, c_np = _best_of(lambda: engine.run(feats), args.repeats)
    del os.environ["AVALIPS_ENGINE_THREADS"]  # the default: convolutions a block ahead
    t_np2, c_np2 = _best_of(lambda: engine.run(feats), args.repeats)
    x = torch.from_numpy((feats - ckpt.feature_mean) / ckpt.feature_std).float()[None]
    with torch.inference_mode():
        t_torch, c_torch = _best_of(lambda: net(x), args.repeats)
        torch.set_num_threads(2)
        t_torch2, c_torch2 = _best_of(lambda: net(x), args.repeats)
        torch.set_num_threads(1)
    for label, wall, cpu in (
        ("numpy engine, 1 thread", t_np, c_np),
        ("numpy engine, 2 threads (convolutions a block ahead; its default)", t_np2, c_np2),
        ("torch, 1 thread", t_torch, c_torch),
        ("torch, 2 threads", t_torch2, c_torch2),
    ):
        print(
            f"offline, {label}: {wall * 1e3:.1f} ms wall ({SECONDS / wall:.0f}x real time), "
            f"{cpu * 1e3:.1f} ms CPU for {SECONDS:.0f} s of features"
        )
    print(
        f"offline, numpy vs torch at 1 thread: {t_torch / t_np:.2f}x faster (wall), "
        f"{c_torch / c_np:.2f}x (CPU)"
    )
    print(
        f"offline, numpy vs torch at 2 threads: {t_torch2 / t_np2:.2f}x faster (wall), "
        f"{c_torch2 / c_np2:.2f}x (CPU)"
    )
    # --- the product's two paths end to end: animate() a 60 s file with either engine
    import soundfile as sf

    from avalips.runtime.inference import animate

    x, rate = sf.read(SPEECH, dtype="float32", frames=int(SECONDS * 16000))
    clip = tmp / "clip.flac"
    sf.write(clip, x, rate)
    torch.set_num_threads(os.cpu_count() or 1)  # torch's own default
    e2e = {}
    for name in ("numpy", "torch"):
        e2e[name] = _best_of(lambda n=name: animate(clip, model=ckpt, avatar=None, engine=n), 3)
        wall, cpu = e2e[name]
        print(
            f"offline end to end (animate, {len(x) / rate:.0f} s file, --engine {name}): "
            f"{wall * 1e3:.0f} ms wall ({len(x) / rate / wall:.0f}x real time), "
            f"{cpu * 1e3:.0f} ms CPU"
        )
    print(
        f"offline end to end, numpy vs torch engine: {e2e['torch'][0] / e2e['numpy'][0]:.2f}x "
        "faster (wall)"
    )
    if med_ort is not None:
        # onnxruntime has the step graph only: offline is the step run over every frame.
        print(
            f"offline, onnxruntime (step graph per frame): {med_ort * n_frames:.0f} ms "
            f"(median step × frames) ({SECONDS / (med_ort * n_frames / 1e3):.0f}x real time)"
        )
        choice = "numpy" if med_np <= med_ort else "onnxruntime"
        print(
            f"light engine by measurement: {choice} (step median numpy {med_np:.3f} ms, "
            f"onnxruntime {med_ort:.3f} ms)"
        )


if __name__ == "__main__":
    main()
