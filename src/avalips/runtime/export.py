"""Write an :class:`~avalips.runtime.animation.Animation` in the formats engines and tools
import.

The formats, their suffixes and a line on each are the entries of
:mod:`avalips.runtime.export_formats`; each has one writer here, registered under its name
(``@_writes``), whose docstring gives the layout: :func:`to_json`, :func:`to_csv`,
:func:`to_arkit_csv` (Live Link Face), :func:`animated_glb` (the avatar with a morph-weight
animation, the audio beside it as ``<name>.glb.wav`` or as named), :func:`to_rhubarb_tsv`
and :func:`to_rhubarb_json` (Rhubarb Lip Sync's cues).

Rhubarb's mouth shapes (A–F basic, G, H, X extended) per Oculus viseme, following Rhubarb's
own description of each shape: ``sil→X`` (rest), ``PP→A`` (closed: P B M), ``FF→G`` (F V),
``TH DD kk CH SS nn→B`` (clenched teeth: most consonants), ``I→B`` (the EE of "bee"),
``E→C`` (open: EH AE), ``aa→D`` (wide open: AA), ``RR O→E`` (slightly rounded: ER AO),
``U→F`` (puckered: UW OW W). Other viseme sets go through the shape of each class's phones
(:data:`RHUBARB_PHONES`, the majority shape). Each frame takes the shape of its strongest
class; runs of one shape become one cue.

Every writer writes to a temporary file beside the target and renames it: an error leaves
nothing behind, and an output folder that does not exist or cannot be written, a device or
FIFO, and an output that is one of the inputs (the audio, the avatar) are refused up front
(:func:`errors.check_output`; a symlink is written through). The audio beside a ``.glb`` is
named after the ``.glb`` (``talk.glb`` -> ``talk.glb.wav``), never after the input.
"""

from __future__ import annotations

import collections
import csv
import io
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from avalips.avatar import ARKIT_NAMES, load_avatar, visemes_to_arkit
from avalips.avatar.gltf import glb_bytes, glb_document, read_glb
from avalips.core import audio, errors
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import DEFAULT_MAP, load_viseme_map
from avalips.core.timebase import SAMPLE_RATE
from avalips.runtime import export_formats
from avalips.runtime.export_formats import resolve_format

JSON_FORMAT = "avalips.animation"
JSON_VERSION = 1

# Live Link Face CSV: 52 ARKit shapes (avatar.recipe.ARKIT_NAMES order, capitalised) + these
LLF_ROTATIONS = (
    "HeadYaw", "HeadPitch", "HeadRoll", "LeftEyeYaw", "LeftEyePitch", "LeftEyeRoll",
    "RightEyeYaw", "RightEyePitch", "RightEyeRoll",
)  # fmt: skip

RHUBARB_OCULUS = {
    "sil": "X", "PP": "A", "FF": "G", "TH": "B", "DD": "B", "kk": "B", "CH": "B", "SS": "B",
    "nn": "B", "RR": "E", "aa": "D", "E": "C", "I": "B", "O": "E", "U": "F",
}  # fmt: skip
# ARPAbet phone -> Rhubarb shape (Rhubarb's shape descriptions), for other viseme sets
RHUBARB_PHONES = {
    **dict.fromkeys("P B M".split(), "A"),
    **dict.fromkeys("F V".split(), "G"),
    **dict.fromkeys("UW OW W UH OY".split(), "F"),
    **dict.fromkeys("AO ER R".split(), "E"),
    **dict.fromkeys("AA AW AY".split(), "D"),
    **dict.fromkeys("EH AE AH EY".split(), "C"),
    "L": "H",
    "sil": "X",
}  # every other phone (consonants, IY, IH) is B

# --------------------------------------------------------------------------- entry point


def check_output(path, *, inputs=()) -> Path:
    """Refuse an output that cannot be written, or is one of ``inputs``, before any work is
    done (:func:`errors.check_output`)."""
    return errors.check_output(path, inputs=inputs)


