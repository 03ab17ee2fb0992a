"""Corpus adapters: GRID as distributed (.mkv here, .mpg in the original) and plain folders."""

from __future__ import annotations

import pytest

from avalips.core.errors import AvalipsError
from avalips.training.corpus import (
    is_grid,
    is_speechocean762,
    load_corpus,
    read_grid_align,
    read_lexicon,
)


def test_shared_grid(grid_dir):
    utts = load_corpus(grid_dir)
    assert len(utts) == 790 and {u.speaker for u in utts} == {"s1"}
    u = utts[0]
    assert (u.id, u.key, u.problem) == ("bbaf2n", "s1/bbaf2n", None)
    assert u.video == u.audio == grid_dir / "s1" / "bbaf2n.mkv"
    assert u.transcript == "bin blue at f two now"
    # alignments/s1/bbaf2n.align: "23750 29500 bin" in 1/25 000 s, CRLF line ends
    assert (u.words[0].word, u.words[0].start, u.words[0].end) == ("bin", 0.95, 1.18)
    assert u.words[-1].word == "now" and u.words[-1].end == 53000 / 25000


def test_align_reader_keeps_silence_and_strips_crlf(grid_dir):
    words = read_grid_align(grid_dir / "alignments" / "s1" / "bbaf2n.align")
    assert [w.word for w in words] == ["sil", "bin", "blue", "at", "f", "two", "now", "sil"]
    assert words[-1].end == 74500 / 25000


def _grid_tree(root):
    (root / "s2").mkdir(parents=True)
    (root / "alignments" / "s2").mkdir(parents=True)
    (root / "audio" / "s2").mkdir(parents=True)
    for uid in ("aaa1a", "bbb2b", "ccc3c"):
        (root / "s2" / f"{uid}.mpg").write_bytes(b"")
    (root / "alignments" / "s2" / "aaa1a.align").write_bytes(b"0 100 sil\r\n100 900 bin\r\n")
    (root / "alignments" / "s2" / "bbb2b.align").write_bytes(b"0 100 sil\r\n100 900 sp\r\n")
    (root / "audio" / "s2" / "aaa1a.wav").write_bytes(b"")


def test_grid_layout_with_mpg_audio_and_missing_alignment(tmp_path):
    _grid_tree(tmp_path)
    assert is_grid(tmp_path)
    a, b, c = load_corpus(tmp_path, "grid")
    assert a.audio == tmp_path / "audio" / "s2" / "aaa1a.wav"  # the .wav wins over the track
    assert a.video.suffix == ".mpg" and a.transcript == "bin" and a.problem is None
    assert b.problem == "bbb2b.align: no words besides silence"
    assert c.problem == "missing alignment alignments/s2/ccc3c.align" and c.audio == c.video


def test_folder_layout(tmp_path):
    (tmp_path / "anna").mkdir()
    (tmp_path / "anna" / "one.mp4").write_bytes(b"")
    (tmp_path / "anna" / "one.txt").write_text("Hello,\n  world.\n")
    (tmp_path / "anna" / "two.mov").write_bytes(b"")
    (tmp_path / "anna" / "two.lab").write_text("good day")
    (tmp_path / "anna" / "three.mkv").write_bytes(b"")
    utts = load_corpus(tmp_path)
    assert [(u.speaker, u.id) for u in utts] == [
        ("anna", "one"),
        ("anna", "three"),
        ("anna", "two"),
    ]
    one, three, two = utts
    assert one.transcript == "Hello, world." and one.words is None and one.problem is None
    assert two.transcript == "good day"
    assert "no transcript" in three.problem


def test_bad_corpus(tmp_path):
    with pytest.raises(AvalipsError, match="not found"):
        load_corpus(tmp_path / "nope")
    with pytest.raises(AvalipsError, match="no videos or audio files"):
        load_corpus(tmp_path, "folder")
    bad = tmp_path / "x.align"
    bad.write_text("0 zz bin\n")
    with pytest.raises(AvalipsError, match="x.align:1"):
        read_grid_align(bad)


# ---------------------------------------------------------------- audio-only corpora


