"""`avalips prepare` end to end on real GRID clips, bad input, resume, report, pool and Ray."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pytest

from avalips.cli import main
from avalips.core.phonemes import PHONES
from avalips.training.dataset import load_record, open_store
from avalips.training.prepare import (
    MANIFEST,
    alignment_quality,
    prepare_corpus,
    record_path,
    summarize,
    write_report,
)

pytest.importorskip("dlib")
pytest.importorskip("pocketsphinx")

GOOD = ("bbaf2n", "sbbbzp")  # sbbbzp: one of GRID's 74-frame clips (75 audio frames)


def _copy_clip(
    grid: Path, root: Path, uid: str, as_id: str | None = None, align: str | None = None
):
    as_id = as_id or uid
    (root / "s1").mkdir(parents=True, exist_ok=True)
    (root / "alignments" / "s1").mkdir(parents=True, exist_ok=True)
    shutil.copy(grid / "s1" / f"{uid}.mkv", root / "s1" / f"{as_id}.mkv")
    if align is not None:
        src = grid / "alignments" / "s1" / f"{align}.align"
        shutil.copy(src, root / "alignments" / "s1" / f"{as_id}.align")


def _remux_video_only(src: Path, dst: Path) -> None:
    with av.open(str(src)) as i, av.open(str(dst), "w") as o:
        s = o.add_stream_from_template(i.streams.video[0])
        for p in i.demux(i.streams.video[0]):
            if p.dts is not None:
                p.stream = s
                o.mux(p)


def _faceless_with_audio(src: Path, dst: Path) -> None:
    """75 frames of a blurred wall with src's audio track (copied)."""
    rng = np.random.default_rng(0)
    with av.open(str(src)) as i, av.open(str(dst), "w") as o:
        v = o.add_stream("mpeg4", rate=25)
        v.width, v.height, v.pix_fmt = 360, 288, "yuv420p"
        a = o.add_stream_from_template(i.streams.audio[0])
        for p in i.demux(i.streams.audio[0]):
            if p.dts is not None:
                p.stream = a
                o.mux(p)
        for _ in range(75):
            img = (100 + 20 * rng.random((288, 360, 3))).astype(np.uint8)
            for p in v.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                o.mux(p)
        for p in v.encode():
            o.mux(p)


