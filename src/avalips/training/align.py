"""Phone alignment (DESIGN step 2): transcript + audio → phone intervals.

Aligners share one interface (:class:`Aligner`) and are found by name in a registry
(:func:`get_aligner`). The default, ``pocketsphinx``, force-aligns the transcript with
pocketsphinx's bundled en-us model and CMU dictionary:

- two passes with ``Decoder(lm=None, bestpath=False)`` (``bestpath=True`` makes the second
  pass fail on ~7 % of GRID clips), ``<sil>`` before the text (else noisy leading silence is
  absorbed into the first phone), ``reinit_feat()`` before each ``start_utt()`` (repeatable
  results), audio longer than ``MAX_CHUNK_S`` aligned in chunks cut at pass-1 word boundaries
  (pass-2 memory grows with the square of the length);
- words missing from the dictionary are added (``add_word``) with the corpus lexicon's
  pronunciations when it has them, else with a spelled-out guess where the caller allows one
  (audio-only records, whose phones are their only labels, do not), listed in the result;
- when the corpus gives word timings (GRID), they constrain and check the result. Constrain:
  speech may not begin more than ``EDGE_TOLERANCE_S`` before the corpus's first word nor end
  that much after its last (pocketsphinx stretches the first phone over breath and lip
  noise in the leading silence by up to 240 ms on GRID s1; such edges are moved to the
  corpus's; the other way round GRID is the one that errs, see :func:`_check_words`).
  Check: every inner word start must then lie within ``CHECK_TOLERANCE_S`` of the
  corpus's (on GRID s1 sound alignments differ from GRID's own, itself automatic, by up to
  ~150 ms at inner boundaries, median 20 ms; failures are off by far more). On failure (or
  an alignment error) it retries with a wider beam, and then falls back to distributing
  each word's dictionary phones evenly inside the corpus's word interval, so the utterance
  is not lost. ``Alignment.method`` says which of ``pocketsphinx``, ``pocketsphinx-wide``
  and ``word-timings`` produced it.
- a transcript that does not match the audio: the first pass fails to reach the end of the
  text at the normal beam and, at the wide beam, fails too or gives an acoustic score per 10 ms
  frame below ``MISMATCH_SCORE``; that raises :class:`TranscriptMismatch` (even with corpus
  word timings) instead of aligning garbage. With ``bestpath=False`` the first pass reached
  the end of the text on all 790 GRID s1 clips (NOTES), so this does not drop good data.

Importers read alignments made elsewhere: Praat TextGrid (what Montreal Forced Aligner
writes), pocketsphinx's JSON (``pocketsphinx align``), HTS/HTK ``.lab`` files.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from avalips.core.errors import AvalipsError, require
from avalips.core.phonemes import normalize_phone, phone_id
from avalips.core.timebase import FPS, SAMPLE_RATE

PS_RATE = 16_000  # the en-us acoustic model's sample rate
PS_FRAME_S = 0.01  # pocketsphinx frames are 10 ms
MAX_CHUNK_S = 60.0
CHECK_TOLERANCE_S = 0.15  # corpus word boundaries vs the forced alignment's (see _check_words)
EDGE_TOLERANCE_S = 0.06  # speech may start/end this much outside the corpus's words
WIDE_BEAM = 1e-80
MISMATCH_SCORE = -20.0  # acoustic score per frame; GRID s1 clips score about -6 to -11
HTK_UNITS_PER_SECOND = 10_000_000  # .lab files count 100 ns


class TranscriptMismatch(AvalipsError):
    """The transcript does not match the audio (the forced alignment is garbage)."""


class UnknownWord(AvalipsError):
    """A transcript word is in neither the aligner's dictionary nor the corpus lexicon."""


@dataclass(frozen=True)
class Interval:
    """A labelled time interval in seconds."""

    label: str
    start: float
    end: float