def test_shared_speechocean762(shared):
    root = shared / "data" / "voices" / "speechocean762"
    utts = load_corpus(root)  # auto-detected: text + utt2spk + audio/
    assert is_speechocean762(root) and not is_speechocean762(shared / "data" / "grid")
    # the folder's README: 5 000 utterances, 250 speakers, 125 F and 125 M
    assert len(utts) == 5000 and len({u.speaker for u in utts}) == 250
    sexes = {u.speaker: u.gender for u in utts}
    assert sorted(sexes.values()).count("f") == 125 and set(sexes.values()) == {"f", "m"}
    assert all(u.problem is None and u.video is None for u in utts)
    u = utts[0]
    # text: "000010011 WE CALL IT BEAR"; utt2spk 0001; spk2gender m; spk2age 6; split train
    assert (u.id, u.speaker, u.transcript) == ("000010011", "0001", "WE CALL IT BEAR")
    assert (u.corpus, u.gender, u.age, u.split) == ("speechocean762", "m", 6, "train")
    assert u.audio == root / "audio" / "0001" / "000010011.ogg"
    # text-phone: W_B IY0_E | K_B AO0_I L_E | IH0_B T_E | B_B EH0_I R_E, marks stripped
    assert u.canonical == tuple("W IY K AO L IH T B EH R".split())
    assert dict(u.lexicon)["call"] == ("K", "AO", "L")
    assert {u.split for u in utts} == {"train", "test"}


def test_lexicon_keeps_every_pronunciation(tmp_path):
    path = tmp_path / "lexicon.txt"
    path.write_text("THE\tDH AH0\nTHE\tDH IY0\nREAD R IY1 D\n\nTHE DH AH1\n")
    lex = read_lexicon(path)  # stress stripped: DH AH1 is DH AH0 again
    assert lex == {"the": (("DH", "AH"), ("DH", "IY")), "read": (("R", "IY", "D"),)}
    path.write_text("THE DH XX\n")
    with pytest.raises(AvalipsError, match="lexicon.txt:1: unknown phone 'XX'"):
        read_lexicon(path)


def _kaldi_tree(root):
    (root / "audio" / "7").mkdir(parents=True)
    for uid in ("u1", "u2", "u4"):
        (root / "audio" / "7" / f"{uid}.ogg").write_bytes(b"")
    (root / "text").write_text("u1 HELLO THERE\nu2\nu3 GOOD DAY\n")
    (root / "utt2spk").write_text("u1 7\nu2 7\nu3 7\nu4 7\n")
    (root / "spk2gender").write_text("7 f\n")
    (root / "text-phone").write_text("u1.1 DH_B EH1_I R_E\nu1.0 HH_B AH0_I L_I OW1_E\n")


def test_kaldi_layout_problems(tmp_path):
    root = tmp_path / "mini"
    _kaldi_tree(root)
    u1, u2, u3, u4 = load_corpus(root)
    assert u1.problem is None and u1.corpus == "mini" and u1.gender == "f" and u1.age is None
    assert u1.canonical == tuple("HH AH L OW DH EH R".split())  # word order by index
    assert u2.problem == "transcript is empty"
    assert u3.problem == "missing audio audio/7/u3.ogg"
    assert u4.problem == "no transcript in text"
    (root / "utt2spk").unlink()
    assert load_corpus(root, "folder")  # without utt2spk it is not Kaldi-style: files
    with pytest.raises(AvalipsError, match="utt2spk: missing"):
        load_corpus(root, "speechocean762")


def test_folder_of_audio_files(tmp_path):
    (tmp_path / "bob").mkdir()
    for name in ("a.wav", "b.flac", "c.ogg", "d.mp4", "d.wav"):
        (tmp_path / "bob" / name).write_bytes(b"")
    (tmp_path / "bob" / "a.txt").write_text("Hello  Gregson\n")
    (tmp_path / "bob" / "b.lab").write_text("")
    (tmp_path / "bob" / "d.txt").write_text("bye")
    (tmp_path / "lexicon.txt").write_text("GREGSON G R EH1 G S AH0 N\n")
    a, b, c, d = load_corpus(tmp_path)
    assert a.video is None and a.audio.name == "a.wav" and a.transcript == "Hello Gregson"
    assert a.lexicon == (("gregson", ("G", "R", "EH", "G", "S", "AH", "N")),)
    assert a.corpus == tmp_path.name and a.canonical is None
    assert b.problem == "b.lab: transcript is empty"
    assert c.problem == "no transcript c.txt or c.lab beside the audio"
    # a video with an audio file of its stem: one utterance, its audio from the audio file
    assert (d.video.name, d.audio.name, d.problem) == ("d.mp4", "d.wav", None)
