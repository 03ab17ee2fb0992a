"""What the landmarks charge for viseme agreement, before any model: the viseme floor of the
GRID s1 test split with and without the aligned viseme forced to be its largest non-silent
weight. A diagnostic, not a score.

    .venv/bin/python tools/floor_agreement.py [--model multivoice] [--store prepared/grid]

The floor (``evaluate.viseme_floor``) is, per frame, the convex mix of the avatar's visemes
whose mouth points best fit the truth (least squares). Here, on every speech frame where its
``argmax_{j≥1} α_j`` is not the aligned class ``y``, the same fit is solved again under
``α_y ≥ α_k`` for every ``k ≥ 1`` (scipy's SLSQP). It prints the floor's own agreement, the
lip error of both floors (% IOD, over valid frames, as ``avalips eval``), and the lowest lip
error of a floor that agrees on a given share of the speech frames (the cheapest frames
forced first). ``--model`` only names the split (its test ids) and the viseme map. About
10 minutes on one core.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
from scipy.optimize import minimize

from avalips.avatar import as_avatar
from avalips.core.face68 import MOUTH, lip_error_frames
from avalips.network.checkpoint import load_checkpoint
from avalips.training import evaluate as E
from avalips.training.dataset import open_store
from avalips.training.train import projection_for


def agreeing_fit(A: np.ndarray, b: np.ndarray, y: int, start: np.ndarray) -> np.ndarray:
    """``argmin ‖A α − b‖²`` over the simplex with ``α_y ≥ α_k`` for every ``k ≥ 1``."""
    C = A.shape[1]
    cons = [{"type": "ineq", "fun": lambda a, k=k: a[y] - a[k]} for k in range(1, C) if k != y]
    cons.append({"type": "eq", "fun": lambda a: a.sum() - 1.0})
    fit = minimize(
        lambda a: np.sum((A @ a - b) ** 2), start, jac=lambda a: 2 * A.T @ (A @ a - b),
        bounds=[(0.0, 1.0)] * C, constraints=cons, method="SLSQP",
        options={"maxiter": 300, "ftol": 1e-14},
    )  # fmt: skip
    return fit.x


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", default="multivoice")
    ap.add_argument("--store", type=Path, default=Path("prepared/grid"))
    args = ap.parse_args()
    ckpt = load_checkpoint(args.model)
    vmap, tr = E._vmap(ckpt), ckpt.training
    P = np.asarray(projection_for(as_avatar("default"), vmap, tr.get("viseme_shapes")), np.float64)
    items, _ = E._items(open_store(args.store), tr, vmap, P, "rest", "rigid")
    A = P[:, MOUTH].reshape(len(P), -1).T
    free, forced, cost = [], [], []
    agree = speech = 0
    for i in (i for i in tr["test_ids"] if i in items):
        it = items[i]
        T = min(len(it.truth), len(it.classes))
        truth, ok, cls = it.truth[:T], it.valid[:T], it.classes[:T]
        alpha = E.viseme_floor(np.where(ok[:, None, None], truth, P[0]), P)
        agreeing, moved = alpha.copy(), np.zeros(T, bool)
        for t in np.flatnonzero(ok & (cls > 0)):
            y = int(cls[t])
            speech += 1
            if int(np.argmax(alpha[t, 1:])) + 1 == y:
                agree += 1
                continue
            moved[t] = True
            start = alpha[t].copy()
            start[y] = start[1:].max() + 1e-3
            agreeing[t] = agreeing_fit(A, truth[t][MOUTH].reshape(-1), y, start / start.sum())
        e_free = lip_error_frames(np.einsum("fc,cpd->fpd", alpha, P), truth)
        e_forced = lip_error_frames(np.einsum("fc,cpd->fpd", agreeing, P), truth)
        free.append(e_free[ok])
        forced.append(e_forced[ok])
        cost.append(e_forced[moved] - e_free[moved])
    free, forced, cost = np.concatenate(free), np.concatenate(forced), np.concatenate(cost)
    print(f"{speech} speech frames; the floor's agreement {100 * agree / speech:.1f} %")
    print(f"floor lip error {free.mean():.3f} % IOD; agreeing everywhere {forced.mean():.3f}")
    cheapest = np.sort(np.clip(cost, 0.0, None))
    for share in (0.3, 0.45, 0.55, 0.65, 0.72, 0.8, 0.9, 1.0):
        need = min(max(0, int(np.ceil(share * speech)) - agree), len(cheapest))
        lip = (free.sum() + cheapest[:need].sum()) / len(free)
        print(f"  agreeing on {100 * share:.0f} % of the speech frames: {lip:.3f}")


if __name__ == "__main__":
    main()
