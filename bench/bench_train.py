"""Training speed: throughput (frames/s), seconds per epoch over the 790 GRID utterances, and
the time it took to train the shipped default model.

    .venv/bin/python bench/bench_train.py [PREPARED] [--epochs 2] [--threads 2] [--key=value ...]

Trains a few epochs of the default model's configuration on PREPARED (default: prepared/grid) in a
temporary run folder; extra --key=value options go to the trainer. An epoch over fewer
utterances is scaled to 790.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from avalips.network.checkpoint import DEFAULT_MODEL_DIR
from avalips.training.train import TrainConfig, parse_overrides, read_log, train

GRID_UTTERANCES = 790


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("prepared", nargs="?", default="prepared/grid")
    ap.add_argument("--epochs", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    args, extra = ap.parse_known_args()
    card = DEFAULT_MODEL_DIR / "config.json"
    base = TrainConfig()
    shipped = {}
    if card.exists():
        shipped = json.loads(card.read_text()).get("training", {})
        base = parse_overrides([], TrainConfig(**shipped.get("config", {})))
    cfg = parse_overrides(
        extra + [f"--epochs={args.epochs}", f"--threads={args.threads}", "--early-stop=1000"], base
    )
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        train(args.prepared, Path(tmp) / "run", config=cfg, progress=False)
        wall = time.perf_counter() - t0
        rows = read_log(Path(tmp) / "run" / "log.csv")
        n_train = len(json.loads((Path(tmp) / "run" / "config.json").read_text())["split"]["train"])
    steady = rows[1:] or rows  # the first epoch pays for warm-up
    sec = sum(r["seconds"] for r in steady) / len(steady)
    fps = sum(r["frames_per_s"] for r in steady) / len(steady)
    print(
        f"model: {cfg.conv_layers} conv x {cfg.channels} ch, LSTM {cfg.lstm_hidden}, "
        f"batch {cfg.batch_size}, "
        f"{args.threads} threads"
    )
    print(f"training throughput: {fps:.0f} frames/s (train + validation pass per epoch)")
    print(f"seconds per epoch: {sec:.1f} s over {n_train} training utterances")
    per_790 = sec * GRID_UTTERANCES / n_train
    print(
        f"seconds per epoch over {GRID_UTTERANCES} utterances: {per_790:.1f} s (target < 30 s: "
        f"{'met' if per_790 < 30 else 'NOT met'})"
    )
    print(f"bench wall time: {wall:.1f} s for {len(rows)} epochs incl. data loading")
    if shipped.get("train_seconds") is not None:
        print(
            f"time to train the default model: {shipped['train_seconds']:.0f} s "
            f"({shipped.get('epochs_run')} epochs, best at epoch {shipped.get('best_epoch')})"
        )
    else:
        print("time to train the default model: no trained default model installed")


if __name__ == "__main__":
    main()