@dataclass
class Alignment:
    """Phone intervals (ARPAbet, stress stripped, silences ``sil``) and word intervals, in
    seconds; ``method``: what produced it; ``info``: details worth recording (scores,
    guessed pronunciations, the check against corpus word timings)."""

    phones: list[Interval]
    words: list[Interval]
    method: str
    info: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return {
            "method": self.method,
            "phones": [[p.label, round(p.start, 4), round(p.end, 4)] for p in self.phones],
            "words": [[w.label, round(w.start, 4), round(w.end, 4)] for w in self.words],
            "info": self.info,
        }


class Aligner(Protocol):
    """Anything that turns audio and a transcript into an :class:`Alignment`."""

    name: str

    def align(
        self,
        audio: np.ndarray,
        transcript: str,
        words: Sequence | None = None,
        *,
        source: Path | None = None,
        lexicon: Sequence[tuple[str, Sequence[str]]] = (),
        guess: bool = True,
    ) -> Alignment:
        """``audio [N]`` float32 mono at SAMPLE_RATE; ``words``: the corpus's word timings
        (objects with ``word``, ``start``, ``end`` in seconds) or None; ``source``: the
        utterance's media file (importers look for their file beside it); ``lexicon``:
        ``(word, phones)`` pronunciations from the corpus for words the aligner's dictionary
        lacks; ``guess``: whether a word in neither may get a spelled-out guess (else
        :class:`UnknownWord`)."""
        ...


_REGISTRY: dict[str, Callable[[], Aligner]] = {}


def register_aligner(name: str):
    """Class decorator: make an aligner available under ``name``."""

    def deco(cls):
        _REGISTRY[name] = cls
        return cls

    return deco


def aligner_names() -> list[str]:
    return sorted(_REGISTRY)


def get_aligner(name: str) -> Aligner:
    if name not in _REGISTRY:
        raise AvalipsError(f"unknown aligner {name!r} (known: {', '.join(aligner_names())})")
    return _REGISTRY[name]()


# ---------------------------------------------------------------- transcripts and dictionary


def transcript_words(text: str) -> list[str]:
    """Lower-case words of a transcript, punctuation dropped (apostrophes kept)."""
    return re.findall(r"[a-z0-9']+(?:\.[a-z](?=\.))?", text.lower().replace("-", " "))


_LETTERS = {
    "a": "AE", "b": "B", "c": "K", "d": "D", "e": "EH", "f": "F", "g": "G", "h": "HH",
    "i": "IH", "j": "JH", "k": "K", "l": "L", "m": "M", "n": "N", "o": "AA", "p": "P",
    "q": "K", "r": "R", "s": "S", "t": "T", "u": "AH", "v": "V", "w": "W", "x": "K S",
    "y": "Y", "z": "Z", "'": "",
}  # fmt: skip
_DIGRAPHS = {
    "th": "TH", "sh": "SH", "ch": "CH", "ng": "NG", "ph": "F", "ck": "K", "ee": "IY",
    "oo": "UW", "ou": "AW", "ai": "EY", "ay": "EY", "ea": "IY", "oa": "OW", "wh": "W",
}  # fmt: skip
_DIGITS = (
    "Z IH R OW", "W AH N", "T UW", "TH R IY", "F AO R", "F AY V", "S IH K S", "S EH V AH N",
    "EY T", "N AY N",
)  # fmt: skip


def guess_pronunciation(word: str) -> str:
    """A crude letter-to-sound guess for a word missing from the dictionary (digits are
    spelled out). Good enough to place boundaries; the result lists every guessed word."""
    phones, i = [], 0
    while i < len(word):
        if word[i].isdigit():
            phones.append(_DIGITS[int(word[i])])
            i += 1
        elif word[i : i + 2] in _DIGRAPHS:
            phones.append(_DIGRAPHS[word[i : i + 2]])
            i += 2
        else:
            phones.append(_LETTERS.get(word[i], ""))
            i += 1
    out = " ".join(p for p in phones if p)
    return out or "AH"


def _model_paths() -> tuple[Path, Path]:
    ps = require("pocketsphinx", "prepare")
    model = Path(ps.get_model_path())
    return model / "en-us" / "en-us", model / "en-us" / "cmudict-en-us.dict"


