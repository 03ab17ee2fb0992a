"""Other voices (DESIGN step 10, "Other voices"): ``avalips eval MODEL PREPARED --voices``.

One report on how a model does for people, rooms and microphones it never trained on:

- **s1 test split**: :func:`avalips.training.evaluate.evaluate` as ``avalips eval`` runs it
  (lip error, still face, floor, gap closed), nothing recomputed here.
- **data/wild** (validation only: nothing is fitted on it): dlib landmarks of every frame
  (cached), aligned to the avatar as in DESIGN step 6. There is no transcript, so the rest
  shape is the clip's own *quiet frames*: the ``QUIET_FRACTION`` of its valid frames with the
  lowest :func:`hop_rms` (the RMS of the frame's own 40 ms of audio, centred on its time).
  Truth and every prediction (model, loudness, floor) are referenced the same way: minus
  their own mean over those frames, plus ``Pr(B_0)``. The mouth-opening correlation is
  Pearson's over valid frames between :func:`mouth_opening` of the truth and of ``g(α)``.
- **voices corpora**: per speaker, mouth activity ``1 − α_0`` in speech against silence
  (speech and silence from the forced alignment of a prepared store where there is one,
  else :func:`energy_vad`), and the share of speakers whose activity in speech is at least
  ``ACTIVITY_RATIO`` times that in silence, by sex and child / adult.
- **viseme agreement** on speech frames (``argmax_{j≥1} α_j`` against the aligned class), per
  class recall, the confusion matrix and the share of speech frames each class is the
  largest of all 15 weights; on the s1 test split and speechocean762's held-out speakers.
  Beside them the same for the s1 test split's *viseme floor* (:func:`floor_agreement`): the
  weights that best fit the truth's own mouth, where ``L_land`` alone pulls a model.
- **perturbation table**: the s1 test split played back through :mod:`avalips.training.augment`.
- **contact sheet**: an artist's avatar (TalkingHead) on words that need each viseme.

The model runs as ``animate`` runs it (numpy engine, default post-processing: silence gate at
-40 dBFS, no smoothing), except in the s1 table and the perturbation table, which are
``evaluate``'s (the network's output without post-processing). The silence gate moves weight to
``α_0`` only, so ``argmax_{j≥1}`` (agreement, recall) is the same either way.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from avalips.avatar import load_avatar
from avalips.core import face68
from avalips.core.audio import features, frame_rms, load_audio
from avalips.core.errors import AvalipsError, atomic_output, write_atomic, write_error
from avalips.core.face68 import INNER_LIP_PAIRS, lip_error
from avalips.core.phonemes import PHONES, normalize_phone
from avalips.core.timebase import HOP, HOP_MS, SAMPLE_RATE
from avalips.network.engine import Engine
from avalips.runtime.postprocess import PostProcess
from avalips.runtime.render import (
    Camera,
    Renderer,
    contact_sheet,
    frame_camera,
    landmark_mesh_index,
    save_png,
)
from avalips.training import augment
from avalips.training import evaluate as ev
from avalips.training import landmarks as lm
from avalips.training.dataset import MANIFEST, load_record, record_path, record_source, save_npz
from avalips.training.evaluate import loudness, pyplot, viseme_floor
from avalips.training.targets import align_to_avatar

QUIET_FRACTION = 0.2  # the share of a wild clip's valid frames that make its rest shape
MIN_QUIET_FRAMES = 5
ACTIVITY_RATIO = 3.0  # "the mouth moves in speech": activity in speech >= 3x in silence
CHILD_AGE = 15  # speechocean762: a speaker younger than this is a child
PER_SPEAKER = 8  # utterances per speechocean762 speaker (of 20): the run stays under 15 min
VAD_SPEECH_DB = 20.0  # energy VAD: speech within this many dB of the utterance's 95th pct,
VAD_SILENCE_DB = 25.0  # silence more than this below it and within VAD_FLOOR_DB of its 5th
VAD_FLOOR_DB = 6.0  # (LibriSpeech's noise floors lie 15-70 dB under its speech)
SILENCE_MARGIN_FRAMES = 2  # a silent frame lies 80 ms (as DESIGN's rest frames) from speech
WORD_MARGIN_S = 0.2  # audio kept either side of a word cut out for the contact sheet

# label -> (augment.perturb kind, amount); each row is reported beside the clean playback
PERTURBATIONS = augment.PLAYBACKS
PERTURB_EXEMPT = "noise 0 dB SNR"  # the target excepts it: reported, not judged

# word -> the viseme classes it is on the sheet for (oculus15 names); together all 14
SHEET_WORDS = {
    "two": ("DD", "U"),
    "oh": ("O",),
    "see": ("SS", "I"),
    "church": ("CH", "RR"),
    "thin": ("TH", "I", "nn"),
    "key": ("kk", "I"),
    "red": ("RR", "E", "DD"),
    "food": ("FF", "U", "DD"),
    "map": ("PP", "aa"),
}
SHEET_COLUMNS = 3  # tiles per word: its first three phones
GRID_SPELLING = {"see": "c", "oh": "o"}  # GRID's letters as its transcripts spell them


# ---------------------------------------------------------------- measures (pure numpy)


def hop_rms(x: np.ndarray, n: int) -> np.ndarray:
    """RMS ``[n]`` of each frame's own 40 ms: samples ``[t·HOP − HOP/2, t·HOP + HOP/2)`` of
    ``x`` (25 kHz; zeros outside the signal), the frame's time at the centre."""
    x = np.asarray(x, np.float64)
    half = HOP // 2
    pad = np.zeros(n * HOP)
    seg = x[: max(0, n * HOP - half)]
    pad[half : half + len(seg)] = seg
    return np.sqrt(np.mean(pad.reshape(n, HOP) ** 2, axis=1))


def quiet_frames(
    level: np.ndarray, valid: np.ndarray, fraction: float = QUIET_FRACTION
) -> np.ndarray:
    """``[T]`` bool: the ``fraction`` of the ``valid`` frames (at least MIN_QUIET_FRAMES) with
    the lowest ``level`` (e.g. :func:`hop_rms`); ties by frame order."""
    valid = np.asarray(valid, bool)
    idx = np.flatnonzero(valid)
    if len(idx) < MIN_QUIET_FRAMES:
        raise AvalipsError(f"{len(idx)} valid frames: too few to find quiet ones in")
    k = max(MIN_QUIET_FRAMES, int(round(fraction * len(idx))))
    order = idx[np.argsort(np.asarray(level)[idx], kind="stable")]
    out = np.zeros(len(valid), bool)
    out[order[:k]] = True
    return out


def reference(shapes: np.ndarray, quiet: np.ndarray, neutral: np.ndarray) -> np.ndarray:
    """``shapes [T, 68, 2]`` minus their mean over the ``quiet`` frames plus ``neutral
    [68, 2]``: the quiet frames' mean becomes the avatar's neutral face."""
    shapes = np.asarray(shapes, np.float64)
    return shapes - shapes[quiet].mean(axis=0) + neutral


def mouth_opening(shapes: np.ndarray) -> np.ndarray:
    """Inner-lip opening ``[...]`` of ``[..., 68, 2]`` shapes (y up): the mean over the three
    inner-lip pairs of upper y minus lower y. Linear in the points, so a constant offset of
    the shapes moves it by a constant and leaves its correlations alone."""
    s = np.asarray(shapes, np.float64)
    up = [a for a, _ in INNER_LIP_PAIRS]
    lo = [b for _, b in INNER_LIP_PAIRS]
    return (s[..., up, 1] - s[..., lo, 1]).mean(axis=-1)


