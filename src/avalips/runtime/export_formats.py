"""The export formats: one entry each (name, file suffixes, one line on what it is), read by
the writers' dispatch (:func:`avalips.runtime.export.save`) and by the command line's
``--format`` help. Standard library only, so ``avalips --help`` imports no numpy.

Adding a format is this entry and one writer in :mod:`avalips.runtime.export` registered
under its name (``@_writes(name)``); tests/test_export.py checks the two match one to one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from avalips.core.errors import AvalipsError


@dataclass(frozen=True)
class Format:
    name: str
    suffixes: tuple[str, ...]  # lower case; the first is the one to name a file with
    description: str
    writes_audio: bool = False  # the audio goes beside it too (export.audio_beside)


REGISTRY: tuple[Format, ...] = (
    Format("json", (".json",), "DESIGN's animation contract (format: avalips.animation)"),
    Format("csv", (".csv",), "time_s, then one column per shape, one row per frame"),
    Format("arkit-csv", (".arkit.csv",), "Live Link Face's CSV: ARKit's 52 shapes at 60 fps"),
    Format("glb", (".glb",), "the animated avatar (morph weights), the audio in OUT.wav", True),
    Format("rhubarb-tsv", (".tsv", ".rhubarb.tsv"), "Rhubarb Lip Sync's TSV mouth cues"),
    Format("rhubarb-json", (".rhubarb.json",), "Rhubarb Lip Sync's JSON mouth cues"),
)
NAMES = tuple(f.name for f in REGISTRY)


def get(name: str) -> Format:
    """The entry of format ``name``; AvalipsError naming the known ones otherwise."""
    for fmt in REGISTRY:
        if fmt.name == name:
            return fmt
    raise AvalipsError(f"format '{name}': expected one of {', '.join(NAMES)}")


def resolve_format(path, format: str | None = None) -> str:
    """The format named, or the one ``path``'s suffix implies (the longest that matches:
    ``a.arkit.csv`` is arkit-csv, not csv); AvalipsError if neither."""
    if format is not None:
        return get(format).name
    name = Path(path).name.lower()
    by_length = sorted(
        ((s, f.name) for f in REGISTRY for s in f.suffixes), key=lambda sf: -len(sf[0])
    )
    for suffix, fmt in by_length:
        if name.endswith(suffix):
            return fmt
    suffixes = " ".join(f.suffixes[0] for f in REGISTRY)
    raise AvalipsError(
        f"{path}: cannot tell the format from the suffix (use {suffixes}, or --format)"
    )


def format_help() -> str:
    """The ``--format`` option's help: the names, and where the default comes from."""
    return f"{', '.join(NAMES[:-1])} or {NAMES[-1]} (default: from the output's suffix)"


def formats_table() -> str:
    """The formats as a table for ``avalips animate --help``: name, suffixes, what it is."""
    rows = [(f.name, " ".join(f.suffixes), f.description) for f in REGISTRY]
    width = [max(len(r[i]) for r in rows) for i in (0, 1)]
    lines = [f"  {n:<{width[0]}}  {s:<{width[1]}}  {d}" for n, s, d in rows]
    return "output formats:\n" + "\n".join(lines)