_dictionary: dict[str, list[str]] = {}


def pronunciation(word: str) -> list[str] | None:
    """The first CMU-dictionary pronunciation of ``word`` (ARPAbet, no stress), or None."""
    if not _dictionary:
        _, dict_path = _model_paths()
        with open(dict_path, encoding="utf-8") as f:
            for line in f:
                head, _, phones = line.partition(" ")
                if "(" not in head and head not in _dictionary:
                    _dictionary[head] = phones.split()
    return _dictionary.get(word.lower())


# ---------------------------------------------------------------- pocketsphinx


class _AlignFailed(Exception):
    def __init__(self, msg: str, first_pass: bool = False):
        super().__init__(msg)
        self.first_pass = first_pass  # the text could not be matched to the audio at all


def _resample_16k(audio: np.ndarray) -> bytes:
    soxr = require("soxr", "prepare")
    x = soxr.resample(np.asarray(audio, np.float32), SAMPLE_RATE, PS_RATE)
    return (np.clip(x, -1.0, 1.0) * 32767).astype("<i2").tobytes()


_decoders: dict = {}
_guessed: set[str] = set()  # words this process added with guessed pronunciations
_from_lexicon: set[str] = set()  # words this process added from a corpus lexicon


def _decoder(beam: float | None):
    """One decoder per beam and process: loading the model and the 134 000-word dictionary
    costs more than aligning a 3 s clip. ``reinit_feat()`` before every utterance keeps the
    results independent of what the decoder aligned before."""
    if beam not in _decoders:
        _decoders[beam] = _new_decoder(beam)
    return _decoders[beam]


def _new_decoder(beam: float | None):
    ps = require("pocketsphinx", "prepare")
    hmm, dict_path = _model_paths()
    kw = {} if beam is None else {"beam": beam, "wbeam": beam, "pbeam": beam}
    return ps.Decoder(
        hmm=str(hmm), dict=str(dict_path), lm=None, bestpath=False, loglevel="FATAL", **kw
    )


def _decode(d, pcm: bytes) -> None:
    d.reinit_feat()
    d.start_utt()
    d.process_raw(pcm, full_utt=True)
    d.end_utt()


def _align_chunk(d, pcm: bytes, words: list[str], offset_s: float):
    """Two-pass alignment of one chunk → (phones, words, score sum, frames)."""
    d.set_align_text("<sil> " + " ".join(words))
    try:
        _decode(d, pcm)
        if d.hyp() is None:
            raise _AlignFailed("the first pass did not reach the end of the text", True)
        d.set_alignment()
        _decode(d, pcm)
        al = d.get_alignment()
    except RuntimeError as exc:
        raise _AlignFailed(str(exc)) from None
    if al is None:
        raise _AlignFailed("no alignment")
    phones, wout, score, frames = [], [], 0, 0
    for w in al:
        start = offset_s + w.start * PS_FRAME_S
        end = start + w.duration * PS_FRAME_S
        name = re.sub(r"\(\d+\)$", "", w.name)
        if name not in ("<sil>", "<s>", "</s>", "[NOISE]"):
            wout.append(Interval(name, start, end))
        for p in w:
            ps_ = offset_s + p.start * PS_FRAME_S
            phones.append(Interval(normalize_phone(p.name), ps_, ps_ + p.duration * PS_FRAME_S))
            score += p.score
            frames += p.duration
    return phones, wout, score, frames