def audio_beside(path, audio_out=None) -> Path:
    """Where the audio of a ``.glb`` export goes: ``audio_out`` when given, else the
    ``.glb``'s own name plus ``.wav`` (``talk.glb.wav``: never the input's name)."""
    path = Path(path)
    return Path(audio_out) if audio_out else path.with_name(path.name + ".wav")


def _input_of(avatar) -> str | None:
    source = getattr(avatar, "source", None)
    if source is None and isinstance(avatar, (str, Path)) and str(avatar) != "default":
        source = str(avatar)
    return source


def save(
    anim, path, format: str | None = None, avatar=None, audio_path=None, audio_out=None
) -> Path:
    """Write ``anim`` to ``path`` as ``format`` (default: by suffix). Returns the path.

    ``avatar`` (Avatar, file or name; default the one the animation was made for) and
    ``audio_path`` (default the animation's source) are used by ``glb`` and ``arkit-csv``.
    ``glb`` also writes the audio to ``audio_out`` (default :func:`audio_beside`). No output
    may be an input (the audio, the avatar).
    """
    fmt = export_formats.get(resolve_format(path, format))
    sound = audio_path or anim.source.get("audio")
    inputs = (sound, _input_of(avatar if avatar is not None else anim.avatar))
    shown = Path(path)
    path = check_output(path, inputs=inputs)
    wav = None
    if fmt.writes_audio and sound:
        wav = check_output(audio_beside(shown, audio_out), inputs=(*inputs, path))
    try:
        _WRITERS[fmt.name](anim, _Job(path, avatar, sound, wav))
    except OSError as exc:
        raise errors.write_error(shown, exc) from None
    return path


@dataclass(frozen=True)
class _Job:
    """Where a writer writes and what it may read besides the animation: the output
    (checked), the avatar (None: the animation's), the source audio and, for a format that
    writes the audio beside its output, where that goes (checked; None: no audio)."""

    path: Path
    avatar: object
    audio: str | None
    wav: Path | None


_WRITERS: dict[str, Callable[[object, _Job], None]] = {}


def _writes(name: str):
    """Register the decorated ``writer(anim, job)`` as the one writer of format ``name`` (an
    entry of :mod:`export_formats`)."""

    def register(writer):
        if name not in export_formats.NAMES or name in _WRITERS:
            raise ValueError(f"format {name!r}: no export_formats entry, or a second writer")
        _WRITERS[name] = writer
        return writer

    return register


def _writes_text(name: str):
    """Register the decorated ``text(anim) -> str`` as format ``name``'s writer: the string
    written atomically."""

    def register(text):
        _writes(name)(lambda anim, job: errors.write_atomic(job.path, text(anim).encode()))
        return text

    return register


# --------------------------------------------------------------------------- json / csv


@_writes_text("json")
def to_json(anim) -> str:
    """DESIGN's animation JSON (values rounded to 1e-6)."""
    doc = {
        "format": JSON_FORMAT,
        "version": JSON_VERSION,
        "fps": anim.fps,
        "start_s": anim.start_s,
        "lookahead_ms": anim.lookahead_ms,
        "viseme_set": anim.viseme_set,
        "shapes": list(anim.shapes),
        "weights": np.round(anim.weights.astype(np.float64), 6).tolist(),
        "model": dict(anim.model_info),
        "source": dict(anim.source),
    }
    if anim.classes:
        doc["classes"] = list(anim.classes)
    return json.dumps(doc, separators=(",", ":")) + "\n"


