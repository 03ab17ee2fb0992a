"""The prepared-store loader: arrays back as written, speaker-disjoint splits."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avalips.core.errors import AvalipsError
from avalips.training.dataset import MANIFEST, open_store, record_path, save_npz
from avalips.training.prepare import store_config


def _store(root, speakers):
    rows, rng = [], np.random.default_rng(0)
    for spk, n in speakers.items():
        for i in range(n):
            uid, t = f"u{i:03d}", 10 + i
            meta = {"id": uid, "speaker": spk}
            save_npz(
                record_path(root, spk, uid),
                features=rng.normal(size=(t, 65)).astype(np.float32),
                landmarks=rng.normal(size=(t, 68, 2)).astype(np.float32),
                valid=np.ones(t, bool),
                phones=np.zeros(t, np.int16),
                meta=np.array(json.dumps(meta)),
            )
            rows.append({"id": uid, "speaker": spk, "status": "ok", "reason": "", "frames": t,
                         "valid_frames": t, "align_method": "pocketsphinx"})  # fmt: skip
    rows.append({"id": "bad", "speaker": "s9", "status": "skipped", "reason": "no face",
                 "frames": 0, "valid_frames": 0, "align_method": None})  # fmt: skip
    (root / "store.json").write_text(json.dumps(store_config("pocketsphinx")))
    (root / MANIFEST).write_text("".join(json.dumps(r) + "\n" for r in rows))
    return rows


def test_loads_arrays_as_written(tmp_path):
    _store(tmp_path, {"s1": 3})
    store = open_store(tmp_path)
    assert [r.id for r in store.records] == ["u000", "u001", "u002"]  # skipped rows left out
    assert len(store.manifest) == 4 and store.config["aligner"] == "pocketsphinx"
    r = store.records[2]
    with np.load(record_path(tmp_path, "s1", "u002")) as z:
        np.testing.assert_array_equal(r.features, z["features"])
        np.testing.assert_array_equal(r.landmarks, z["landmarks"])
    assert r.n_frames == 12 and r.phones.dtype == np.int16 and r.meta["speaker"] == "s1"


def test_split_by_speaker(tmp_path):
    _store(tmp_path, {f"s{k}": 10 for k in range(10)})
    store = open_store(tmp_path)
    train, val, test = store.split(seed=1, fractions=(0.8, 0.1, 0.1))
    spk = [{r.speaker for r in part} for part in (train, val, test)]
    assert not (spk[0] & spk[1]) and not (spk[0] & spk[2]) and not (spk[1] & spk[2])
    assert (len(train), len(val), len(test)) == (80, 10, 10)
    again = store.split(seed=1, fractions=(0.8, 0.1, 0.1))
    assert [r.id for r in again[1]] == [r.id for r in val]
    two = open_store(_two(tmp_path))
    tr, va, te = two.split(seed=0)
    assert tr and va and not te  # two speakers: one trains, one validates


def _two(tmp_path):
    root = tmp_path / "two"
    root.mkdir()
    _store(root, {"a": 5, "b": 5})
    return root


def test_split_one_speaker_by_utterance(tmp_path):
    _store(tmp_path, {"s1": 20})
    store = open_store(tmp_path)
    train, val, test = store.split(seed=3, fractions=(0.7, 0.15, 0.15))
    ids = [r.id for r in train + val + test]
    assert sorted(ids) == sorted(r.id for r in store.records)  # a partition
    assert (len(train), len(val), len(test)) == (14, 3, 3)
    assert [r.id for r in store.split(seed=4)[0]] != [r.id for r in store.split(seed=3)[0]]


def test_errors(tmp_path):
    with pytest.raises(AvalipsError, match="not a prepared store"):
        open_store(tmp_path)
    _store(tmp_path, {"s1": 1})
    record_path(tmp_path, "s1", "u000").write_bytes(b"junk")
    with pytest.raises(AvalipsError, match="u000.npz"):
        open_store(tmp_path)
    with pytest.raises(AvalipsError, match="fractions"):
        open_store(_two(tmp_path)).split(fractions=(0.5, 0.1))


@pytest.mark.parametrize(
    "damage, fault",
    [
        (lambda root: (root / "store.json").write_text("{not json"), "not a readable"),
        (lambda root: _edit_config(root, version=2), "newer avalips .store version 2"),
        (lambda root: _edit_config(root, format="something"), "not a prepared store"),
        (lambda root: (root / MANIFEST).write_text("{junk\n"), "corrupt manifest"),
    ],
)
def test_damaged_store_is_one_error_naming_it(tmp_path, damage, fault):
    _store(tmp_path, {"s1": 1})
    damage(tmp_path)
    with pytest.raises(AvalipsError, match=fault) as exc:
        open_store(tmp_path)
    assert str(tmp_path) in str(exc.value) and "\n" not in str(exc.value)


def test_a_file_is_not_a_store(tmp_path):
    (tmp_path / "x.wav").write_bytes(b"RIFF")
    with pytest.raises(AvalipsError, match=r"x\.wav: not a prepared store \(a file"):
        open_store(tmp_path / "x.wav")


def _edit_config(root, **changes):
    cfg = json.loads((root / "store.json").read_text())
    (root / "store.json").write_text(json.dumps({**cfg, **changes}))


def test_records_name_their_corpus_and_old_records_are_video(tmp_path):
    # the first stores' records carry neither meta "corpus" nor "video": GRID, with video
    _store(tmp_path, {"s1": 1})
    (old,) = open_store(tmp_path).records
    assert (old.corpus, old.video) == ("grid", True)
    t = 7
    meta = {"id": "a1", "speaker": "0001", "corpus": "speechocean762", "video": False}
    save_npz(
        record_path(tmp_path, "0001", "a1"),
        features=np.zeros((t, 65), np.float32),
        landmarks=np.full((t, 68, 2), np.nan, np.float32),
        valid=np.zeros(t, bool),
        phones=np.zeros(t, np.int16),
        meta=np.array(json.dumps(meta)),
    )
    with open(tmp_path / MANIFEST, "a") as f:
        f.write(json.dumps({"id": "a1", "speaker": "0001", "status": "ok", "frames": t}) + "\n")
    store = open_store(tmp_path)  # an audio-only record opens with the video layout
    new = next(r for r in store.records if r.id == "a1")
    assert (new.corpus, new.video, new.landmarks.shape) == ("speechocean762", False, (t, 68, 2))


def test_save_npz_writes_whole_files_only(tmp_path):
    """save_npz goes through errors.write_atomic: the arrays read back, no temporary file is
    left beside them, and an unwritable target is one error naming it."""
    path = tmp_path / "records" / "s1" / "u.npz"
    save_npz(path, features=np.arange(6.0).reshape(2, 3))
    with np.load(path) as z:
        np.testing.assert_array_equal(z["features"], np.arange(6.0).reshape(2, 3))
    assert sorted(p.name for p in path.parent.iterdir()) == ["u.npz"]
    (tmp_path / "dir.npz").mkdir()
    with pytest.raises(AvalipsError, match="dir.npz: is a folder"):
        save_npz(tmp_path / "dir.npz", x=np.zeros(1))
