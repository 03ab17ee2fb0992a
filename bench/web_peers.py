"""The browser peers' lip error beside avalips-web's (issue 18), in the same browser.

    .venv/bin/python bench/web_peers.py [--prepared prepared/grid] [--fit 120] [--json out]

Every clip goes through headless Chromium (bench/web_bench.mjs's ``peers`` task):
avalips-web (``createLipSync``, each clip at its own rate: = ``avalips.animate`` within
1e-3), ``@met4citizen/headaudio`` 0.1.0 and ``wlipsync`` 1.3.1 (npm, bench/.peers/web; each
through its own AudioWorklet in an OfflineAudioContext, the clips one after another with
silence between, at 16 kHz, the rate both analyse at).

- headaudio's output is its viseme events eased by its own ``update(dt)`` (what a render loop
  applies to the avatar), replayed every 10 ms of audio time: 15 Oculus values.
- wlipsync ships no profile (uLipSync's are made by calibration in Unity), so one is made the
  way uLipSync calibrates, with wlipsync's own WebAssembly MFCC: 32 MFCC frames per class
  (A I U E O and silence, uLipSync's default set) from the middle halves of the aligned
  vowels of the fit utterances (s1's training split: AA AE AH AW AY → A, IY IH → I, UW → U,
  EH EY → E, AO OW → O, sil → silence), on uLipSync's default profile settings. Its output:
  each class's smoothed weight times the volume (what drives a face), per 512-sample block.
- Each output is placed at the centre of the audio it analysed (the latency compensated, as a
  DelayNode of that much would) and resampled to 25 fps.

Scoring: bench/compare.py's rules. A least-squares affine map from each system's outputs to
the 68 landmarks is fitted on ``--fit`` utterances of the s1 training split (compare.py's
draw) and never on anything else; lip error (% IOD) on the s1 test split through it, and on
../shared/data/wild through the same map, each wild clip referenced to its own quiet frames
as ``avalips eval --voices`` does (truth and prediction alike; validation only, nothing fitted
there). avalips-web is also scored through the avatar's projection g (its own mapping).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import soundfile as sf

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import compare  # noqa: E402
from bench_web import JS, ROOT, SHARED, _peers, _serve  # noqa: E402

WILD = SHARED / "data" / "wild"
PEER_RATE = 16000
CHUNK_CLIPS = 50  # clips per OfflineAudioContext render
LEAD_S, GAP_S = 1.0, 0.5  # silence before the first clip (the peers load their models) and between
CALIBRATION = {  # uLipSync's classes ← GRID's aligned phones
    "A": ("AA", "AE", "AH", "AW", "AY"),
    "I": ("IY", "IH"),
    "U": ("UW",),
    "E": ("EH", "EY"),
    "O": ("AO", "OW"),
    "-": ("sil",),
}
MIN_PHONE_S = 0.06


def _write(clips: Path, name: str, x: np.ndarray, sr: int) -> None:
    np.asarray(x, "<f4").tofile(clips / f"{name}.f32")
    (clips / f"{name}.json").write_text(json.dumps({"sr": int(sr)}))


def _chunks(items: list[tuple[str, np.ndarray]], prefix: str) -> tuple[list, dict]:
    """Clips one after another (16 kHz) → [(chunk name, samples, [(clip, t0, t1)])], and
    each clip's chunk and start."""
    out, where = [], {}
    for c in range(0, len(items), CHUNK_CLIPS):
        parts, spans, t = [np.zeros(int(LEAD_S * PEER_RATE), np.float32)], [], LEAD_S
        name = f"{prefix}{c // CHUNK_CLIPS}"
        for clip, x in items[c : c + CHUNK_CLIPS]:
            spans.append((clip, t, t + len(x) / PEER_RATE))
            where[clip] = (name, t)
            parts += [x, np.zeros(int(GAP_S * PEER_RATE), np.float32)]
            t += len(x) / PEER_RATE + GAP_S
        out.append((name, np.concatenate(parts), spans))
    return out, where


