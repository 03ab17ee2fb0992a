"""Phones and visemes (DESIGN step 2).

The phone inventory is ARPAbet's 39 phones without stress, plus ``sil`` (id 0) for every
kind of silence. A viseme map, stored as JSON under ``data/visemes/``, turns phones into
``N + 1`` classes; class 0 is always silence, the neutral face.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import json
import re
from pathlib import Path

import numpy as np

from avalips.core.errors import AvalipsError

SILENCE = "sil"
PHONES: tuple[str, ...] = (SILENCE,) + tuple(
    "AA AE AH AO AW AY B CH D DH EH ER EY F G HH IH IY JH K L M N NG OW OY P R S SH T TH UH UW V "
    "W Y Z ZH".split()
)
DEFAULT_MAP = "oculus15"
MAP_FORMAT = "avalips.visemes"

_PHONE_IDS = {p: i for i, p in enumerate(PHONES)}
# what aligners and corpora write for silence, pauses and non-speech (compared lower-case)
_SILENCES = {"", "sil", "sp", "spn", "<sil>", "pau", "h#", "#", "<s>", "</s>", "sil_s", "epi"}
_FILLER = re.compile(r"^(\+.*\+|\[.*\])$")  # fillers: pocketsphinx +NSN+, Kaldi [noise]
# TIMIT / Buckeye / HTS symbols outside the 39, folded as CMUdict transcribes them: the one
# table for every reader (normalize_phone, and through it the aligner's importers). The flap DX
# goes to T because CMUdict writes flaps that way in most words ("water" W AO1 T ER0, "better",
# "city"); the glottal stop Q has no mouth shape of its own, so it is silence.
PHONE_FOLDS: dict[str, str] = {
    "AX": "AH", "AX-H": "AH", "AXH": "AH", "AXR": "ER", "IX": "IH", "UX": "UW", "EL": "L",
    "EM": "M", "EN": "N", "NX": "N", "DX": "T", "HV": "HH", "ENG": "NG", "Q": SILENCE,
}  # fmt: skip


def normalize_phone(p: str) -> str:
    """One of PHONES for an aligner's phone label.

    Strips stress digits (``AH0`` → ``AH``) and Kaldi word-position suffixes (``_B``),
    upper-cases, folds silence and filler labels (``sp``, ``spn``, ``SIL``, ``<sil>``,
    ``pau``, ``h#``, ``+NSN+``, empty) to ``'sil'`` and TIMIT's extra symbols to the 39
    by :data:`PHONE_FOLDS` (``AX`` → ``AH``, ``DX`` → ``T``). Anything else raises
    AvalipsError.
    """
    s = str(p).strip()
    if s.lower() in _SILENCES or _FILLER.match(s):
        return SILENCE
    s = re.sub(r"_[BEIS]$", "", s.upper())
    s = s.rstrip("012")
    s = PHONE_FOLDS.get(s, s)
    if s in _PHONE_IDS:  # upper-cased: only PHONE_FOLDS can give "sil" here
        return s
    raise AvalipsError(f"unknown phone {p!r}: expected an ARPAbet phone or a silence label")


def phone_id(p: str) -> int:
    """Index into PHONES of ``normalize_phone(p)``."""
    return _PHONE_IDS[normalize_phone(p)]


@dataclasses.dataclass(frozen=True)
class VisemeMap:
    """A phone → viseme-class map. ``classes[0]`` is silence / the neutral face.

    ``phone_to_class`` maps every one of PHONES to a class index; ``reasons`` holds the
    "why" written beside each assignment in the JSON (may be empty for derived maps).
    """

    name: str
    classes: tuple[str, ...]
    phone_to_class: dict[str, int]
    source: str = ""
    reasons: dict[str, str] = dataclasses.field(default_factory=dict)
    class_notes: dict[str, str] = dataclasses.field(default_factory=dict)

    @property
    def n_classes(self) -> int:
        """N + 1: the viseme classes including class 0."""
        return len(self.classes)

    def class_of(self, phone: str) -> int:
        """Class index of a phone label (normalised first)."""
        return self.phone_to_class[normalize_phone(phone)]

    def phone_ids_to_classes(self, ids) -> np.ndarray:
        """Class per frame for phone ids ``[T]`` (indices into PHONES): ``[T]`` int64."""
        ids = np.asarray(ids)
        if ids.size and (ids.min() < 0 or ids.max() >= len(PHONES)):
            raise AvalipsError(
                f"phone ids must lie in 0..{len(PHONES) - 1}, got {ids.min()}..{ids.max()}"
            )
        return self._lookup()[ids.astype(np.int64)]

    def _lookup(self) -> np.ndarray:
        return np.array([self.phone_to_class[p] for p in PHONES], np.int64)

    def to_dict(self) -> dict:
        """The JSON form (what the files under data/visemes/ hold; ``from_dict`` reads it)."""
        d = {
            "format": MAP_FORMAT,
            "version": 1,
            "name": self.name,
            "source": self.source,
            "classes": list(self.classes),
        }
        if self.class_notes:
            d["class_notes"] = dict(self.class_notes)
        d["phones"] = []
        for p in PHONES:
            entry = {"phone": p, "viseme": self.classes[self.phone_to_class[p]]}
            if p in self.reasons:
                entry["why"] = self.reasons[p]
            d["phones"].append(entry)
        return d

    @classmethod
    def from_dict(cls, d: dict, *, origin: str = "viseme map") -> VisemeMap:
        """Validate and build a map; AvalipsError naming ``origin`` for anything wrong."""

        def bad(problem: str) -> AvalipsError:
            return AvalipsError(f"{origin}: {problem}")

        if not isinstance(d, dict):
            raise bad("expected a JSON object")
        if d.get("format", MAP_FORMAT) != MAP_FORMAT:
            raise bad(f"format is {d.get('format')!r}, expected {MAP_FORMAT!r}")
        if d.get("version", 1) != 1:
            raise bad(f"version {d.get('version')!r} is not supported (1 is)")
        name = d.get("name")
        if not isinstance(name, str) or not name:
            raise bad("needs a 'name'")
        classes = d.get("classes")
        if (
            not isinstance(classes, list)
            or len(classes) < 2
            or not all(isinstance(c, str) and c for c in classes)
        ):
            raise bad("'classes' must list at least two class names, silence first")
        if len(set(classes)) != len(classes):
            raise bad(f"duplicate class names in {classes}")
        index = {c: i for i, c in enumerate(classes)}
        phones = d.get("phones")
        if not isinstance(phones, list):
            raise bad("'phones' must be a list of {phone, viseme, why}")
        phone_to_class: dict[str, int] = {}
        reasons: dict[str, str] = {}
        for entry in phones:
            if not isinstance(entry, dict) or "phone" not in entry or "viseme" not in entry:
                raise bad(f"bad phone entry {entry!r}: needs 'phone' and 'viseme'")
            try:
                p = normalize_phone(entry["phone"])
            except AvalipsError as exc:
                raise bad(str(exc)) from None
            if p in phone_to_class:
                raise bad(f"phone {p} is assigned twice")
            if entry["viseme"] not in index:
                raise bad(f"phone {p} goes to {entry['viseme']!r}, which is not in 'classes'")
            phone_to_class[p] = index[entry["viseme"]]
            if entry.get("why"):
                reasons[p] = str(entry["why"])
        missing = [p for p in PHONES if p not in phone_to_class]
        if missing:
            raise bad(f"phones without a class: {' '.join(missing)}")
        if phone_to_class[SILENCE] != 0:
            got = classes[phone_to_class[SILENCE]]
            raise bad(f"silence must be class 0 ({classes[0]!r}), not {got!r}")
        notes = d.get("class_notes") or {}
        if not isinstance(notes, dict):
            raise bad("'class_notes' must be an object")
        return cls(
            name=name,
            classes=tuple(classes),
            phone_to_class=phone_to_class,
            source=str(d.get("source", "")),
            reasons=reasons,
            class_notes={str(k): str(v) for k, v in notes.items()},
        )


def _maps_dir():
    return importlib.resources.files("avalips") / "data" / "visemes"


def viseme_map_names() -> list[str]:
    """Names of the maps shipped in the package, the default first."""
    names = sorted(
        f.name[: -len(".json")] for f in _maps_dir().iterdir() if f.name.endswith(".json")
    )
    return sorted(names, key=lambda n: n != DEFAULT_MAP)


def load_viseme_map(name_or_path: str | Path | VisemeMap = DEFAULT_MAP) -> VisemeMap:
    """A shipped map by name (``viseme_map_names()``) or a map JSON file by path."""
    if isinstance(name_or_path, VisemeMap):
        return name_or_path
    text = str(name_or_path)
    if isinstance(name_or_path, str) and text in viseme_map_names():
        origin = f"viseme map {text}"
        raw = (_maps_dir() / f"{text}.json").read_text(encoding="utf-8")
    else:
        path = Path(name_or_path)
        if not path.is_file():
            if path.suffix == "" and "/" not in text:
                raise AvalipsError(
                    f"viseme map {text!r}: no such map (known: {', '.join(viseme_map_names())})"
                )
            raise AvalipsError(f"{path}: no such viseme map file")
        origin = str(path)
        try:
            raw = path.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise AvalipsError(f"{path}: cannot read ({exc})") from None
    try:
        d = json.loads(raw)
    except json.JSONDecodeError as exc:
        raise AvalipsError(f"{origin}: not valid JSON ({exc})") from None
    return VisemeMap.from_dict(d, origin=origin)