def _chunks(d, pcm: bytes, words: list[str]) -> list[tuple[int, int, list[str]]]:
    """Split a long utterance at pass-1 word boundaries into pieces of ≤ MAX_CHUNK_S:
    ``(start_sample, end_sample, words)`` at 16 kHz."""
    n = len(pcm) // 2
    if n <= MAX_CHUNK_S * PS_RATE:
        return [(0, n, words)]
    d.set_align_text("<sil> " + " ".join(words))
    _decode(d, pcm)
    if d.hyp() is None:
        raise _AlignFailed("the first pass did not reach the end of the text", True)
    segs = [s for s in d.seg() if re.sub(r"\(\d+\)$", "", s.word) not in ("<sil>", "<s>", "</s>")]
    if len(segs) != len(words):
        raise _AlignFailed("pass-1 words do not match the text")
    per = int(PS_RATE * PS_FRAME_S)
    out, start, first = [], 0, 0
    for i, s in enumerate(segs):
        end = (s.end_frame + 1) * per
        nxt = (segs[i + 1].start_frame * per) if i + 1 < len(segs) else n
        if i + 1 == len(segs) or nxt - start > MAX_CHUNK_S * PS_RATE:
            cut = n if i + 1 == len(segs) else (end + nxt) // 2
            out.append((start, cut, words[first : i + 1]))
            start, first = cut, i + 1
    return out


def _clamp_edges(
    phones: list[Interval], words: list[Interval], corpus_words: Sequence
) -> tuple[list[Interval], list[Interval], int]:
    """Move speech that starts before / ends after the corpus's words by more than
    EDGE_TOLERANCE_S to the corpus's edges (keeping at least 30 ms of the edge phone)."""
    if not words or not corpus_words:
        return phones, words, 0
    phones, words, moved = list(phones), list(words), 0
    first = next(i for i, p in enumerate(phones) if p.label != "sil")
    last = max(i for i, p in enumerate(phones) if p.label != "sil")
    t0, t1 = corpus_words[0].start, corpus_words[-1].end
    if phones[first].start < t0 - EDGE_TOLERANCE_S:
        new = min(t0, phones[first].end - 0.03)
        phones[first] = Interval(phones[first].label, new, phones[first].end)
        if first > 0:
            phones[first - 1] = Interval("sil", phones[first - 1].start, new)
        words[0] = Interval(words[0].label, new, words[0].end)
        moved += 1
    if phones[last].end > t1 + EDGE_TOLERANCE_S:
        new = max(t1, phones[last].start + 0.03)
        phones[last] = Interval(phones[last].label, phones[last].start, new)
        if last + 1 < len(phones):
            phones[last + 1] = Interval("sil", new, phones[last + 1].end)
        words[-1] = Interval(words[-1].label, words[-1].start, new)
        moved += 1
    return phones, words, moved


def _check_words(result: list[Interval], corpus_words: Sequence) -> tuple[bool, float]:
    """Whether every inner word start (words 2…n) lies within CHECK_TOLERANCE_S of the
    corpus's; the largest deviation in seconds. The outer edges are not checked: GRID's own
    first word sometimes starts far too early (``lay`` at 0.16 s in lbaq5s, where the audio
    is silent until 0.63 s), and :func:`_clamp_edges` has already bounded ours."""
    if len(result) != len(corpus_words):
        return False, float("inf")
    dev = [abs(a.start - b.start) for a, b in zip(result[1:], corpus_words[1:], strict=True)]
    worst = max(dev, default=0.0)
    return worst <= CHECK_TOLERANCE_S, worst


def distribute_phones(corpus_words: Sequence, duration: float) -> Alignment:
    """The fallback: each word's dictionary phones spread evenly over the word's interval,
    ``sil`` in between."""
    phones, words, t = [], [], 0.0
    guessed = []
    for w in corpus_words:
        if w.start > t:
            phones.append(Interval("sil", t, w.start))
        pron = pronunciation(w.word)
        if pron is None:
            pron = guess_pronunciation(w.word).split()
            guessed.append(w.word)
        step = (w.end - w.start) / len(pron)
        for i, p in enumerate(pron):
            phones.append(
                Interval(normalize_phone(p), w.start + i * step, w.start + (i + 1) * step)
            )
        words.append(Interval(w.word, w.start, w.end))
        t = w.end
    if duration > t:
        phones.append(Interval("sil", t, duration))
    return Alignment(phones, words, "word-timings", {"guessed_words": guessed})