def _curve(rows: list, t0: float, dur: float, n: int) -> np.ndarray:
    """A peer's rows [t, values...] within one clip's span → [n, K] at 25 fps."""
    r = np.asarray(rows, float)
    keep = (r[:, 0] >= t0 - 0.2) & (r[:, 0] <= t0 + dur + 0.2)
    r = r[keep]
    return compare.resample_curve(r[:, 0] - t0, r[:, 1:], n)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--prepared", default=str(ROOT / "prepared" / "grid"), help="records store")
    ap.add_argument("--fit", type=int, default=120, help="training utterances for the maps")
    ap.add_argument("--cache", default=str(ROOT / ".cache" / "voices"), help="wild landmarks")
    ap.add_argument("--json", type=Path, help="also write the figures here")
    args = ap.parse_args()

    from avalips.avatar import load_avatar
    from avalips.core.audio import load_audio
    from avalips.core.face68 import g as g_np
    from avalips.core.face68 import lip_error
    from avalips.core.timebase import HOP
    from avalips.training import voices
    from avalips.training.evaluate import resolve_model
    from avalips.training.targets import align_to_avatar
    from avalips.training.train import projection_for

    peers = _peers()
    if not all(peers.values()):
        print(f"web_peers: browser peers missing: {peers}")
        return 1
    ckpt, _ = resolve_model("default")
    av = load_avatar("default")
    P = np.asarray(projection_for(av, ckpt.viseme_map, (ckpt.training or {}).get("viseme_shapes")))
    P0 = P[0]
    utts, train, test = compare.load_utterances(args.prepared, ckpt, P0)
    rng = np.random.default_rng(0)
    fit_ids = sorted(train[k] for k in rng.permutation(len(train))[: args.fit])
    ids = fit_ids + list(test)
    wild = sorted(p for p in WILD.iterdir() if p.suffix == ".mp4")
    print(f"web_peers: {len(fit_ids)} fit + {len(test)} test + {len(wild)} wild", file=sys.stderr)

    import soxr

    with tempfile.TemporaryDirectory() as tmp:
        www = Path(tmp) / "www"
        clips = www / "clips"
        clips.mkdir(parents=True)
        (www / "js").symlink_to(JS, target_is_directory=True)
        (www / "peers").mkdir()
        for name, pkg in peers.items():
            (www / "peers" / name).symlink_to(pkg, target_is_directory=True)
        (www / "page.html").write_text(
            '<!doctype html><meta charset=utf-8><link rel="icon" href="data:,"><title>p</title>'
        )
        grid16 = []
        for i in ids:
            x, sr = sf.read(compare.grid_wav(utts[i]), dtype="float32")
            _write(clips, i, x, sr)
            grid16.append((i, soxr.resample(x, sr, PEER_RATE).astype(np.float32)))
        wild16, wild25 = [], {}
        for p in wild:
            x = load_audio(p, sample_rate=PEER_RATE)
            _write(clips, f"wild_{p.stem}", x, PEER_RATE)
            wild16.append((f"wild_{p.stem}", x))
            wild25[p.stem] = load_audio(p)
        chunks, where = _chunks(grid16, "grid")
        wchunks, wwhere = _chunks(wild16, "wild")
        where.update(wwhere)
        for name, x, _ in chunks + wchunks:
            _write(clips, name, x, PEER_RATE)
        calibration = []
        for i in fit_ids:
            chunk, t = where[i]
            for ph, a, b in utts[i].intervals:
                cls = next((c for c, phs in CALIBRATION.items() if ph in phs), None)
                if cls and b - a >= MIN_PHONE_S:
                    q = (b - a) / 4
                    calibration.append([chunk, t + a + q, t + b - q, cls])
        index = {
            "native": [*ids, *(n for n, _ in wild16)],
            "chunks": [{"name": n, "sr": PEER_RATE, "clips": s} for n, _, s in chunks + wchunks],
            "calibration": calibration,
        }
        (clips / "peers.json").write_text(json.dumps(index))
        spans = {c: b - a for ch in index["chunks"] for c, a, b in ch["clips"]}
        server, url = _serve(www)
        try:
            load = os.getloadavg()[0]
            run = subprocess.run(
                ["node", str(HERE / "web_bench.mjs"), url, "peers", tmp],
                cwd=ROOT,
                capture_output=True,
                text=True,
                timeout=1800,
                env={**os.environ, "PEERS_INDEX": "peers.json", "CLIPS_DIR": str(clips)},
            )
            result = json.loads((Path(tmp) / "result.json").read_text())
        finally:
            server.terminate()
            server.wait(timeout=10)
    if run.returncode or result["errors"]:
        print(f"web_peers: browser run failed: {result['errors'][:5]} {run.stderr[-2000:]}")
        return 1

    def outputs(system: str, clip: str, n: int) -> np.ndarray:
        if system == "avalips-web":
            rows = np.asarray(result["avalips"][clip]["rows"], float)
            return compare.fit_frames(rows[:, 1:], n)
        chunk, t0 = where[clip]
        return _curve(result[system][chunk]["rows"], t0, spans[clip], n)

    systems = ("avalips-web", "headaudio", "wlipsync")
    maps, s1 = {}, {}
    for s in systems:
        out = {i: outputs(s, i, utts[i].n) for i in ids}
        maps[s] = compare.fit_affine(
            [out[i] for i in fit_ids],
            [utts[i].truth for i in fit_ids],
            [utts[i].valid for i in fit_ids],
        )
        s1[s] = compare.lip_error_over(
            {i: compare.apply_affine(maps[s], out[i]) for i in test}, utts, test
        )[0]
        if s == "avalips-web":
            s1["avalips-web (g)"] = compare.lip_error_over(
                {i: g_np(out[i], P) for i in test}, utts, test
            )[0]
    refs = {
        r["name"].split(" (")[0]: r["lip_error_pct"]
        for r in compare.references(utts, fit_ids, test, P)
    }

    wild_rows = []
    for p in wild:
        pts, valid = voices.wild_landmarks(p, Path(args.cache))
        x = wild25[p.stem]
        T = min(math.ceil(len(x) / HOP), len(valid))
        aligned = align_to_avatar(pts[:T], P0)
        valid = np.asarray(valid[:T], bool) & np.isfinite(aligned).all(axis=(1, 2))
        quiet = voices.quiet_frames(voices.hop_rms(x, T), valid)
        truth = voices.reference(aligned, quiet, P0)
        still = voices.reference(np.broadcast_to(P0, truth.shape), quiet, P0)
        row = {"clip": p.stem, "frames": T, "still": lip_error(still, truth, valid)}
        for s in systems:
            o = outputs(s, f"wild_{p.stem}", T)
            shapes = compare.apply_affine(maps[s], o)
            row[s] = lip_error(voices.reference(shapes, quiet, P0), truth, valid)
            if s == "avalips-web":
                g = voices.reference(g_np(o, P), quiet, P0)
                row["avalips-web (g)"] = lip_error(g, truth, valid)
        wild_rows.append(row)

    cal = result["calibration"]["counts"]
    print(
        f"s1: {len(test)} test utterances, maps fitted on {len(fit_ids)} training utterances "
        f"(compare.py's draw); data/wild: {len(wild)} clips; load average {load:.1f}; "
        f"wlipsync profile from {sum(cal.values())} MFCC frames of the fit utterances "
        f"({', '.join(f'{k}: {v}' for k, v in cal.items())}; 32 kept per class)"
    )
    print()
    cols = ["avalips-web (g)", "avalips-web", "headaudio", "wlipsync"]
    head = {
        "avalips-web (g)": "avalips-web, its own g",
        "avalips-web": "avalips-web, affine",
        "headaudio": "headaudio 0.1.0, affine",
        "wlipsync": "wlipsync 1.3.1, affine",
    }
    print("| lip error, % IOD | " + " | ".join(head[c] for c in cols) + " | still face |")
    print("|---|" + "---|" * (len(cols) + 1))

    def line(label: str, values: list[str], last: str) -> None:
        print(f"| {label} | " + " | ".join(values) + f" | {last} |")

    line("s1 test split", [f"{s1[c]:.3f}" for c in cols], f"{refs['still face']:.3f}")
    for r in wild_rows:
        label = f"wild {r['clip']} ({r['frames']} frames)"
        line(label, [f"{r[c]:.3f}" for c in cols], f"{r['still']:.3f}")
    mean = {c: float(np.mean([r[c] for r in wild_rows])) for c in [*cols, "still"]}
    line("wild, mean of the clips", [f"{mean[c]:.3f}" for c in cols], f"{mean['still']:.3f}")
    below = [f"{sum(r[c] < r['still'] for r in wild_rows)} of {len(wild_rows)}" for c in cols]
    line("wild clips below the still face", below, "")
    events = sum(r["events"] for r in result["headaudio"].values())
    print(
        f"\nreferences on the s1 test split: loudness alone {refs['loudness alone']:.3f}, "
        f"viseme floor {refs['viseme floor']:.3f}; headaudio: {events} viseme events"
    )
    if args.json:
        figures = {"s1": s1, "refs": refs, "wild": wild_rows, "calibration": result["calibration"]}
        args.json.write_text(json.dumps(figures))
    return 0


if __name__ == "__main__":
    sys.exit(main())