@pytest.fixture(scope="module")
def corpus(grid_dir, tmp_path_factory):
    root = tmp_path_factory.mktemp("grid")
    for uid in GOOD:
        _copy_clip(grid_dir, root, uid, align=uid)
    # bad input, each next to good clips so that the run must go on
    _copy_clip(grid_dir, root, "bbaf3s", "zmissing")  # no alignment file
    _copy_clip(grid_dir, root, "bbaf3s", "ztrunc", align="bbaf3s")
    data = (root / "s1" / "ztrunc.mkv").read_bytes()
    (root / "s1" / "ztrunc.mkv").write_bytes(data[: len(data) * 2 // 5])
    _copy_clip(grid_dir, root, "bbaf3s", "zwrongtext", align="pgaq8p")
    for name in ("zsilent", "zfaceless"):
        shutil.copy(grid_dir / "alignments/s1/bbaf4p.align", root / f"alignments/s1/{name}.align")
    _remux_video_only(grid_dir / "s1" / "bbaf4p.mkv", root / "s1" / "zsilent.mkv")
    _faceless_with_audio(grid_dir / "s1" / "bbaf4p.mkv", root / "s1" / "zfaceless.mkv")
    return root


@pytest.fixture(scope="module")
def prepared(corpus, tmp_path_factory):
    out = tmp_path_factory.mktemp("prepared")
    rows = prepare_corpus(corpus, out, workers=1, progress=False)
    return out, rows


def test_statuses_and_reasons(prepared):
    out, rows = prepared
    by_id = {r["id"]: r for r in rows}
    assert [r["id"] for r in rows] == sorted(by_id)  # manifest sorted by speaker, id
    assert {k for k, r in by_id.items() if r["status"] == "ok"} == set(GOOD)
    reasons = {k: r["reason"] for k, r in by_id.items() if r["status"] != "ok"}
    print(json.dumps(reasons, indent=1))
    assert reasons["zmissing"] == "missing alignment alignments/s1/zmissing.align"
    assert "truncated or corrupt" in reasons["ztrunc"]
    assert "does not match" in reasons["zwrongtext"]
    assert "no audio" in reasons["zsilent"]
    assert reasons["zfaceless"] == "face found in only 0 of 75 frames"
    lines = (out / MANIFEST).read_text().splitlines()
    assert [json.loads(line) for line in lines] == rows
    assert not (out / "manifest.partial.jsonl").exists()
    assert not [p for p in out.rglob("*") if p.name.endswith(".tmp")]
    text = summarize(rows)
    assert "done: 2  skipped: 5" in text and "without a face: 0" in text
    assert "sbbbzp a75/v74" in text


def test_records_frames_and_metadata(prepared):
    out, _ = prepared
    a = load_record(record_path(out, "s1", "bbaf2n"))
    assert a.features.shape == (75, 65) and a.landmarks.shape == (75, 68, 2)
    assert a.valid.all() and a.phones.dtype == np.int16
    assert a.meta["align_method"] == "pocketsphinx" and not a.meta["truncated"]
    assert a.meta["source"]["audio_sample_rate"] == 44100 and a.meta["sample_rate"] == 25000
    assert {"dlib-bin", "pocketsphinx", "av"} <= set(a.meta["tools"])
    assert (a.meta["corpus"], a.meta["video"], a.corpus, a.video) == ("grid", True, "grid", True)
    # meta "words": the aligned words as [start, end, word], GRID's own words in order
    assert [w for _, _, w in a.meta["words"]] == [w["word"] for w in a.meta["corpus_words"]]
    assert [[s, e, w] for w, s, e in a.meta["alignment"]["words"]] == a.meta["words"]
    # the 74-frame clip: audio gives ceil(2.98 s * 25) = 75 frames, truncated to the video's 74
    b = load_record(record_path(out, "s1", "sbbbzp"))
    assert (b.meta["frames_audio"], b.meta["frames_video"], b.n_frames) == (75, 74, 74)
    assert b.meta["truncated"] and b.features.shape == (74, 65)
    # features are DESIGN step 1 of the clip's audio
    from avalips.core.audio import features, load_audio

    np.testing.assert_array_equal(a.features, features(load_audio(a.meta["source"]["audio"])))


def test_landmarks_fall_on_the_face(prepared, grid_dir):
    import dlib

    from avalips.training.landmarks import iter_gray_frames

    out, _ = prepared
    detector = dlib.get_frontal_face_detector()
    for uid in GOOD:
        rec = load_record(record_path(out, "s1", uid))
        lm = rec.landmarks
        eyes, mouth, nose = lm[:, 36:48].mean(1), lm[:, 48:68].mean(1), lm[:, 30]
        assert (eyes[:, 1] < nose[:, 1]).all() and (nose[:, 1] < mouth[:, 1]).all()
        for k, gray in iter_gray_frames(grid_dir / "s1" / f"{uid}.mkv"):
            if k % 25:
                continue
            (box,) = detector(gray, 0)  # an independent detection on this frame
            x0, y0, x1, y1 = box.left(), box.top(), box.right(), box.bottom()
            face = lm[k, 36:68]  # eyes, nose, mouth
            assert ((face[:, 0] > x0) & (face[:, 0] < x1)).all()
            assert ((face[:, 1] > y0) & (face[:, 1] < y1)).all()
            assert mouth[k, 1] > y0 + 2 * (y1 - y0) / 3  # mouth in the lower third
            assert eyes[k, 1] < y0 + (y1 - y0) / 2  # eyes in the upper half


def test_phone_boundaries_near_grid_word_boundaries(prepared):
    out, _ = prepared
    for uid in GOOD:
        rec = load_record(record_path(out, "s1", uid))
        phones = rec.meta["alignment"]["phones"]
        bounds = np.array([p[1] for p in phones[1:]])
        grid = rec.meta["corpus_words"]
        inner = [w["start"] for w in grid[1:]]
        outer = [grid[0]["start"], grid[-1]["end"]]
        worst_in = max(np.abs(bounds - s).min() for s in inner)
        worst_out = max(np.abs(bounds - s).min() for s in outer)
        print(f"{uid}: GRID word boundary to nearest phone boundary: inner worst"
              f" {worst_in * 1000:.0f} ms, outer worst {worst_out * 1000:.0f} ms")  # fmt: skip
        assert rec.meta["align_method"] == "pocketsphinx"
        assert worst_in <= 0.060
        # GRID's own outer edges are generous (its first word can start 0.47 s before any
        # sound, lbaq5s); here they are within 70 ms
        assert worst_out <= 0.100
        # the per-frame ids follow the intervals: frame t takes the phone covering t * 40 ms
        for t in range(rec.n_frames):
            lab = next(p[0] for p in phones if p[1] <= t / 25 < p[2])
            assert PHONES[rec.phones[t]] == lab


def test_rerun_changes_nothing_and_resume_redoes_only_whats_missing(prepared, corpus):
    out, rows = prepared
    manifest = (out / MANIFEST).read_bytes()
    files = sorted(out.rglob("*.npz"))
    mtimes = [p.stat().st_mtime_ns for p in files]
    assert prepare_corpus(corpus, out, workers=1, progress=False) == rows
    assert (out / MANIFEST).read_bytes() == manifest
    assert [p.stat().st_mtime_ns for p in files] == mtimes
    # a killed run: one record missing, the manifest gone, a torn journal line
    record_path(out, "s1", "sbbbzp").unlink()
    lines = manifest.decode().splitlines(keepends=True)
    (out / MANIFEST).unlink()
    (out / "manifest.partial.jsonl").write_text("".join(lines[:3]) + lines[3][:10])
    prepare_corpus(corpus, out, workers=1, progress=False)
    assert (out / MANIFEST).read_bytes() == manifest
    assert record_path(out, "s1", "bbaf2n").stat().st_mtime_ns == mtimes[0]
    assert record_path(out, "s1", "sbbbzp").is_file()


def test_store_opens_and_report_draws(prepared, tmp_path):
    out, rows = prepared
    store = open_store(out)
    assert [r.id for r in store.records] == list(GOOD) and store.speakers() == ["s1"]
    pngs = write_report(out, rows, tmp_path / "report", n=2)
    assert [p.name for p in pngs] == [f"s1_{uid}.png" for uid in GOOD]
    from PIL import Image

    with Image.open(pngs[0]) as im:
        assert im.size == (900, 750)
        assert np.asarray(im.convert("L")).std() > 20  # a picture, not a blank page


def test_cli_exit_codes(corpus, tmp_path, capsys):
    bad = tmp_path / "bad"
    _copy_clip_bad = bad / "s1"
    _copy_clip_bad.mkdir(parents=True)
    shutil.copy(corpus / "s1" / "zmissing.mkv", _copy_clip_bad / "x.mkv")
    assert main(["prepare", str(bad), "-o", str(tmp_path / "o1"), "--no-progress"]) == 1
    assert "missing alignment" in capsys.readouterr().out


@pytest.mark.parametrize(
    "extra, named",
    [
        (["--workers", "-1"], "--workers -1"),
        (["--limit", "0"], "--limit 0"),
        (["--limit", "-1"], "--limit -1"),  # was: every utterance but the last
    ],
)
def test_cli_bad_parameters_fail_before_work(corpus, tmp_path, capsys, extra, named):
    out = tmp_path / "o"
    assert main(["prepare", str(corpus), "-o", str(out), "--no-progress", *extra]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err
    assert not out.exists()


def test_cli_output_that_is_a_file_is_one_error(corpus, tmp_path, capsys):
    out = tmp_path / "store.txt"
    out.write_text("not a folder")
    assert main(["prepare", str(corpus), "-o", str(out), "--no-progress", "--limit", "1"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "store.txt: is a file" in err[0], err


@pytest.mark.slow
def test_process_pool_gives_the_same_records(prepared, corpus, tmp_path):
    out, _ = prepared
    rows = prepare_corpus(corpus, tmp_path / "pool", workers=2, progress=False)
    assert rows == prepare_corpus(corpus, out, workers=1, progress=False)
    for uid in GOOD:
        a = load_record(record_path(out, "s1", uid))
        b = load_record(record_path(tmp_path / "pool", "s1", uid))
        for name in ("features", "landmarks", "valid", "phones"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name))


# ---------------------------------------------------------------- audio-only corpora

SO_GOOD = ("000010011", "000010035", "000010075")  # speaker 0001 (m, 6 years), split train


@pytest.fixture(scope="module")
def so762(shared, tmp_path_factory):
    """A few real speechocean762 utterances in the corpus's own layout, and bad input."""
    src = shared / "data" / "voices" / "speechocean762"
    root = tmp_path_factory.mktemp("so") / "speechocean762"
    (root / "audio" / "0001").mkdir(parents=True)
    table = {f: (src / f).read_text().splitlines() for f in ("text", "split", "text-phone")}
    text = {line.split()[0]: line for line in table["text"]}
    for uid in SO_GOOD:
        shutil.copy(src / "audio" / "0001" / f"{uid}.ogg", root / "audio" / "0001")
    donor = src / "audio" / "0001" / "000010053.ogg"  # "THREE TWO TWO SEVEN"
    for uid in ("zempty", "zunknown", "znotext"):
        shutil.copy(donor, root / "audio" / "0001" / f"{uid}.ogg")
    (root / "audio" / "0001" / "zbadaudio.ogg").write_bytes(b"OggS but nothing after it")
    bad = ["zbadaudio WE CALL IT BEAR", "zmissing WE CALL IT BEAR", "zempty",
           "zunknown THREE TWO GROGZON SEVEN"]  # fmt: skip
    (root / "text").write_text("\n".join([text[u] for u in SO_GOOD] + bad) + "\n")
    ids = [*SO_GOOD, "zbadaudio", "zmissing", "zempty", "zunknown", "znotext"]
    (root / "utt2spk").write_text("".join(f"{u} 0001\n" for u in ids))
    keep = [line for line in table["split"] if line.split()[0] in SO_GOOD]
    (root / "split").write_text("\n".join(keep) + "\n")
    keep = [line for line in table["text-phone"] if line.split(".")[0] in SO_GOOD]
    (root / "text-phone").write_text("\n".join(keep) + "\n")
    for name in ("spk2gender", "spk2age", "lexicon.txt"):
        shutil.copy(src / name, root / name)
    return root


@pytest.fixture(scope="module")
def so_prepared(so762, tmp_path_factory):
    out = tmp_path_factory.mktemp("so_prepared")
    return out, prepare_corpus(so762, out, workers=1, progress=False)


def test_audio_only_statuses_reasons_and_quality(so_prepared):
    out, rows = so_prepared
    by_id = {r["id"]: r for r in rows}
    assert {k for k, r in by_id.items() if r["status"] == "ok"} == set(SO_GOOD)
    reasons = {k: r["reason"] for k, r in by_id.items() if r["status"] != "ok"}
    assert reasons == {
        "zbadaudio": reasons["zbadaudio"],
        "zmissing": "missing audio audio/0001/zmissing.ogg",
        "zempty": "transcript is empty",
        "zunknown": "word 'grogzon' is in neither the CMU dictionary nor the corpus lexicon",
        "znotext": "no transcript in text",
    }
    assert reasons["zbadaudio"].startswith("cannot read as audio or video")
    assert all(r["corpus"] == "speechocean762" and r["video"] is False for r in rows)
    # "WE CALL IT BEAR": the aligned phones are the canonical W IY K AO L IH T B EH R exactly
    # (checked by hand against text-phone)
    assert (by_id["000010011"]["phone_errors"], by_id["000010011"]["canonical_phones"]) == (0, 10)
    text = summarize(rows)
    assert "done: 3  skipped: 5" in text and "speechocean762 (audio only) 3 of 8" in text
    assert "without a face" not in text and "frame counts differing" not in text
    q = alignment_quality(rows)
    errs = sum(by_id[u]["phone_errors"] for u in SO_GOOD)
    assert q["n"] == 3 and q["per"] == errs / sum(by_id[u]["canonical_phones"] for u in SO_GOOD)
    assert f"phone error rate {100 * q['per']:.2f} %" in text


def test_alignment_quality_known_answer():
    rows = [
        {"status": "ok", "speaker": "s", "id": str(i), "phone_errors": e, "canonical_phones": n}
        for i, (e, n) in enumerate([(0, 10), (1, 10), (3, 20)])
    ]
    rows.append({"status": "ok", "speaker": "s", "id": "x", "canonical_phones": None})
    q = alignment_quality(rows)
    # 4 errors over 40 phones; per utterance 0, 0.1, 0.15: median 0.1, one of three exact
    assert q["n"] == 3 and q["per"] == pytest.approx(0.1)
    assert q["median_per"] == pytest.approx(0.1) and q["exact"] == pytest.approx(1 / 3)
    assert q["worst"][0] == (0.15, "s/2")
    assert alignment_quality(rows[3:]) is None


def test_audio_only_records_keep_the_video_layout(so_prepared, so762):
    from avalips.core.audio import features, load_audio
    from avalips.core.timebase import n_frames

    out, _ = so_prepared
    rec = load_record(record_path(out, "0001", "000010011"))
    audio = load_audio(so762 / "audio" / "0001" / "000010011.ogg")
    t = n_frames(len(audio))
    assert rec.features.shape == (t, 65) and rec.landmarks.shape == (t, 68, 2)
    assert np.isnan(rec.landmarks).all() and rec.valid.dtype == bool and not rec.valid.any()
    np.testing.assert_array_equal(rec.features, features(audio))
    m = rec.meta
    assert (m["video"], m["corpus"], m["gender"], m["age"], m["corpus_split"]) == (
        False, "speechocean762", "m", 6, "train")  # fmt: skip
    assert m["source"]["video"] is None and m["source"]["audio_sample_rate"] == 16000
    assert [w for _, _, w in m["words"]] == ["we", "call", "it", "bear"]
    # the words tile the phones: every non-silent phone lies inside one word, in order
    phones = [p for p in m["alignment"]["phones"] if p[0] != "sil"]
    inside = [[p[0] for p in phones if s - 1e-6 <= p[1] and p[2] <= e + 1e-6]
              for s, e, _ in m["words"]]  # fmt: skip
    assert inside == [["W", "IY"], ["K", "AO", "L"], ["IH", "T"], ["B", "EH", "R"]]
    for k in range(rec.n_frames):  # frame t takes the phone covering t * 40 ms
        lab = next(p[0] for p in m["alignment"]["phones"] if p[1] <= k / 25 < p[2])
        assert PHONES[rec.phones[k]] == lab
    store = open_store(out)
    assert [r.id for r in store.records] == list(SO_GOOD)
    assert {(r.corpus, r.video) for r in store.records} == {("speechocean762", False)}


def test_audio_only_rerun_and_resume(so_prepared, so762):
    out, rows = so_prepared
    manifest = (out / MANIFEST).read_bytes()
    mtime = record_path(out, "0001", SO_GOOD[0]).stat().st_mtime_ns
    assert prepare_corpus(so762, out, workers=1, progress=False) == rows
    record_path(out, "0001", SO_GOOD[1]).unlink()  # a lost record: redone, and only it
    prepare_corpus(so762, out, workers=1, progress=False)
    assert (out / MANIFEST).read_bytes() == manifest
    assert record_path(out, "0001", SO_GOOD[0]).stat().st_mtime_ns == mtime
    assert record_path(out, "0001", SO_GOOD[1]).is_file()


def test_generic_audio_folder_through_the_cli(speech_dir, tmp_path, capsys):
    root = tmp_path / "voices"
    (root / "anna").mkdir(parents=True)
    shutil.copy(speech_dir / "arctic_a0009.wav", root / "anna")
    shutil.copy(speech_dir / "arctic_a0009.txt", root / "anna")
    for name in ("notext", "empty", "mismatch"):
        shutil.copy(speech_dir / "arctic_a0009.wav", root / "anna" / f"{name}.wav")
    (root / "anna" / "empty.txt").write_text(" \n")
    shutil.copy(speech_dir / "jfk.txt", root / "anna" / "mismatch.txt")
    (root / "anna" / "broken.wav").write_bytes(b"RIFF\x00\x00")
    (root / "anna" / "broken.txt").write_text("hello")
    out = tmp_path / "out"
    assert main(["prepare", str(root), "-o", str(out), "--format", "folder", "--workers", "1",
                 "--no-progress", "--report", str(tmp_path / "rep")]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "done: 1  skipped: 4" in printed and "voices (audio only) 1 of 5" in printed
    rows = {r["id"]: r for r in map(json.loads, (out / MANIFEST).read_text().splitlines())}
    assert rows["notext"]["reason"] == "no transcript notext.txt or notext.lab beside the audio"
    assert rows["empty"]["reason"] == "empty.txt: transcript is empty"
    assert "does not match the audio" in rows["mismatch"]["reason"]
    assert "broken.wav" in rows["broken"]["reason"] or "cannot read" in rows["broken"]["reason"]
    rec = load_record(record_path(out, "anna", "arctic_a0009"))
    assert rec.meta["corpus"] == "voices" and not rec.valid.any()
    assert rows["arctic_a0009"]["per"] is None  # a folder has no canonical phones
    # the phones are the reference labelling's 38 (arctic_a0009_phone.lab), as test_align checks
    from avalips.training.align import read_lab

    ref = [p.label for p in read_lab(speech_dir / "arctic_a0009_phone.lab").phones]
    assert [p[0] for p in rec.meta["alignment"]["phones"] if p[0] != "sil"] == [
        p for p in ref if p != "sil"]  # fmt: skip
    assert (tmp_path / "rep" / "anna_arctic_a0009.png").is_file()


@pytest.mark.slow
def test_ray_local(prepared, corpus, so_prepared, so762, tmp_path):
    """GRID and an audio-only corpus on one local Ray instance (one start: a second in the same
    process is slow and was flaky on a loaded machine)."""
    ray = pytest.importorskip("ray", reason="ray is an optional extra: pip install '.[ray]'")
    out, _ = prepared
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        rows = prepare_corpus(corpus, tmp_path / "ray", ray="local", limit=1, progress=False)
        so_rows = prepare_corpus(so762, tmp_path / "so", ray="local", limit=1, progress=False)
    finally:
        ray.shutdown()
    assert [(r["id"], r["status"]) for r in so_rows] == [(SO_GOOD[0], "ok")]
    a = load_record(record_path(so_prepared[0], "0001", SO_GOOD[0]))
    b = load_record(record_path(tmp_path / "so", "0001", SO_GOOD[0]))
    np.testing.assert_array_equal(a.phones, b.phones)
    np.testing.assert_array_equal(a.features, b.features)
    assert [r["status"] for r in rows] == ["ok"]
    a = load_record(record_path(out, "s1", GOOD[0]))
    b = load_record(record_path(tmp_path / "ray", "s1", GOOD[0]))
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.phones, b.phones)
