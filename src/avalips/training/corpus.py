"""Corpus adapters: a corpus folder on disk → a list of utterances.

Two layouts are understood:

- **GRID** as distributed: speaker folders of videos (``s1/*.mpg``, or the re-encoded
  ``s1/*.mkv``, possibly nested one level deeper), word alignments in
  ``alignments/<speaker>/<id>.align`` (``start end word`` in 1/25 000 s, CRLF line ends,
  ``sil``/``sp`` for silence), and optionally ``audio/<speaker>/<id>.wav`` (25 or 50 kHz),
  which then wins over the video's audio track. The transcript is the non-silence words.
- **folder**: any tree of videos or audio files, each with a transcript ``<stem>.txt`` or
  ``<stem>.lab`` (plain text, as Montreal Forced Aligner reads it) beside it; speaker = parent
  folder name; an audio file beside a video of the same stem is that video's audio. An audio
  file alone gives an audio-only utterance (no landmarks). A ``lexicon.txt`` at the root
  (``WORD PHONES…``, ARPAbet) supplies words missing from the CMU dictionary.
- **speechocean762** (Kaldi-style, audio only): ``text``, ``utt2spk``, ``spk2gender``,
  ``spk2age``, ``split``, ``text-phone`` (canonical phones per word), ``lexicon.txt`` and
  ``audio/<speaker>/<utterance>.ogg``.

An utterance whose inputs are incomplete (a missing alignment or transcript) is still listed,
with ``problem`` saying why, so that the run can report it instead of losing it silently.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from avalips.core.errors import AvalipsError
from avalips.core.phonemes import normalize_phone
from avalips.core.timebase import grid_units_to_seconds
from avalips.training.align import timed_labels, transcript_words

VIDEO_SUFFIXES = (".mpg", ".mpeg", ".mkv", ".mp4", ".avi", ".mov", ".webm")
AUDIO_SUFFIXES = (".wav", ".flac", ".ogg", ".opus", ".mp3", ".m4a")
LEXICON = "lexicon.txt"  # a corpus's pronunciation lexicon, at its root
SILENCE_WORDS = frozenset({"sil", "sp"})
_GRID_SPEAKER = re.compile(r"^s\d+$")


@dataclass(frozen=True)
class Word:
    """A word interval in seconds."""

    word: str
    start: float
    end: float


@dataclass(frozen=True)
class Utterance:
    """One utterance of a corpus.

    ``video``: the file whose frames give the landmarks (None: audio only); ``audio``: the
    file the audio is read from (the video itself unless the corpus has separate audio);
    ``words``: the corpus's own word timings (non-silence words only), or None; ``problem``:
    why the utterance cannot be prepared (None when its inputs are complete); ``corpus``: the
    corpus's name (records' ``meta.corpus``); ``canonical``: the corpus's phones for the
    transcript (ARPAbet, stress and word-position marks stripped), what an alignment is
    scored against; ``lexicon``: the corpus lexicon's pronunciations of the transcript's words
    (the aligner uses them for words missing from its dictionary).
    """

    id: str
    speaker: str
    video: Path | None
    audio: Path
    transcript: str
    words: tuple[Word, ...] | None = None
    problem: str | None = None
    corpus: str = "grid"
    gender: str | None = None  # "f" | "m", where the corpus says
    age: int | None = None
    split: str | None = None  # the corpus's own split: "train" | "test"
    canonical: tuple[str, ...] | None = None  # the phones the speaker was asked to say
    lexicon: tuple[tuple[str, tuple[str, ...]], ...] = ()  # (word, phones) for its words

    @property
    def key(self) -> str:
        """``speaker/id``: unique within a corpus (GRID ids repeat across speakers)."""
        return f"{self.speaker}/{self.id}"


def read_grid_align(path: Path) -> list[Word]:
    """Words of a GRID ``.align`` file, silences (``sil``, ``sp``) included, in seconds."""
    try:
        text = Path(path).read_text(encoding="utf-8", errors="strict")
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read alignment ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise AvalipsError(f"{path}: alignment is not text") from None
    words = []
    for n, start, end, word in timed_labels(path, text.splitlines(), "word"):
        if end < start:
            raise AvalipsError(f"{path}:{n}: word ends before it starts")
        words.append(Word(word.lower(), grid_units_to_seconds(start), grid_units_to_seconds(end)))
    if not words:
        raise AvalipsError(f"{path}: alignment is empty")
    return words


def is_grid(root: Path) -> bool:
    """A GRID layout has an ``alignments/`` folder or ``s<N>`` speaker folders of videos."""
    root = Path(root)
    if (root / "alignments").is_dir():
        return True
    return any(p.is_dir() and _GRID_SPEAKER.match(p.name) for p in root.iterdir())


def _videos_under(folder: Path) -> list[Path]:
    return sorted(
        p for p in folder.rglob("*") if p.suffix.lower() in VIDEO_SUFFIXES and p.is_file()
    )


def grid_utterances(root: Path) -> list[Utterance]:
    """Utterances of a GRID corpus folder, sorted by speaker then id."""
    root = Path(root)
    speakers = sorted(
        p for p in root.iterdir() if p.is_dir() and p.name not in ("alignments", "audio")
    )
    out = []
    for spk_dir in speakers:
        for video in _videos_under(spk_dir):
            spk, uid = spk_dir.name, video.stem
            wav = root / "audio" / spk / f"{uid}.wav"
            audio = wav if wav.is_file() else video
            align = root / "alignments" / spk / f"{uid}.align"
            if not align.is_file():
                rel = align.relative_to(root)
                out.append(Utterance(uid, spk, video, audio, "", None, f"missing alignment {rel}"))
                continue
            try:
                words = tuple(w for w in read_grid_align(align) if w.word not in SILENCE_WORDS)
            except AvalipsError as exc:
                out.append(Utterance(uid, spk, video, audio, "", None, str(exc)))
                continue
            problem = None if words else f"{align.name}: no words besides silence"
            text = " ".join(w.word for w in words)
            out.append(Utterance(uid, spk, video, audio, text, words, problem))
    return out


def _read_transcript(path: Path) -> str:
    try:
        return " ".join(path.read_text(encoding="utf-8").split())
    except (OSError, UnicodeDecodeError) as exc:
        raise AvalipsError(f"{path}: cannot read transcript ({exc})") from None


def _media_under(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted(p for p in folder.rglob("*") if p.suffix.lower() in suffixes and p.is_file())


def read_lexicon(path: Path) -> dict[str, tuple[tuple[str, ...], ...]]:
    """A pronunciation lexicon (``WORD PHONES…`` per line, Kaldi / Montreal Forced Aligner
    style, ARPAbet with or without stress): lower-case word → its pronunciations, in file
    order, each phone normalised (``AH0`` → ``AH``)."""
    try:
        lines = Path(path).read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise AvalipsError(f"{path}: cannot read lexicon ({exc})") from None
    out: dict[str, list[tuple[str, ...]]] = {}
    for n, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        if len(parts) < 2:
            raise AvalipsError(f"{path}:{n}: expected 'WORD PHONES…', got {line!r}")
        try:
            pron = tuple(normalize_phone(p) for p in parts[1:])
        except AvalipsError as exc:
            raise AvalipsError(f"{path}:{n}: {exc}") from None
        prons = out.setdefault(parts[0].lower(), [])
        if pron not in prons:
            prons.append(pron)
    return {w: tuple(p) for w, p in out.items()}


def _lexicon_for(transcript: str, lexicon: dict) -> tuple[tuple[str, tuple[str, ...]], ...]:
    words = dict.fromkeys(transcript_words(transcript))  # the words the aligner will see
    return tuple((w, pron) for w in words if w in lexicon for pron in lexicon[w])


def folder_utterances(root: Path) -> list[Utterance]:
    """Utterances of a generic folder corpus: each video or audio file with ``.txt``/``.lab``
    beside it (an audio file beside a video of its stem is the video's audio)."""
    root = Path(root)
    lexicon = read_lexicon(root / LEXICON) if (root / LEXICON).is_file() else {}
    name = root.resolve().name
    media: dict[Path, dict[str, Path]] = {}
    for path in _media_under(root, VIDEO_SUFFIXES + AUDIO_SUFFIXES):
        kind = "video" if path.suffix.lower() in VIDEO_SUFFIXES else "audio"
        media.setdefault(path.with_suffix(""), {}).setdefault(kind, path)
    out = []
    for stem, files in media.items():
        video = files.get("video")
        audio = files.get("audio", video)
        spk = stem.parent.name if stem.parent != root else root.name
        uid = stem.name
        what = "video" if video else "audio"
        transcript, problem = "", f"no transcript {uid}.txt or {uid}.lab beside the {what}"
        for suffix in (".txt", ".lab"):
            path = stem.with_name(uid + suffix)
            if path.is_file():
                try:
                    transcript = _read_transcript(path)
                    problem = None if transcript else f"{path.name}: transcript is empty"
                except AvalipsError as exc:
                    problem = str(exc)
                break
        out.append(Utterance(uid, spk, video, audio, transcript, None, problem, corpus=name,
                             lexicon=_lexicon_for(transcript, lexicon)))  # fmt: skip
    out.sort(key=lambda u: (u.speaker, u.id))
    return out


# ---------------------------------------------------------------- speechocean762 (Kaldi-style)

_KALDI_FILES = ("text", "utt2spk")  # what makes a folder Kaldi-style; the rest is optional


def is_speechocean762(root: Path) -> bool:
    """A Kaldi-style audio corpus: ``text`` and ``utt2spk`` files and an ``audio/`` folder."""
    root = Path(root)
    return all((root / f).is_file() for f in _KALDI_FILES) and (root / "audio").is_dir()


def _kaldi_table(path: Path, *, required: bool) -> dict[str, str]:
    """``key rest-of-line`` per line (the rest may be empty: an empty transcript)."""
    if not path.is_file():
        if required:
            raise AvalipsError(f"{path}: missing (a Kaldi-style corpus needs it)")
        return {}
    try:
        lines = path.read_text(encoding="utf-8").splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise AvalipsError(f"{path}: cannot read ({exc})") from None
    out = {}
    for line in lines:
        parts = line.split(None, 1)
        if parts:
            out[parts[0]] = " ".join(parts[1].split()) if len(parts) > 1 else ""
    return out


def _canonical(text_phone: dict[str, str]) -> dict[str, tuple[str, ...]]:
    """``<utt>.<word index> PHONES`` lines → utterance → its phones in word order, stress
    digits and the ``_B/_I/_E/_S`` word-position suffixes stripped."""
    per: dict[str, list[tuple[int, str]]] = {}
    for key, phones in text_phone.items():
        utt, _, idx = key.rpartition(".")
        if utt and idx.isdigit():
            per.setdefault(utt, []).append((int(idx), phones))
    out = {}
    for utt, words in per.items():
        try:
            out[utt] = tuple(normalize_phone(p) for _, ph in sorted(words) for p in ph.split())
        except AvalipsError:
            continue  # an unreadable canonical line: the utterance is prepared unscored
    return out


def speechocean762_utterances(root: Path) -> list[Utterance]:
    """Utterances of a speechocean762-layout corpus (audio only), sorted by speaker then id."""
    root = Path(root)
    text = _kaldi_table(root / "text", required=True)
    utt2spk = _kaldi_table(root / "utt2spk", required=True)
    gender = _kaldi_table(root / "spk2gender", required=False)
    age = _kaldi_table(root / "spk2age", required=False)
    split = _kaldi_table(root / "split", required=False)
    canonical = _canonical(_kaldi_table(root / "text-phone", required=False))
    lexicon = read_lexicon(root / LEXICON) if (root / LEXICON).is_file() else {}
    out = []
    for uid in sorted(set(utt2spk) | set(text)):
        spk = utt2spk.get(uid, "")
        transcript = text.get(uid, "")
        audio = next(
            (p for s in AUDIO_SUFFIXES if (p := root / "audio" / spk / f"{uid}{s}").is_file()),
            root / "audio" / spk / f"{uid}.ogg",
        )
        if not spk:
            problem = "not in utt2spk"
        elif uid not in text:
            problem = "no transcript in text"
        elif not transcript:
            problem = "transcript is empty"
        elif not audio.is_file():
            problem = f"missing audio {audio.relative_to(root)}"
        else:
            problem = None
        a = age.get(spk, "")
        out.append(
            Utterance(
                uid, spk or "unknown", None, audio, transcript, None, problem,
                corpus=root.resolve().name, gender=gender.get(spk) or None,
                age=int(a) if a.isdigit() else None, split=split.get(uid) or None,
                canonical=canonical.get(uid), lexicon=_lexicon_for(transcript, lexicon),
            )
        )  # fmt: skip
    out.sort(key=lambda u: (u.speaker, u.id))
    return out


FORMATS = ("auto", "grid", "folder", "speechocean762")


def load_corpus(root: str | Path, corpus_format: str = "auto") -> list[Utterance]:
    """All utterances of the corpus at ``root`` (``corpus_format``: one of FORMATS)."""
    root = Path(root)
    if not root.is_dir():
        raise AvalipsError(f"{root}: corpus folder not found")
    if corpus_format == "auto":
        if is_speechocean762(root):
            corpus_format = "speechocean762"
        else:
            corpus_format = "grid" if is_grid(root) else "folder"
    if corpus_format == "grid":
        utts = grid_utterances(root)
    elif corpus_format == "folder":
        utts = folder_utterances(root)
    elif corpus_format == "speechocean762":
        utts = speechocean762_utterances(root)
    else:
        raise AvalipsError(f"unknown corpus format {corpus_format!r} ({', '.join(FORMATS)})")
    if not utts:
        kinds = ", ".join(VIDEO_SUFFIXES + AUDIO_SUFFIXES)
        raise AvalipsError(f"{root}: no videos or audio files found ({kinds})")
    keys = [u.key for u in utts]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})[0]
        raise AvalipsError(f"{root}: two files share the utterance name {dup}")
    return utts