def _add_missing_word(d, word: str, prons: list[str] | None, guess: bool) -> None:
    """Give the decoder ``word`` when its dictionary lacks it: the corpus lexicon's
    pronunciations (alternates as ``word(2)``…, as CMUdict writes them), else a guess when
    allowed. A word added once stays for the process (the decoder is shared), so a word
    guessed for one corpus is refused for a later one that may not guess."""
    unknown = f"word {word!r} is in neither the CMU dictionary nor the corpus lexicon"
    if d.lookup_word(word) is not None:
        if word in _guessed and not guess:
            raise UnknownWord(unknown)
        return
    if prons:
        for i, pron in enumerate(prons):
            d.add_word(word if i == 0 else f"{word}({i + 1})", pron, i + 1 == len(prons))
        _from_lexicon.add(word)
    elif guess:
        d.add_word(word, guess_pronunciation(word), True)
        _guessed.add(word)
    else:
        raise UnknownWord(unknown)


@register_aligner("pocketsphinx")
class PocketsphinxAligner:
    """Forced alignment with pocketsphinx (see the module docstring)."""

    name = "pocketsphinx"

    def align(
        self, audio, transcript, words=None, *, source=None, lexicon=(), guess=True
    ) -> Alignment:
        text = transcript_words(transcript)
        if not text:
            raise AvalipsError("empty transcript")
        prons: dict[str, list[str]] = {}
        for w, phones in lexicon:
            prons.setdefault(w.lower(), []).append(" ".join(phones))
        pcm = _resample_16k(audio)
        duration = len(audio) / SAMPLE_RATE
        notes: dict = {}
        unmatched = 0  # beams at which the first pass could not reach the end of the text
        for method, beam in (("pocketsphinx", None), ("pocketsphinx-wide", WIDE_BEAM)):
            d = _decoder(beam)
            for w in dict.fromkeys(text):
                _add_missing_word(d, w, prons.get(w), guess)
            guessed = [w for w in dict.fromkeys(text) if w in _guessed]
            try:
                phones, wout, score, frames = [], [], 0.0, 0
                for a, b, ws in _chunks(d, pcm, text):
                    p, w_, s, f = _align_chunk(d, pcm[2 * a : 2 * b], ws, a / PS_RATE)
                    phones += p
                    wout += w_
                    score += s
                    frames += f
            except _AlignFailed as exc:
                notes[method] = str(exc)
                unmatched += exc.first_pass
                continue
            per_frame = score / max(frames, 1)
            info = {"score_per_frame": round(per_frame, 3), "guessed_words": guessed}
            if prons:
                info["lexicon_words"] = [w for w in dict.fromkeys(text) if w in _from_lexicon]
            if unmatched and per_frame < MISMATCH_SCORE:
                notes[method] = f"acoustic score {per_frame:.1f} per frame"
                unmatched += 1
                break
            if words:
                phones, wout, info["edges_clamped"] = _clamp_edges(phones, wout, words)
                ok, worst = _check_words(wout, words)
                info["max_word_deviation_s"] = round(worst, 4) if np.isfinite(worst) else None
                if not ok:
                    notes[method] = f"word boundaries off by up to {worst * 1000:.0f} ms"
                    continue
            phones = _tidy(phones, duration)
            return Alignment(phones, wout, method, {**info, **({"failed": notes} if notes else {})})
        if words and unmatched < 2:
            al = distribute_phones(words, duration)
            al.info["failed"] = notes
            return al
        raise TranscriptMismatch(
            "transcript does not match the audio ("
            + "; ".join(f"{k}: {v}" for k, v in notes.items())
            + ")"
        )


def _tidy(phones: list[Interval], duration: float) -> list[Interval]:
    """Merge neighbouring silences and close the last interval at the clip's end."""
    out: list[Interval] = []
    for p in phones:
        if out and p.label == "sil" and out[-1].label == "sil":
            out[-1] = Interval("sil", out[-1].start, p.end)
        else:
            out.append(p)
    if out and out[-1].end < duration:
        last = out[-1]
        if last.label == "sil":
            out[-1] = Interval("sil", last.start, duration)
        else:
            out.append(Interval("sil", last.end, duration))
    return out


# ---------------------------------------------------------------- importers


