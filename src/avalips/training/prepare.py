"""Corpus → prepared store of training records (DESIGN steps 1–3).

Per utterance: audio features ``[T, 65]`` (step 1), video landmarks ``[T, 68, 2]`` with
``valid [T]`` (step 3), and phone ids ``[T]`` (step 2: frame ``t`` takes the phone covering
``t · 40 ms``), written to ``OUT/records/<speaker>/<id>.npz`` with a JSON ``meta``; a manifest
``OUT/manifest.jsonl`` lists every utterance with its status and reason; ``OUT/store.json``
holds the store's configuration and tool versions. Layout: docs/internals.md.

**Audio-only corpora** (speechocean762, a folder of audio files with transcripts) give
records of the same layout so that training reads them unchanged: ``landmarks`` all NaN,
``valid`` all False, ``meta.video`` false. Every record's meta names its ``corpus``, the
aligned ``words`` (``[start_s, end_s, word]``) and, where the corpus says, the speaker's
``gender`` and ``age`` and the corpus's own ``corpus_split``. Where the corpus gives canonical
phones, each manifest row scores the alignment against them (``phone_errors``,
``canonical_phones``, ``per``) and the summary totals it.

**Frame counts.** Audio gives ``n_frames(N) = ceil(N / 1000)`` frames, the video one per
decoded picture. When they differ by at most ``MAX_FRAME_MISMATCH``, both are truncated to the
shorter (GRID's four 74-frame clips have 2.98 s of audio = 75 audio frames: the last audio
frame is dropped) and the record says so (``meta.frames_audio``, ``meta.frames_video``,
``meta.truncated``); a larger difference skips the utterance.

**Atomic and resumable.** Each record is written to a temporary file and renamed; finished
utterances are journalled to ``manifest.partial.jsonl`` as they complete, and the sorted
manifest replaces it at the end. A re-run reads both and skips every utterance already done
(ok with its record on disk, or skipped), so it rewrites the manifest identically.

**Bad input** (no face, corrupt or truncated file, no audio track, a transcript that does
not match the audio, a missing alignment file, a non-25 fps video) skips the utterance with
its reason; the run continues and exits 0 unless nothing could be prepared.
"""

from __future__ import annotations

import json
import os
import platform
import re
import sys
import time
from collections import Counter
from dataclasses import asdict
from importlib import metadata
from pathlib import Path

import numpy as np

from avalips import __version__
from avalips.core.audio import FEATURE_DIM, features, load_audio
from avalips.core.errors import AvalipsError, atomic_output, require, write_atomic
from avalips.core.face68 import MOUTH
from avalips.core.phonemes import PHONES, SILENCE
from avalips.core.timebase import FPS, HOP, LOOKAHEAD_MS, SAMPLE_RATE, WINDOW
from avalips.training.align import (
    Alignment,
    TranscriptMismatch,
    UnknownWord,
    get_aligner,
    phone_errors,
    phones_per_frame,
)
from avalips.training.corpus import Utterance, Word, load_corpus
from avalips.training.dataset import (
    MANIFEST,
    STORE_FORMAT,
    STORE_VERSION,
    load_record,
    record_path,
    save_npz,
)
from avalips.training.landmarks import MIN_VALID_FRACTION, iter_gray_frames, track_video, video_fps

MAX_FRAME_MISMATCH = 2  # audio vs video frames; more means the two do not belong together
JOURNAL = "manifest.partial.jsonl"
_TOOLS = ("avalips", "numpy", "av", "dlib-bin", "pocketsphinx", "soxr", "soundfile")


def tool_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for name in _TOOLS:
        try:
            out[name] = __version__ if name == "avalips" else metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def store_config(aligner: str) -> dict:
    """What ``store.json`` records: anything that changes the records' content."""
    return {
        "format": STORE_FORMAT,
        "version": STORE_VERSION,
        "timebase": {
            "sample_rate": SAMPLE_RATE,
            "fps": FPS,
            "hop": HOP,
            "window": WINDOW,
            "lookahead_ms": LOOKAHEAD_MS,
        },  # fmt: skip
        "features": {"dim": FEATURE_DIM, "order": ["mfcc13", "logfbank26", "ssc26"]},
        "landmarks": {"points": 68, "units": "pixels, y down", "markup": "iBUG 68"},
        "phones": _phones(),
        "aligner": aligner,
        "tools": tool_versions(),
    }


