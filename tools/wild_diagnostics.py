"""Why a model does what it does on ../shared/data/wild: a diagnostic, not a score.

    .venv/bin/python tools/wild_diagnostics.py MODEL [MODEL ...] [--cache .cache/voices]

For each clip, as ``avalips eval --voices`` measures it (the model as ``animate`` runs it,
truth and prediction referenced to the clip's quiet frames), it prints:

- the lip error with the prediction's deviation from the neutral face scaled by 0, ¼, ½, ¾
  and 1 (0 is the still face);
- the ratio of the prediction's inner-lip opening deviation to the truth's ("std ratio": >1
  opens wider than the speaker, <1 less);
- the opening correlation with the prediction shifted by −4…+4 frames (is it an audio-video
  offset?);
- how far audio can explain the clip: the correlation of the truth's opening with the log RMS
  of each frame's own 40 ms of audio, and of the prediction's opening with it.

These figures are picked on the clips themselves, so they explain the report but must never
choose a model setting: data/wild is for validation only.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from avalips.avatar import load_avatar
from avalips.core.face68 import g, lip_error
from avalips.network.checkpoint import load_checkpoint
from avalips.training import voices as V
from avalips.training.targets import align_to_avatar

SCALES = (0.0, 0.25, 0.5, 0.75, 1.0)
LAGS = range(-4, 5)


def lagged(a: np.ndarray, b: np.ndarray, valid: np.ndarray, lag: int) -> float:
    """Correlation of ``a[t + lag]`` with ``b[t]`` over the frames valid in ``a``."""
    n = len(a)
    if lag >= 0:
        return V.correlation(a[lag:], b[: n - lag], valid[lag:])
    return V.correlation(a[: n + lag], b[-lag:], valid[: n + lag])


def clip_rows(model: str, wild: Path, cache: Path):
    ckpt = load_checkpoint(model)
    animator = V._Animator(ckpt)
    P = load_avatar("default").projection(ckpt.viseme_map)
    P0 = P[0]
    for path in sorted(wild.glob("*.mp4")):
        x, feats, rms = V._audio(path)
        pts, valid = V.wild_landmarks(path, cache)
        T = min(len(feats), len(valid))
        _, alpha = animator(feats, rms)
        aligned = align_to_avatar(pts[:T], P0, "rigid")
        valid = np.asarray(valid[:T], bool) & np.isfinite(aligned).all(axis=(1, 2))
        level = V.hop_rms(x, T)
        quiet = V.quiet_frames(level, valid)
        truth = V.reference(aligned, quiet, P0)
        pred = V.reference(g(alpha[:T], P), quiet, P0)
        errors = [lip_error(P0 + s * (pred - P0), truth, valid) for s in SCALES]
        o_truth, o_pred = V.mouth_opening(truth), V.mouth_opening(pred)
        ratio = np.std(o_pred[valid]) / np.std(o_truth[valid])
        corr = [lagged(o_truth, o_pred, valid, lag) for lag in LAGS]
        log_level = np.log(level + 1e-5)
        loud = (V.correlation(o_truth, log_level, valid), V.correlation(o_pred, log_level, valid))
        yield path.stem, errors, ratio, corr, loud


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--wild", type=Path, default=V.default_shared() / "data" / "wild")
    ap.add_argument("--cache", type=Path, default=Path(".cache/voices"))
    args = ap.parse_args()
    for model in args.models:
        print(
            f"{model}: lip error at scale {' '.join(map(str, SCALES))}; std ratio; "
            f"opening r at lag {LAGS.start}..{LAGS.stop - 1}; r with log RMS, truth / model"
        )
        for name, errors, ratio, corr, loud in clip_rows(model, args.wild, args.cache):
            print(
                f"  {name:14s} "
                + " ".join(f"{e:.2f}" for e in errors)
                + f"  {ratio:.2f}  "
                + " ".join(f"{c:+.2f}" for c in corr)
                + f"  {loud[0]:+.2f} / {loud[1]:+.2f}"
            )


if __name__ == "__main__":
    main()
