"""Training on several stores: audio-only records, per-corpus splits, weighted speaker draws,
L_land in IOD units and the viseme agreement of validation."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from _synthetic import FakeAvatar, FakeMap, make_store, train_config
from avalips.core.errors import AvalipsError

torch = pytest.importorskip("torch")

from avalips.training import losses as L  # noqa: E402
from avalips.training import train as T  # noqa: E402


def _audio_store(n_spk=6, per_spk=3, T_=30, seed=1):
    """Audio-only records as `prepare` writes them for speechocean762: no landmark frame,
    meta video false, the corpus's own train/test split by speaker."""
    base = make_store(n_utt=n_spk * per_spk, T=T_, seed=seed)
    for i, r in enumerate(base.records):
        spk = f"so{i // per_spk:02d}"
        r.id, r.speaker = f"so_{i:03d}", spk
        r.landmarks = np.full_like(r.landmarks, np.nan)
        r.valid = np.zeros(T_, bool)
        split = "test" if (i // per_spk) % 3 == 2 else "train"
        r.meta = json.dumps({"corpus": "speechocean762", "video": False, "corpus_split": split})
    return SimpleNamespace(records=base.records, path="audio", info={})


_cfg = train_config


def _utts(cfg=None):
    cfg = cfg or _cfg()
    av = FakeAvatar()
    grid, _ = T.load_utterances(make_store(n_utt=10), FakeMap(), av.P[0], cfg)
    audio, norms = T.load_utterances(_audio_store(), FakeMap(), av.P[0], cfg)
    return grid, audio, norms


def test_audio_only_records_have_no_targets_no_norm_and_keep_their_classes():
    grid, audio, norms = _utts()
    assert norms == {}  # no rest shape without landmarks
    assert all(not u.video and not u.valid.any() and u.corpus == "speechocean762" for u in audio)
    assert all(u.video and u.valid.all() and u.corpus == "grid" for u in grid)
    assert all(np.isfinite(u.targets).all() for u in audio)  # NaN replaced before the loss
    assert any((u.classes > 0).any() for u in audio)


def test_each_corpus_keeps_its_own_split():
    grid, audio, _ = _utts()
    cfg = _cfg(val_speakers=0.25)
    both = T.split_sources(grid + audio, cfg)
    alone = T.split_ids([(u.id, u.speaker) for u in grid], cfg.seed, 0.2, 0.2)
    for k in ("train", "val", "test"):  # adding a corpus leaves GRID's split as it was
        assert [i for i in both[k] if not i.startswith("so_")] == alone[k]
    spk = {u.id: u.speaker for u in audio}
    test_spk = {spk[i] for i in both["test"] if i in spk}
    assert test_spk == {u.speaker for u in audio if u.extra["corpus_split"] == "test"}
    train_spk = {spk[i] for i in both["train"] if i in spk}
    val_spk = {spk[i] for i in both["val"] if i in spk}
    assert len(val_spk) == 1 and not (val_spk & train_spk) and not (test_spk & train_spk)


def test_a_corpus_without_a_split_of_its_own_is_split_by_utterance():
    # prepare writes corpus_split, gender and age as null for GRID (meta as in a real
    # record): its one speaker must still get validation and test utterances
    store = make_store(n_utt=10)
    for r in store.records:
        r.meta = json.dumps({"corpus": "grid", "corpus_split": None, "gender": None, "age": None})
    cfg = _cfg()
    grid, _ = T.load_utterances(store, FakeMap(), FakeAvatar().P[0], cfg)
    assert all(u.extra == {} for u in grid)
    split = T.split_sources(grid, cfg)
    assert split == T.split_ids([(u.id, u.speaker) for u in grid], cfg.seed, 0.2, 0.2)
    assert len(split["val"]) == 2 and len(split["test"]) == 2


def test_draws_weigh_sources_then_speakers_equally():
    grid, audio, _ = _utts()
    # one GRID speaker with 10 utterances, 6 audio speakers with 3 each
    p = T.draw_weights(grid + audio, _cfg(source_weights="grid=3,speechocean762=1"))
    assert p.sum() == pytest.approx(1.0)
    assert p[: len(grid)].sum() == pytest.approx(0.75)  # 3 : 1
    by_spk: dict[str, float] = {}
    for u, w in zip(audio, p[len(grid) :], strict=True):
        by_spk[u.speaker] = by_spk.get(u.speaker, 0.0) + w
    assert np.allclose(list(by_spk.values()), 0.25 / 6)
    with pytest.raises(AvalipsError, match="librispeech"):
        T.draw_weights(grid, _cfg(source_weights="librispeech=1"))
    for bad in ("grid", "grid=-1", "grid=nan", "=2"):
        with pytest.raises(AvalipsError, match="source-weights"):
            T.parse_source_weights(bad)


def test_land_loss_in_iod_units_is_the_avatar_unit_loss_over_the_iod():
    rng = np.random.default_rng(0)
    P = torch.tensor(rng.normal(size=(3, 68, 2)), dtype=torch.float32)
    alpha = torch.softmax(torch.tensor(rng.normal(size=(2, 5, 3)), dtype=torch.float32), -1)
    target = torch.tensor(rng.normal(size=(2, 5, 68, 2)), dtype=torch.float32)
    valid = torch.ones(2, 5, dtype=torch.bool)
    metres = L.land_loss(alpha, target, valid, P)
    # the same scene in centimetres: avatar and targets 100x, IOD 100x → the same loss
    cm = L.land_loss(alpha, target * 100, valid, P * 100, iod=100.0)
    assert float(cm) == pytest.approx(float(metres), rel=1e-5)


def test_training_on_two_stores_learns_and_reports_agreement_per_corpus(tmp_path):
    best = T.train(
        ["grid", "audio"],
        tmp_path / "run",
        config=_cfg(epochs=12, lambda1=1.0, lambda2=1.0, val_speakers=0.25),
        avatar=FakeAvatar(),
        viseme_set=FakeMap(),
        progress=False,
        store=[make_store(n_utt=10), _audio_store()],
    )
    log = T.read_log(tmp_path / "run" / "log.csv")
    assert {"val_agreement", "val_agreement_grid", "val_agreement_speechocean762"} <= set(log[0])
    # the synthetic classes are plain in the features: agreement rises well above chance
    assert max(r["val_agreement_speechocean762"] for r in log) > 0.6
    summary = json.loads((best / "config.json").read_text())["training"]["corpora"]
    assert summary["speechocean762"]["video"] is False and summary["grid"]["video"] is True
    assert summary["speechocean762"]["test"][1] == 2  # speakers so02, so05 held out


def test_agreement_counts_speech_frames_whose_largest_weight_is_the_class():
    class Oracle(torch.nn.Module):
        """Predicts each frame's class exactly (one-hot), and silence as class 2."""

        def forward(self, x):
            cls = self.cls
            a = torch.nn.functional.one_hot(torch.where(cls == 0, 2, cls), 3).float()
            return a, torch.log(a.clamp_min(1e-6))

    grid, audio, _ = _utts()
    net = Oracle()
    mean, std = np.zeros(65, np.float32), np.ones(65, np.float32)
    items = audio[:4]
    net.cls = T.pad_batch(items, mean, std)[3]
    P = torch.tensor(FakeAvatar().P, dtype=torch.float32)
    val = T.evaluate_split(net, items, mean, std, P, (0.0, 0.0), 4, "cpu")
    assert val["agreement"] == 1.0  # silence frames are not counted
    net.cls = torch.where(net.cls == 1, 2, net.cls)  # now class 1 frames are called 2
    val = T.evaluate_split(net, items, mean, std, P, (0.0, 0.0), 4, "cpu")
    speech = np.concatenate([u.classes for u in items]) > 0
    ones = np.concatenate([u.classes for u in items]) == 1
    assert val["agreement"] == pytest.approx(1 - ones.sum() / speech.sum())


def test_stream_norm_reaches_the_checkpoint_and_the_training_input(tmp_path):
    from avalips.network.checkpoint import load_checkpoint

    best = T.train(
        "synthetic",
        tmp_path / "run",
        config=_cfg(epochs=2, stream_norm="ema:tau_s=2"),
        avatar=FakeAvatar(),
        viseme_set=FakeMap(),
        progress=False,
        store=make_store(n_utt=10),
    )
    sn = load_checkpoint(best).config.stream_norm
    assert sn is not None and sn.tau_s == 2.0
    with pytest.raises(AvalipsError, match="stream_norm"):
        T.parse_overrides(["--stream-norm=ema:tau_s=zero"])


def test_class_mean_targets_average_each_class_over_video_frames():
    grid, audio, _ = _utts()
    av = FakeAvatar()
    tpl = T.class_mean_targets(grid + audio, 3, av.P[0])
    # the synthetic targets are the avatar's class shapes exactly (rest-normalised to P0)
    assert np.allclose(tpl, av.P, atol=1e-4)
    u = T.with_class_targets(audio[0], tpl)
    assert u.valid.all() and np.allclose(u.targets, av.P[audio[0].classes], atol=1e-4)
    assert T.with_class_targets(grid[0], tpl) is grid[0]


def test_the_opening_prior_is_kept_across_a_resume(tmp_path):
    """--reg-form=prior carries its running openings in last.pt: a run stopped after epoch 1
    and resumed ends where the run without a stop does (a resumed run that started its prior
    afresh would hold the audio-only frames to other openings, and its losses would differ)."""

    def run(name, epochs, resume=False):
        return T.train(
            ["grid", "audio"],
            tmp_path / name,
            config=_cfg(epochs=epochs, reg_form="prior", lambda2=1.0),
            avatar=FakeAvatar(),
            viseme_set=FakeMap(),
            resume=resume,
            progress=False,
            store=[make_store(n_utt=10), _audio_store()],
        )

    whole = run("whole", 3)
    run("stopped", 2)
    state = torch.load(tmp_path / "stopped" / "last.pt", weights_only=False)
    opening = state["opening_prior"]["opening"]
    assert torch.isfinite(opening).all() and ((opening >= 0) & (opening <= 1)).all()
    resumed = run("stopped", 3, resume=True)
    a, b = (T.read_log(p.parent / "log.csv") for p in (whole, resumed))
    assert [r["train_loss"] for r in a] == [r["train_loss"] for r in b]