def _phones() -> list[str]:
    return list(PHONES)


# ---------------------------------------------------------------- one utterance


def _row(utt: Utterance, status: str, reason: str = "", **extra) -> dict:
    row = {"id": utt.id, "speaker": utt.speaker, "status": status, "reason": reason,
           "frames": 0, "valid_frames": 0, "align_method": None, "corpus": utt.corpus,
           "video": utt.video is not None}  # fmt: skip
    row.update(extra)
    return row


def _short(msg: str, utt: Utterance) -> str:
    """A reason without the machine's paths (the manifest row names the utterance)."""
    for p in {str(f) for f in (utt.video, utt.audio) if f is not None}:
        msg = msg.replace(p + ": ", "").replace(p, Path(p).name)
    return " ".join(msg.split())


def _source_rate(path: Path) -> int | None:
    try:
        if path.suffix.lower() in (".wav", ".flac", ".ogg", ".opus"):
            import soundfile

            return int(soundfile.info(str(path)).samplerate)
        av = require("av", "prepare")
        with av.open(str(path)) as c:
            return int(c.streams.audio[0].rate) if c.streams.audio else None
    except Exception:  # noqa: BLE001 - only informative; load_audio reports real faults
        return None


def prepare_utterance(utt: Utterance, out: str, aligner: str = "pocketsphinx") -> dict:
    """Prepare one utterance into ``out``; return its manifest row (never raises for bad
    input: the row's status is ``skipped`` and ``reason`` says why)."""
    try:
        return _prepare(utt, Path(out), aligner)
    except AvalipsError as exc:
        return _row(utt, "skipped", _short(str(exc), utt))
    except Exception as exc:  # noqa: BLE001 - a library failing on odd input must not end the run
        return _row(utt, "skipped", _short(f"error: {type(exc).__name__}: {exc}", utt))


