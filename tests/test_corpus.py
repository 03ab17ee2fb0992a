"""Corpus adapters: GRID as distributed (.mkv here, .mpg in the original) and plain folders."""

from __future__ import annotations

import pytest

from avalips.corpus import is_grid, load_corpus, read_grid_align
from avalips.errors import AvalipsError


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
