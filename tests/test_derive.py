"""The data-driven viseme map: phonemes with identical mouth shapes merge; class shapes are
recovered as the ARKit mixes that made them."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from avalips.core.phonemes import PHONES, load_viseme_map
from avalips.training import derive as D

GROUPS = {  # phones that share one mouth shape, and the ARKit mix that makes it
    ("B", "M", "P"): {"mouthPressLeft": 0.6, "mouthPressRight": 0.6},
    ("F", "V"): {"mouthRollLower": 0.8},
    ("AA", "AE"): {"jawOpen": 0.5},
    ("UW", "OW"): {"mouthPucker": 0.7, "mouthFunnel": 0.3},
}


def _records(P0, basis_of, rng, n_utt=12):
    recs = []
    seq = [p for g in GROUPS for p in g]
    for u in range(n_utt):
        frames, phones = [], []
        for _ in range(6):
            frames.append(P0)
            phones.append(0)
        for p in rng.permutation(seq):
            group = next(g for g in GROUPS if p in g)
            shape = P0 + basis_of(GROUPS[group])
            for _ in range(4):
                frames.append(shape + rng.normal(0, 2e-5, P0.shape))
                phones.append(PHONES.index(p))
        for _ in range(6):
            frames.append(P0)
            phones.append(0)
        px = (np.array(frames) * 2000 + [180, 140]) * [1.0, -1.0]
        recs.append(
            SimpleNamespace(
                id=f"u{u}",
                speaker="s1",
                landmarks=px,
                valid=np.ones(len(px), bool),
                phones=np.array(phones, np.int16),
            )
        )
    return recs


def test_nnls_is_scipys_on_a_hand_made_problem():
    """min (x-2)² + (y+1)² + (x+y-1)²: unconstrained (2, -1); with y ≥ 0 the optimum is on
    y = 0, where (x-2)² + (x-1)² is least at x = 1.5 (and the y-gradient, 1.5, is positive)."""
    scipy_opt = pytest.importorskip("scipy.optimize")
    A = np.array([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    b = np.array([2.0, -1.0, 1.0])
    np.testing.assert_allclose(D.nnls(A, b), [1.5, 0.0], atol=1e-12)
    rng = np.random.default_rng(0)
    A, b = rng.normal(size=(40, 12)), rng.normal(size=40)
    np.testing.assert_array_equal(D.nnls(A, b), scipy_opt.nnls(A, b)[0])


def test_derive_merges_identical_shapes_and_recovers_their_mixes(tmp_path):
    from avalips.avatar import load_avatar

    av = load_avatar("default")
    names, basis = D._arkit_basis(av)
    P0 = D.neutral_projection(av)

    def basis_of(mix):
        return sum(w * basis[names.index(n)] for n, w in mix.items())

    store = SimpleNamespace(records=_records(P0, basis_of, np.random.default_rng(1)))
    out = tmp_path / "map.json"
    d = D.derive("synthetic", out, n_classes=5, avatar=av, store=store)
    vmap = load_viseme_map(out)
    assert vmap.n_classes == 5 and vmap.classes[0] == "sil"
    for group in GROUPS:
        assert len({vmap.class_of(p) for p in group}) == 1, group
    assert len({vmap.class_of(g[0]) for g in GROUPS}) == 4
    # vowels and consonants never share a class, and every phone has one
    assert {vmap.classes[vmap.class_of("AA")][0], vmap.classes[vmap.class_of("B")][0]} == {"V", "C"}
    assert vmap.class_of("AH") != 0 and vmap.class_of("Z") != 0
    # each class's fitted mix reproduces its mean aligned lip shape, with the shapes that made it
    # dominant (alignment on the rigid points removes what a shape does to them, so the weights
    # are not exactly the generating ones)
    resid = d["derivation"]["shape_fit_residual_pct"]
    for group, mix in GROUPS.items():
        cls = vmap.classes[vmap.class_of(group[0])]
        assert resid[cls] < 3.0
        got = d["shapes"][cls]
        top = sorted(got, key=got.get, reverse=True)[: len(mix)]
        assert set(top) == set(mix), (cls, got)
    assert json.loads(out.read_text())["derivation"]["frames_per_phone"]["B"] == 12 * 4


def test_refuses_too_many_classes():
    from avalips.core.errors import AvalipsError

    rng = np.random.default_rng(2)
    P0 = rng.normal(0, 0.03, (68, 2))
    recs = _records(P0, lambda mix: rng.normal(0, 1e-3, (68, 2)), rng, n_utt=4)
    with pytest.raises(AvalipsError, match="cannot make 20 classes"):
        D.derive_map(recs, P0, 20)


def test_derive_refuses_bad_output_and_foreign_store_naming_them(tmp_path):
    from avalips.avatar import load_avatar
    from avalips.core.errors import AvalipsError

    with pytest.raises(AvalipsError, match=r"missing/map\.json: output folder .* does not exist"):
        D.derive(tmp_path / "no-store", tmp_path / "missing" / "map.json")  # before the store
    foreign = SimpleNamespace(records=[], config={"features": {"dim": 40}})
    with pytest.raises(AvalipsError, match=r"^other-store: records carry 40 features"):
        D.derive("other-store", tmp_path / "map.json", store=foreign)
    rng = np.random.default_rng(2)
    P0 = D.neutral_projection(load_avatar("default"))
    few = SimpleNamespace(records=_records(P0, lambda mix: rng.normal(0, 1e-3, (68, 2)), rng, 4))
    with pytest.raises(AvalipsError, match=r"^small-store: only \d+ phones"):
        D.derive("small-store", tmp_path / "map.json", n_classes=40, store=few)
    assert list(tmp_path.iterdir()) == []
