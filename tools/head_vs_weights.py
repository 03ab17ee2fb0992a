"""Which visemes the phoneme head recognises on speechocean762's held-out speakers, against
which the weights pick: a diagnostic, not a score.

    .venv/bin/python tools/head_vs_weights.py MODEL [--store prepared/so762] [--every 12]

Over every ``--every``-th record of the prepared store (by id) whose speaker is in the corpus's
*test* split, for each aligned viseme class (speech frames only): the head's recall (its
argmax is the class) and the weights' (``argmax_{j≥1} α_j`` is the class, as
``avalips eval --voices`` counts agreement), each with the three classes picked most often.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from avalips.network.checkpoint import load_checkpoint
from avalips.network.engine import Engine
from avalips.training import voices as V


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("model")
    ap.add_argument("--store", type=Path, default=Path("prepared/so762"))
    ap.add_argument("--every", type=int, default=12)
    args = ap.parse_args()
    ckpt = load_checkpoint(args.model)
    engine, vmap = Engine(ckpt), ckpt.viseme_map
    split = V._read_table(V.default_shared() / "data" / "voices" / "speechocean762" / "split")
    rows = sorted(V._store_rows(args.store), key=lambda r: r["id"])[:: args.every]
    C = vmap.n_classes
    head, weights = np.zeros((C, C), np.int64), np.zeros((C, C), np.int64)
    n = 0
    for row in rows:
        rec = V._load(args.store, row)
        if V._corpus_split(rec, split) != "test":
            continue
        n += 1
        cls = vmap.phone_ids_to_classes(np.asarray(rec.phones))
        feats = np.asarray(rec.features, np.float32)
        alpha, p = engine.run(feats), engine.phone_probs(feats)
        T = min(len(cls), len(alpha))
        np.add.at(head, (cls[:T], p[:T].argmax(axis=1)), 1)
        np.add.at(weights, (cls[:T], alpha[:T, 1:].argmax(axis=1) + 1), 1)
    print(f"{args.model}: {n} held-out utterances; recall (the three classes picked most)")
    names = vmap.classes

    def top(row: np.ndarray) -> str:
        total = max(int(row.sum()), 1)
        return " ".join(f"{names[i]} {row[i] / total:.2f}" for i in np.argsort(-row)[:3])

    for c in range(1, C):
        total = max(int(head[c].sum()), 1)
        print(
            f"  {names[c]:3s} {int(head[c].sum()):6d} frames  head {head[c, c] / total:.2f}"
            f" ({top(head[c])})  weights {weights[c, c] / total:.2f} ({top(weights[c])})"
        )


if __name__ == "__main__":
    main()
