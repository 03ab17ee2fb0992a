"""Corpus adapters: a corpus folder on disk → a list of utterances.

Two layouts are understood:

- **GRID** as distributed: speaker folders of videos (``s1/*.mpg``, or the re-encoded
  ``s1/*.mkv``, possibly nested one level deeper), word alignments in
  ``alignments/<speaker>/<id>.align`` (``start end word`` in 1/25 000 s, CRLF line ends,
  ``sil``/``sp`` for silence), and optionally ``audio/<speaker>/<id>.wav`` (25 or 50 kHz),
  which then wins over the video's audio track. The transcript is the non-silence words.
- **folder**: any tree of videos, each with a transcript ``<stem>.txt`` or ``<stem>.lab``
  (plain text, as Montreal Forced Aligner reads it) beside it; speaker = parent folder name.

An utterance whose inputs are incomplete (a missing alignment or transcript) is still listed,
with ``problem`` saying why, so that the run can report it instead of losing it silently.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from avalips.errors import AvalipsError
from avalips.timebase import grid_units_to_seconds

VIDEO_SUFFIXES = (".mpg", ".mpeg", ".mkv", ".mp4", ".avi", ".mov", ".webm")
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

    ``video``: the file whose frames give the landmarks; ``audio``: the file the audio is read
    from (the video itself unless the corpus has separate audio); ``words``: the corpus's own
    word timings (non-silence words only), or None; ``problem``: why the utterance cannot be
    prepared (None when its inputs are complete).
    """

    id: str
    speaker: str
    video: Path
    audio: Path
    transcript: str
    words: tuple[Word, ...] | None = None
    problem: str | None = None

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
    for n, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        parts = line.split()
        try:
            start, end, word = int(parts[0]), int(parts[1]), parts[2]
        except (ValueError, IndexError):
            raise AvalipsError(f"{path}:{n}: expected 'start end word', got {line!r}") from None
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


def folder_utterances(root: Path) -> list[Utterance]:
    """Utterances of a generic folder corpus: each video with ``.txt``/``.lab`` beside it."""
    root = Path(root)
    out = []
    for video in _videos_under(root):
        spk = video.parent.name if video.parent != root else root.name
        uid = video.stem
        transcript, problem = "", f"no transcript {uid}.txt or {uid}.lab beside the video"
        for suffix in (".txt", ".lab"):
            path = video.with_suffix(suffix)
            if path.is_file():
                try:
                    transcript = _read_transcript(path)
                    problem = None if transcript else f"{path.name}: transcript is empty"
                except AvalipsError as exc:
                    problem = str(exc)
                break
        out.append(Utterance(uid, spk, video, video, transcript, None, problem))
    out.sort(key=lambda u: (u.speaker, u.id))
    return out


def load_corpus(root: str | Path, corpus_format: str = "auto") -> list[Utterance]:
    """All utterances of the corpus at ``root`` (``corpus_format``: auto, grid or folder)."""
    root = Path(root)
    if not root.is_dir():
        raise AvalipsError(f"{root}: corpus folder not found")
    if corpus_format == "auto":
        corpus_format = "grid" if is_grid(root) else "folder"
    if corpus_format == "grid":
        utts = grid_utterances(root)
    elif corpus_format == "folder":
        utts = folder_utterances(root)
    else:
        raise AvalipsError(f"unknown corpus format {corpus_format!r} (auto, grid, folder)")
    if not utts:
        raise AvalipsError(f"{root}: no videos found ({', '.join(VIDEO_SUFFIXES)})")
    keys = [u.key for u in utts]
    if len(set(keys)) != len(keys):
        dup = sorted({k for k in keys if keys.count(k) > 1})[0]
        raise AvalipsError(f"{root}: two videos share the utterance name {dup}")
    return utts
