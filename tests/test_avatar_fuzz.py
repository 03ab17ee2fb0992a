"""Fuzzing the avatar loaders (issue 16): mutated real .glb files, a .gltf with an external
buffer and a data: URI, and OBJ folders. Every load either gives an Avatar or fails with one
AvalipsError line; none raises anything else (nor warns), hangs, or holds more memory than
the avatar budget (peak traced by tracemalloc, which sees numpy's arrays, under a budget
lowered so that a mutation that slips past the accounting would show).

Derandomized (the same examples every run) and bounded: a few seconds in all.
"""

from __future__ import annotations

import copy
import json
import os
import signal
import struct
import tracemalloc
import warnings
from datetime import timedelta
from pathlib import Path

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from avalips.avatar import load_avatar, safety  # noqa: E402
from avalips.avatar.load import default_avatar_path  # noqa: E402
from avalips.core.errors import AvalipsError  # noqa: E402

BUDGET = 96 * 2**20  # bytes: above the default avatar's accounting (43 MiB), far below RAM
HANG_S = 30  # one load of these files takes well under a second


def _settings(n: int):
    # AVALIPS_FUZZ_SCALE=k runs k times the examples, randomized: a longer campaign by hand
    scale = int(os.environ.get("AVALIPS_FUZZ_SCALE", "0"))
    return settings(
        max_examples=n * max(scale, 1),
        derandomize=not scale,
        database=None,
        deadline=timedelta(seconds=HANG_S),
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
    )


# Values that have broken parsers: sizes past 2^31 and 2^63, negatives, NaN, wrong types,
# paths out of the folder, special files, empty and nested containers.
VALUES = st.one_of(
    st.sampled_from(
        [
            0,
            -1,
            1,
            3,
            4,
            5,
            6,
            255,
            5121,
            5123,
            5125,
            5126,
            2**31,
            2**32 + 3,
            2**63,
            2**64,
            300_000_000,
            10**12,
            1.5,
            -0.0,
            float("nan"),
            float("inf"),
            -1e308,
            "",
            "VEC3",
            "SCALAR",
            "MAT4",
            "../secret.bin",
            "/dev/zero",
            "data:,",
            "data:;base64,AAAA",
            None,
            True,
            False,
            [],
            {},
            [0, 0, 0],
            [1e308] * 16,
            [0] * 4,
            {"count": 2**31},
            {"bufferView": 0},
            [[[[[]]]]],
        ]
    ),  # fmt: skip
    st.integers(-(2**40), 2**40),
)


@st.composite
def json_mutations(draw):
    """A list of (where, operation, value): ``where`` picks one of the document's values (of
    every depth alike, so most land deep inside accessors and meshes); the operation sets,
    deletes or duplicates it."""
    out = []
    for _ in range(draw(st.integers(1, 4))):
        where = draw(st.integers(0, 2**24))
        out.append((where, draw(st.sampled_from(["set", "set", "delete", "copy"])), draw(VALUES)))
    return out


def _paths(node, prefix=()) -> list[tuple]:
    out = [prefix]
    items = (
        node.items()
        if isinstance(node, dict)
        else enumerate(node)
        if isinstance(node, list)
        else ()
    )
    for k, v in items:
        out += _paths(v, (*prefix, k))
    return out


def _mutate(doc, mutations) -> None:
    for where, op, value in mutations:
        paths = _paths(doc)[1:]
        if not paths:
            return
        *route, key = paths[where % len(paths)]
        parent = doc
        for k in route:
            parent = parent[k]
        node = parent[key]
        if op == "set":
            parent[key] = copy.deepcopy(value)
        elif op == "delete":
            del parent[key]
        elif isinstance(parent, list):
            parent.append(copy.deepcopy(node))  # a copy: counts and references shift
        else:
            parent[key] = [copy.deepcopy(node)] * 2


byte_edits = st.lists(st.tuples(st.integers(0, 2**32), st.integers(0, 255)), min_size=0, max_size=8)


def _split(path: Path) -> tuple[dict, bytes]:
    data = path.read_bytes()
    n = struct.unpack_from("<I", data, 12)[0]
    doc = json.loads(data[20 : 20 + n])
    return doc, data[20 + n + 8 :]


def _glb(doc: dict, blob: bytes) -> bytes:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    out = struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(text) + 8 + len(blob))
    return (
        out
        + struct.pack("<II", len(text), 0x4E4F534A)
        + text
        + struct.pack("<II", len(blob), 0x004E4942)
        + blob
    )


def _edit(data: bytes, edits) -> bytes:
    if not edits or not data:
        return data
    buf = bytearray(data)
    for where, value in edits:
        buf[where % len(buf)] = value
    return bytes(buf)


class _Hang(Exception):
    pass


def _alarm(signum, frame):
    raise _Hang(f"one avatar load ran past {HANG_S} s")


def _load_bounded(path: Path, monkeypatch) -> None:
    """Load ``path``: an Avatar or one AvalipsError line, within the budget and in time."""
    monkeypatch.setattr(safety, "MEMORY_BUDGET", BUDGET)
    previous = signal.signal(signal.SIGALRM, _alarm)
    signal.setitimer(signal.ITIMER_REAL, HANG_S)
    tracemalloc.start()
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", RuntimeWarning)  # overflow noise counts as a fault
            load_avatar(path)
    except AvalipsError as exc:
        assert "\n" not in str(exc) and str(exc).strip(), repr(exc)
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
    assert peak <= BUDGET, f"{path.name}: {peak / 2**20:.0f} MiB traced, budget {BUDGET >> 20}"


