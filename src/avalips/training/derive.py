"""A data-driven phoneme → viseme map (``avalips visemes derive``), in the spirit of Bear and
Harvey: phonemes whose aligned mouth shapes are visually confusable share a class.

1. Targets of DESIGN step 6 (aligned to the avatar, rest-normalised) give every valid frame a
   mouth shape: the 20 mouth points minus ``Pr(B_0)``'s, over the frame's inter-ocular
   distance. Frames take the phone of the forced alignment.
2. Each phone with enough frames gets its mean shape; every frame is classified to the
   nearest phone mean, which gives a confusion matrix ``C[p, q]`` (share of p's frames that
   look most like q).
3. Starting from one class per phone, the two classes with the highest mean symmetric
   confusion are merged, vowels only with vowels and consonants only with consonants, until
   ``classes`` (silence included) remain. Phones too rare to measure join the class holding
   most of their Oculus viseme-mates (else the largest class of their kind).
4. Each class needs a shape on the avatar: the class's mean aligned lip shape is fitted as a
   non-negative mix of the avatar's ARKit-style shapes (non-negative least squares on the
   projected mouth points of ``B_0 + Σ w_i D_i``). The weights are written into the map
   (``"shapes"``), so any ARKit-style avatar realises a derived map.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from avalips.avatar import as_avatar
from avalips.avatar.core import project
from avalips.avatar.recipe import ARKIT_NAMES, arkit_delta
from avalips.core.errors import AvalipsError, check_output, require, write_atomic
from avalips.core.face68 import MOUTH, iod
from avalips.core.phonemes import DEFAULT_MAP, PHONES, VisemeMap, load_viseme_map
from avalips.training.dataset import check_store, open_store
from avalips.training.targets import make_targets

MIN_FRAMES = 15  # a phone with fewer frames is too rare to measure
SPEECH_SHAPES = ("jaw", "mouth", "cheek", "tongue")  # ARKit shapes a viseme may use (no blinks)
VOWELS = frozenset("AA AE AH AO AW AY EH ER EY IH IY OW OY UH UW".split())


# ---------------------------------------------------------------- non-negative least squares


def nnls(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``argmin_{x ≥ 0} ‖A x − b‖``: ``A [M, K]``, ``b [M]`` → ``x [K]`` (scipy's
    Lawson-Hanson active-set solver; scipy comes with the ``train`` extra)."""
    optimize = require("scipy.optimize", "train")
    x, _ = optimize.nnls(np.asarray(A, np.float64), np.asarray(b, np.float64))
    return x


# ---------------------------------------------------------------- the map


def phone_shapes(records, P0: np.ndarray, normalisation: str = "rest", align: str = "rigid"):
    """Per-frame mouth shapes ``[F, 40]`` (fraction of IOD, relative to ``P0``), their phone
    ids ``[F]``, and the same in avatar units relative to ``P0`` (``[F, 20, 2]``)."""
    records = list(records)
    targets, _ = make_targets(records, P0, normalisation=normalisation, subset=align)
    shapes, phones, deltas = [], [], []
    for r in records:
        t = targets[r.id].astype(np.float64)
        v = np.asarray(r.valid, bool) & np.isfinite(t).all(axis=(1, 2))
        scale = iod(t[v])
        d = t[v][:, MOUTH] - P0[MOUTH]
        deltas.append(d)
        shapes.append(d.reshape(len(d), -1) / scale[:, None])
        phones.append(np.asarray(r.phones)[v])
    return np.concatenate(shapes), np.concatenate(phones).astype(int), np.concatenate(deltas)


def confusion(shapes: np.ndarray, phones: np.ndarray, ids: list[int]) -> np.ndarray:
    """Nearest-mean confusion ``C [n, n]`` among phone ``ids`` (rows sum to 1)."""
    means = np.stack([shapes[phones == p].mean(axis=0) for p in ids])
    C = np.zeros((len(ids), len(ids)))
    for i, p in enumerate(ids):
        x = shapes[phones == p]
        d = ((x[:, None, :] - means[None]) ** 2).sum(-1)
        C[i] = np.bincount(d.argmin(1), minlength=len(ids)) / len(x)
    return C


