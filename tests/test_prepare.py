"""`avalips prepare` end to end on real GRID clips, bad input, resume, report, pool and Ray."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import numpy as np
import pytest

from avalips.cli import main
from avalips.dataset import load_record, open_store
from avalips.phonemes import PHONES
from avalips.prepare import MANIFEST, prepare_corpus, record_path, summarize, write_report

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
    # the 74-frame clip: audio gives ceil(2.98 s * 25) = 75 frames, truncated to the video's 74
    b = load_record(record_path(out, "s1", "sbbbzp"))
    assert (b.meta["frames_audio"], b.meta["frames_video"], b.n_frames) == (75, 74, 74)
    assert b.meta["truncated"] and b.features.shape == (74, 65)
    # features are DESIGN step 1 of the clip's audio
    from avalips.audio import features, load_audio

    np.testing.assert_array_equal(a.features, features(load_audio(a.meta["source"]["audio"])))


def test_landmarks_fall_on_the_face(prepared, grid_dir):
    import dlib

    from avalips.landmarks import iter_gray_frames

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


@pytest.mark.slow
def test_ray_local(prepared, corpus, tmp_path):
    ray = pytest.importorskip("ray", reason="ray is an optional extra: pip install 'avalips[ray]'")
    out, _ = prepared
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        rows = prepare_corpus(corpus, tmp_path / "ray", ray="local", limit=1, progress=False)
    finally:
        ray.shutdown()
    assert [r["status"] for r in rows] == ["ok"]
    a = load_record(record_path(out, "s1", GOOD[0]))
    b = load_record(record_path(tmp_path / "ray", "s1", GOOD[0]))
    np.testing.assert_array_equal(a.landmarks, b.landmarks)
    np.testing.assert_array_equal(a.phones, b.phones)