@_writes_text("csv")
def to_csv(anim) -> str:
    """``time_s`` and one column per shape; one row per frame."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["time_s", *anim.shapes])
    for t, row in zip(anim.times.tolist(), anim.weights.tolist(), strict=True):
        w.writerow([f"{t:.3f}", *(f"{v:.6f}" for v in row)])
    return buf.getvalue()


# --------------------------------------------------------------------------- ARKit


def arkit_weights(anim) -> tuple[list[str], np.ndarray]:
    """(ARKit's 52 names, ``[T, 52]``): the visemes expanded through the ARKit recipe."""
    cols = [i for i, s in enumerate(anim.shapes) if not s.endswith("_sil")]
    return visemes_to_arkit(anim.weights[:, cols], [anim.shapes[i] for i in cols])


ARKIT_FPS = 60  # the Timecode's frame field counts at 60 fps, as Live Link Face records


def _timecode(frame: int, fps: int = ARKIT_FPS) -> str:
    """``HH:MM:SS:FF.mmm`` of frame number ``frame`` at ``fps`` (FF 0 … fps-1; the
    sub-frame ``.mmm`` is 000: every row lies on a frame)."""
    s, f = divmod(frame, fps)
    m, s = divmod(s, 60)
    h, m = divmod(m, 60)
    return f"{h:02d}:{m:02d}:{s:02d}:{f:02d}.000"


def arkit_rows(anim) -> tuple[list[str], np.ndarray, np.ndarray]:
    """(ARKit's 52 names, row frame numbers ``[J]`` at 60 fps, values ``[J, 52]``): the
    25 fps keys resampled to rows at 60 fps from ``start_s`` (rounded to 1/60 s) to the
    audio's end, linearly between keys as an importer plays them. The rows reach frame 59
    at least (padded with 0, the rest face): Unreal 5.3+ infers the rate from the largest
    FF, and a file whose FF stays below 30 would read as 30 fps."""
    names, values = arkit_weights(anim)
    first = int(round(anim.start_s * ARKIT_FPS))
    n_rows = int(np.floor(anim.duration_s * ARKIT_FPS + 1e-6)) + 1 if anim.n_frames else 0
    frames = first + np.arange(max(n_rows, ARKIT_FPS - first % ARKIT_FPS) if n_rows else 0)
    t = frames / ARKIT_FPS
    rows = np.zeros((len(frames), len(names)), np.float32)
    if anim.n_frames:
        live = frames < first + n_rows
        for j in range(len(names)):
            rows[live, j] = np.interp(t[live], anim.times, values[:, j])
    return names, frames, rows


@_writes_text("arkit-csv")
def to_arkit_csv(anim) -> str:
    """Live Link Face's CSV: Timecode ``HH:MM:SS:FF.mmm`` with FF at 60 fps (one row per
    60 fps frame, :func:`arkit_rows`), BlendShapeCount 61, the 52 ARKit shapes, then the 9
    rotations (0: no head motion). The file declares no rate of its own: the frame field
    implies it, and Unreal's importer reads FF / 60 (5.2) or infers 60 from FF reaching 59
    (5.3+), so both place every row at its time."""
    names, frames, values = arkit_rows(anim)
    header = ["Timecode", "BlendShapeCount", *(n[0].upper() + n[1:] for n in names)]
    header += LLF_ROTATIONS
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    zeros = ["0.0"] * len(LLF_ROTATIONS)
    count = str(len(names) + len(LLF_ROTATIONS))
    for frame, row in zip(frames.tolist(), values.tolist(), strict=True):
        w.writerow([_timecode(frame), count, *(f"{v:.6f}" for v in row), *zeros])
    return buf.getvalue()


# --------------------------------------------------------------------------- Rhubarb


def rhubarb_shapes(anim) -> list[str]:
    """The Rhubarb shape of each viseme class of the animation."""
    classes = list(anim.classes)
    if not classes:
        raise AvalipsError("animation does not record its viseme classes (needed for Rhubarb)")
    if anim.viseme_set == DEFAULT_MAP and set(classes) == set(RHUBARB_OCULUS):
        return [RHUBARB_OCULUS[c] for c in classes]

    vm = load_viseme_map(anim.viseme_set)
    votes = [collections.Counter() for _ in classes]
    for phone, cls in vm.phone_to_class.items():
        votes[cls][RHUBARB_PHONES.get(phone, "B")] += 1
    return ["X"] + [v.most_common(1)[0][0] if v else "B" for v in votes[1:]]


def rhubarb_duration(anim) -> float:
    """The recording's length as Rhubarb states it: truncated to a multiple of 0.01 s
    (4.268 s → 4.26), never rounded up past the audio."""
    return math.floor(anim.duration_s * 100 + 1e-6) / 100  # 1e-6: 4.26 stored as 4.2599…


def rhubarb_cues(anim) -> list[tuple[float, float, str]]:
    """``(start_s, end_s, shape)`` runs of the strongest class's Rhubarb shape, contiguous
    from 0 to :func:`rhubarb_duration` (the last cue ends there, as Rhubarb's do; a frame
    starting at or after it is dropped)."""
    shapes = rhubarb_shapes(anim)
    strongest = anim.alpha().argmax(axis=1)
    per_frame = [shapes[c] for c in strongest.tolist()]
    end = rhubarb_duration(anim)
    cues = []
    start = 0
    for t in range(1, len(per_frame) + 1):
        if t == len(per_frame) or per_frame[t] != per_frame[start]:
            t0 = round(anim.start_s + start / anim.fps, 2)
            if t0 >= end:
                break
            cues.append((t0, round(anim.start_s + t / anim.fps, 2), per_frame[start]))
            start = t
    if cues:
        cues[-1] = (cues[-1][0], end, cues[-1][2])
    return cues


@_writes_text("rhubarb-tsv")
def to_rhubarb_tsv(anim) -> str:
    """Rhubarb's TSV: one ``start<TAB>shape`` line per cue, then always the closing line
    ``<duration><TAB>X`` at the recording's end (truncated to 0.01 s), as Rhubarb writes it
    ("the last output line in TSV format is special"), also after a final X cue."""
    cues = rhubarb_cues(anim)
    lines = [f"{s:.2f}\t{v}" for s, _, v in cues]
    lines.append(f"{rhubarb_duration(anim):.2f}\tX")
    return "\n".join(lines) + "\n"


@_writes("rhubarb-json")
def _write_rhubarb_json(anim, job: _Job) -> None:
    errors.write_atomic(job.path, to_rhubarb_json(anim, job.audio).encode())


def to_rhubarb_json(anim, sound_file=None) -> str:
    """Rhubarb's JSON: ``{"metadata": {"soundFile", "duration"}, "mouthCues": [...]}``,
    the duration truncated to 0.01 s and the last cue ending there; laid out as Rhubarb
    prints it (times with two decimals, one cue per line)."""
    sound = json.dumps(str(Path(sound_file).resolve()) if sound_file else "")
    cues = ",\n".join(
        f'    {{ "start": {s:.2f}, "end": {e:.2f}, "value": {json.dumps(v)} }}'
        for s, e, v in rhubarb_cues(anim)
    )
    return (
        "{\n"
        '  "metadata": {\n'
        f'    "soundFile": {sound},\n'
        f'    "duration": {rhubarb_duration(anim):.2f}\n'
        "  },\n"
        '  "mouthCues": [\n' + (cues + "\n" if cues else "") + "  ]\n"
        "}\n"
    )


# --------------------------------------------------------------------------- glb


def _arkit_canonical(target: str) -> tuple[str, float] | None:
    """ARKit name a target realises (ICT's ``_L``/``_R`` sides and halves included)."""
    if target in ARKIT_NAMES:
        return target, 1.0
    for suffix, side in (("_L", "Left"), ("_R", "Right")):
        if target.endswith(suffix):
            base = target[: -len(suffix)]
            if base + side in ARKIT_NAMES:
                return base + side, 1.0
            if base in ARKIT_NAMES:  # ICT splits browInnerUp / cheekPuff into halves
                return base, 1.0
    return None


def _target_curves(anim, avatar, names: list[str]) -> np.ndarray | None:
    """``[T, len(names)]`` weights of a glb mesh's targets, or None if none is driven."""
    direct = dict(zip(anim.shapes, anim.weights.T, strict=True))
    synthesized = set(getattr(avatar, "synthesized", ()) or ())
    arkit = None
    if synthesized & set(anim.shapes) or not any(n in direct for n in names):
        arkit_names, values = arkit_weights(anim)
        arkit = dict(zip(arkit_names, values.T, strict=True))
    out = np.zeros((anim.n_frames, len(names)), np.float32)
    driven = False
    for j, name in enumerate(names):
        if name in direct and name not in synthesized:
            out[:, j] = direct[name]
            driven = True
        elif arkit is not None and (canon := _arkit_canonical(name)) is not None:
            out[:, j] = arkit[canon[0]] * canon[1]
            driven = True
    return out if driven else None


def animated_glb(anim, avatar) -> bytes:
    """The avatar's .glb with one animation "avalips": every node whose mesh has morph
    targets gets a ``weights`` channel (LINEAR, one key per frame, ``T * K`` outputs).

    The clip lasts as long as the audio: a last key at the audio's end holds the last
    frame (frame keys alone end 40 ms or less before it). Channels whose weights are the
    same (meshes with the same targets) share one sampler, so the data is stored once.
    Every buffer view the meshes read gets its ``target`` (vertex data or indices), as the
    Khronos validator asks; the animation's views have none (they are not GPU buffers)."""
    source = getattr(avatar, "source", None)
    if source and Path(source).suffix.lower() == ".glb" and Path(source).is_file():
        doc, blob = read_glb(source)  # the file as it is: materials, textures, skins kept
    else:
        doc, blob = glb_document(avatar.meshes)
    blob = bytearray(blob)
    doc.setdefault("bufferViews", [])
    doc.setdefault("accessors", [])
    if not doc.get("buffers"):
        doc["buffers"] = [{"byteLength": 0}]

    def add(arr: np.ndarray, type_: str, minmax: bool = False) -> int:
        blob.extend(b"\0" * (-len(blob) % 4))
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": arr.nbytes})
        blob.extend(arr.astype("<f4").tobytes())
        acc = {
            "bufferView": len(doc["bufferViews"]) - 1,
            "componentType": 5126,
            "count": int(arr.shape[0]),
            "type": type_,
        }
        if minmax:
            acc["min"], acc["max"] = [float(arr.min())], [float(arr.max())]
        doc["accessors"].append(acc)
        return len(doc["accessors"]) - 1

    key_times, hold = _clip_times(anim)
    times = add(key_times, "SCALAR", minmax=True) if anim.n_frames else None
    samplers, channels = [], []
    curves_of_mesh: dict[int, int] = {}
    sampler_of_curves: dict[bytes, int] = {}
    for ni, node in enumerate(doc.get("nodes", [])):
        mi = node.get("mesh")
        if mi is None:
            continue
        mesh = doc["meshes"][mi]
        n_targets = len(mesh["primitives"][0].get("targets", []))
        if n_targets == 0:
            continue
        names = (mesh.get("extras") or {}).get("targetNames") or []
        if len(names) != n_targets:
            continue
        if mi not in curves_of_mesh:
            curves = _target_curves(anim, avatar, names)
            if curves is None:
                continue
            if hold:
                curves = np.concatenate([curves, curves[-1:]])
            data = np.ascontiguousarray(curves, "<f4").tobytes()
            if data not in sampler_of_curves:
                samplers.append(
                    {"input": times, "output": add(curves.reshape(-1), "SCALAR"),
                     "interpolation": "LINEAR"}
                )  # fmt: skip
                sampler_of_curves[data] = len(samplers) - 1
            curves_of_mesh[mi] = sampler_of_curves[data]
        channels.append({"sampler": curves_of_mesh[mi], "target": {"node": ni, "path": "weights"}})
    if not channels or times is None:
        raise AvalipsError(
            f"{source or avatar.name}: no mesh of the avatar has morph targets this animation "
            f"drives (shapes {', '.join(anim.shapes[:4])}, ...)"
        )
    doc["animations"] = [{"name": "avalips", "samplers": samplers, "channels": channels}] + [
        a for a in doc.get("animations", []) if a.get("name") != "avalips"
    ]
    _set_buffer_view_targets(doc)
    doc["buffers"][0]["byteLength"] = len(blob)
    return glb_bytes(doc, blob)


def _clip_times(anim) -> tuple[np.ndarray, bool]:
    """The key times ``[T (+1)]`` float32 and whether a last key at the audio's end was
    added (when the audio lasts past the last frame's time: 11.00 s against 10.96 s)."""
    times = anim.times.astype(np.float32)
    end = np.float32(anim.start_s + anim.duration_s)
    if anim.n_frames and end > times[-1]:
        return np.append(times, end), True
    return times, False


ARRAY_BUFFER, ELEMENT_ARRAY_BUFFER = 34962, 34963  # glTF bufferView.target


def _set_buffer_view_targets(doc: dict) -> None:
    """``target`` on every buffer view that only mesh vertex attributes (morph targets
    included) or only indices read, where the avatar's file left it out; a view with other
    readers (animation, images, sparse data) or both kinds keeps none."""
    accessors = doc.get("accessors", [])
    kind_of: dict[int, int] = {}  # accessor -> the target its mesh use asks for
    for mesh in doc.get("meshes", []):
        for prim in mesh.get("primitives", []):
            attrs = [*prim.get("attributes", {}).values()]
            attrs += [a for t in prim.get("targets", []) for a in t.values()]
            for acc in attrs:
                kind_of[acc] = ARRAY_BUFFER
            if "indices" in prim:
                kind_of[prim["indices"]] = ELEMENT_ARRAY_BUFFER
    uses: dict[int, set] = collections.defaultdict(set)
    for i, acc in enumerate(accessors):
        if "bufferView" in acc:
            uses[acc["bufferView"]].add(kind_of.get(i, "other"))
        for part in ("indices", "values"):
            if part in acc.get("sparse", {}):
                uses[acc["sparse"][part]["bufferView"]].add("other")
    for i, view in enumerate(doc.get("bufferViews", [])):
        kinds = uses.get(i, set())
        if "target" not in view and len(kinds) == 1 and "other" not in kinds:
            view["target"] = next(iter(kinds))


@_writes("glb")
def _write_glb(anim, job: _Job) -> None:
    """:func:`animated_glb` to ``job.path`` and the source audio (25 kHz mono PCM WAV) to
    ``job.wav``: both written before either is renamed into place, so a failure leaves
    neither (the .glb is renamed first, the audio last)."""
    avatar = job.avatar if job.avatar is not None else anim.avatar
    if avatar is None or isinstance(avatar, (str, Path)):
        avatar = load_avatar(avatar or "default")
    data = animated_glb(anim, avatar)
    if not (job.audio and job.wav is not None):
        errors.write_atomic(job.path, data)
        return
    with errors.atomic_output(job.wav) as tmp:
        _write_wav(Path(job.audio), tmp)
        errors.write_atomic(job.path, data)


def _write_wav(audio_path: Path, out: str) -> None:
    """The source audio as 25 kHz mono PCM WAV in ``out``, streamed chunk by chunk."""
    import soundfile

    with soundfile.SoundFile(
        out, "w", samplerate=SAMPLE_RATE, channels=1, subtype="PCM_16", format="WAV"
    ) as f:
        for chunk in audio.iter_audio(audio_path):
            f.write(chunk)