def cluster(C: np.ndarray, groups: list[int], n_clusters: int) -> list[list[int]]:
    """Average-linkage merging on symmetric confusion, only within equal ``groups``."""
    S = (C + C.T) / 2
    clusters = [[i] for i in range(len(C))]
    while len(clusters) > n_clusters:
        best, pair = -1.0, None
        for a in range(len(clusters)):
            for b in range(a + 1, len(clusters)):
                if groups[clusters[a][0]] != groups[clusters[b][0]]:
                    continue
                s = S[np.ix_(clusters[a], clusters[b])].mean()
                if s > best:
                    best, pair = s, (a, b)
        if pair is None:
            raise AvalipsError(
                f"cannot merge to {n_clusters} classes with vowels and consonants kept apart"
            )
        a, b = pair
        clusters[a] = clusters[a] + clusters[b]
        del clusters[b]
    return clusters


def derive_map(
    records, P0: np.ndarray, n_classes: int, *, name: str = "derived", min_frames: int = MIN_FRAMES
):
    """A VisemeMap with ``n_classes`` classes (silence included) derived from ``records``.

    Returns ``(VisemeMap, info)``; ``info`` holds frames per phone and the class mean shapes
    (avatar units, relative to ``P0``, ``[20, 2]`` each) for the shape fit.
    """
    if n_classes < 3:
        raise AvalipsError(
            f"--classes {n_classes}: need at least 3 (silence, a vowel, a consonant)"
        )
    shapes, phones, deltas = phone_shapes(records, P0)
    counts = np.bincount(phones, minlength=len(PHONES))
    seen = [i for i in range(1, len(PHONES)) if counts[i] >= min_frames]
    if len(seen) < n_classes - 1:
        raise AvalipsError(
            f"only {len(seen)} phones have {min_frames}+ frames in the records: "
            f"cannot make {n_classes} classes"
        )
    groups = [int(PHONES[p] in VOWELS) for p in seen]
    if len(set(groups)) < 2:
        raise AvalipsError("the records need both vowels and consonants to derive a map")
    C = confusion(shapes, phones, seen)
    clusters = cluster(C, groups, n_classes - 1)
    # consonant classes first, then vowels; within each, the most frequent first
    clusters.sort(key=lambda c: (groups[c[0]], -sum(counts[seen[i]] for i in c)))
    phone_class = {"sil": 0}
    names = ["sil"]
    nc = nv = 0
    for c in clusters:
        if groups[c[0]]:
            nv += 1
            names.append(f"V{nv}")
        else:
            nc += 1
            names.append(f"C{nc}")
        for i in c:
            phone_class[PHONES[seen[i]]] = len(names) - 1
    oculus = load_viseme_map(DEFAULT_MAP)
    for p in PHONES[1:]:
        if p in phone_class:
            continue
        mates = [q for q in phone_class if q != "sil" and oculus.class_of(q) == oculus.class_of(p)]
        kind = p in VOWELS
        mates = [q for q in mates if (q in VOWELS) == kind]
        if mates:
            votes = np.bincount([phone_class[q] for q in mates])
            phone_class[p] = int(votes.argmax())
        else:
            same = [k for k, n in enumerate(names) if n.startswith("V" if kind else "C")]
            phone_class[p] = same[0]
    reasons = {
        p: f"{int(counts[i])} frames"
        + ("" if counts[i] >= min_frames else ", too few: joined its Oculus mates")
        for i, p in enumerate(PHONES)
    }
    vmap = VisemeMap(
        name=name,
        classes=tuple(names),
        phone_to_class=phone_class,
        source=f"derived from {len(shapes)} aligned frames by nearest-mean confusion "
        "(Bear & Harvey style)",
        reasons=reasons,
    )
    class_of = vmap.phone_ids_to_classes(phones)
    means = {
        k: deltas[class_of == k].mean(axis=0) for k in range(1, len(names)) if (class_of == k).any()
    }
    info = {
        "frames_per_phone": {PHONES[i]: int(counts[i]) for i in range(len(PHONES))},
        "class_means": means,
        "confusion_phones": [PHONES[p] for p in seen],
    }
    return vmap, info


# ---------------------------------------------------------------- class shapes on the avatar


