"""Phone alignment (DESIGN step 2) against a reference alignment and GRID's word timings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avalips.core.audio import load_audio
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import PHONE_FOLDS, PHONES, load_viseme_map, normalize_phone
from avalips.training.align import (
    Interval,
    TranscriptMismatch,
    UnknownWord,
    aligner_names,
    distribute_phones,
    get_aligner,
    phone_errors,
    phones_per_frame,
    read_lab,
    read_pocketsphinx_json,
    read_textgrid,
)
from avalips.training.corpus import Word, load_corpus

pytest.importorskip("pocketsphinx")


@pytest.fixture(scope="module")
def arctic(speech_dir):
    return (
        load_audio(speech_dir / "arctic_a0009.wav"),
        (speech_dir / "arctic_a0009.txt").read_text(),
        read_lab(speech_dir / "arctic_a0009_phone.lab"),
    )


def test_lab_reader_reads_the_reference(arctic):
    ref = arctic[2]
    # 40 labels: pau + 38 phones + pau; the current phone is between '-' and '+'
    assert [p.label for p in ref.phones[:4]] == ["sil", "HH", "IY", "T"]
    assert len(ref.phones) == 40 and ref.phones[0].start == 0.0
    assert ref.phones[1].start == pytest.approx(0.13)  # 1 300 000 × 100 ns


def test_onsets_match_the_arctic_reference(arctic):
    audio, text, ref = arctic
    al = get_aligner("pocketsphinx").align(audio, text)
    assert al.method == "pocketsphinx"
    hyp = [p for p in al.phones if p.label != "sil"]
    want = [p for p in ref.phones if p.label != "sil"]
    assert [p.label for p in hyp] == [p.label for p in want]  # all 38 phones
    err = np.array([abs(h.start - r.start) for h, r in zip(hyp, want, strict=True)]) * 1000
    print(f"arctic_a0009 onset error: mean {err.mean():.1f} ms, median {np.median(err):.1f} ms,"
          f" max {err.max():.1f} ms")  # fmt: skip
    # NOTES measured mean 12 ms, median 10 ms, all within 50 ms: a 10 ms frame step and the
    # label's own precision make ~1 frame the floor; a broken aligner is off by 100s of ms
    assert err.mean() < 20 and np.median(err) <= 15 and err.max() <= 50
    # phones tile the clip, ordered, without gaps
    assert al.phones[0].start == 0.0
    assert al.phones[-1].end == pytest.approx(len(audio) / 25000)
    for a, b in zip(al.phones, al.phones[1:], strict=False):
        assert a.end == pytest.approx(b.start) and a.end > a.start


def test_word_boundaries_agree_with_grid(grid_dir):
    utts = load_corpus(grid_dir)[::40][:12]
    aligner = get_aligner("pocketsphinx")
    inner, methods = [], []
    for u in utts:
        al = aligner.align(load_audio(u.audio), u.transcript, u.words)
        methods.append(al.method)
        assert al.method.startswith("pocketsphinx"), (u.id, al.info)
        assert [w.label for w in al.words] == [w.word for w in u.words]
        inner += [abs(a.start - w.start) for a, w in zip(al.words[1:], u.words[1:], strict=True)]
        # outer edges: never more than EDGE_TOLERANCE_S outside GRID's speech
        assert al.words[0].start >= u.words[0].start - 0.06 - 1e-9
        assert al.words[-1].end <= u.words[-1].end + 0.06 + 1e-9
    dev = np.array(inner) * 1000
    print(f"GRID inner word boundaries vs forced alignment: mean {dev.mean():.1f} ms, "
          f"median {np.median(dev):.1f} ms, max {dev.max():.0f} ms, "
          f"within 60 ms {np.mean(dev <= 60):.1%}")  # fmt: skip
    # NOTES: on all 790 clips inner boundaries differ by 20 ms on average (GRID's own timings
    # are automatic too); 10 ms frames and GRID's 10 ms grid make ~10-20 ms the floor
    assert np.mean(dev) < 30 and np.mean(dev <= 60) > 0.9 and dev.max() <= 150


def test_bad_grid_timings_fall_back_to_the_corpus_words(grid_dir):
    u = load_corpus(grid_dir)[0]
    audio = load_audio(u.audio)
    shifted = [Word(w.word, w.start + 0.3, w.end + 0.3) for w in u.words]
    al = get_aligner("pocketsphinx").align(audio, u.transcript, shifted)
    assert al.method == "word-timings"
    assert set(al.info["failed"]) == {"pocketsphinx", "pocketsphinx-wide"}
    # each word's dictionary phones share its interval evenly: "bin" = B IH N
    b, ih, n = (p for p in al.phones if shifted[0].start <= p.start < shifted[0].end)
    assert [b.label, ih.label, n.label] == ["B", "IH", "N"]
    assert b.start == shifted[0].start and n.end == pytest.approx(shifted[0].end)
    assert ih.end - ih.start == pytest.approx((shifted[0].end - shifted[0].start) / 3)


def test_transcript_that_does_not_match_is_refused(arctic, speech_dir):
    audio = arctic[0]
    with pytest.raises(TranscriptMismatch, match="does not match"):
        get_aligner("pocketsphinx").align(audio, (speech_dir / "jfk.txt").read_text())


def test_unknown_words_get_a_guessed_pronunciation(arctic):
    audio, text, _ = arctic
    al = get_aligner("pocketsphinx").align(audio, text.replace("Gregson", "Grogzon"))
    assert al.info["guessed_words"] == ["grogzon"]
    assert "grogzon" in [w.label for w in al.words]


def test_distribute_phones_and_frames():
    words = [Word("bin", 0.1, 0.4), Word("at", 0.5, 0.6)]
    al = distribute_phones(words, 0.8)
    assert [(p.label, round(p.start, 3), round(p.end, 3)) for p in al.phones] == [
        ("sil", 0.0, 0.1),
        ("B", 0.1, 0.2),
        ("IH", 0.2, 0.3),
        ("N", 0.3, 0.4),
        ("sil", 0.4, 0.5),
        ("AE", 0.5, 0.55),
        ("T", 0.55, 0.6),
        ("sil", 0.6, 0.8),
    ]  # fmt: skip  (CMUdict: bin B IH N, at AE T)
    # frame t takes the phone covering t * 40 ms
    phones = [Interval("sil", 0, 0.1), Interval("B", 0.1, 0.21), Interval("IH", 0.21, 0.3)]
    ids = phones_per_frame(phones, 10)
    got = [PHONES[i] for i in ids]
    assert got == ["sil"] * 3 + ["B"] * 3 + ["IH"] * 2 + ["sil"] * 2  # 0.32 s: past the end
    assert ids.dtype == np.int16 and PHONES[0] == "sil"


def test_textgrid_long_and_short(tmp_path):
    def tier(k, name, intervals):
        out = f'    item [{k}]:\n        class = "IntervalTier"\n        name = "{name}"\n'
        out += f"        xmin = 0\n        xmax = 1.0\n        intervals: size = {len(intervals)}\n"
        for i, (a, b, text) in enumerate(intervals, 1):
            out += f"        intervals [{i}]:\n            xmin = {a}\n            xmax = {b}\n"
            out += f'            text = "{text}"\n'
        return out

    long = tmp_path / "a.TextGrid"
    long.write_text(
        'File type = "ooTextFile"\nObject class = "TextGrid"\n\nxmin = 0\nxmax = 1.0\n'
        "tiers? <exists>\nsize = 2\nitem []:\n"
        + tier(1, "words", [(0, 0.3, ""), (0.3, 1.0, "hi")])
        + tier(2, "phones", [(0, 0.3, "sil"), (0.3, 0.5, "HH"), (0.5, 1.0, "AY1")])
    )
    short = tmp_path / "b.TextGrid"
    short.write_text(
        '"ooTextFile"\n"TextGrid"\n0\n1.0\n<exists>\n1\n"IntervalTier"\n"phones"\n0\n1.0\n3\n'
        '0\n0.3\n""\n0.3\n0.5\n"hh"\n0.5\n1.0\n"ay"\n'
    )
    want = [("sil", 0.0, 0.3), ("HH", 0.3, 0.5), ("AY", 0.5, 1.0)]
    for path in (long, short):
        al = read_textgrid(path)
        assert [(p.label, p.start, p.end) for p in al.phones] == want
    assert [(w.label, w.start, w.end) for w in read_textgrid(long).words] == [("hi", 0.3, 1.0)]
    bad = tmp_path / "c.TextGrid"
    bad.write_text("hello")
    with pytest.raises(AvalipsError, match="c.TextGrid"):
        read_textgrid(bad)


def test_pocketsphinx_json(tmp_path):
    path = tmp_path / "a.json"
    doc = {"b": 0.0, "d": 1.0, "p": 1, "t": "hi", "w": [
        {"b": 0.0, "d": 0.3, "p": 1, "t": "<sil>", "w": [
            {"b": 0.0, "d": 0.3, "p": 1, "t": "SIL"}]},
        {"b": 0.3, "d": 0.7, "p": 1, "t": "hi(2)", "w": [
            {"b": 0.3, "d": 0.2, "p": 1, "t": "HH"}, {"b": 0.5, "d": 0.5, "p": 1, "t": "AY"}]},
    ]}  # fmt: skip
    path.write_text(json.dumps(doc) + "\n")
    al = read_pocketsphinx_json(path)
    got = [(p.label, p.start, round(p.end, 6)) for p in al.phones]
    assert got == [("sil", 0.0, 0.3), ("HH", 0.3, 0.5), ("AY", 0.5, 1.0)]
    assert [(w.label, w.start, w.end) for w in al.words] == [("hi", 0.3, 1.0)]


def test_registry():
    assert {"pocketsphinx", "textgrid", "pocketsphinx-json", "lab"} <= set(aligner_names())
    with pytest.raises(AvalipsError, match="unknown aligner"):
        get_aligner("nope")


def test_file_aligner_reads_beside_the_source(speech_dir, arctic):
    audio, _, ref = arctic
    al = get_aligner("lab").align(audio, "", source=speech_dir / "arctic_a0009.wav")
    assert al.method == "lab" and al.phones[:-1] == ref.phones[:-1]
    # the last silence is stretched to the end of the audio
    assert al.phones[-1].end == pytest.approx(len(audio) / 25000)
    assert al.phones[-1].end > ref.phones[-1].end


def test_phone_errors_known_answers():
    # hand-counted Levenshtein distances
    assert phone_errors([], []) == 0
    assert phone_errors("K AE T".split(), "K AE T".split()) == 0
    assert phone_errors("K AE T".split(), "B AE T".split()) == 1  # one substitution
    assert phone_errors("K AE T S".split(), "K AE T".split()) == 1  # one insertion
    assert phone_errors("AE T".split(), "K AE T".split()) == 1  # one deletion
    assert phone_errors("T AE K".split(), "K AE T".split()) == 2
    assert phone_errors([], "K AE T".split()) == 3 and phone_errors("K".split(), []) == 1


def test_corpus_lexicon_supplies_missing_words(arctic):
    audio, text, ref = arctic
    text = text.replace("Gregson", "Grugzon")  # not in CMUdict: the lexicon has it
    gregson = ("G", "R", "EH", "G", "S", "AH", "N")  # CMUdict's "gregson"
    al = get_aligner("pocketsphinx").align(audio, text, lexicon=[("grugzon", gregson)])
    assert al.info["lexicon_words"] == ["grugzon"] and al.info["guessed_words"] == []
    # with the right pronunciation every phone matches the reference again (38 of 38)
    hyp = [p.label for p in al.phones if p.label != "sil"]
    assert hyp == [p.label for p in ref.phones if p.label != "sil"]


def test_a_word_in_no_dictionary_is_refused_when_guessing_is_off(arctic):
    audio, text, _ = arctic
    with pytest.raises(UnknownWord, match="'grigzon' is in neither"):
        get_aligner("pocketsphinx").align(audio, text.replace("Gregson", "Grigzon"), guess=False)
    # a word guessed earlier in this process is refused too, not reused silently
    get_aligner("pocketsphinx").align(audio, text.replace("Gregson", "Grogzin"))
    with pytest.raises(UnknownWord, match="'grogzin'"):
        get_aligner("pocketsphinx").align(audio, text.replace("Gregson", "Grogzin"), guess=False)


def test_aligner_importers_and_viseme_maps_fold_phones_by_one_table(tmp_path):
    # every extra symbol an HTS/TIMIT label file may carry, through the aligner's .lab reader
    extra = sorted(PHONE_FOLDS)
    lab = tmp_path / "x.lab"
    lab.write_text("".join(f"{i} {i + 1} {p.lower()}\n" for i, p in enumerate(extra)))
    got = [p.label for p in read_lab(lab).phones]
    folded = [PHONE_FOLDS[p] for p in extra]
    # _tidy merges neighbouring silences: compare with the same merge applied to the table
    want = [p for i, p in enumerate(folded) if not (p == "sil" and i and folded[i - 1] == "sil")]
    assert got == want
    assert dict(zip(extra, folded, strict=True))["DX"] == "T"  # the flap, as CMUdict writes it
    vmap = load_viseme_map("oculus15")
    for p in extra:
        # a viseme map reads a label through normalize_phone, so through the same table
        assert vmap.class_of(p) == vmap.class_of(PHONE_FOLDS[p]), p
        assert normalize_phone(p) == PHONE_FOLDS[p]


def test_the_aligner_and_the_viseme_maps_read_the_same_fold_table(tmp_path, monkeypatch):
    """One object, not two equal tables: a fold added to phonemes.PHONE_FOLDS reaches the
    aligner's label readers and the viseme maps alike, and align.py keeps no table of its own
    (two copies once disagreed: DX -> D in one, DX -> T in the other)."""
    from avalips.training import align

    monkeypatch.setitem(PHONE_FOLDS, "XQ", "B")  # a symbol no corpus writes
    lab = tmp_path / "x.lab"
    lab.write_text("0 1 sil\n1 2 xq\n2 3 sil\n")
    assert [p.label for p in read_lab(lab).phones] == ["sil", "B", "sil"]
    vmap = load_viseme_map("oculus15")
    assert vmap.class_of("XQ") == vmap.class_of("B") == vmap.classes.index("PP")
    tables = [n for n, v in vars(align).items() if isinstance(v, dict) and "DX" in v]
    assert tables == ["PHONE_FOLDS"] or tables == [], tables
    assert getattr(align, "PHONE_FOLDS", PHONE_FOLDS) is PHONE_FOLDS