def read_textgrid(path: str | Path, tier: str | None = None) -> Alignment:
    """Phones (and words, when there is a words tier) of a Praat TextGrid, long or short text
    format. The phone tier is ``tier`` or the first whose name contains "phone"."""
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read TextGrid ({exc.strerror})") from None
    text = (
        raw.decode("utf-16") if raw[:2] in (b"\xff\xfe", b"\xfe\xff") else raw.decode("utf-8-sig")
    )
    text = re.sub(r"\[\s*\d*\s*\]", "", text)
    tokens = re.findall(r'"(?:[^"]|"")*"|[-+]?\d*\.?\d+(?:[eE][-+]?\d+)?', text)
    vals = [t[1:-1].replace('""', '"') if t.startswith('"') else float(t) for t in tokens]
    try:
        if vals[:2] != ["ooTextFile", "TextGrid"]:
            raise ValueError
        i, tiers = 5, {}
        n_tiers = int(vals[4])
        for _ in range(n_tiers):
            kind, name, n = vals[i], vals[i + 1], int(vals[i + 4])
            i += 5
            if kind == "IntervalTier":
                tiers[name] = [
                    Interval(vals[i + 3 * k + 2], vals[i + 3 * k], vals[i + 3 * k + 1])
                    for k in range(n)
                ]
                i += 3 * n
            else:
                i += 2 * n
    except (ValueError, IndexError, TypeError):
        raise AvalipsError(f"{path}: not a Praat TextGrid") from None
    names = list(tiers)
    phone_tier = tier or next((n for n in names if "phone" in n.lower()), None)
    if phone_tier not in tiers:
        raise AvalipsError(f"{path}: no phone tier (tiers: {', '.join(names) or 'none'})")
    word_tier = next((n for n in names if "word" in n.lower()), None)
    phones = [Interval(_phone(p.label, path), p.start, p.end) for p in tiers[phone_tier]]
    words = [w for w in tiers.get(word_tier, []) if w.label.strip() and _phone(w.label, path, True)]
    return Alignment(_tidy(phones, 0.0), words, "textgrid", {"file": path.name})


def _phone(label: str, path: Path, word: bool = False) -> str:
    """A file's phone label as one of PHONES; TIMIT's extra symbols (what HTS and other
    labellers write) fold by phonemes.PHONE_FOLDS, the table the viseme maps read through."""
    if word:
        return "" if normalize_phone_safe(label) == "sil" else label
    try:
        return normalize_phone(label)
    except AvalipsError:
        raise AvalipsError(f"{path}: unknown phone {label!r}") from None


def normalize_phone_safe(label: str) -> str:
    try:
        return normalize_phone(label)
    except AvalipsError:
        return label


def read_pocketsphinx_json(path: str | Path) -> Alignment:
    """Phones and words of ``pocketsphinx align --phone`` JSON output
    (``{"t", "b", "d", "w": [{"t", "b", "d", "w": [phones]}]}``, times in seconds)."""
    path = Path(path)
    try:
        docs = [
            json.loads(line)
            for line in path.read_text(encoding="utf-8").splitlines()
            if line.strip()
        ]
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read ({exc.strerror})") from None
    except json.JSONDecodeError as exc:
        raise AvalipsError(f"{path}: not JSON ({exc.msg})") from None
    phones, words = [], []
    for doc in docs:
        for w in doc.get("w", []):
            b, e = float(w["b"]), float(w["b"]) + float(w["d"])
            silent = normalize_phone_safe(w["t"]) == "sil"
            if not silent:
                words.append(Interval(re.sub(r"\(\d+\)$", "", w["t"]), b, e))
            if not w.get("w"):
                if not silent:
                    raise AvalipsError(
                        f"{path}: word {w['t']!r} has no phones (align with --phone)"
                    )
                phones.append(Interval("sil", b, e))
            for p in w.get("w", []):
                pb = float(p["b"])
                phones.append(Interval(_phone(p["t"], path), pb, pb + float(p["d"])))
    if not phones:
        raise AvalipsError(f"{path}: no phones in the alignment")
    return Alignment(_tidy(phones, 0.0), words, "pocketsphinx-json", {"file": path.name})