@pytest.fixture(scope="module")
def real_glbs(assets_dir):
    return {
        "default": _split(default_avatar_path()),
        "brunette": _split(assets_dir / "talkinghead" / "brunette-t.glb"),
    }


@_settings(15)
@given(mutations=json_mutations(), edits=byte_edits, cut=st.integers(0, 64))
def test_mutated_talkinghead_glb(real_glbs, tmp_path, monkeypatch, mutations, edits, cut):
    doc, blob = copy.deepcopy(real_glbs["brunette"][0]), real_glbs["brunette"][1]
    _mutate(doc, mutations)
    data = _edit(_glb(doc, blob), edits)
    path = tmp_path / "m.glb"
    path.write_bytes(data[: len(data) - cut] if cut > 60 else data)  # now and then truncated
    _load_bounded(path, monkeypatch)


@_settings(4)
@given(mutations=json_mutations(), edits=byte_edits)
def test_mutated_default_glb(real_glbs, tmp_path, monkeypatch, mutations, edits):
    doc, blob = copy.deepcopy(real_glbs["default"][0]), real_glbs["default"][1]
    _mutate(doc, mutations)
    path = tmp_path / "m.glb"
    path.write_bytes(_edit(_glb(doc, blob), edits))
    _load_bounded(path, monkeypatch)


def _gltf_pair(folder: Path) -> dict:
    """A small annotated head as a .gltf with an external buffer and a data: URI."""
    from avalips.avatar import Mesh, write_glb

    rng = np.random.default_rng(0)
    pos = rng.normal(size=(40, 3)).astype(np.float32)
    jaw = np.zeros_like(pos)
    jaw[:5] = 0.01
    mesh = Mesh("head", pos, rng.integers(0, 40, (30, 3)).astype(np.int32),
                targets={"jawOpen": jaw, "viseme_aa": jaw * 2})  # fmt: skip
    write_glb(folder / "src.glb", [mesh], landmarks={"landmarks": list(range(40)) + [0] * 28,
                                                     "rigid": [0, 16], "mesh": "head"})  # fmt: skip
    doc, blob = _split(folder / "src.glb")
    import base64

    (folder / "part.bin").write_bytes(blob)
    doc["buffers"] = [
        {"byteLength": len(blob), "uri": "part.bin"},
        {"byteLength": len(blob), "uri": "data:application/octet-stream;base64,"
         + base64.b64encode(blob).decode()},
    ]  # fmt: skip
    doc["bufferViews"][0]["buffer"] = 1
    return doc


@_settings(40)
@given(mutations=json_mutations(), bin_edits=byte_edits)
def test_mutated_gltf_with_external_buffer(tmp_path, monkeypatch, mutations, bin_edits):
    doc = _gltf_pair(tmp_path)
    _, blob = _split(tmp_path / "src.glb")
    (tmp_path / "part.bin").write_bytes(_edit(blob, bin_edits))
    (tmp_path.parent / "secret.bin").write_bytes(blob)
    _mutate(doc, mutations)
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    _load_bounded(tmp_path / "a.gltf", monkeypatch)


_NEUTRAL = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nf 1/1 2 3\nf 3 4 1\n# quad\n"
_SHAPE = "v 0 0 0\nv 1 0 0\nv 1 0.5 0\nv 0 0.5 0\n"
OBJ_TOKENS = st.sampled_from(
    ["v", "f", "vt", "nan", "inf", "-1", "0", "5", "1e999", "99999999999999999999", "1/2/3",
     "//", "#", "\n", " ", "\t", "\0", "x", "-99999999999999999999"]
)  # fmt: skip


@_settings(30)
@given(
    which=st.sampled_from(["neutral.obj", "jawOpen.obj"]),
    at=st.integers(0, 2**16),
    insert=st.lists(OBJ_TOKENS, min_size=1, max_size=6),
    drop=st.integers(0, 8),
)
def test_mutated_obj_folder(tmp_path, monkeypatch, which, at, insert, drop):
    texts = {"neutral.obj": _NEUTRAL, "jawOpen.obj": _SHAPE}
    text = texts[which]
    at %= len(text) + 1
    texts[which] = text[:at] + " ".join(insert) + text[at + drop :]
    for name, body in texts.items():
        (tmp_path / name).write_text(body)
    _load_bounded(tmp_path, monkeypatch)


def test_the_unmutated_inputs_load(real_glbs, tmp_path, monkeypatch):
    """The fuzzers start from files that load: their refusals come from the mutations."""
    for name, (doc, blob) in real_glbs.items():
        (tmp_path / f"{name}.glb").write_bytes(_glb(doc, blob))
        _load_bounded(tmp_path / f"{name}.glb", monkeypatch)
        assert load_avatar(tmp_path / f"{name}.glb").meshes
    gltf = tmp_path / "g"
    gltf.mkdir()
    (gltf / "a.gltf").write_text(json.dumps(_gltf_pair(gltf)))
    assert load_avatar(gltf / "a.gltf").meshes[0].n_vertices == 40
    obj = tmp_path / "obj"
    obj.mkdir()
    (obj / "neutral.obj").write_text(_NEUTRAL)
    (obj / "jawOpen.obj").write_text(_SHAPE)
    assert "jawOpen" in load_avatar(obj).meshes[0].targets