def _prepare(utt: Utterance, out: Path, aligner_name: str) -> dict:
    if utt.problem:
        return _row(utt, "skipped", utt.problem)
    if utt.video is None:
        return _prepare_audio_only(utt, out, aligner_name)
    fps = video_fps(utt.video)
    if abs(fps - FPS) > 0.01:
        return _row(utt, "skipped", f"video is {fps:.3g} fps, not {FPS}")
    audio = load_audio(utt.audio)
    feats = features(audio)
    track = track_video(utt.video)  # before aligning: a truncated file is reported as such
    t_audio, t_video = len(feats), track.n_frames
    if abs(t_audio - t_video) > MAX_FRAME_MISMATCH:
        return _row(
            utt,
            "skipped",
            f"audio has {t_audio} frames, video {t_video}: they do not belong together",
        )
    t = min(t_audio, t_video)
    valid = track.valid[:t]
    n_valid = int(valid.sum())
    row = dict(frames=t, valid_frames=n_valid, frames_audio=t_audio, frames_video=t_video)
    if n_valid < MIN_VALID_FRACTION * t:
        return _row(utt, "skipped", f"face found in only {n_valid} of {t} frames", **row)
    try:
        alignment = get_aligner(aligner_name).align(
            audio, utt.transcript, utt.words, source=utt.video, lexicon=utt.lexicon
        )
    except TranscriptMismatch as exc:
        return _row(utt, "skipped", str(exc), **row)
    row["align_method"] = alignment.method
    row.update(_quality(utt, alignment))
    phones = phones_per_frame(alignment.phones, t)
    meta = _meta(utt, alignment, track, t_audio, t_video, t)
    save_npz(
        record_path(out, utt.speaker, utt.id),
        features=feats[:t].astype(np.float32),
        landmarks=track.landmarks[:t].astype(np.float32),
        valid=valid,
        phones=phones,
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    return _row(utt, "ok", **row)


def _prepare_audio_only(utt: Utterance, out: Path, aligner_name: str) -> dict:
    """An audio-only record: the same arrays as a video record so that training reads it
    unchanged, with ``landmarks`` all NaN and ``valid`` all False (its frames carry phone
    labels only). The phones are its only labels, so a word missing from both the CMU
    dictionary and the corpus lexicon skips it rather than getting a guessed pronunciation."""
    audio = load_audio(utt.audio)
    feats = features(audio)
    t = len(feats)
    row = dict(frames=t, valid_frames=0, frames_audio=t, frames_video=None)
    try:
        alignment = get_aligner(aligner_name).align(
            audio, utt.transcript, None, source=utt.audio, lexicon=utt.lexicon, guess=False
        )
    except (TranscriptMismatch, UnknownWord) as exc:
        return _row(utt, "skipped", str(exc), **row)
    row["align_method"] = alignment.method
    row.update(_quality(utt, alignment))
    meta = _meta(utt, alignment, None, t, None, t)
    save_npz(
        record_path(out, utt.speaker, utt.id),
        features=feats.astype(np.float32),
        landmarks=np.full((t, 68, 2), np.nan, np.float32),
        valid=np.zeros(t, bool),
        phones=phones_per_frame(alignment.phones, t),
        meta=np.array(json.dumps(meta, sort_keys=True)),
    )
    return _row(utt, "ok", **row)


def _quality(utt: Utterance, al: Alignment) -> dict:
    """The alignment against the corpus's canonical phones: ``phone_errors`` (edit distance
    of the aligned phone sequence, silences left out, to the canonical one), ``canonical_phones``
    (its length) and ``per`` (their ratio); None where the corpus has no canonical phones.
    With pocketsphinx the aligned phones are a dictionary pronunciation of each word, so this
    measures how far the chosen pronunciations are from what the speaker was asked to say,
    not where the boundaries lie."""
    if not utt.canonical:
        return {"phone_errors": None, "canonical_phones": None, "per": None}
    hyp = [p.label for p in al.phones if p.label != SILENCE]
    errors = phone_errors(hyp, utt.canonical)
    n = len(utt.canonical)
    return {"phone_errors": errors, "canonical_phones": n, "per": round(errors / n, 4)}


def _meta(utt: Utterance, al: Alignment, track, t_audio: int, t_video, t: int) -> dict:
    return {
        "id": utt.id,
        "speaker": utt.speaker,
        "corpus": utt.corpus,
        "video": track is not None,
        "gender": utt.gender,
        "age": utt.age,
        "corpus_split": utt.split,
        "source": {
            "video": str(utt.video) if utt.video is not None else None,
            "audio": str(utt.audio),
            "audio_sample_rate": _source_rate(utt.audio),
        },  # fmt: skip
        "transcript": utt.transcript,
        "corpus_words": [asdict(w) for w in utt.words] if utt.words else None,
        # the aligned words as [start_s, end_s, word]: where an evaluation cuts single words
        "words": [[round(w.start, 4), round(w.end, 4), w.label] for w in al.words],
        "canonical_phones": list(utt.canonical) if utt.canonical else None,
        "alignment_quality": _quality(utt, al),
        "sample_rate": SAMPLE_RATE,
        "fps": FPS,
        "frames": t,
        "frames_audio": t_audio,
        "frames_video": t_video,
        "truncated": t_video is not None and t_audio != t_video,
        "video_size": list(track.size) if track is not None else None,
        "detections": track.detections if track is not None else 0,
        "redetections": track.redetections if track is not None else 0,
        "align_method": al.method,
        "alignment": al.to_dict(),
        "tools": tool_versions(),
    }


# ---------------------------------------------------------------- the corpus


def _read_rows(path: Path) -> list[dict]:
    rows = []
    if path.is_file():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                pass  # a torn last line of a killed run
    return rows


def _done_rows(out: Path) -> dict[str, dict]:
    done = {}
    for row in _read_rows(out / MANIFEST) + _read_rows(out / JOURNAL):
        key = f"{row['speaker']}/{row['id']}"
        if row["status"] == "skipped" or record_path(out, row["speaker"], row["id"]).is_file():
            done[key] = row
    return done


def _open_store(out: Path, aligner: str) -> None:
    if out.exists() and not out.is_dir():
        raise AvalipsError(f"{out}: is a file, expected the prepared store's folder")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise AvalipsError(f"{out}: cannot create the store folder ({exc.strerror})") from None
    cfg = store_config(aligner)
    path = out / "store.json"
    if path.is_file():
        try:
            old = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise AvalipsError(f"{path}: unreadable ({exc}); use a new output folder") from None
        mine = {k: v for k, v in cfg.items() if k != "tools"}
        theirs = {k: v for k, v in old.items() if k != "tools"}
        if mine != theirs:
            raise AvalipsError(f"{out}: prepared with other settings; use a new output folder")
        return
    write_atomic(path, (json.dumps(cfg, indent=1, sort_keys=True) + "\n").encode())


def _run_pool(todo, out, aligner, workers, bar, on_row):
    if workers <= 1:
        for utt in todo:
            on_row(prepare_utterance(utt, str(out), aligner))
            bar.update()
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    env = {k: os.environ.get(k) for k in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    os.environ.update({k: v or "1" for k, v in env.items()})  # one thread per worker
    with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
        futures = [pool.submit(prepare_utterance, u, str(out), aligner) for u in todo]
        for f in as_completed(futures):
            on_row(f.result())
            bar.update()


def _ray_connect(address: str):
    """Join (or with "local" start) the Ray cluster; AvalipsError naming it when that fails."""
    ray = require("ray", "ray")
    if not ray.is_initialized():
        try:
            ray.init(address=None if address == "local" else address, include_dashboard=False,
                     log_to_driver=False)  # fmt: skip
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise AvalipsError(f"--ray {address}: cannot join the cluster ({exc})") from None
    return ray


def _run_ray(todo, out, aligner, address, bar, on_row):
    ray = _ray_connect(address)
    task = ray.remote(num_cpus=1)(prepare_utterance)
    pending = [task.remote(u, str(out), aligner) for u in todo]
    while pending:
        done, pending = ray.wait(pending, num_returns=1)
        for ref in done:
            on_row(ray.get(ref))
            bar.update()


def prepare_corpus(
    corpus: str | Path,
    out: str | Path,
    *,
    corpus_format: str = "auto",
    workers: int = 0,
    ray: str | None = None,
    aligner: str = "pocketsphinx",
    limit: int | None = None,
    progress: bool = True,
) -> list[dict]:
    """Prepare every utterance of ``corpus`` into ``out``; return the manifest rows."""
    from tqdm import tqdm

    out = Path(out)
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 0:
        raise AvalipsError(f"--workers {workers!r}: must be 0 (one per CPU) or more")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 1):
        raise AvalipsError(f"--limit {limit!r}: must be 1 or more")
    get_aligner(aligner)  # fail on a bad name before any work
    utts = load_corpus(corpus, corpus_format)
    if limit is not None:
        utts = utts[:limit]
    if ray:
        _ray_connect(ray)  # before the store folder is made
    _open_store(out, aligner)
    done = _done_rows(out)
    keys = {u.key for u in utts}
    rows = {k: r for k, r in done.items() if k in keys}
    todo = [u for u in utts if u.key not in rows]
    workers = workers or os.cpu_count() or 1
    journal = open(out / JOURNAL, "a", encoding="utf-8")  # noqa: SIM115 - closed below

    def on_row(row: dict) -> None:
        rows[f"{row['speaker']}/{row['id']}"] = row
        journal.write(json.dumps(row, sort_keys=True) + "\n")
        journal.flush()
        n_ok = sum(r["status"] == "ok" for r in rows.values())
        bar.set_postfix(ok=n_ok, skipped=len(rows) - n_ok, refresh=False)

    bar = tqdm(total=len(utts), initial=len(utts) - len(todo), unit="utt",
               disable=not progress, dynamic_ncols=True, desc="prepare")  # fmt: skip
    try:
        if ray:
            _run_ray(todo, out, aligner, ray, bar, on_row)
        else:
            _run_pool(todo, out, aligner, min(workers, max(len(todo), 1)), bar, on_row)
    finally:
        bar.close()
        journal.close()
    ordered = [rows[u.key] for u in utts]
    text = "".join(json.dumps(r, sort_keys=True) + "\n" for r in ordered)
    write_atomic(out / MANIFEST, text.encode())
    (out / JOURNAL).unlink(missing_ok=True)
    return ordered


# ---------------------------------------------------------------- summary and report


def _reason_kind(reason: str) -> str:
    """Group reasons for the summary: the reason without numbers and the parenthesis."""
    r = re.sub(r"\(.*\)", "", reason)
    r = re.sub(r"\b[\w.-]+\.(mpg|mkv|mp4|avi|mov|webm|align|txt|lab|wav)\b", "FILE", r)
    return re.sub(r"\d+", "N", r).strip(" :")


def summarize(rows: list[dict], seconds: float | None = None) -> str:
    """The end-of-run summary: done, skipped with reasons, faceless frames (video records),
    alignment methods, frame-count mismatches, and the alignment against the corpus's
    canonical phones where it has them."""
    ok = [r for r in rows if r["status"] == "ok"]
    skipped = [r for r in rows if r["status"] != "ok"]
    vid = [r for r in ok if r.get("video", True)]
    lines = [f"utterances: {len(rows)}  done: {len(ok)}  skipped: {len(skipped)}"]
    corpora = Counter((r.get("corpus", "grid"), r.get("video", True)) for r in rows)
    if len(corpora) > 1 or not next(iter(corpora))[1]:
        done = Counter((r.get("corpus", "grid"), r.get("video", True)) for r in ok)
        lines.append("corpora: " + ", ".join(
            f"{c} ({'video' if v else 'audio only'}) {done[c, v]} of {n}"
            for (c, v), n in sorted(corpora.items())))  # fmt: skip
    if skipped:
        lines.append("skipped:")
        kinds: dict[str, list[dict]] = {}
        for r in skipped:
            kinds.setdefault(_reason_kind(r["reason"]), []).append(r)
        for kind, rs in sorted(kinds.items(), key=lambda kv: -len(kv[1])):
            ids = ", ".join(f"{r['speaker']}/{r['id']}" for r in rs[:5])
            more = f" (+{len(rs) - 5} more)" if len(rs) > 5 else ""
            lines.append(f"  {len(rs):5d}  {kind}: {ids}{more}")
            if len(rs) == 1:
                lines.append(f"         {rs[0]['reason']}")
    if len(vid) < len(ok):
        audio_only = sum(r["frames"] for r in ok if not r.get("video", True))
        speakers = len({(r.get("corpus"), r["speaker"]) for r in ok if not r.get("video", True)})
        lines.append(f"audio-only frames: {audio_only}  speakers: {speakers}")
    if vid:
        v_frames = sum(r["frames"] for r in vid)
        faceless = sum(r["frames"] - r["valid_frames"] for r in vid)
        pct = 100 * faceless / v_frames if v_frames else 0.0
        lines.append(f"frames: {v_frames}  without a face: {faceless} ({pct:.2f} %)")
        with_faceless = sum(r["frames"] > r["valid_frames"] for r in vid)
        lines.append(f"utterances with faceless frames: {with_faceless}")
    methods = Counter(r["align_method"] for r in ok)
    lines.append("alignment: " + ", ".join(f"{m} {n}" for m, n in sorted(methods.items())))
    fallbacks = sum(n for m, n in methods.items() if m != "pocketsphinx")
    pct = 100 * fallbacks / len(ok) if ok else 0.0
    lines.append(
        f"alignment fallbacks (wider beam or corpus word timings): {fallbacks} ({pct:.1f} %)"
    )
    lines += _quality_lines(rows)
    if vid:
        trunc = [r for r in vid if r.get("frames_audio") != r.get("frames_video")]
        lines.append(
            f"audio/video frame counts differing (truncated to the shorter): {len(trunc)}"
            + (
                " — "
                + ", ".join(
                    f"{r['id']} a{r['frames_audio']}/v{r['frames_video']}" for r in trunc[:8]
                )
                if trunc
                else ""
            )  # fmt: skip
        )
    if seconds is not None and seconds > 0:
        lines.append(f"time: {seconds:.1f} s")
    return "\n".join(lines)


def alignment_quality(rows: list[dict]) -> dict | None:
    """Alignment against the canonical phones over the ``ok`` rows that have them: ``n``
    utterances, ``per`` (all errors over all canonical phones), ``median_per``, ``exact``
    (share of utterances with no error), ``worst`` (up to 5 ``(per, speaker/id)``); None when
    no row has canonical phones."""
    scored = [r for r in rows if r["status"] == "ok" and r.get("canonical_phones")]
    if not scored:
        return None
    per = np.array([r["phone_errors"] / r["canonical_phones"] for r in scored])
    worst = sorted(zip(per, (f"{r['speaker']}/{r['id']}" for r in scored), strict=True),
                   key=lambda x: -x[0])[:5]  # fmt: skip
    return {
        "n": len(scored),
        "per": sum(r["phone_errors"] for r in scored) / sum(r["canonical_phones"] for r in scored),
        "median_per": float(np.median(per)),
        "exact": float(np.mean(per == 0)),
        "worst": [(round(float(p), 4), k) for p, k in worst],
    }


def _quality_lines(rows: list[dict]) -> list[str]:
    q = alignment_quality(rows)
    if q is None:
        return []
    return [
        f"aligned phones vs the corpus's canonical phones ({q['n']} utterances): phone error "
        f"rate {100 * q['per']:.2f} % (edit distance, silences left out; median per utterance "
        f"{100 * q['median_per']:.2f} %, {100 * q['exact']:.1f} % of utterances exact)",
        "  worst: " + ", ".join(f"{k} {100 * p:.0f} %" for p, k in q["worst"]),
    ]


def write_report(
    out: str | Path, rows: list[dict], report_dir: str | Path, n: int = 4
) -> list[Path]:
    """PNGs for up to ``n`` prepared utterances: a video frame with its 68 landmarks, the
    mouth opening over time and the phone/word timeline."""
    mpl = require("matplotlib", "train")
    mpl.use("Agg")
    import matplotlib.pyplot as plt

    report_dir = Path(report_dir)
    report_dir.mkdir(parents=True, exist_ok=True)
    written = []
    ok = [r for r in rows if r["status"] == "ok"]
    step = max(len(ok) // n, 1)
    for r in ok[::step][:n]:
        rec = load_record(record_path(out, r["speaker"], r["id"]))
        meta = rec.meta
        if meta.get("video") is False:
            written.append(_audio_only_page(rec, report_dir / f"{r['speaker']}_{r['id']}.png"))
            continue
        opening = np.linalg.norm(rec.landmarks[:, 66] - rec.landmarks[:, 62], axis=1)
        k = int(np.nanargmax(opening)) if np.isfinite(opening).any() else 0
        gray = next(g for i, g in iter_gray_frames(meta["source"]["video"]) if i == k)
        fig = plt.figure(figsize=(9, 7.5))
        ax = fig.add_axes([0.05, 0.38, 0.9, 0.58])
        ax.imshow(gray, cmap="gray")
        pts = rec.landmarks[k]
        for lo, hi, colour in ((0, 17, "y"), (17, 27, "c"), (27, 36, "m"), (36, 48, "lime"),
                               (MOUTH.start, MOUTH.stop, "r")):  # fmt: skip
            ax.plot(pts[lo:hi, 0], pts[lo:hi, 1], "o", ms=2.5, color=colour)
        ax.set_title(f"{r['speaker']}/{r['id']}  frame {k} ({k / FPS:.2f} s)  "
                     f"“{meta['transcript']}”  [{meta['align_method']}]", fontsize=9)  # fmt: skip
        ax.axis("off")
        tl = fig.add_axes([0.07, 0.06, 0.88, 0.28])
        t = np.arange(len(rec.valid)) / FPS
        tl.plot(t, opening, "k-", lw=1, label="mouth opening (px, 62–66)")
        top = np.nanmax(opening) if np.isfinite(opening).any() else 1.0
        for label, s, e in meta["alignment"]["phones"]:
            if label != "sil":
                tl.axvspan(s, e, ymin=0.0, ymax=0.12, color="tab:blue", alpha=0.25, lw=0.5, ec="k")
                tl.text((s + e) / 2, -0.06 * top, label, ha="center", fontsize=6)
        for label, s, e in meta["alignment"]["words"]:
            tl.text((s + e) / 2, 1.08 * top, label, ha="center", fontsize=7, color="tab:blue")
        for w in meta["corpus_words"] or []:
            tl.axvline(w["start"], color="tab:orange", lw=0.6, ls="--")
        inv = ~rec.valid
        if inv.any():
            tl.fill_between(t, 0, top, where=inv, color="red", alpha=0.15, label="no face")
        tl.axvline(k / FPS, color="r", lw=0.8)
        tl.set_ylim(-0.12 * top, 1.18 * top)
        tl.set_xlim(0, len(t) / FPS)
        tl.set_xlabel("s   (phones: blue; corpus word starts: orange dashes)")
        tl.legend(fontsize=7, loc="upper right")
        path = report_dir / f"{r['speaker']}_{r['id']}.png"
        with atomic_output(path) as tmp:
            fig.savefig(tmp, dpi=100, format="png")
        plt.close(fig)
        written.append(path)
    return written


def _audio_only_page(rec, path: Path) -> Path:
    """An audio-only record's page: log frame energy (feature 0: c0 is the log energy,
    DESIGN step 1) under its phones and words."""
    import matplotlib.pyplot as plt

    meta = rec.meta
    fig, tl = plt.subplots(figsize=(9, 3.5))
    t = np.arange(rec.n_frames) / FPS
    energy = rec.features[:, 0]
    lo, hi = float(energy.min()), float(energy.max())
    span = hi - lo or 1.0
    tl.plot(t, energy, "k-", lw=1, label="log frame energy")
    for label, s, e in meta["alignment"]["phones"]:
        if label != "sil":
            tl.axvspan(s, e, ymin=0.0, ymax=0.12, color="tab:blue", alpha=0.25, lw=0.5, ec="k")
            tl.text((s + e) / 2, lo - 0.06 * span, label, ha="center", fontsize=6)
    for s, e, word in meta["words"]:
        tl.text((s + e) / 2, hi + 0.08 * span, word, ha="center", fontsize=7, color="tab:blue")
    q = meta.get("alignment_quality") or {}
    per = f"  PER {100 * q['per']:.0f} %" if q.get("per") is not None else ""
    tl.set_title(f"{meta['speaker']}/{meta['id']}  “{meta['transcript']}”  "
                 f"[{meta['align_method']}{per}]", fontsize=9)  # fmt: skip
    tl.set_ylim(lo - 0.12 * span, hi + 0.18 * span)
    tl.set_xlim(0, len(t) / FPS)
    tl.set_xlabel("s   (phones: blue; audio only: no landmarks)")
    tl.legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=100, format="png")
    plt.close(fig)
    return path


def cli_prepare(args) -> int:
    t0 = time.perf_counter()
    rows = prepare_corpus(
        args.corpus,
        args.output,
        corpus_format=args.corpus_format,
        workers=args.workers,
        ray=args.ray,
        aligner=args.aligner,
        limit=args.limit,
        progress=not args.no_progress,
    )
    print(summarize(rows, time.perf_counter() - t0))
    if args.report:
        for path in write_report(args.output, rows, args.report):
            print(f"report: {path}")
    if not any(r["status"] == "ok" for r in rows):
        print("avalips prepare: nothing could be prepared", file=sys.stderr)
        return 1
    return 0


__all__ = ["prepare_corpus", "prepare_utterance", "summarize", "alignment_quality",
           "write_report", "cli_prepare", "store_config", "Word"]  # fmt: skip