def timed_labels(path, lines: list[str], what: str) -> list[tuple[int, int, int, str]]:
    """The ``start end <what>`` lines of a label file (blank ones skipped, integer times) as
    ``(line number, start, end, label)``; AvalipsError naming the line that is not."""
    out = []
    for n, line in enumerate(lines, 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            out.append((n, int(parts[0]), int(parts[1]), parts[2]))
        except (ValueError, IndexError):
            raise AvalipsError(f"{path}:{n}: expected 'start end {what}', got {line!r}") from None
    return out


def read_lab(path: str | Path) -> Alignment:
    """Phones of an HTS/HTK label file: ``start end label`` in 100 ns units; in a
    full-context label the current phone is between ``-`` and ``+``."""
    path = Path(path)
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read ({exc.strerror})") from None
    phones = []
    for _, start, end, label in timed_labels(path, lines, "label"):
        m = re.search(r"-([^+]+)\+", label)
        phone = m.group(1) if m else label
        phones.append(
            Interval(_phone(phone, path), start / HTK_UNITS_PER_SECOND, end / HTK_UNITS_PER_SECOND)
        )
    if not phones:
        raise AvalipsError(f"{path}: no labels")
    return Alignment(_tidy(phones, 0.0), [], "lab", {"file": path.name})


class _FileAligner:
    """An aligner that imports an alignment file beside the utterance's media file."""

    name = ""
    suffixes: tuple[str, ...] = ()
    reader: Callable[[Path], Alignment]

    def align(
        self, audio, transcript, words=None, *, source=None, lexicon=(), guess=True
    ) -> Alignment:
        if source is None:
            raise AvalipsError(f"the {self.name} aligner needs the utterance's file")
        for suffix in self.suffixes:
            path = Path(source).parent / (Path(source).stem + suffix)
            if path.is_file():
                al = type(self).reader(path)
                al.phones = _tidy(al.phones, len(audio) / SAMPLE_RATE)
                return al
        raise AvalipsError(f"{source}: no {' or '.join(self.suffixes)} alignment beside it")


@register_aligner("textgrid")
class TextGridAligner(_FileAligner):
    name, suffixes, reader = "textgrid", (".TextGrid", ".textgrid"), read_textgrid


@register_aligner("pocketsphinx-json")
class PocketsphinxJsonAligner(_FileAligner):
    name, suffixes, reader = "pocketsphinx-json", (".json",), read_pocketsphinx_json


@register_aligner("lab")
class LabAligner(_FileAligner):
    name, suffixes, reader = "lab", ("_phone.lab", ".lab"), read_lab


def phone_errors(hyp: Sequence[str], ref: Sequence[str]) -> int:
    """Edit distance (substitutions, insertions, deletions; Levenshtein) between two phone
    sequences: the error count of a phone error rate ``phone_errors(hyp, ref) / len(ref)``."""
    prev = list(range(len(ref) + 1))
    for i, h in enumerate(hyp, 1):
        cur = [i] + [0] * len(ref)
        for j, r in enumerate(ref, 1):
            cur[j] = min(prev[j] + 1, cur[j - 1] + 1, prev[j - 1] + (h != r))
        prev = cur
    return prev[-1]


def phones_per_frame(phones: Sequence[Interval], n: int) -> np.ndarray:
    """``[n]`` int16 phone ids: frame ``t`` takes the phone whose interval covers ``t / FPS``
    seconds (``sil`` where none does)."""
    times = np.arange(n) / FPS
    out = np.zeros(n, np.int16)
    starts = np.array([p.start for p in phones])
    ends = np.array([p.end for p in phones])
    ids = np.array([phone_id(p.label) for p in phones], np.int16)
    k = np.searchsorted(starts, times, side="right") - 1
    inside = (k >= 0) & (times < ends[np.clip(k, 0, None)])
    out[inside] = ids[k[inside]]
    return out
