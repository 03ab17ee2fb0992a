"""A tiny synthetic prepared store and avatar for training/evaluation tests.

The mouth opens with the loudness of a synthetic signal, so a model can learn it.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

N_PHONES = 40


def FakeMap():
    """A 3-class VisemeMap: silence, phone ids 1..19 → class A, 20.. → class B."""
    from avalips.core.phonemes import PHONES, VisemeMap

    p2c = {p: (0 if i == 0 else 1 if i < 20 else 2) for i, p in enumerate(PHONES)}
    return VisemeMap("fake3", ("sil", "A", "B"), p2c, source="test")


class FakeAvatar:
    name = "fake"
    sha256 = "0" * 64

    def __init__(self, seed=0):
        rng = np.random.default_rng(seed)
        base = rng.normal(0, 1, (68, 2))
        base[36], base[45] = (-1.0, 0.5), (1.0, 0.5)  # IOD = 2
        self.P = np.stack([base, base.copy(), base.copy()])
        self.P[1, 48:68, 1] += 0.2  # class A lifts the mouth
        self.P[2, 48:68, 1] -= 0.3  # class B opens it

    def projection(self, vmap):
        return self.P

    def missing_shapes(self, vmap):
        return []


def make_store(n_utt=12, T=30, seed=0, avatar=None, speakers=("s1",)):
    """Records whose landmarks follow the classes through the avatar (in pixels, y down)."""
    avatar = avatar or FakeAvatar()
    rng = np.random.default_rng(seed)
    records = []
    for i in range(n_utt):
        phones = np.zeros(T, np.int16)
        on = rng.integers(5, 10)
        for t in range(on, T - 5):
            phones[t] = 5 if (t // 4) % 2 else 25
        cls = FakeMap().phone_ids_to_classes(phones)
        up = avatar.P[cls]  # [T,68,2] avatar frame, rest = P0
        px = (up * 50 + [180, 140]) * np.array([1.0, -1.0])
        feats = rng.normal(0, 0.1, (T, 65)).astype(np.float32)
        feats[:, 0] += 3.0 * (cls == 1) - 3.0 * (cls == 2)
        feats[:, 1] += 2.0 * (cls > 0)
        records.append(
            SimpleNamespace(
                id=f"u{i:03d}",
                speaker=speakers[i % len(speakers)],
                features=feats,
                landmarks=px.astype(np.float32),
                valid=np.ones(T, bool),
                phones=phones,
                meta="{}",
            )
        )
    return SimpleNamespace(records=records, path="synthetic", info={})


def train_config(**kw):
    """A tiny, fast TrainConfig for the synthetic store (overrides in ``kw``)."""
    from avalips.training.train import TrainConfig

    base = dict(
        channels=16,
        lstm_hidden=16,
        conv_layers=2,
        epochs=6,
        batch_size=4,
        threads=1,
        val_fraction=0.2,
        test_fraction=0.2,
        early_stop=100,
        lr=1e-2,
    )
    base.update(kw)
    return TrainConfig(**base)
