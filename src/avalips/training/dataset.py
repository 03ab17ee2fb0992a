"""Read a prepared store (see prepare.py and docs/internals.md) into RAM for training.

Records are small (a 3 s GRID clip is ~30 kB), so :func:`open_store` loads every ``ok``
utterance's arrays at once with a few threads (790 GRID clips in about a second) and
splits by speaker.
"""

from __future__ import annotations

import io
import json
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avalips.core import timebase
from avalips.core.audio import FEATURE_DIM
from avalips.core.errors import AvalipsError, write_atomic
from avalips.core.phonemes import PHONES

STORE_FORMAT = "avalips.prepared"
STORE_VERSION = 1
MANIFEST = "manifest.jsonl"
_ARRAYS = ("features", "landmarks", "valid", "phones")


def record_path(out: str | Path, speaker: str, uid: str) -> Path:
    return Path(out) / "records" / speaker / f"{uid}.npz"


def save_npz(path: str | Path, **arrays) -> None:
    """``np.savez`` of ``arrays`` into ``path`` (its folder made), whole or not at all
    (``errors.write_atomic``): records, augmentation copies, landmark caches."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    write_atomic(path, buf.getvalue())


@dataclass
class Record:
    """One prepared utterance: ``features [T, 65]`` float32, ``landmarks [T, 68, 2]``
    float32 pixels (y down, NaN where invalid; all NaN in an audio-only record), ``valid [T]``
    bool, ``phones [T]`` int16 (ids into ``phonemes.PHONES``), ``meta`` (the record's JSON
    metadata)."""

    id: str
    speaker: str
    features: np.ndarray
    landmarks: np.ndarray
    valid: np.ndarray
    phones: np.ndarray
    meta: dict = field(repr=False)

    @property
    def n_frames(self) -> int:
        return len(self.valid)

    @property
    def corpus(self) -> str:
        """The corpus's name (``meta.corpus``: "grid", "speechocean762", a folder's name);
        records of the first stores do not name it and are GRID's."""
        name = self.meta.get("corpus")
        return name if isinstance(name, str) and name else "grid"

    @property
    def video(self) -> bool:
        """False for an audio-only record (landmarks all NaN, ``valid`` all False)."""
        return self.meta.get("video", True) is not False


def load_record(path: str | Path) -> Record:
    """One record file; raises AvalipsError naming it when it is unreadable or inconsistent."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in _ARRAYS}
            meta = json.loads(str(z["meta"]))
    except (OSError, KeyError, ValueError) as exc:
        raise AvalipsError(f"{path}: not a prepared record ({exc})") from None
    t = len(arrays["valid"])
    shapes = {"features": (t, 65), "landmarks": (t, 68, 2), "phones": (t,)}
    for k, shape in shapes.items():
        if arrays[k].shape != shape:
            raise AvalipsError(f"{path}: {k} has shape {arrays[k].shape}, expected {shape}")
    return Record(meta["id"], meta["speaker"], **arrays, meta=meta)


@dataclass
class Store:
    """A prepared store held in RAM: ``records`` (status ok), ``manifest`` (every row),
    ``config`` (store.json)."""

    path: Path
    config: dict
    manifest: list[dict]
    records: list[Record]

    def speakers(self) -> list[str]:
        return sorted({r.speaker for r in self.records})

    def split(
        self, seed: int = 0, fractions: tuple[float, float, float] = (0.8, 0.1, 0.1)
    ) -> tuple[list[Record], list[Record], list[Record]]:
        """Train / validation / test records. Speaker-disjoint when there are several
        speakers (speakers are shuffled with ``seed``; each goes to the share in which the midpoint
        of its utterances falls, counting utterances; train always gets one, validation and
        then test get one while another share can spare one); utterance-disjoint, shuffled with
        ``seed``, when there is one."""
        if len(fractions) != 3 or min(fractions) < 0 or not 0.999 < sum(fractions) < 1.001:
            raise AvalipsError(f"split fractions {fractions}: need three shares summing to 1")
        rng = np.random.default_rng(seed)
        speakers = self.speakers()
        if len(speakers) <= 1:
            order = [self.records[i] for i in rng.permutation(len(self.records))]
            n = len(order)
            a = int(round(fractions[0] * n))
            b = a + int(round(fractions[1] * n))
            return order[:a], order[a:b], order[b:]
        by_spk = {s: [r for r in self.records if r.speaker == s] for s in speakers}
        order = [speakers[i] for i in rng.permutation(len(speakers))]
        goal = np.cumsum(fractions) * len(self.records)
        sizes = np.array([len(by_spk[s]) for s in order])
        mids = np.cumsum(sizes) - sizes / 2
        # each speaker goes to the share its utterances' midpoint falls in; train gets the first
        assign = [min(int(np.searchsorted(goal, m, side="right")), 2) for m in mids]
        assign[0] = 0
        for k in (1, 2):  # a non-empty share gets a speaker while another share can spare one
            if fractions[k] > 0 and k not in assign:
                spare = [i for i in reversed(range(len(order))) if assign.count(assign[i]) > 1]
                if spare:
                    assign[spare[0]] = k
        parts: list[list[Record]] = [[], [], []]
        for s, k in zip(order, assign, strict=True):
            parts[k] += by_spk[s]
        return parts[0], parts[1], parts[2]


def open_store(path: str | Path, *, workers: int = 4) -> Store:
    """Load the store at ``path``: every ``ok`` utterance of its manifest, in manifest order."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise AvalipsError(f"{path}: not a prepared store (a file, not a folder)")
    try:
        config = json.loads((path / "store.json").read_text(encoding="utf-8"))
        lines = (path / MANIFEST).read_text(encoding="utf-8").splitlines()
    except FileNotFoundError as exc:
        raise AvalipsError(f"{path}: not a prepared store (no {Path(exc.filename).name})") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AvalipsError(f"{path}: not a readable prepared store ({exc})") from None
    if not isinstance(config, dict) or config.get("format") != STORE_FORMAT:
        raise AvalipsError(f"{path}/store.json: not a prepared store's description")
    version = config.get("version")
    if not isinstance(version, int) or version < 1:
        raise AvalipsError(f"{path}/store.json: store version {version!r} is not valid")
    if version > STORE_VERSION:
        raise AvalipsError(
            f"{path}/store.json: written by a newer avalips (store version {version}); "
            f"this one reads version {STORE_VERSION}"
        )
    try:
        manifest = [json.loads(line) for line in lines if line.strip()]
        ok = [r for r in manifest if r["status"] == "ok"]
        files = [record_path(path, r["speaker"], r["id"]) for r in ok]
    except (json.JSONDecodeError, KeyError, TypeError) as exc:
        raise AvalipsError(f"{path}/{MANIFEST}: corrupt manifest ({exc!r})") from None
    with ThreadPoolExecutor(workers) as pool:
        records = list(pool.map(load_record, files))
    return Store(path, config, manifest, records)


