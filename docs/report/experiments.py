"""Train, compare and ship the s1-only model (``grid-s1``, the default until issue 19); write its
evaluation report (docs/report/grid-s1/).

    OMP_NUM_THREADS=2 .venv/bin/python docs/report/experiments.py PHASE... [--prepared prepared]

Phases, in order: ``train`` (the runs below, each skipped when finished, resumed when killed),
``ship`` (the run best on validation → src/avalips/data/models/grid-s1/, with the run without
phoneme regularisation as its ablation), ``report`` (``avalips eval grid-s1`` with
``--report docs/report/grid-s1``), ``extras`` (normalisation rest/mean/none, augmentation under
perturbed playback, the ICT identity variant) → docs/report/experiments.md. Runs live under
runs/ (not in git).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import shutil
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
RUNS = ROOT / "runs"
SHIP = ROOT / "src" / "avalips" / "data" / "models" / "grid-s1"
REPORT = ROOT / "docs" / "report"
ICT = ROOT.parent / "shared" / "assets" / "ict-facekit" / "ict_face.npz"

SMALL = ["--channels=128", "--lstm-hidden=128", "--conv-layers=3"]
AUG = ["--aug-speed", "--aug-noise", "--aug-silence", "--aug-pitch", "--aug-formant"]
COMMON = ["--early-stop=15"]
# L_land is in avatar units (metres: the ICT face's IOD is 0.089), the phoneme terms in nats, so
# the DESIGN's λ1 = λ2 = 1 lets the phoneme terms outweigh the landmarks ~100 to 1 (measured: the
# validation lip error stalled at 3.1 % IOD, worse than the still face). λ is tuned on validation.
LAMBDA = ["--lambda1=0.01", "--lambda2=0.01"]
RUNS_TO_TRAIN = {  # name: (options, avatar), the first ones ship first
    "full128": (SMALL + LAMBDA, "default"),
    "full128_l0001": (SMALL + ["--lambda1=0.001", "--lambda2=0.001"], "default"),
    "noreg128": (SMALL + ["--no-phoneme-reg"], "default"),
    "full256": (["--lambda1=0.001", "--lambda2=0.001"], "default"),
    "noreg256": (["--no-phoneme-reg"], "default"),
    "aug128": (SMALL + LAMBDA + AUG, "default"),
    "mean128": (SMALL + LAMBDA + ["--normalisation=mean"], "default"),
    "none128": (SMALL + LAMBDA + ["--normalisation=none"], "default"),
    "ict_identity128": (SMALL + LAMBDA, "ict-identity"),
}
CANDIDATES = (
    "full128",
    "full128_l0001",
    "full256",
    "noreg128",
    "noreg256",
    "aug128",
)  # settings the default is chosen from
ICT_IDENTITY = {0: 2.0, 1: -1.5}  # identity modes and their weights of the variant


def ict_variant():
    """The default ICT avatar with another ICT identity (identity modes added to the neutral)."""
    from avalips.avatar import load_avatar

    av = load_avatar("default")
    z = np.load(ICT, allow_pickle=False)
    keep = np.concatenate([np.arange(0, 9409), np.arange(11248, 14062)])
    delta = sum(w * z["identity_deltas"][k].astype(np.float64) for k, w in ICT_IDENTITY.items())
    face = av.meshes[av.landmark_mesh]
    assert len(face.positions) == len(keep)
    new_face = dataclasses.replace(
        face, positions=(face.positions + 0.01 * delta[keep]).astype(np.float32)
    )
    meshes = list(av.meshes)
    meshes[av.landmark_mesh] = new_face
    tag = ",".join(f"{w:+g}*identity{k:03d}" for k, w in ICT_IDENTITY.items())
    sha = hashlib.sha256((av.sha256 + tag).encode()).hexdigest()
    return dataclasses.replace(av, name=f"ict {tag}", meshes=meshes, sha256=sha)


def _avatar(name):
    return ict_variant() if name == "ict-identity" else name


def run_done(name) -> bool:
    return (RUNS / name / "summary.json").exists()


def train_runs(prepared, only=None, threads=2):
    from avalips.training.train import parse_overrides, train

    for name, (opts, avatar) in RUNS_TO_TRAIN.items():
        if only and name not in only:
            continue
        if run_done(name):
            continue
        cfg = parse_overrides(COMMON + opts + [f"--threads={threads}"])
        resume = (RUNS / name / "last.pt").exists()
        print(f"== training {name}: {' '.join(COMMON + opts)} (avatar {avatar})", flush=True)
        train(
            prepared,
            RUNS / name,
            config=cfg,
            avatar=_avatar(avatar),
            resume=resume,
            progress=True,
            bar=False,
        )


def best_val(name) -> float:
    from avalips.training.train import read_log

    rows = read_log(RUNS / name / "log.csv")
    return min(rows, key=lambda r: r["val_land"])["val_lip_error_pct"]  # the kept checkpoint's


def ship():
    done = [c for c in CANDIDATES if run_done(c)]
    scores = {c: best_val(c) for c in done}
    choice = min(scores, key=scores.get)
    print("validation lip error (% IOD):", {k: round(v, 3) for k, v in scores.items()}, "→", choice)
    tmp = SHIP.with_name("default.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(RUNS / choice / "best", tmp)
    shutil.copy(RUNS / choice / "log.csv", tmp / "training_log.csv")
    # the ablation: the best run of the other kind (with / without the phoneme head)
    chosen_reg = "noreg" not in choice
    others = [c for c in scores if ("noreg" not in c) != chosen_reg]
    if others:
        other = min(others, key=scores.get)
        label = "no-phoneme-reg" if chosen_reg else "phoneme-reg"
        abl = tmp / "ablations" / label
        shutil.copytree(RUNS / other / "best", abl)
        shutil.copy(RUNS / other / "log.csv", abl / "training_log.csv")
    card = SHIP / "MODEL_CARD.md"
    if card.exists():
        shutil.copy(card, tmp / "MODEL_CARD.md")
    (tmp / "selection.json").write_text(
        json.dumps(
            {
                "chosen": choice,
                "validation_lip_error_pct": scores,
                "runs": {k: RUNS_TO_TRAIN[k][0] for k in scores},
            },
            indent=1,
        )
        + "\n"
    )
    old = SHIP.with_name("default.old")
    shutil.rmtree(old, ignore_errors=True)
    if SHIP.exists():
        SHIP.rename(old)
    tmp.rename(SHIP)
    shutil.rmtree(old, ignore_errors=True)


def report(prepared):
    from avalips.cli import main

    rc = main(["eval", "grid-s1", str(prepared), "--report", str(REPORT / "grid-s1")])
    if rc:
        sys.exit(rc)


def _silence_weight(ckpt_path, prepared, avatar="default"):
    """Test-split lip error and the mean viseme weight Σ_{j≥1} α_j on rest frames (silence
    at least 80 ms from speech) for a run."""
    from avalips.training import evaluate as E
    from avalips.training.targets import rest_mask

    res = E.evaluate(
        ckpt_path,
        prepared,
        avatar=_avatar(avatar) if avatar != "default" else "default",
        perturb=False,
    )
    model = res.model
    net = E.load_net(res.ckpt)
    w, pp = [], []
    for i in res.ids:
        it = res.items[i]
        a, _ = E.model_alpha(net, res.ckpt, it.features)
        m = rest_mask(np.where(it.classes == 0, 0, 1), np.ones(len(a), bool))
        w.append(a[m, 1:].sum(1))
        pp.append(a[m, 1])
    return res, model.overall(), float(np.concatenate(w).mean()), float(np.concatenate(pp).mean())


def extras(prepared):
    from avalips.training import evaluate as E

    lines = [
        "# Further measurements",
        "",
        "Test split of the default model's split (seeded); "
        "all runs 3 conv × 128 channels, LSTM 128, phoneme regularisation with "
        "λ1 = λ2 = 0.01, early stop 15 (the shipped model: 4 × 256, λ = 0.001).",
        "",
    ]
    lines += [
        "## Target normalisation (DESIGN step 6)",
        "",
        "Each run is evaluated on targets made its own way; the still face and the floor "
        "are those of the same targets. Silence weight: mean Σ_{j≥1} α_j over test frames "
        "at least 80 ms inside a silence (0 = the neutral face); PP: α of viseme PP there.",
        "",
        "| normalisation | model lip error | still face | viseme floor | silence weight "
        "| α_PP in silence |",
        "|---|---|---|---|---|---|",
    ]
    for name, label in (
        ("full128", "rest (default)"),
        ("mean128", "mean of all frames"),
        ("none128", "none"),
    ):
        if not run_done(name):
            continue
        res, err, sil, pp = _silence_weight(RUNS / name, prepared)
        lines.append(
            f"| {label} | {err:.3f} | {res.still.overall():.3f} | "
            f"{res.floor.overall():.3f} | {sil:.3f} | {pp:.3f} |"
        )
    lines += [
        "",
        "## Augmentation under perturbed playback",
        "",
        "Lip error (% IOD) of each run on the test utterances played back as recorded and "
        "perturbed (features recomputed from the perturbed audio).",
        "",
    ]
    rows = []
    for name, label in (
        ("full128", "no augmentation"),
        ("aug128", "speed + noise + silence + pitch + formant"),
    ):
        if not run_done(name):
            continue
        res = E.evaluate(RUNS / name, prepared, perturb=True)
        model = res.model
        rows.append((label, model.overall(), res.perturbed))
    if rows:
        keys = list(rows[0][2])
        lines.append("| training | as recorded | " + " | ".join(keys) + " |")
        lines.append("|---|---|" + "---|" * len(keys))
        for label, e, p in rows:
            lines.append(f"| {label} | {e:.3f} | " + " | ".join(f"{p[k]:.3f}" for k in keys) + " |")
    if run_done("ict_identity128"):
        var = ict_variant()
        lines += [
            "",
            "## Another avatar geometry: an ICT identity variant",
            "",
            f"Avatar: the ICT face with {var.name.removeprefix('ict ')}. Targets aligned to and "
            "normalised by this avatar's neutral; the default model's outputs (viseme weights) "
            "drive it unchanged, or a model is trained for its geometry.",
            "",
            "| model | lip error (% IOD) |",
            "|---|---|",
        ]
        reuse = E.evaluate(RUNS / "full128", prepared, avatar=var, perturb=False)
        own = E.evaluate(RUNS / "ict_identity128", prepared, avatar=var, perturb=False)
        m_reuse = reuse.model.overall()
        m_own = own.model.overall()
        lines += [
            f"| still face | {reuse.still.overall():.3f} |",
            f"| default model reused (trained on the default avatar) | {m_reuse:.3f} |",
            f"| trained for this avatar | {m_own:.3f} |",
            f"| viseme floor | {reuse.floor.overall():.3f} |",
            "",
            f"Gain of training for the target geometry: {m_reuse - m_own:+.3f} points of IOD.",
        ]
    (REPORT / "experiments.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("phases", nargs="+", choices=["train", "ship", "report", "extras"])
    ap.add_argument("--prepared", default=str(ROOT / "prepared"))
    ap.add_argument("--only", nargs="*")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    import torch

    torch.set_num_threads(a.threads)
    for phase in a.phases:
        if phase == "train":
            train_runs(a.prepared, a.only, a.threads)
        elif phase == "ship":
            ship()
        elif phase == "report":
            report(a.prepared)
        else:
            extras(a.prepared)


if __name__ == "__main__":
    main()