def correlation(a: np.ndarray, b: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Pearson's r of two series over ``valid`` frames; NaN when either is constant (to
    rounding) or fewer than two frames are left."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    v = np.isfinite(a) & np.isfinite(b)
    if valid is not None:
        v &= np.asarray(valid, bool)
    a, b = a[v], b[v]
    if any(len(s) < 2 or np.ptp(s) <= 1e-9 * np.abs(s).max() for s in (a, b)):
        return float("nan")  # constant up to rounding: no correlation to speak of
    a, b = a - a.mean(), b - b.mean()
    return float((a * b).sum() / np.sqrt((a * a).sum() * (b * b).sum()))


def energy_vad(x: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """``(speech [n], silence [n])`` bool from the audio alone. Per frame the level of
    :func:`hop_rms` in dB; speech: within VAD_SPEECH_DB of the utterance's 95th percentile
    level; silence: below both its 5th percentile + VAD_FLOOR_DB (the noise floor, whatever
    the room) and the 95th percentile − VAD_SILENCE_DB (clearly under speech), and
    SILENCE_MARGIN_FRAMES from any frame that is not; frames in between are neither."""
    level = 20 * np.log10(np.maximum(hop_rms(x, n), 1e-10))
    top, floor = (float(v) for v in np.percentile(level, [95, 5]))
    speech = level >= top - VAD_SPEECH_DB
    quiet = level < min(floor + VAD_FLOOR_DB, top - VAD_SILENCE_DB)
    return speech, _away_from(~quiet, quiet)


def _away_from(active: np.ndarray, candidates: np.ndarray) -> np.ndarray:
    """``candidates`` that lie more than SILENCE_MARGIN_FRAMES from every ``active`` frame."""
    near = active.copy()
    for k in range(1, SILENCE_MARGIN_FRAMES + 1):
        near[k:] |= active[:-k]
        near[:-k] |= active[k:]
    return candidates & ~near


def phone_speech_silence(phones: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(speech, silence)`` from frame phones (0 = sil): speech is every phone frame, silence
    the sil frames at least SILENCE_MARGIN_FRAMES (80 ms) from speech (DESIGN's rest frames)."""
    speech = np.asarray(phones) != 0
    return speech, _away_from(speech, ~speech)


# ---------------------------------------------------------------- result types


@dataclass
class WildClip:
    """One data/wild clip. Lip errors in % IOD over valid frames, every shape referenced to
    the clip's quiet frames; correlations of the inner-lip opening with the truth's."""

    name: str
    frames: int
    valid_frames: int
    quiet_frames: int
    model: float
    still: float
    floor: float
    loudness: float
    corr_model: float
    corr_loudness: float

    @property
    def gap_closed(self) -> float:
        return (self.still - self.model) / (self.still - self.floor)


@dataclass
class SpeakerActivity:
    """Mean ``1 − α_0`` of one speaker over speech and silence frames, with animate's
    post-processing (``speech``, ``silence``) and of the network alone (``*_raw``)."""

    corpus: str
    speaker: str
    sex: str  # "F" / "M"
    age: int | None
    utterances: int
    labels: str  # "alignment" or "energy VAD"
    speech_frames: int
    silence_frames: int
    speech: float
    silence: float
    speech_raw: float
    silence_raw: float

    @property
    def group(self) -> str:
        return "adult" if self.age is None or self.age >= CHILD_AGE else "child"

    def moves(self, raw: bool = False) -> bool | None:
        """Activity in speech ≥ ACTIVITY_RATIO × in silence; None without silence frames."""
        if self.silence_frames == 0 or self.speech_frames == 0:
            return None
        sp, si = (self.speech_raw, self.silence_raw) if raw else (self.speech, self.silence)
        return bool(sp >= ACTIVITY_RATIO * si and sp > 0)


@dataclass
class Agreement:
    """Viseme agreement on ``name``'s speech frames (aligned class ≠ 0).

    ``confusion [C−1, C−1]`` counts frames (row: aligned class 1..N, column: argmax_{j≥1});
    ``largest [C]`` the share of speech frames where each class (0 = sil) is the largest of
    all C weights after post-processing; :attr:`spoken` the share aligned to each class (a
    class spoken on under 1 % of the frames is the largest on ≥ 1 % only by false alarms).
    """

    name: str
    classes: tuple[str, ...]
    utterances: int
    confusion: np.ndarray
    largest: np.ndarray

    @property
    def frames(self) -> int:
        return int(self.confusion.sum())

    @property
    def agreement(self) -> float:
        n = self.confusion.sum()
        return float(np.trace(self.confusion) / n) if n else float("nan")

    @property
    def spoken(self) -> np.ndarray:
        """``[C−1]``: the share of the speech frames aligned to each class 1..N."""
        n = self.confusion.sum()
        return self.confusion.sum(axis=1) / n if n else np.zeros(len(self.confusion))

    @property
    def recall(self) -> np.ndarray:
        rows = self.confusion.sum(axis=1)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(rows > 0, np.diag(self.confusion) / np.maximum(rows, 1), np.nan)


@dataclass
class SheetTile:
    word: str
    phone: str
    expected: str  # the viseme class the phone maps to
    top: str  # the largest of the 15 weights at that frame
    top_weight: float
    expected_weight: float
    source: str  # utterance key the word was cut from


@dataclass
class Target:
    name: str
    met: bool | None  # None: not measured
    figure: str


@dataclass
class VoicesResult:
    """Everything ``avalips eval --voices`` measured; :func:`write_voices_report` writes it."""

    model: str
    s1_table: str
    s1_test: dict  # lip error of model / still / floor / loudness, gap closed, utterances
    wild: list[WildClip]
    activity: list[SpeakerActivity]
    agreement: list[Agreement]
    clean: float
    perturbed: dict  # label -> lip error % IOD
    sheet: list[SheetTile]
    sheet_image: np.ndarray | None = field(default=None, repr=False)
    confusion_labels: tuple[str, ...] = ()
    wild_traces: dict = field(default_factory=dict, repr=False)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0
    floor_agreement: Agreement | None = None  # the s1 test split's viseme floor (the truth's)

    def targets(self) -> list[Target]:
        return _targets(self)


# ---------------------------------------------------------------- the model as animate runs it


class _Animator:
    """``(raw α [T, C], α after animate's default post-processing)`` from raw features and the
    window RMS, through the numpy engine (equal to ``animate`` on the same audio)."""

    def __init__(self, ckpt):
        self.engine = Engine(ckpt)

    def __call__(self, feats: np.ndarray, rms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raw = np.asarray(self.engine.run(np.asarray(feats, np.float32)), np.float64)
        return raw, np.asarray(PostProcess()(raw, _fit(rms, len(raw))), np.float64)


def _fit(a: np.ndarray, n: int) -> np.ndarray:
    a = np.asarray(a)
    return a[:n] if len(a) >= n else np.pad(a, (0, n - len(a)), mode="edge")


def _audio(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(samples @25 kHz, features [T, 65], window RMS [T])`` of a file."""
    x = load_audio(path)
    return x, features(x), frame_rms(x)


# ---------------------------------------------------------------- data/wild


def _sha(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def wild_landmarks(path: Path, cache_dir: Path | None) -> tuple[np.ndarray, np.ndarray]:
    """``(landmarks [T, 68, 2] px, valid [T])`` of every frame (landmarks.track_video), cached
    by the file's content and the tracker's settings."""
    key = f"{path.stem}-{_sha(path)[:16]}-d{lm.DETECT_EVERY}u{lm.UPSAMPLE}.npz"
    cached = cache_dir / "wild" / key if cache_dir else None
    if cached is not None and cached.exists():
        with np.load(cached) as z:
            return z["landmarks"], z["valid"]
    track = lm.track_video(path)
    if cached is not None:
        save_npz(cached, landmarks=track.landmarks, valid=track.valid)
    return track.landmarks, track.valid


def evaluate_wild_clip(
    path: Path, animator, P: np.ndarray, loud, cache_dir: Path | None, subset: str = "rigid"
) -> tuple[WildClip, dict]:
    """One clip of data/wild (see the module docstring); also its opening traces."""
    x, feats, rms = _audio(path)
    pts, valid = wild_landmarks(path, cache_dir)
    T = min(len(feats), len(valid))
    _, alpha = animator(feats, rms)
    P0 = P[0]
    aligned = align_to_avatar(pts[:T], P0, subset)
    valid = np.asarray(valid[:T], bool) & np.isfinite(aligned).all(axis=(1, 2))
    quiet = quiet_frames(hop_rms(x, T), valid)
    truth = reference(aligned, quiet, P0)
    shapes = {
        "model": face68.g(alpha[:T], P),
        "still": np.broadcast_to(P0, truth.shape),
        "floor": face68.g(viseme_floor(np.where(valid[:, None, None], truth, P0), P), P),
        "loudness": loud.predict(loudness(feats)[:T]),
    }
    shapes = {k: reference(v, quiet, P0) for k, v in shapes.items()}
    err = {k: lip_error(v, truth, valid) for k, v in shapes.items()}
    o_truth = mouth_opening(truth)
    clip = WildClip(
        name=path.stem,
        frames=T,
        valid_frames=int(valid.sum()),
        quiet_frames=int(quiet.sum()),
        model=err["model"],
        still=err["still"],
        floor=err["floor"],
        loudness=err["loudness"],
        corr_model=correlation(o_truth, mouth_opening(shapes["model"]), valid),
        corr_loudness=correlation(o_truth, mouth_opening(shapes["loudness"]), valid),
    )
    traces = {
        "truth": np.where(valid, o_truth, np.nan),
        "model": mouth_opening(shapes["model"]),
        "loudness": mouth_opening(shapes["loudness"]),
        "quiet": quiet,
    }
    return clip, traces


# ---------------------------------------------------------------- voices corpora


def _read_lines(path: Path) -> list[str]:
    try:
        return path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read ({exc.strerror or exc})") from None


def _read_table(path: Path) -> dict[str, str]:
    out = {}
    for line in _read_lines(path):
        parts = line.split(None, 1)
        if len(parts) == 2:
            out[parts[0]] = parts[1].strip()
    return out


def so762_speakers(root: Path) -> dict[str, tuple[str, int | None]]:
    """speechocean762's ``{speaker: (sex "F"/"M", age)}`` from spk2gender and spk2age."""
    sex = _read_table(root / "spk2gender")
    age = _read_table(root / "spk2age")
    out = {}
    for s, g in sex.items():
        try:
            a = int(age[s]) if s in age else None
        except ValueError:
            raise AvalipsError(f"{root / 'spk2age'}: age of {s} is not a number") from None
        out[s] = (g.upper(), a)
    return out


def librispeech_speakers(root: Path) -> dict[str, str]:
    """``{speaker id: "F"/"M"}`` from LibriSpeech's SPEAKERS.TXT (``ID | SEX | ...``)."""
    out = {}
    for line in _read_lines(root / "SPEAKERS.TXT"):
        if line.startswith(";") or "|" not in line:
            continue
        fields = [f.strip() for f in line.split("|")]
        if len(fields) >= 2 and fields[1] in ("F", "M"):
            out[fields[0]] = fields[1]
    return out


def _subsample(items: list, n: int) -> list:
    """``n`` evenly spaced items of a sorted list (all when ``n`` is 0 or more than it has)."""
    if n <= 0 or len(items) <= n:
        return list(items)
    return [items[i] for i in np.unique(np.linspace(0, len(items) - 1, n).round().astype(int))]


@dataclass
class _Acc:
    n: int = 0
    sp: list = field(default_factory=lambda: [0, 0.0, 0.0])  # frames, post sum, raw sum
    si: list = field(default_factory=lambda: [0, 0.0, 0.0])

    def add(self, mask: np.ndarray, post: np.ndarray, raw: np.ndarray, into: list) -> None:
        into[0] += int(mask.sum())
        into[1] += float((1 - post[mask, 0]).sum())
        into[2] += float((1 - raw[mask, 0]).sum())

    def result(self, corpus, speaker, sex, age, labels) -> SpeakerActivity:
        def mean(a, i):
            return a[i] / a[0] if a[0] else float("nan")

        return SpeakerActivity(
            corpus, speaker, sex, age, self.n, labels, self.sp[0], self.si[0],
            mean(self.sp, 1), mean(self.si, 1), mean(self.sp, 2), mean(self.si, 2),
        )  # fmt: skip


def _store_rows(store: Path) -> list[dict]:
    """Manifest rows of a prepared store whose status is ok."""

    try:
        lines = (store / MANIFEST).read_text(encoding="utf-8").splitlines()
        rows = [json.loads(line) for line in lines if line.strip()]
    except FileNotFoundError:
        raise AvalipsError(f"{store}: not a prepared store (no {MANIFEST})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AvalipsError(f"{store}/{MANIFEST}: unreadable ({exc})") from None
    return [r for r in rows if r.get("status") == "ok"]


def _load(store: Path, row: dict):
    return load_record(record_path(store, row["speaker"], row["id"]))


def _source(rec) -> str | None:
    return record_source(rec)


def _corpus_split(rec, split: dict[str, str]) -> str | None:
    """A record's corpus split: its meta's ``corpus_split``, else the corpus's ``split`` file."""
    return (rec.meta or {}).get("corpus_split") or split.get(rec.id)


def so762_activity(
    root: Path, store: Path | None, animator, per_speaker: int, progress=None
) -> tuple[list[SpeakerActivity], list]:
    """Per-speaker activity on speechocean762 and, from the store, the held-out speakers'
    ``(alpha, classes)`` pairs for agreement. With a store: its records (features, frame
    phones: speech / silence from the alignment); without: the audio and :func:`energy_vad`."""
    info = so762_speakers(root)
    split = _read_table(root / "split")
    accs: dict[str, _Acc] = {}
    held_out = []
    labels = "alignment" if store else "energy VAD"
    if store:
        rows = sorted(_store_rows(store), key=lambda r: (r["speaker"], r["id"]))
        by_spk: dict[str, list] = {}
        for r in rows:
            by_spk.setdefault(r["speaker"], []).append(r)
        chosen = [r for rs in by_spk.values() for r in _subsample(rs, per_speaker)]
        for r in _tick(chosen, progress, "speechocean762"):
            rec = _load(store, r)
            src = _source(rec)
            if src is None:
                raise AvalipsError(f"{store}: record {r['id']} names no source audio")
            rms = frame_rms(load_audio(src))
            raw, post = animator(rec.features, rms)
            speech, silence = phone_speech_silence(rec.phones)
            acc = accs.setdefault(rec.speaker, _Acc())
            acc.n += 1
            acc.add(speech, post, raw, acc.sp)
            acc.add(silence, post, raw, acc.si)
            if _corpus_split(rec, split) == "test":
                held_out.append((raw, post, np.asarray(rec.phones)))
    else:
        audio = root / "audio"
        for spk in _tick(sorted(p.name for p in audio.iterdir() if p.is_dir()), progress, "so762"):
            files = _subsample(sorted((audio / spk).glob("*.ogg")), per_speaker)
            acc = accs.setdefault(spk, _Acc())
            for f in files:
                _vad_utterance(f, animator, acc)
    out = []
    for spk, acc in sorted(accs.items()):
        sex, age = info.get(spk, ("?", None))
        out.append(acc.result("speechocean762", spk, sex, age, labels))
    return out, held_out


def _vad_utterance(path: Path, animator, acc: _Acc) -> None:
    x, feats, rms = _audio(path)
    raw, post = animator(feats, rms)
    speech, silence = energy_vad(x, len(raw))
    acc.n += 1
    acc.add(speech, post, raw, acc.sp)
    acc.add(silence, post, raw, acc.si)


def librispeech_activity(root: Path, animator, progress=None) -> list[SpeakerActivity]:
    """Per-speaker activity on LibriSpeech (every utterance; speech / silence by energy VAD:
    the corpus has no transcripts here)."""
    sex = librispeech_speakers(root)
    audio = root / "audio"
    if not audio.is_dir():
        raise AvalipsError(f"{audio}: no such folder")
    out = []
    for spk in _tick(sorted(p.name for p in audio.iterdir() if p.is_dir()), progress, "libri"):
        acc = _Acc()
        for f in sorted((audio / spk).glob("*.ogg")):
            _vad_utterance(f, animator, acc)
        if acc.n:
            out.append(acc.result("librispeech", spk, sex.get(spk, "?"), None, "energy VAD"))
    return out


def _tick(items, progress, label):
    if progress is None:
        return items
    return progress(items, desc=label, leave=False)


# ---------------------------------------------------------------- viseme agreement


def agreement(name: str, pairs: list, vmap) -> Agreement:
    """Agreement over ``pairs`` of ``(raw α [T, C], post-processed α [T, C], classes [T])``
    (classes: aligned viseme class per frame; 0 = silence)."""
    C = vmap.n_classes
    conf = np.zeros((C - 1, C - 1), np.int64)
    largest = np.zeros(C)
    for raw, post, cls in pairs:
        cls = np.asarray(cls)[: len(raw)]
        speech = cls != 0
        pred = np.argmax(raw[: len(cls), 1:], axis=1) + 1
        np.add.at(conf, (cls[speech] - 1, pred[speech] - 1), 1)
        top = np.argmax(post[: len(cls)], axis=1)[speech]
        largest += np.bincount(top, minlength=C)
    n = conf.sum()
    return Agreement(name, tuple(vmap.classes), len(pairs), conf, largest / n if n else largest)


def floor_agreement(name: str, items: list, P: np.ndarray, vmap) -> Agreement:
    """The agreement of the viseme floor (``evaluate.viseme_floor``: per frame the convex mix
    whose mouth points best fit the truth) on ``items`` (``EvalItem`` with landmarks): how
    often the truth's own best weights make each viseme the largest. Frames without valid
    landmarks are left out (counted as silence)."""
    pairs = []
    for it in items:
        T = min(len(it.truth), len(it.classes))
        valid = np.asarray(it.valid[:T], bool)
        alpha = viseme_floor(np.where(valid[:, None, None], it.truth[:T], P[0]), P)
        pairs.append((alpha, alpha, np.where(valid, it.classes[:T], 0)))
    return agreement(name, pairs, vmap)


# ---------------------------------------------------------------- contact sheet


def _intervals(items) -> list[tuple[str, float, float]]:
    """``[(label, start s, end s)]`` from ``[label, start, end]`` or ``[start, end, label]``
    lists or ``{word, start, end}`` dicts; anything else is skipped."""
    out = []
    for w in items or []:
        if isinstance(w, dict):
            w = (w.get("word"), w.get("start"), w.get("end"))
        if not isinstance(w, (list, tuple)) or len(w) < 3:
            continue
        label = next((v for v in w[:3] if isinstance(v, str)), None)
        times = [float(v) for v in w[:3] if isinstance(v, (int, float))]
        if label is not None and len(times) == 2:
            out.append((label, times[0], times[1]))
    return out


def _words_of(meta: dict) -> list[tuple[str, float, float]]:
    """``[(word lower-case, start s, end s)]`` of a record: the aligned words (meta ``words``,
    else the alignment's), which match its phones, else the corpus's own timings."""
    for items in (
        meta.get("words"),
        (meta.get("alignment") or {}).get("words"),
        meta.get("corpus_words"),
    ):
        out = [(w.lower(), s, e) for w, s, e in _intervals(items)]
        if out:
            return out
    return []


def _find_word(word: str, so762_root: Path | None, so762_store: Path | None, grid_records):
    """``(record, start, end)`` of a spoken ``word``: a held-out speechocean762 speaker first,
    then any of its speakers, then GRID; None when none has it."""
    if so762_store is not None and so762_root is not None:
        text = _read_table(so762_root / "text")
        with_word = {u for u, t in text.items() if word.upper() in t.split()}
        split = _read_table(so762_root / "split")
        rows = [r for r in _store_rows(so762_store) if r["id"] in with_word]
        rows.sort(key=lambda r: (split.get(r["id"]) != "test", r["id"]))
        for r in rows:
            rec = _load(so762_store, r)
            for w, s, e in _words_of(rec.meta):
                if w == word:
                    return rec, s, e
    spelled = GRID_SPELLING.get(word, word)
    for rec in grid_records:
        for w, s, e in _words_of(rec.meta):
            if w == spelled:
                return rec, s, e
    return None


def mouth_camera(avatar, margin: float = 1.5):
    """A frontal camera on the mouth: centred on the top of the box of the vertices the
    ``viseme_aa`` target moves (lips, jaw, chin), ``margin`` times the box's width across; the
    whole head when the avatar has no such target."""
    cam = frame_camera(avatar)
    mesh = avatar.meshes[landmark_mesh_index(avatar)]
    delta = mesh.targets.get("viseme_aa")
    if delta is None:
        return cam
    d = np.linalg.norm(np.asarray(delta, np.float64), axis=1)
    moved = np.asarray(mesh.positions, np.float64)[d > 0.2 * d.max()]
    lo, hi = moved[:, :2].min(0), moved[:, :2].max(0)
    half = margin * float(max(hi - lo)) / 2
    # the lips sit at the top of what the jaw-opening shape moves: centre the view there
    return Camera((float(lo[0] + hi[0]) / 2, float(hi[1])), half, cam.z_near, cam.z_far)


def contact_sheet_tiles(
    words: dict, ckpt, vmap, avatar_path, so762_root, so762_store, grid_records, tile: int = 192
) -> tuple[list[SheetTile], np.ndarray | None, list[str]]:
    """Each word cut from its utterance (± WORD_MARGIN_S) and animated alone, as a user saying
    one word; per phone of the word, the avatar at the frame nearest the phone's centre. One
    row per word. Returns the tiles, the sheet image (None when no word was found) and notes
    (words not found)."""
    animator = _Animator(ckpt)
    avatar = load_avatar(str(avatar_path))
    names = ["viseme_sil"] + [f"viseme_{c}" for c in vmap.classes[1:]]
    tiles, images, labels, notes = [], [], [], []
    with Renderer(avatar, size=tile, camera=mouth_camera(avatar)) as r:
        r.columns(names)  # refuses an avatar without the 15 Oculus targets, naming them
        for word in words:
            found = _find_word(word, so762_root, so762_store, grid_records)
            if found is None:
                notes.append(f'"{word}": in no record\'s word timings')
                continue
            rec, s, e = found
            x = load_audio(_source(rec))
            a = max(0, int((s - WORD_MARGIN_S) * SAMPLE_RATE))
            b = min(len(x), int((e + WORD_MARGIN_S) * SAMPLE_RATE))
            _, alpha = animator(features(x[a:b]), frame_rms(x[a:b]))
            row = []
            for ph, mid in _phone_segments(rec, s, e)[:SHEET_COLUMNS]:
                t = int(np.clip(round((mid - a / SAMPLE_RATE) * 1000 / HOP_MS), 0, len(alpha) - 1))
                w = alpha[t]
                expected = vmap.classes[vmap.class_of(ph)]
                top = int(np.argmax(w))
                tile_ = SheetTile(
                    word=word,
                    phone=normalize_phone(ph),
                    expected=expected,
                    top=vmap.classes[top],
                    top_weight=float(w[top]),
                    expected_weight=float(w[vmap.classes.index(expected)]),
                    source=f"{rec.speaker}/{rec.id}",
                )
                tiles.append(tile_)
                row.append(r.render(dict(zip(names, w.astype(np.float32).tolist(), strict=True))))
                weight = f"{tile_.expected_weight:.2f}".lstrip("0")
                labels.append(f"{word} {tile_.phone}: {expected} {weight} ({tile_.top})")
            if not row:
                notes.append(f'"{word}" ({rec.speaker}/{rec.id}): no phone inside its timing')
                continue
            blank = np.full_like(row[0], 255)
            images += row + [blank] * (SHEET_COLUMNS - len(row))
            labels += [""] * (SHEET_COLUMNS - len(row))
    if not images:
        return tiles, None, notes
    title = "word phone: the viseme it needs, that weight (the largest weight)"
    sheet = contact_sheet(images, labels, columns=SHEET_COLUMNS, tile=tile, title=title)
    return tiles, sheet, notes


def _phone_segments(rec, start: float, end: float) -> list[tuple[str, float]]:
    """``[(phone, centre s)]`` of the aligned phones (meta ``alignment.phones``, else runs of
    the frame phones) whose centre lies in ``[start, end)``, silence left out."""
    phones = _intervals((rec.meta.get("alignment") or {}).get("phones"))
    if not phones:
        ids = np.asarray(rec.phones)
        edges = np.flatnonzero(np.diff(ids)) + 1
        starts = np.concatenate([[0], edges])
        ends = np.concatenate([edges, [len(ids)]])
        # frame t shows the phone at t * 40 ms: a run of frames a..b-1 spans half a frame more
        phones = [
            (PHONES[ids[a]], (a - 0.5) * HOP_MS / 1000, (b - 0.5) * HOP_MS / 1000)
            for a, b in zip(starts, ends, strict=True)
        ]
    out = []
    for label, s, e in phones:
        mid = (s + e) / 2
        if start <= mid < end and label.lower() != "sil":
            out.append((label, mid))
    return out


# ---------------------------------------------------------------- the whole evaluation


def default_shared() -> Path:
    """``$AVALIPS_SHARED`` or ``../shared`` from the working directory (beside a checkout)."""
    return Path(os.environ.get("AVALIPS_SHARED") or Path.cwd().parent / "shared")


def _folder(path, what: str) -> Path:
    p = Path(path)
    if not p.is_dir():
        raise AvalipsError(f"{p}: no such folder ({what})")
    return p


def evaluate_voices(
    model="default",
    prepared=None,
    *,
    avatar="default",
    wild=None,
    voices=None,
    so762_store=None,
    sheet_avatar=None,
    cache_dir=".cache/voices",
    per_speaker: int = PER_SPEAKER,
    progress: bool = False,
    log=print,
) -> VoicesResult:
    """Every measure of the module docstring for ``model`` (a name, checkpoint or run folder).

    ``prepared``: the GRID store of the s1 test split (default: the one the model names);
    ``wild``: data/wild; ``voices``: data/voices (both default to ``default_shared()/data``);
    ``so762_store``: a prepared store of speechocean762 (default ``prepared/so762`` when it
    exists; without it speech / silence come from :func:`energy_vad` and there is no agreement
    on its held-out speakers nor words from it on the sheet); ``sheet_avatar``: the avatar of
    the contact sheet (default: TalkingHead's, read where it lies); ``cache_dir``: where the
    wild clips' landmarks are kept (None: not cached); ``per_speaker``: speechocean762
    utterances per speaker (0: all 20).
    """
    t_start = time.perf_counter()
    shared = default_shared()
    wild = _folder(wild or shared / "data" / "wild", "--wild: the data/wild clips")
    voices = _folder(voices or shared / "data" / "voices", "--voices-data: data/voices")
    so762_root = _folder(voices / "speechocean762", "speechocean762 in --voices-data")
    libri_root = _folder(voices / "librispeech", "librispeech in --voices-data")
    if so762_store is None and Path("prepared/so762/manifest.jsonl").exists():
        so762_store = "prepared/so762"
    so762_store = Path(so762_store) if so762_store else None
    if so762_store is not None and not (so762_store / "manifest.jsonl").exists():
        raise AvalipsError(f"{so762_store}: not a prepared store (no manifest.jsonl)")
    # read where it lies at run time, never copied
    sheet_avatar = Path(sheet_avatar or shared / "assets" / "talkinghead" / "brunette-t.glb")
    if not sheet_avatar.is_file():
        raise AvalipsError(f"{sheet_avatar}: no such avatar file (--sheet-avatar)")
    clips = sorted(p for p in wild.iterdir() if p.suffix.lower() in (".mp4", ".mkv", ".mov"))
    if not clips:
        raise AvalipsError(f"{wild}: no video clips")
    cache = Path(cache_dir) if cache_dir else None
    bar = __import__("tqdm").tqdm if progress else None
    notes: list[str] = []

    def step(msg):
        log(f"[{time.perf_counter() - t_start:6.0f} s] {msg}")

    step("s1 test split (evaluate)")
    result = ev.evaluate(model, prepared, avatar=avatar, perturb=False)
    ckpt, P, vmap, items, ids = result.ckpt, result.P, result.vmap, result.items, result.ids
    model_res = result.model
    loud_res = next(m for m in result.methods if m.name.startswith("loudness"))
    still, floor = result.still.overall(), result.floor.overall()
    s1 = {
        "utterances": len(ids),
        "model": model_res.overall(),
        "still": still,
        "floor": floor,
        "loudness": loud_res.overall(),
        "gap_closed": (still - model_res.overall()) / (still - floor),
    }
    animator = _Animator(ckpt)

    step("viseme agreement on the s1 test split")
    s1_pairs = []
    for i in ids:
        it = items[i]
        if not it.source:
            raise AvalipsError(f"{result.prepared}: record {i} names no source audio")
        raw, post = animator(it.features, frame_rms(load_audio(it.source)))
        s1_pairs.append((raw, post, it.classes))
    agreements = [agreement("GRID s1 test split", s1_pairs, vmap)]
    floor = floor_agreement("viseme floor, GRID s1 test split", [items[i] for i in ids], P, vmap)

    step(f"data/wild: {len(clips)} clips (dlib landmarks cached in {cache})")
    loud = ev.LoudnessBaseline().fit([items[i] for i in result.train_ids], P[0])
    wild_rows, traces = [], {}
    for c in clips:
        clip, tr = evaluate_wild_clip(c, animator, P, loud, cache)
        wild_rows.append(clip)
        traces[clip.name] = tr

    step(f"speechocean762 ({per_speaker or 'all'} utterances per speaker)")
    activity, held_out = so762_activity(so762_root, so762_store, animator, per_speaker, bar)
    if so762_store is None:
        notes.append(
            "No speechocean762 store (prepared/so762 or --so762-store): its speech / silence "
            "came from the energy VAD, its held-out agreement was not measured and its words "
            "were not on the contact sheet."
        )
    else:
        held = [(r, p, vmap.phone_ids_to_classes(ph)) for r, p, ph in held_out]
        if held:
            agreements.append(agreement("speechocean762 held-out speakers", held, vmap))
        else:
            notes.append(f"{so762_store}: no record with corpus_split 'test' for agreement.")
    step("librispeech (every utterance)")
    activity += librispeech_activity(libri_root, animator, bar)

    step("perturbed playback of the s1 test split")
    perturbed = ev.perturbed_errors(ev.load_net(ckpt), ckpt, items, ids, P, PERTURBATIONS)
    if not perturbed:
        notes.append("The s1 test split's source audio could not be read: no perturbation table.")

    step("contact sheet")
    tiles, sheet, sheet_notes = contact_sheet_tiles(
        SHEET_WORDS, ckpt, vmap, sheet_avatar, so762_root, so762_store, _grid_records(result)
    )
    notes += sheet_notes
    step("done")
    return VoicesResult(
        model=str(model),
        s1_table=ev.table(result),
        s1_test=s1,
        wild=wild_rows,
        activity=activity,
        agreement=agreements,
        clean=model_res.overall(),
        perturbed=perturbed,
        sheet=tiles,
        sheet_image=sheet,
        confusion_labels=tuple(vmap.classes[1:]),
        wild_traces=traces,
        notes=notes,
        seconds=time.perf_counter() - t_start,
        floor_agreement=floor,
    )


def _grid_records(result: ev.EvalResult) -> list:
    """The records of the s1 store, test utterances first (GRID's spoken words)."""
    store = result.store
    if store is None:
        return []
    test = set(result.ids)
    return sorted(store.records, key=lambda r: (r.id not in test, r.id))


# ---------------------------------------------------------------- targets (issue 19)

GROUPS = ("F", "M", "child", "adult")


def activity_groups(rows: list[SpeakerActivity], raw: bool = False) -> dict:
    """``{(corpus or "all", group): (speakers, speakers judged, share moving)}``, group one of
    GROUPS (a sex or an age group), pooled over the corpora under "all"."""
    out = {}
    for corpus in sorted({r.corpus for r in rows}) + ["all"]:
        for g in GROUPS:
            sel = [r for r in rows if corpus in ("all", r.corpus) and g in (r.sex, r.group)]
            if not sel:
                continue
            judged = [m for m in (r.moves(raw) for r in sel) if m is not None]
            share = float(np.mean(judged)) if judged else float("nan")
            out[(corpus, g)] = (len(sel), len(judged), share)
    return out


def _share_line(groups: dict) -> str:
    return ", ".join(f"{g} {_pct(v[2])} of {v[1]}" for (c, g), v in groups.items() if c == "all")


def _targets(res: VoicesResult) -> list[Target]:
    t = []
    if res.wild:
        corr = float(np.nanmean([c.corr_model for c in res.wild]))
        loud = float(np.nanmean([c.corr_loudness for c in res.wild]))
        t.append(
            Target(
                "data/wild: mouth-opening correlation ≥ 0.35, mean over the clips",
                corr >= 0.35,
                f"{corr:.2f} (loudness alone {loud:.2f})",
            )
        )
        below = sum(c.model < c.still for c in res.wild)
        t.append(
            Target(
                "data/wild: lip error below the still face on ≥ 4 of the 5 clips",
                below >= 4,
                f"{below} of {len(res.wild)}",
            )
        )
    if res.activity:
        groups = activity_groups(res.activity)
        ok = [v[2] >= 0.95 for (c, _), v in groups.items() if c == "all"]
        t.append(
            Target(
                f"voices: activity in speech ≥ {ACTIVITY_RATIO:g}× in silence for ≥ 95 % of the "
                "speakers of each sex and age group (animate's defaults)",
                bool(ok) and all(ok),
                _share_line(groups)
                + "; the network alone, no silence gate: "
                + _share_line(activity_groups(res.activity, raw=True)),
            )
        )
    by_name = {a.name: a for a in res.agreement}
    goals = {"GRID s1 test split": 0.55, "speechocean762 held-out speakers": 0.45}
    for name, goal in goals.items():
        a = by_name.get(name)
        t.append(
            Target(
                f"viseme agreement ≥ {100 * goal:.0f} % of speech frames, {name}",
                None if a is None else a.agreement >= goal,
                "not measured" if a is None else _pct(a.agreement, 1),
            )
        )
    for a in res.agreement:
        names = a.classes[1:]
        low = [n for n, s in zip(names, a.largest[1:], strict=True) if not s >= 0.01]
        t.append(
            Target(
                f"each of the {len(names)} visemes the largest weight on ≥ 1 % of speech "
                f"frames, {a.name}",
                not low,
                f"{len(names) - len(low)} of {len(names)}"
                + (f"; under 1 %: {' '.join(low)}" if low else ""),
            )
        )
        low = [n for n, r in zip(names, a.recall, strict=True) if not r >= 0.25]
        t.append(
            Target(
                f"each viseme's recall ≥ 25 %, {a.name}",
                not low,
                f"{len(names) - len(low)} of {len(names)}"
                + (f"; under 25 %: {' '.join(low)}" if low else ""),
            )
        )
    if res.perturbed:
        cost = {k: v / res.clean - 1 for k, v in res.perturbed.items() if k != PERTURB_EXEMPT}
        bad = [k for k, v in cost.items() if v > 0.10]
        worst = max(cost, key=cost.get)
        t.append(
            Target(
                "each perturbation costs ≤ 10 % of lip error over clean, s1 test "
                f"({PERTURB_EXEMPT} excepted)",
                not bad,
                f"worst {worst}: {100 * cost[worst]:+.0f} %; over 10 %: {len(bad)} of {len(cost)}",
            )
        )
    e = res.s1_test["model"]
    t.append(Target("s1 test split lip error ≤ 1.80 + 0.05 % IOD", e <= 1.85, f"{e:.3f} % IOD"))
    return t


# ---------------------------------------------------------------- the report


def _pct(v: float, digits: int = 0) -> str:
    return "–" if not np.isfinite(v) else f"{100 * v:.{digits}f} %"


def report_markdown(res: VoicesResult, command: str = "") -> str:
    """The markdown of ``voices.md`` (figures named as :func:`write_voices_report` writes)."""
    L = [f"# Other voices: model `{res.model}`", ""]
    if command:
        L += [f"Made by `{command}` in {res.seconds / 60:.1f} min.", ""]
    L += [
        "How each figure is measured is in `src/avalips/training/voices.py`'s docstring; in "
        "short: the "
        "model runs as `animate` runs it (numpy engine, silence gate at −40 dBFS, no "
        "smoothing), except in the s1 table and the perturbation table, which are `avalips "
        "eval`'s (the network's output, no post-processing).",
        "",
        "## Targets (issue 19)",
        "",
        "| target | figure | met |",
        "|---|---|---|",
    ]
    for t in res.targets():
        met = "not measured" if t.met is None else ("met" if t.met else "**not met**")
        L.append(f"| {t.name} | {t.figure} | {met} |")
    s1 = res.s1_test
    L += [
        "",
        f"## GRID s1 test split ({s1['utterances']} utterances)",
        "",
        res.s1_table,
        "",
        f"Gap closed by the model: {_pct(s1['gap_closed'], 1)}.",
        "",
        "## data/wild: five speakers on real-world video (validation only)",
        "",
        f"Rest shape of each clip: the mean over its *quiet frames*, the {100 * QUIET_FRACTION:.0f}"
        " % of its valid video frames with the lowest RMS of their own 40 ms of audio "
        "(samples t·40 ms ± 20 ms). Truth and every prediction are referenced the same way "
        "(minus their own mean over those frames, plus the avatar's neutral), so a constant "
        "offset costs nothing. Landmarks: dlib on every frame, aligned to the avatar as in "
        "DESIGN step 6. Loudness alone: frame RMS through the affine map fitted on the s1 "
        "training split. Correlation: Pearson's r over valid frames between the inner-lip "
        "opening (mean of the three inner-lip pairs, upper minus lower y) of the truth and of "
        "the prediction. Lip errors in % IOD.",
        "",
        "| clip | frames (quiet) | model | still face | floor | loudness | gap closed "
        "| opening r: model | loudness |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for c in res.wild:
        L.append(
            f"| {c.name} | {c.valid_frames} ({c.quiet_frames}) | {c.model:.2f} | {c.still:.2f} "
            f"| {c.floor:.2f} | {c.loudness:.2f} | {_pct(c.gap_closed)} | {c.corr_model:.2f} "
            f"| {c.corr_loudness:.2f} |"
        )
    if res.wild:
        keys = ("model", "still", "floor", "loudness", "corr_model", "corr_loudness")
        m = {k: float(np.mean([getattr(c, k) for c in res.wild])) for k in keys}
        gap = (m["still"] - m["model"]) / (m["still"] - m["floor"])
        L.append(
            f"| mean of the clips | | {m['model']:.2f} | {m['still']:.2f} | {m['floor']:.2f} "
            f"| {m['loudness']:.2f} | {_pct(gap)} | {m['corr_model']:.2f} "
            f"| {m['corr_loudness']:.2f} |"
        )
        L += ["", "![inner-lip opening on data/wild](voices_wild.png)", ""]
    L += [
        "## Voices corpora: does the mouth move in speech and close in silence?",
        "",
        "Per speaker, the mean non-silence weight `1 − α_0` over speech frames and over "
        f"silence frames; a speaker *moves* when the first is ≥ {ACTIVITY_RATIO:g}× the second. "
        "Speech and silence: speechocean762 from its forced alignment (the prepared store; "
        "speech = phone frames, silence = `sil` frames ≥ 80 ms from any phone) where the store "
        "exists, else, and for LibriSpeech, an energy VAD (frame level = RMS of its own 40 ms in "
        f"dB; speech: within {VAD_SPEECH_DB:g} dB of the utterance's 95th percentile level; "
        f"silence: below both its 5th percentile + {VAD_FLOOR_DB:g} dB and the 95th percentile "
        f"− {VAD_SILENCE_DB:g} dB, and ≥ 80 ms from any frame that is not). "
        f"Children: speechocean762 speakers under {CHILD_AGE}; LibriSpeech's are all adults. "
        "A speaker with no silence frame cannot be judged ('judged' counts the others). "
        "'network' is the same without the silence gate. Median activities with the gate.",
        "",
        "| corpus | group | speakers | judged | moving | moving (network) | median speech "
        "| median silence |",
        "|---|---|---|---|---|---|---|---|",
    ]
    post, raw = activity_groups(res.activity), activity_groups(res.activity, raw=True)
    for (corpus, g), (n, judged, share) in post.items():
        sel = [r for r in res.activity if corpus in ("all", r.corpus) and g in (r.sex, r.group)]
        sp = np.nanmedian([r.speech for r in sel])
        si = np.nanmedian([r.silence for r in sel if r.silence_frames])
        L.append(
            f"| {corpus} | {g} | {n} | {judged} | {_pct(share)} | {_pct(raw[(corpus, g)][2])} "
            f"| {sp:.3f} | {si:.3f} |"
        )
    counts: dict = {}
    for r in res.activity:
        counts.setdefault((r.corpus, r.labels), [0, 0])
        counts[(r.corpus, r.labels)][0] += 1
        counts[(r.corpus, r.labels)][1] += r.utterances
    L += [
        "",
        "Utterances and labels: "
        + "; ".join(
            f"{c}: {u} utterances of {n} speakers, {lab}"
            for (c, lab), (n, u) in sorted(counts.items())
        ),
        "",
        "## Viseme agreement",
        "",
        "On speech frames (aligned class ≠ sil): agreement is the share where the largest "
        "viseme weight (`argmax_{j≥1} α_j`) is the aligned class; recall per aligned class; "
        "'largest' the share of speech frames where the class is the largest of all 15 "
        "weights (sil included, after the silence gate); 'spoken' the share aligned to the "
        "class (one spoken on under 1 % of the frames reaches 1 % 'largest' only by false "
        "alarms). The last two columns are the s1 test split's viseme floor: per frame the "
        "convex mix of the avatar's visemes whose mouth points best fit the truth, before any "
        "model. A viseme the floor seldom makes the largest is one whose full-weight shape "
        "the speaker's mouth does not take on this avatar: the landmarks teach a model to "
        "keep it small.",
        "",
        "| split | utterances | speech frames | agreement |",
        "|---|---|---|---|",
    ]
    for a in res.agreement:
        L.append(f"| {a.name} | {a.utterances} | {a.frames} | {_pct(a.agreement, 1)} |")
    if res.agreement:
        fl = res.floor_agreement
        head = "| class |" + "".join(
            f" spoken, {a.name} | recall | largest |" for a in res.agreement
        )
        head += " recall, floor | largest, floor |" if fl is not None else ""
        cols = "---|---|---|" * len(res.agreement) + ("---|---|" if fl is not None else "")
        L += ["", head, "|---|" + cols]
        for k, name in enumerate(res.agreement[0].classes):
            row = f"| {name} |"
            for a in res.agreement:
                if k:
                    row += f" {_pct(a.spoken[k - 1], 1)} | {_pct(a.recall[k - 1])} |"
                else:
                    row += "  |  |"
                row += f" {_pct(a.largest[k], 1)} |"
            if fl is not None:
                row += f" {_pct(fl.recall[k - 1]) if k else ''} | {_pct(fl.largest[k], 1)} |"
            L.append(row)
        L += ["", "![confusion matrices](voices_confusion.png)", ""]
    L += [
        "## Perturbed playback of the s1 test split",
        "",
        "The test utterances' audio through `avalips.training.augment.perturb` (noise and the "
        "room drawn from one seeded generator), features recomputed, the network's output "
        "scored as in the s1 table.",
        "",
        "| playback | lip error (% IOD) | clean | change |",
        "|---|---|---|---|",
    ]
    for k, v in res.perturbed.items():
        L.append(f"| {k} | {v:.3f} | {res.clean:.3f} | {100 * (v / res.clean - 1):+.1f} % |")
    L += [
        "",
        "## The TalkingHead avatar on words that need each viseme",
        "",
        f"Each word cut from its utterance (± {WORD_MARGIN_S * 1000:.0f} ms) and animated "
        f"alone; one tile per phone of the word (its first {SHEET_COLUMNS}), at the frame "
        "nearest the phone's centre in the forced alignment. Label: the phone → the viseme it "
        "maps to and that viseme's weight, then the largest of the 15 weights. Avatar: "
        "`../shared/assets/talkinghead/brunette-t.glb`, read at run time.",
        "",
    ]
    if res.sheet_image is not None:
        L += ["![contact sheet](voices_sheet.png)", ""]
    L += ["| word | phone | needs | its weight | largest | from |", "|---|---|---|---|---|---|"]
    for s in res.sheet:
        L.append(
            f"| {s.word} | {s.phone} | {s.expected} | {s.expected_weight:.2f} | {s.top} "
            f"{s.top_weight:.2f} | {s.source} |"
        )
    if res.notes:
        L += ["", "## Notes", ""] + [f"- {n}" for n in res.notes]
    return "\n".join(L) + "\n"


def _plot_confusion(res: VoicesResult, path: Path) -> None:
    plt = pyplot()
    n = len(res.agreement)
    fig, axes = plt.subplots(1, n, figsize=(5.2 * n, 4.8), squeeze=False)
    for ax, a in zip(axes[0], res.agreement, strict=True):
        m = a.confusion / np.maximum(a.confusion.sum(axis=1, keepdims=True), 1)
        ax.imshow(m, vmin=0, vmax=1, cmap="viridis")
        names = a.classes[1:]
        ax.set_xticks(range(len(names)), names, rotation=90, fontsize=7)
        ax.set_yticks(range(len(names)), names, fontsize=7)
        ax.set_xlabel("largest viseme weight")
        ax.set_ylabel("aligned viseme (row-normalised)")
        ax.set_title(
            f"{a.name}\nagreement {100 * a.agreement:.1f} % of {a.frames} speech frames",
            fontsize=8,
        )
        for i in range(len(names)):
            for j in range(len(names)):
                if m[i, j] >= 0.1:
                    color = "black" if m[i, j] > 0.5 else "white"
                    ax.text(j, i, f"{100 * m[i, j]:.0f}", ha="center", va="center",
                            fontsize=5, color=color)  # fmt: skip
    fig.tight_layout()
    fig.savefig(path, dpi=120, format="png")
    plt.close(fig)


def _standardised(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    return (v - np.nanmean(v)) / (np.nanstd(v) or 1.0)


def _plot_wild(res: VoicesResult, path: Path) -> None:
    plt = pyplot()
    n = len(res.wild_traces)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.7 * n), squeeze=False)
    for ax, (name, tr) in zip(axes[:, 0], res.wild_traces.items(), strict=True):
        t = np.arange(len(tr["truth"])) * HOP_MS / 1000
        ax.plot(t, _standardised(tr["truth"]), "k", lw=1, label="video (dlib)")
        ax.plot(t, _standardised(tr["model"]), "C0", lw=1, label="model")
        ax.plot(t, _standardised(tr["loudness"]), "C1", lw=0.8, alpha=0.7, label="loudness")
        q = np.flatnonzero(tr["quiet"])
        ax.plot(t[q], np.full(len(q), -3.2), "|", color="grey", ms=4, label="quiet frames")
        ax.set_ylabel(name, fontsize=7)
        ax.set_ylim(-3.6, 4)
    axes[0, 0].legend(fontsize=6, ncol=4, loc="upper right")
    axes[-1, 0].set_xlabel("s (inner-lip opening, each series standardised)")
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)


def summary(res: VoicesResult) -> dict:
    """The figures as JSON-ready data (``voices.json``)."""
    return {
        "model": res.model,
        "s1_test": res.s1_test,
        "wild": [asdict(c) | {"gap_closed": c.gap_closed} for c in res.wild],
        "activity_groups": {
            f"{c}/{g}": {"speakers": n, "judged": j, "moving": s}
            for (c, g), (n, j, s) in activity_groups(res.activity).items()
        },
        "activity_groups_network": {
            f"{c}/{g}": {"speakers": n, "judged": j, "moving": s}
            for (c, g), (n, j, s) in activity_groups(res.activity, raw=True).items()
        },
        "agreement": {
            a.name: {
                "agreement": a.agreement,
                "frames": a.frames,
                "spoken": dict(zip(a.classes[1:], map(float, a.spoken), strict=True)),
                "recall": dict(zip(a.classes[1:], map(float, a.recall), strict=True)),
                "largest": dict(zip(a.classes, map(float, a.largest), strict=True)),
            }
            for a in res.agreement + ([res.floor_agreement] if res.floor_agreement else [])
        },
        "clean": res.clean,
        "perturbed": res.perturbed,
        "targets": [asdict(t) for t in res.targets()],
        "seconds": res.seconds,
    }


def write_voices_report(res: VoicesResult, folder, command: str = "") -> Path:
    """``folder/voices.md`` with ``voices_confusion.png``, ``voices_wild.png``,
    ``voices_sheet.png`` and ``voices.json``; each file written whole through a rename, the
    markdown last."""
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        if res.agreement:
            with atomic_output(folder / "voices_confusion.png") as tmp:
                _plot_confusion(res, tmp)
        if res.wild_traces:
            with atomic_output(folder / "voices_wild.png") as tmp:
                _plot_wild(res, tmp)
        if res.sheet_image is not None:
            save_png(folder / "voices_sheet.png", res.sheet_image)
        text = json.dumps(summary(res), indent=1, default=float)
        write_atomic(folder / "voices.json", (text + "\n").encode())
        write_atomic(folder / "voices.md", report_markdown(res, command).encode())
    except OSError as exc:
        raise write_error(folder, exc) from None
    return folder / "voices.md"


def cli_voices(args) -> int:
    """``avalips eval MODEL PREPARED --voices --report DIR``: the targets on stdout, the
    report in DIR, progress on stderr."""
    import sys

    if not args.report:
        raise AvalipsError("--voices writes a report: give --report DIR")
    if Path(args.report).exists() and not Path(args.report).is_dir():
        raise AvalipsError(f"--report {args.report}: is a file, expected a folder")
    if args.per_speaker < 0:
        raise AvalipsError(f"--per-speaker {args.per_speaker}: must be 0 (all) or more")
    # evaluate_voices' keywords from the options that set them (--voices-data, --cache)
    options = {"avatar": "avatar", "wild": "wild", "voices": "voices_data", "cache_dir": "cache",
               "so762_store": "so762_store", "sheet_avatar": "sheet_avatar",
               "per_speaker": "per_speaker"}  # fmt: skip
    res = evaluate_voices(args.model, args.prepared, log=lambda m: print(m, file=sys.stderr),
                          **{k: getattr(args, a) for k, a in options.items()})  # fmt: skip
    for t in res.targets():
        met = "not measured" if t.met is None else ("met" if t.met else "NOT MET")
        print(f"{met:>12}  {t.name}: {t.figure}")
    command = "avalips " + " ".join(sys.argv[1:]) if "eval" in sys.argv[1:2] else ""
    print(f"report: {write_voices_report(res, args.report, command)}")
    return 0