def record_meta(record) -> dict:
    """A record's ``meta`` as a dict (the store keeps it as a JSON string)."""
    meta = getattr(record, "meta", None)
    if isinstance(meta, (str, bytes)):
        try:
            meta = json.loads(meta)
        except ValueError:
            return {}
    if hasattr(meta, "item") and not isinstance(meta, dict):  # a 0-d numpy array
        return record_meta(type("R", (), {"meta": meta.item()}))
    return meta if isinstance(meta, dict) else {}


def record_source(record, kind: str = "audio") -> str | None:
    """The path of a record's source audio (or ``kind="video"``), where the store names it."""
    src = record_meta(record).get("source")
    if isinstance(src, dict):
        return src.get(kind) or src.get("video")
    return src if isinstance(src, str) else None


def check_store(store, prepared, avatar=None) -> None:
    """Refuse a store whose records were made with another configuration than this code's, or
    (where the store names one) for another avatar than ``avatar``."""
    info = getattr(store, "config", None) or getattr(store, "info", None)
    if not isinstance(info, dict):
        path = Path(prepared) / "store.json"
        info = json.loads(path.read_text()) if path.exists() else {}
    tb = info.get("timebase") or {}
    for key in ("sample_rate", "fps", "hop", "window", "lookahead_ms"):
        if key in tb and int(tb[key]) != int(getattr(timebase, key.upper())):
            raise AvalipsError(
                f"{prepared}: records were made with {key} {tb[key]}, this avalips uses "
                f"{getattr(timebase, key.upper())}: prepare them again"
            )
    dim = (info.get("features") or {}).get("dim")
    if dim is not None and int(dim) != FEATURE_DIM:
        raise AvalipsError(
            f"{prepared}: records carry {dim} features per frame, this avalips uses "
            f"{FEATURE_DIM}: another feature configuration, prepare them again"
        )
    phones = info.get("phones")
    if phones is not None:
        if tuple(phones) != tuple(PHONES):
            raise AvalipsError(f"{prepared}: records use another phone set than this avalips")
    made_for = info.get("avatar")
    if made_for and avatar is not None and made_for.get("sha256") != avatar.sha256:
        raise AvalipsError(
            f"{prepared}: records were made for avatar '{made_for.get('name')}', "
            f"not '{avatar.name}': prepare them again or train with that avatar"
        )
