"""`avalips visemes list|show|derive`: the registered viseme maps, and a map derived from data."""

from __future__ import annotations

from avalips.core.errors import AvalipsError
from avalips.core.phonemes import DEFAULT_MAP, PHONES, load_viseme_map, viseme_map_names
from avalips.training.derive import cli_derive


def cli_visemes(args) -> int:
    """`avalips visemes list|show|derive`."""
    if args.visemes_command == "derive":
        return cli_derive(args)
    if args.visemes_command == "list":
        for name in viseme_map_names():
            m = load_viseme_map(name)
            default = "  (default)" if name == DEFAULT_MAP else ""
            cite = m.source if len(m.source) <= 70 else m.source[:69] + "…"
            print(f"{name:16s} {m.n_classes:2d} classes{default}  {cite}")
        return 0
    if args.visemes_command == "show":
        m = load_viseme_map(args.name)
        print(f"{m.name}: {m.n_classes} classes (class 0 = {m.classes[0]}, silence/neutral)")
        print(f"source: {m.source}")
        for k, c in enumerate(m.classes):
            note = m.class_notes.get(c, "")
            print(f"\n{k:2d} {c}" + (f" - {note}" if note else ""))
            for p in PHONES:
                if m.phone_to_class[p] == k:
                    why = m.reasons.get(p, "")
                    print(f"     {p:4s} {why}")
        return 0
    raise AvalipsError(f"visemes: unknown sub-command {args.visemes_command!r}")