def _arkit_basis(avatar):
    """ARKit names the avatar has, and their projected landmark deltas ``[K, 68, 2]``."""
    mesh = avatar.meshes[avatar.landmark_mesh]
    idx = avatar.landmark_vertices()
    names, basis = [], []
    for a in ARKIT_NAMES:
        if not a.startswith(SPEECH_SHAPES):
            continue
        d = arkit_delta(mesh.targets, a)
        if d is not None:
            names.append(a)
            basis.append(project(np.asarray(d, np.float64), idx))
    if not names:
        raise AvalipsError(
            f"{avatar.source or avatar.name}: no ARKit-style shapes to build classes from"
        )
    return names, np.stack(basis)


def fit_class_shapes(avatar, class_means: dict, classes: tuple) -> tuple[dict, dict]:
    """Per class, non-negative ARKit weights whose projected mouth best matches the class's
    mean aligned lip shape (``[20, 2]`` relative to ``Pr(B_0)``). Returns
    ``({class: {arkit name: weight}}, {class: residual as % of the shape's norm})``."""
    names, basis = _arkit_basis(avatar)
    A = basis[:, MOUTH].reshape(len(names), -1).T
    shapes, resid = {}, {}
    for k, mean in class_means.items():
        b = np.asarray(mean).ravel()
        w = nnls(A, b)
        cls = classes[k]
        shapes[cls] = {n: round(float(x), 4) for n, x in zip(names, w, strict=True) if x > 1e-4}
        resid[cls] = float(100 * np.linalg.norm(A @ w - b) / max(np.linalg.norm(b), 1e-12))
    return shapes, resid


def recipe_projection(avatar, vmap, shapes: dict) -> np.ndarray:
    """``P [N+1, 68, 2]`` for a map whose classes are ARKit mixes: ``Pr(B_0 + Σ w_i D_i)``."""
    names, basis = _arkit_basis(avatar)
    P0 = project(avatar.shape_positions(avatar.silence_target), avatar.landmark_vertices())
    out = [P0]
    for cls in vmap.classes[1:]:
        mix = shapes.get(cls)
        if mix is None:
            raise AvalipsError(f"viseme map '{vmap.name}': no shape recipe for class '{cls}'")
        unknown = [n for n in mix if n not in names]
        if unknown:
            raise AvalipsError(
                f"{avatar.source or avatar.name}: cannot realise class '{cls}' of "
                f"'{vmap.name}': no shape {', '.join(unknown)}"
            )
        out.append(P0 + sum(w * basis[names.index(n)] for n, w in mix.items()))
    return np.stack(out)


def neutral_projection(avatar) -> np.ndarray:
    return project(avatar.shape_positions(avatar.silence_target), avatar.landmark_vertices())


def derive(prepared, output, n_classes: int = 12, avatar="default", store=None) -> dict:
    """Derive a map from a prepared store and write it (with class shapes) to ``output``."""
    out = check_output(output)
    if n_classes < 3:
        raise AvalipsError(
            f"--classes {n_classes}: need at least 3 (silence, a vowel, a consonant)"
        )
    av = as_avatar(avatar)
    store = store or open_store(prepared)
    check_store(store, prepared, av)
    P0 = neutral_projection(av)
    try:
        vmap, info = derive_map(store.records, P0, n_classes, name=Path(output).stem)
    except AvalipsError as exc:
        raise AvalipsError(f"{prepared}: {exc}") from None
    shapes, resid = fit_class_shapes(av, info["class_means"], vmap.classes)
    d = vmap.to_dict()
    d["shapes"] = shapes
    d["derivation"] = {
        "method": "nearest-mean confusion of aligned mouth shapes, average-linkage merging "
        "within vowels and within consonants; class shapes by NNLS on the avatar's ARKit shapes",
        "prepared": str(prepared),
        "avatar": {"name": av.name, "sha256": av.sha256},
        "frames_per_phone": info["frames_per_phone"],
        "shape_fit_residual_pct": {k: round(v, 2) for k, v in resid.items()},
    }
    write_atomic(out, (json.dumps(d, indent=1) + "\n").encode())
    return d


def cli_derive(args) -> int:
    d = derive(args.prepared, args.output, args.classes, args.avatar)
    print(f"{args.output}: {len(d['classes'])} classes")
    for k, c in enumerate(d["classes"]):
        members = [e["phone"] for e in d["phones"] if e["viseme"] == c]
        fit = d["derivation"]["shape_fit_residual_pct"].get(c)
        tail = "" if fit is None else f"   (shape fit residual {fit:.0f} %)"
        print(f"{k:2d} {c:4s} {' '.join(members)}{tail}")
    return 0
