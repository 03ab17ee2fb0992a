"""glTF 2.0 (.glb / .gltf) morph-target meshes in and out, with numpy only.

The reader validates on the way in, as a sandbox (:mod:`avalips.avatar.safety`): every
field it uses is checked for its JSON type; every accessor, buffer view and buffer against
what the file declares and what it holds before a byte is read (never outside a declared
buffer), and every declared size against the avatar memory budget before anything is
allocated for it; external buffers and images are read only from regular files inside the
avatar's folder. Any fault raises AvalipsError naming the file and the object. Node
transforms are applied (for skinned meshes the rest pose of the joints, as the spec asks).
Supports interleaved views, sparse accessors, normalized integers (KHR_mesh_quantization),
data: URIs and external buffers. The writer emits what the default avatar needs: float
positions, sparse int16 morph deltas (KHR_mesh_quantization), per-mesh materials, extras.

The GLB container (12-byte header, JSON chunk, BIN chunk, 4-byte padding) is read by
:func:`split_glb` and written by :func:`glb_bytes`, here only: the animated export
(:mod:`avalips.runtime.export`) reads an avatar's file with :func:`read_glb` and writes it
back with :func:`glb_bytes`.
"""

from __future__ import annotations

import base64
import hashlib
import json
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avalips.avatar import safety
from avalips.avatar.core import Mesh
from avalips.core.errors import AvalipsError, write_atomic

_COMPONENTS = {
    5120: np.dtype("<i1"),
    5121: np.dtype("<u1"),
    5122: np.dtype("<i2"),
    5123: np.dtype("<u2"),
    5125: np.dtype("<u4"),
    5126: np.dtype("<f4"),
}
_NORM = {5120: 127.0, 5121: 255.0, 5122: 32767.0, 5123: 65535.0}
_NCOMP = {"SCALAR": 1, "VEC2": 2, "VEC3": 3, "VEC4": 4, "MAT4": 16}
GLB_MAGIC, GLB_VERSION = 0x46546C67, 2  # b"glTF", container version 2
_JSON_CHUNK, _BIN_CHUNK = 0x4E4F534A, 0x004E4942  # b"JSON", b"BIN\0"
_SUPPORTED_EXTENSIONS = {"KHR_mesh_quantization", "KHR_materials_unlit"}
_QUANT = 32767.0  # SHORT normalized: decoded = c / 32767
_ARRAYS = (
    "accessors", "bufferViews", "buffers", "images", "materials", "meshes", "nodes", "scenes",
    "skins", "textures",
)  # fmt: skip
_MAX_CHUNKS = 64  # GLB chunks: the spec defines two (JSON, BIN), readers skip others
MAX_PRIMITIVES = 10_000  # mesh primitives decoded from one file (an avatar has tens)
MAX_TARGETS = 1024  # morph targets of one primitive (ARKit's 52 and 15 visemes are 67)
# Python's own objects per decoded primitive and per morph target, beyond their arrays
_PRIMITIVE_BYTES, _TARGET_BYTES = 16384, 4096
_SKIN_BYTES = 1024  # per vertex: the [4, 4, 4] joint matrices gathered, their blend, products
_FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass
class GltfContent:
    """What the reader returns: meshes in world space and the avalips annotation, if any;
    ``sha256`` of the file and the external buffer bytes it read."""

    meshes: list[Mesh]
    landmarks: dict | None = None  # {"landmarks": [68], "rigid": [...], "mesh": name}
    extras: dict = field(default_factory=dict)
    sha256: str = ""


def _is_uint(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and v >= 0


def _short(v) -> str:
    text = repr(v)
    return text if len(text) <= 60 else text[:57] + "..."


def split_glb(raw: memoryview, where: str) -> tuple[memoryview, memoryview | None]:
    """``(JSON chunk, first BIN chunk or None)`` of the GLB container ``raw``, checked: the
    header's magic, version and length, every chunk inside the declared length, at most
    :data:`_MAX_CHUNKS`, the JSON chunk first; AvalipsError naming ``where`` otherwise."""

    def fail(what: str) -> AvalipsError:
        return AvalipsError(f"{where}: {what}")

    if len(raw) < 20:
        raise fail("truncated GLB header")
    magic, version, length = struct.unpack_from("<III", raw, 0)
    if magic != GLB_MAGIC or version != GLB_VERSION:
        raise fail(f"GLB header magic/version {magic:#x}/{version}, want glTF/2")
    if length > len(raw):
        raise fail(f"GLB declares {length} bytes but the file has {len(raw)}")
    pos, chunks = 12, []
    while pos + 8 <= length:
        size, kind = struct.unpack_from("<II", raw, pos)
        if pos + 8 + size > length:
            raise fail(f"GLB chunk at byte {pos} ({size} bytes) runs past the end")
        chunks.append((kind, raw[pos + 8 : pos + 8 + size]))
        pos += 8 + size
        if len(chunks) > _MAX_CHUNKS:  # 8-byte empty chunks: a slow loop, not a model
            raise fail(f"GLB has more than {_MAX_CHUNKS} chunks")
    if not chunks or chunks[0][0] != _JSON_CHUNK:
        raise fail("GLB does not start with a JSON chunk")
    bins = [c for k, c in chunks[1:] if k == _BIN_CHUNK]
    return chunks[0][1], bins[0] if bins else None


def glb_bytes(doc: dict, binary: bytes) -> bytes:
    """The GLB container of ``doc`` (compact JSON) and ``binary``: header, JSON chunk padded
    with spaces and BIN chunk padded with zeros to 4 bytes, as the spec asks."""
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)
    binary = bytes(binary) + b"\0" * (-len(binary) % 4)
    total = 12 + 8 + len(text) + 8 + len(binary)
    return b"".join(
        [
            struct.pack("<III", GLB_MAGIC, GLB_VERSION, total),
            struct.pack("<II", len(text), _JSON_CHUNK),
            text,
            struct.pack("<II", len(binary), _BIN_CHUNK),
            binary,
        ]
    )


def read_glb(path: str | Path, *, budget: safety.Budget | None = None) -> tuple[dict, bytes]:
    """``(JSON document, binary chunk)`` of a .glb file, validated as :func:`read_gltf`
    validates a file before it decodes a mesh (a regular file within the memory budget, the
    container, the JSON, its top-level arrays and extensions); AvalipsError otherwise. For a
    tool that edits the document and writes it back with :func:`glb_bytes`."""
    rd = _Reader(Path(path), budget)
    if not rd.glb:
        raise rd.fail("not a binary glTF (.glb)")
    return rd.doc, bytes(rd.bin) if rd.bin is not None else b""


class _Reader:
    def __init__(self, path: Path, budget: safety.Budget | None = None, digest=None):
        self.path = path
        self.folder = path.absolute().parent
        self.budget = budget or safety.Budget(path)
        self.bin: memoryview | None = None
        self.primitives = 0
        self.skins: dict[int, np.ndarray] = {}  # skin index -> its joint matrices
        raw = safety.read_regular(path, self.budget, str(path))
        self.digest = hashlib.sha256() if digest is None else digest
        self.digest.update(raw)
        self.glb = raw[:4] == b"glTF"
        text = raw
        if self.glb:
            text, self.bin = split_glb(memoryview(raw), str(path))
        text = bytes(text)
        safety.check_json(text, self.budget, str(path))
        try:
            doc = json.loads(text)
        except (ValueError, RecursionError) as exc:  # JSONDecodeError, UnicodeDecodeError
            raise AvalipsError(f"{path}: not a glTF file (JSON: {_short(str(exc))})") from None
        del text
        if not isinstance(doc, dict) or not isinstance(doc.get("asset"), dict):
            raise AvalipsError(f"{path}: not a glTF file (no 'asset')")
        self.doc = doc
        version = doc["asset"].get("version", "")
        if not isinstance(version, str) or not version.startswith("2."):
            raise self.fail(f"glTF version {_short(version)}, only 2.x is supported")
        required = doc.get("extensionsRequired", [])
        if not isinstance(required, list) or not all(isinstance(e, str) for e in required):
            raise self.fail("'extensionsRequired' must be a list of names")
        unsupported = set(required) - _SUPPORTED_EXTENSIONS
        if unsupported:
            raise self.fail(f"requires unsupported extension(s) {sorted(unsupported)[:8]}")
        for kind in _ARRAYS:
            items = doc.get(kind, [])
            if not isinstance(items, list):
                raise self.fail(f"'{kind}' must be an array")
            if len(items) > safety.MAX_ITEMS:
                raise self.fail(f"{len(items)} {kind}, at most {safety.MAX_ITEMS}")
            for i, item in enumerate(items):
                if not isinstance(item, dict):
                    raise self.fail(f"{kind}[{i}] is not an object")
        self._buffers: dict[int, memoryview] = {}

    def fail(self, what: str) -> AvalipsError:
        return AvalipsError(f"{self.path}: {what}")

    def item(self, kind: str, index, what: str) -> dict:
        items = self.doc.get(kind, [])
        if not _is_uint(index) or not index < len(items):
            raise self.fail(
                f"{what} refers to {kind}[{_short(index)}], but the file has {len(items)}"
            )
        return items[index]

    def sub(self, obj: dict, key: str, what: str) -> dict:
        """``obj[key]`` when it is an object, {} when absent; a fault otherwise."""
        value = obj.get(key, {})
        if not isinstance(value, dict):
            raise self.fail(f"{what}.{key} is not an object")
        return value

    def indices(self, obj: dict, key: str, what: str) -> list[int]:
        """``obj[key]`` as a list of indices (whole numbers >= 0), [] when absent."""
        value = obj.get(key, [])
        if not isinstance(value, list) or not all(_is_uint(v) for v in value):
            raise self.fail(f"{what}.{key} must be a list of indices")
        return value

    def numbers(self, value, n: int, what: str) -> np.ndarray:
        """``value`` as ``n`` finite floats (float64)."""
        if (
            not isinstance(value, list)
            or len(value) != n
            or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                for v in value
            )
        ):
            raise self.fail(f"{what} must be {n} finite numbers")
        return np.array(value, dtype=np.float64)

    def names(self, value, what: str) -> list[str] | None:
        if value is None:
            return None
        if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
            raise self.fail(f"{what} targetNames must be a list of names")
        return value

    def buffer(self, index, what: str) -> memoryview:
        if _is_uint(index) and index in self._buffers:
            return self._buffers[index]
        buf = self.item("buffers", index, what)
        declared = buf.get("byteLength")
        if not _is_uint(declared):
            raise self.fail(f"buffers[{index}] has no valid byteLength")
        uri = buf.get("uri")
        if uri is None:
            if index != 0 or self.bin is None:
                raise self.fail(f"buffers[{index}] has no uri and there is no GLB binary chunk")
            data = self.bin
        elif not isinstance(uri, str):
            raise self.fail(f"buffers[{index}] uri is not a string")
        elif uri.startswith("data:"):
            data = self._data_uri(uri, f"buffers[{index}]")
        else:
            file = safety.inside(self.folder, uri, f"{self.path}: buffers[{index}]")
            where = f"{self.path}: buffers[{index}] file {uri[:200]!r}"
            raw = safety.read_regular(file, self.budget, where, size=declared)
            self.digest.update(raw)
            data = memoryview(raw)
        if len(data) < declared:
            raise self.fail(f"buffers[{index}] declares {declared} bytes but holds {len(data)}")
        self._buffers[index] = data[:declared]
        return self._buffers[index]

    def _data_uri(self, uri: str, what: str) -> memoryview:
        head, sep, payload = uri.partition(",")
        if not sep or not head.endswith(";base64"):
            raise self.fail(f"{what} has a malformed data: URI (base64 expected)")
        self.budget.charge(len(payload) * 3 // 4, f"{what} data: URI")
        try:
            return memoryview(base64.b64decode(payload, validate=True))
        except ValueError:  # binascii.Error
            raise self.fail(f"{what} has a malformed data: URI") from None

    def view(self, index, what: str) -> tuple[memoryview, int | None]:
        bv = self.item("bufferViews", index, what)
        offset, length = bv.get("byteOffset", 0), bv.get("byteLength")
        if not _is_uint(length) or not _is_uint(offset):
            raise self.fail(f"bufferViews[{index}] has an invalid byteOffset/byteLength")
        data = self.buffer(bv.get("buffer"), f"bufferViews[{index}]")
        if offset + length > len(data):
            raise self.fail(
                f"bufferViews[{index}] (bytes {offset}..{offset + length}) runs past the end of "
                f"buffers[{bv['buffer']}] ({len(data)} bytes)"
            )
        stride = bv.get("byteStride")
        if stride is not None and (not _is_uint(stride) or not 4 <= stride <= 252):
            raise self.fail(f"bufferViews[{index}] has an invalid byteStride {_short(stride)}")
        return data[offset : offset + length], stride

    def _read(self, view: memoryview, offset, count: int, dtype, ncomp: int, stride, what: str):
        """``[count, ncomp]`` of ``dtype`` from ``view``: a read-only view of the buffer when
        the elements are packed, a copy of the elements when they are interleaved."""
        elem = dtype.itemsize * ncomp
        stride = stride or elem
        if not _is_uint(offset):
            raise self.fail(f"{what} has an invalid byteOffset {_short(offset)}")
        if stride < elem:
            raise self.fail(f"{what}: byteStride {stride} is smaller than an element ({elem})")
        end = offset + stride * (count - 1) + elem
        if end > len(view):
            raise self.fail(
                f"{what} reads bytes {offset}..{end} past the end of its bufferView "
                f"({len(view)} bytes)"
            )
        if stride == elem:
            return np.frombuffer(view, dtype, count * ncomp, offset).reshape(count, ncomp)
        rows = np.ndarray((count, elem), np.uint8, view, offset, (stride, 1))
        return rows.copy().view(dtype).reshape(count, ncomp)

    def accessor(self, index, what: str, types: tuple[str, ...], integer=False) -> np.ndarray:
        """[count, ncomp] float32 (normalized ints decoded), or raw integers if `integer`."""
        acc = self.item("accessors", index, what)
        what = f"accessors[{index}] ({what})"
        ctype, kind, count = acc.get("componentType"), acc.get("type"), acc.get("count")
        if not _is_uint(ctype) or ctype not in _COMPONENTS:
            raise self.fail(f"{what} has an invalid componentType {_short(ctype)}")
        if not isinstance(kind, str) or kind not in types:
            raise self.fail(f"{what} has type {_short(kind)}, expected {' or '.join(types)}")
        if not _is_uint(count) or count < 1:
            raise self.fail(f"{what} has an invalid count {_short(count)}")
        dtype, ncomp = _COMPONENTS[ctype], _NCOMP[kind]
        if kind == "MAT4" and ctype != 5126:
            raise self.fail(f"{what}: MAT4 must be float")
        values = count * ncomp
        # Held: the decoded array and the float64 copy a caller transforms; passing: the
        # raw values (or the zeros of a sparse accessor) and a float64 quotient.
        self.budget.check(values * (dtype.itemsize + 16), what + f" (count {count})")
        self.budget.charge(values * 8, what + f" (count {count})")
        sparse = acc.get("sparse")
        if "bufferView" in acc:
            view, stride = self.view(acc["bufferView"], what)
            out = self._read(view, acc.get("byteOffset", 0), count, dtype, ncomp, stride, what)
            if sparse is not None:
                out = out.copy()
        else:
            out = np.zeros((count, ncomp), dtype)
        if sparse is not None:
            if not isinstance(sparse, dict):
                raise self.fail(f"{what} sparse is not an object")
            n = sparse.get("count")
            if not _is_uint(n) or not 1 <= n <= count:
                raise self.fail(f"{what} has an invalid sparse count {_short(n)}")
            ind, val = self.sub(sparse, "indices", what), self.sub(sparse, "values", what)
            ictype = ind.get("componentType")
            if not _is_uint(ictype) or ictype not in (5121, 5123, 5125):
                raise self.fail(f"{what} sparse indices have componentType {_short(ictype)}")
            iview, _ = self.view(ind.get("bufferView"), what + " sparse indices")
            idx = self._read(
                iview,
                ind.get("byteOffset", 0),
                n,
                _COMPONENTS[ictype],
                1,
                None,
                what + " sparse indices",
            )[:, 0]
            if idx.max() >= count:
                raise self.fail(f"{what} sparse index {int(idx.max())} >= count {count}")
            vview, _ = self.view(val.get("bufferView"), what + " sparse values")
            out[idx] = self._read(
                vview, val.get("byteOffset", 0), n, dtype, ncomp, None, what + " sparse values"
            )
        normalized = acc.get("normalized", False)
        if not isinstance(normalized, bool):
            raise self.fail(f"{what} normalized must be true or false")
        if integer:
            if ctype == 5126 or normalized:
                raise self.fail(f"{what} must hold plain integers, not componentType {ctype}")
            return out
        if normalized:
            if ctype not in _NORM:
                raise self.fail(f"{what} is normalized but its components are {dtype}")
            return np.maximum(out / _NORM[ctype], -1.0).astype(np.float32)
        return out.astype(np.float32)


def _node_matrix(rd: _Reader, node: dict, i: int) -> np.ndarray:
    if "matrix" in node:
        return rd.numbers(node["matrix"], 16, f"nodes[{i}].matrix").reshape(4, 4).T
    t = rd.numbers(node.get("translation", [0, 0, 0]), 3, f"nodes[{i}].translation")
    x, y, z, w = rd.numbers(node.get("rotation", [0, 0, 0, 1]), 4, f"nodes[{i}].rotation")
    s = rd.numbers(node.get("scale", [1, 1, 1]), 3, f"nodes[{i}].scale")
    r = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    m = np.eye(4)
    m[:3, :3] = r * s
    m[:3, 3] = t
    return m


def _world_matrices(rd: _Reader) -> dict[int, np.ndarray]:
    """Every node's world matrix, walking up its parents without recursion (a file may nest
    its nodes as deep as it has nodes)."""
    nodes = rd.doc.get("nodes", [])
    parent: dict[int, int] = {}
    for i, node in enumerate(nodes):
        for c in rd.indices(node, "children", f"nodes[{i}]"):
            rd.item("nodes", c, f"nodes[{i}].children")
            if c in parent or c == i:
                raise rd.fail(f"nodes[{c}] has more than one parent (not a tree)")
            parent[c] = i
    rd.budget.charge(len(nodes) * 512, f"{len(nodes)} nodes")
    world: dict[int, np.ndarray] = {}
    for i in range(len(nodes)):
        chain: list[int] = []
        j: int | None = i
        while j is not None and j not in world:
            chain.append(j)
            if len(chain) > len(nodes):
                raise rd.fail("the node hierarchy has a cycle")
            j = parent.get(j)
        m = world[j] if j is not None else np.eye(4)
        for k in reversed(chain):
            m = m @ _node_matrix(rd, nodes[k], k)
            world[k] = m
    return world


def _scene_nodes(rd: _Reader) -> list[int]:
    """Nodes reached from the default scene (all nodes when the file has no scene), once each."""
    nodes = rd.doc.get("nodes", [])
    scenes = rd.doc.get("scenes")
    if not scenes:
        return list(range(len(nodes)))
    scene = rd.item("scenes", rd.doc.get("scene", 0), "scene")
    out: list[int] = []
    seen: set[int] = set()
    stack = list(rd.indices(scene, "nodes", "scene"))[::-1]
    while stack:
        i = stack.pop()
        if i in seen:
            continue
        node = rd.item("nodes", i, "scene")
        seen.add(i)
        out.append(i)
        stack.extend(rd.indices(node, "children", f"nodes[{i}]")[::-1])
    return out


def _triangles(rd: _Reader, prim: dict, n_vertices: int, what: str) -> np.ndarray | None:
    mode = prim.get("mode", 4)
    if not _is_uint(mode) or mode not in (4, 5, 6):
        return None  # points and lines carry no surface
    if "indices" in prim:
        idx = rd.accessor(prim["indices"], what + " indices", ("SCALAR",), integer=True)
        if idx.dtype.kind != "u":
            raise rd.fail(f"{what}: indices must be unsigned integers, not {idx.dtype}")
        idx = idx[:, 0].astype(np.int64)
    else:
        rd.budget.charge(n_vertices * 8, what + " implicit indices")
        idx = np.arange(n_vertices)
    if idx.size and idx.max() >= n_vertices:
        raise rd.fail(f"{what}: index {int(idx.max())} out of range ({n_vertices} vertices)")
    if mode == 4:
        if idx.size % 3:
            raise rd.fail(f"{what}: {idx.size} triangle indices, not a multiple of 3")
        return idx.reshape(-1, 3).astype(np.int32)
    rd.budget.charge(idx.size * 48, what + " strip/fan triangles")
    k = np.arange(max(idx.size - 2, 0))
    if mode == 5:  # strip: every other triangle flips to keep the winding
        tri = np.stack([idx[k], idx[k + 1 + (k % 2)], idx[k + 2 - (k % 2)]], axis=1)
    else:
        tri = np.stack([np.full_like(k, idx[0]), idx[k + 1], idx[k + 2]], axis=1)
    return tri.astype(np.int32)


def _skin_matrices(rd: _Reader, skin_index, world, prim, n, what) -> np.ndarray:
    """[V, 4, 4] rest-pose skinning matrix per vertex (linear blend of the joints)."""
    jm = rd.skins.get(skin_index) if _is_uint(skin_index) else None
    if jm is None:
        jm = _joint_matrices(rd, skin_index, world, what)
        rd.skins[skin_index] = jm  # one skin serves many primitives: computed once
    attrs = prim["attributes"]
    if "JOINTS_0" not in attrs or "WEIGHTS_0" not in attrs:
        return np.broadcast_to(np.eye(4), (n, 4, 4))
    jv = rd.accessor(attrs["JOINTS_0"], what + " JOINTS_0", ("VEC4",), integer=True)
    jv = jv.astype(np.int64)
    wv = rd.accessor(attrs["WEIGHTS_0"], what + " WEIGHTS_0", ("VEC4",)).astype(np.float64)
    if len(jv) != n or len(wv) != n:
        raise rd.fail(f"{what}: JOINTS_0/WEIGHTS_0 count differs from POSITION ({n})")
    if jv.size and (jv.max() >= len(jm) or jv.min() < 0):
        raise rd.fail(f"{what}: joint index {int(jv.max())} out of range ({len(jm)} joints)")
    if not np.isfinite(wv).all():
        raise rd.fail(f"{what}: WEIGHTS_0 has a NaN or infinite value")
    rd.budget.check(n * _SKIN_BYTES, what + " skinning")
    total = wv.sum(1, keepdims=True)
    wv = np.where(total > 0, wv / np.where(total > 0, total, 1), [[1, 0, 0, 0]])
    return np.einsum("vk,vkij->vij", wv, jm[jv])


def _joint_matrices(rd: _Reader, skin_index, world, what) -> np.ndarray:
    """[J, 4, 4] world @ inverse bind matrix of each joint of a skin ([1] identity if none)."""
    skin = rd.item("skins", skin_index, what)
    joints = rd.indices(skin, "joints", f"skins[{skin_index}]")
    for j in joints:
        rd.item("nodes", j, f"skins[{skin_index}].joints")
    if "inverseBindMatrices" in skin:
        ibm = rd.accessor(skin["inverseBindMatrices"], "inverseBindMatrices", ("MAT4",))
        if len(ibm) < len(joints):
            raise rd.fail(
                f"skins[{skin_index}]: {len(ibm)} inverse bind matrices, {len(joints)} joints"
            )
        if not np.isfinite(ibm).all():
            raise rd.fail(f"skins[{skin_index}]: an inverse bind matrix is NaN or infinite")
        ibm = ibm.astype(np.float64).reshape(-1, 4, 4).transpose(0, 2, 1)
    else:
        ibm = np.broadcast_to(np.eye(4), (len(joints), 4, 4))
    rd.budget.charge(len(joints) * 256, f"skins[{skin_index}] joints")
    if not joints:
        return np.eye(4)[None]
    return np.stack([world[j] @ ibm[k] for k, j in enumerate(joints)])


def _texture_bytes(rd: _Reader, material: dict, what: str) -> bytes | None:
    tex = rd.sub(material, "pbrMetallicRoughness", what).get("baseColorTexture")
    if not isinstance(tex, dict):
        return None
    texture = rd.item("textures", tex.get("index"), "baseColorTexture")
    if "source" not in texture:
        return None
    image = rd.item("images", texture["source"], "texture")
    where = f"images[{texture['source']}]"
    if "bufferView" in image:
        view = rd.view(image["bufferView"], where)[0]
        rd.budget.charge(len(view), where)
        data = bytes(view)
    else:
        uri = image.get("uri", "")
        if not isinstance(uri, str):
            raise rd.fail(f"{where} uri is not a string")
        if uri.startswith("data:"):
            data = bytes(rd._data_uri(uri, where))
        elif not uri:
            return None
        else:
            file = safety.inside(rd.folder, uri, f"{rd.path}: {where}")
            if not file.is_file():
                return None  # a missing texture still leaves a usable mesh
            data = safety.read_regular(file, rd.budget, f"{rd.path}: {where} file {uri[:200]!r}")
    size = safety.image_size(data)
    if size is None:
        return None  # not PNG or JPEG (glTF's image formats): the mesh keeps its colour
    w, h = size
    if not (0 < w <= safety.MAX_IMAGE_SIDE and 0 < h <= safety.MAX_IMAGE_SIDE):
        raise rd.fail(f"{where} is {w} x {h} pixels (at most {safety.MAX_IMAGE_SIDE} a side)")
    rd.budget.charge(4 * w * h, f"{where} ({w} x {h} pixels decoded)")
    return data


def read_gltf(path: str | Path, *, budget: safety.Budget | None = None, digest=None) -> GltfContent:
    """Read the meshes of a .glb/.gltf, in world space, with their morph targets.

    Only meshes with morph targets are kept when the file has any (a body or hair without
    targets does not move with speech); otherwise all meshes. ``budget``: the memory budget
    to charge (default: a fresh one of :data:`safety.MEMORY_BUDGET`); ``digest``: a hashlib
    object to update with the file's bytes and its external buffers' (``sha256`` is its digest).
    """
    rd = _Reader(Path(path), budget, digest)
    # A file's transforms may overflow (scales of 1e300): every result is checked for
    # finite values after the arithmetic, so numpy's warnings would only be noise.
    with np.errstate(all="ignore"):
        return _read_content(rd)


def _read_content(rd: _Reader) -> GltfContent:
    world = _world_matrices(rd)
    meshes: list[Mesh] = []
    annotation, names_seen = None, set()
    for ni in _scene_nodes(rd):
        node = rd.doc["nodes"][ni]
        if "mesh" not in node:
            continue
        mi = node["mesh"]
        gm = rd.item("meshes", mi, f"nodes[{ni}]")
        prims = gm.get("primitives", [])
        if not isinstance(prims, list):
            raise rd.fail(f"meshes[{mi}].primitives must be a list")
        extras = rd.sub(gm, "extras", f"meshes[{mi}]")
        target_names = rd.names(extras.get("targetNames"), f"meshes[{mi}]")
        base_name = next(
            (v for v in (gm.get("name"), node.get("name")) if isinstance(v, str) and v),
            f"mesh{mi}",
        )
        first_index = len(meshes)
        for pi, prim in enumerate(prims):
            what = f"meshes[{mi}] '{base_name[:80]}' primitive {pi}"
            if not isinstance(prim, dict):
                raise rd.fail(f"meshes[{mi}].primitives[{pi}] is not an object")
            rd.primitives += 1
            if rd.primitives > MAX_PRIMITIVES:
                raise rd.fail(f"more than {MAX_PRIMITIVES} mesh primitives in the scene")
            mesh = _read_primitive(rd, prim, what, target_names, world, node, ni)
            if mesh is None:
                continue
            name = base_name if len(prims) == 1 else f"{base_name}.{pi}"
            if name in names_seen:  # a mesh placed by several nodes
                node_name = node.get("name")
                name += f"@{node_name if isinstance(node_name, str) else ni}"
            k = 2
            while name in names_seen:
                name = f"{base_name}@{ni}.{pi}.{k}"
                k += 1
            names_seen.add(name)
            mesh.name = name
            meshes.append(mesh)
        av = extras.get("avalips") or rd.sub(node, "extras", f"nodes[{ni}]").get("avalips")
        if isinstance(av, dict) and annotation is None and len(meshes) > first_index:
            annotation = {
                "landmarks": av.get("landmarks"),
                "rigid": av.get("rigid"),
                "mesh": av.get("landmark_mesh", meshes[first_index].name),
            }
    root_extras = rd.doc.get("extras")
    root_extras = root_extras if isinstance(root_extras, dict) else {}
    root_av = root_extras.get("avalips")
    if annotation is None and isinstance(root_av, dict):
        annotation = {
            "landmarks": root_av.get("landmarks"),
            "rigid": root_av.get("rigid"),
            "mesh": root_av.get("landmark_mesh"),
        }
    if not meshes:
        raise rd.fail("no triangle meshes in the scene")
    if any(m.targets for m in meshes):
        meshes = [m for m in meshes if m.targets]
    return GltfContent(
        meshes=meshes, landmarks=annotation, extras=root_extras, sha256=rd.digest.hexdigest()
    )


def _finite(rd: _Reader, arr: np.ndarray, what: str, label: str) -> None:
    """Refuse values float32 cannot hold: NaN, infinite, or beyond its range."""
    ok = np.isfinite(arr).all(1) & (np.abs(arr) <= _FLOAT32_MAX).all(1)
    if not ok.all():
        bad = int(np.flatnonzero(~ok)[0])
        raise rd.fail(f"{what}: {label} has a NaN or infinite value at vertex {bad}")


def _read_primitive(rd, prim, what, target_names, world, node, ni) -> Mesh | None:
    attrs = prim.get("attributes")
    if not isinstance(attrs, dict) or "POSITION" not in attrs:
        raise rd.fail(f"{what} has no POSITION attribute")
    rd.budget.charge(_PRIMITIVE_BYTES, what)
    pos = rd.accessor(attrs["POSITION"], what + " POSITION", ("VEC3",))
    n = len(pos)
    faces = _triangles(rd, prim, n, what)
    if faces is None:
        return None
    normals = None
    if "NORMAL" in attrs:
        normals = rd.accessor(attrs["NORMAL"], what + " NORMAL", ("VEC3",)).astype(np.float64)
        if len(normals) != n:
            raise rd.fail(f"{what}: NORMAL has {len(normals)} vertices, POSITION {n}")
    uvs = colors = None
    if "TEXCOORD_0" in attrs:
        uvs = rd.accessor(attrs["TEXCOORD_0"], what + " TEXCOORD_0", ("VEC2",)).astype(np.float32)
        if len(uvs) != n:
            raise rd.fail(f"{what}: TEXCOORD_0 has {len(uvs)} vertices, POSITION {n}")
    if "COLOR_0" in attrs:
        c = rd.accessor(attrs["COLOR_0"], what + " COLOR_0", ("VEC3", "VEC4")).astype(np.float32)
        if len(c) != n:
            raise rd.fail(f"{what}: COLOR_0 has {len(c)} vertices, POSITION {n}")
        colors = np.concatenate([c, np.ones((n, 1), np.float32)], 1) if c.shape[1] == 3 else c
    targets_in = prim.get("targets", [])
    if not isinstance(targets_in, list) or not all(isinstance(t, dict) for t in targets_in):
        raise rd.fail(f"{what}: targets must be a list of objects")
    if len(targets_in) > MAX_TARGETS:
        raise rd.fail(f"{what}: {len(targets_in)} morph targets (at most {MAX_TARGETS})")
    names = target_names or rd.names(rd.sub(prim, "extras", what).get("targetNames"), what)
    if names is None:
        names = [f"target_{k}" for k in range(len(targets_in))]
    if len(names) != len(targets_in) or len(set(names)) != len(names):
        raise rd.fail(
            f"{what}: {len(targets_in)} morph targets but targetNames lists "
            f"{len(names)} (or repeats a name)"
        )
    targets = {}
    for name, tg in zip(names, targets_in, strict=True):
        rd.budget.charge(_TARGET_BYTES, what)
        if "POSITION" not in tg:
            rd.budget.charge(n * 12, f"{what} morph target '{name[:80]}'")
            targets[name] = np.zeros((n, 3), np.float32)
            continue
        d = rd.accessor(tg["POSITION"], f"{what} morph target '{name[:80]}'", ("VEC3",))
        if len(d) != n:
            raise rd.fail(f"{what}: morph target '{name[:80]}' has {len(d)} vertices, the base {n}")
        targets[name] = d
    for label, arr in [
        ("POSITION", pos),
        *((f"morph target '{k[:80]}'", v) for k, v in targets.items()),
    ]:
        if not np.isfinite(arr).all():
            bad = int(np.flatnonzero(~np.isfinite(arr).all(1))[0])
            raise rd.fail(f"{what}: {label} has a NaN or infinite value at vertex {bad}")
    # Bring everything to world space: rest-pose skinning, else the node's transform. Each
    # target goes through float64 on its own, so one float64 copy is held at a time.
    pos = pos.astype(np.float64)
    if "skin" in node:
        m = _skin_matrices(rd, node["skin"], world, prim, n, what)
        if not np.isfinite(m).all():
            raise rd.fail(f"{what}: the skin's joint matrices are not finite")
        if np.allclose(m, np.eye(4), atol=1e-6):
            move = None
        else:
            lin = m[:, :3, :3]
            pos = np.einsum("vij,vj->vi", lin, pos) + m[:, :3, 3]
            if normals is not None:
                normals = np.einsum("vij,vj->vi", lin, normals)

            def move(d):
                return np.einsum("vij,vj->vi", lin, d)

        det = np.linalg.det(m[:, :3, :3]).mean()
    else:
        m = world[ni]
        lin = m[:3, :3]
        pos = pos @ lin.T + m[:3, 3]
        det = np.linalg.det(lin)
        if normals is not None:
            # a singular transform (a zero scale) has no normal matrix: recomputed later
            normals = normals @ np.linalg.inv(lin) if abs(det) > 1e-12 else None

        def move(d):
            return d @ lin.T

    _finite(rd, pos, what, "POSITION (in world space)")
    if move is not None:
        for k, d in targets.items():
            d = move(d.astype(np.float64))
            _finite(rd, d, what, f"morph target '{k[:80]}' (in world space)")
            targets[k] = d.astype(np.float32)
    if det < 0:  # a mirroring transform turns the winding around
        faces = faces[:, ::-1].copy()
    if normals is not None:
        length = np.linalg.norm(normals, axis=1, keepdims=True)
        normals = (normals / np.where(length > 0, length, 1)).astype(np.float32)
        if not np.isfinite(normals).all():
            normals = None
    material = {}
    if "material" in prim:
        material = rd.item("materials", prim["material"], what)
    pbr = rd.sub(material, "pbrMetallicRoughness", what + " material")
    factor = pbr.get("baseColorFactor", [1, 1, 1, 1])
    factor = rd.numbers(factor, 4, what + " material baseColorFactor")
    mesh = Mesh(
        name="",
        positions=pos.astype(np.float32),
        faces=faces,
        normals=normals,
        uvs=uvs,
        colors=colors,
        color=tuple(float(x) for x in factor),
        targets=targets,
    )
    mesh.texture = _texture_bytes(rd, material, what + " material")
    return mesh


# ---- writing -------------------------------------------------------------------------


class _Blob:
    def __init__(self):
        self.parts: list[bytes] = []
        self.size = 0
        self.views: list[dict] = []
        self.accessors: list[dict] = []

    def view(self, data: bytes) -> int:
        pad = -self.size % 4
        if pad:
            self.parts.append(b"\0" * pad)
            self.size += pad
        self.views.append({"buffer": 0, "byteOffset": self.size, "byteLength": len(data)})
        self.parts.append(data)
        self.size += len(data)
        return len(self.views) - 1

    def accessor(self, arr: np.ndarray, kind: str, ctype: int, minmax=False, **extra) -> int:
        view = self.view(arr.astype(_COMPONENTS[ctype]).tobytes())
        acc = {"bufferView": view, "componentType": ctype, "count": len(arr), "type": kind, **extra}
        if minmax:
            acc["min"] = [float(x) for x in arr.min(0)]
            acc["max"] = [float(x) for x in arr.max(0)]
        self.accessors.append(acc)
        return len(self.accessors) - 1

    def sparse_target(self, delta: np.ndarray, quantize: bool) -> int:
        n = delta.shape[0]
        q = quantize and np.abs(delta).max(initial=0) <= 1.0
        values = np.round(delta * _QUANT).astype(np.int16) if q else delta.astype(np.float32)
        keep = np.flatnonzero(np.abs(values).max(1) > 0)
        ctype = 5122 if q else 5126
        acc: dict = {"componentType": ctype, "count": n, "type": "VEC3"}
        if q:
            acc["normalized"] = True
        if keep.size == 0:
            acc["min"], acc["max"] = [0, 0, 0], [0, 0, 0]
        else:
            kv = values[keep]
            cast = int if q else float
            acc["min"] = [cast(min(0, x)) for x in kv.min(0)]
            acc["max"] = [cast(max(0, x)) for x in kv.max(0)]
            ictype = 5123 if n <= 65535 else 5125
            acc["sparse"] = {
                "count": int(keep.size),
                "indices": {
                    "bufferView": self.view(keep.astype(_COMPONENTS[ictype]).tobytes()),
                    "componentType": ictype,
                },
                "values": {"bufferView": self.view(kv.tobytes())},
            }
        self.accessors.append(acc)
        return len(self.accessors) - 1


def write_glb(path: str | Path, meshes: list[Mesh], **options) -> None:
    """Write meshes (sharing target names) to a .glb, atomically (:func:`errors.write_atomic`);
    ``options`` are :func:`glb_document`'s."""
    write_atomic(path, glb_bytes(*glb_document(meshes, **options)))


def glb_document(
    meshes: list[Mesh],
    *,
    landmarks: dict | None = None,
    quantize: bool = True,
    generator: str = "avalips",
    extras: dict | None = None,
) -> tuple[dict, bytes]:
    """The glTF document and binary buffer of meshes (sharing target names), for
    :func:`glb_bytes`.

    Morph deltas go as sparse accessors; with `quantize`, as SHORT normalized values
    (KHR_mesh_quantization: steps of 1/32767 avatar units, so for metres 0.03 mm) when they
    fit in [-1, 1]. landmarks: {"landmarks": [68], "rigid": [...], "mesh": name} is stored in
    that mesh's extras as {"avalips": {"landmarks", "rigid", "landmark_mesh"}}.
    """
    blob = _Blob()
    names = list(dict.fromkeys(n for m in meshes for n in m.targets))
    doc_meshes, materials = [], []
    for mesh in meshes:
        attrs = {"POSITION": blob.accessor(mesh.positions, "VEC3", 5126, minmax=True)}
        if mesh.normals is not None:
            attrs["NORMAL"] = blob.accessor(mesh.normals, "VEC3", 5126)
        if mesh.uvs is not None:
            attrs["TEXCOORD_0"] = blob.accessor(mesh.uvs, "VEC2", 5126)
        if mesh.colors is not None:
            c = np.round(np.clip(mesh.colors, 0, 1) * 255)
            attrs["COLOR_0"] = blob.accessor(c, "VEC4", 5121, normalized=True)
        ictype = 5123 if mesh.n_vertices <= 65535 else 5125
        indices = blob.accessor(mesh.faces.reshape(-1, 1), "SCALAR", ictype)
        zero = np.zeros((mesh.n_vertices, 3), np.float32)
        targets = [
            {"POSITION": blob.sparse_target(mesh.targets.get(n, zero), quantize)} for n in names
        ]
        materials.append(
            {
                "name": mesh.name,
                "pbrMetallicRoughness": {
                    "baseColorFactor": [float(x) for x in mesh.color],
                    "metallicFactor": 0.0,
                    "roughnessFactor": 0.6,
                },
            }
        )
        prim = {"attributes": attrs, "indices": indices, "material": len(materials) - 1, "mode": 4}
        if names:
            prim["targets"] = targets
        gm: dict = {"name": mesh.name, "primitives": [prim]}
        if names:
            gm["weights"] = [0.0] * len(names)
            gm["extras"] = {"targetNames": names}
        if landmarks and landmarks.get("mesh") == mesh.name:
            gm.setdefault("extras", {})["avalips"] = {
                "landmarks": [int(i) for i in landmarks["landmarks"]],
                "rigid": [int(i) for i in landmarks.get("rigid", [])],
                "landmark_mesh": mesh.name,
            }
        doc_meshes.append(gm)
    quantized = any(a.get("normalized") and a["componentType"] == 5122 for a in blob.accessors)
    doc = {
        "asset": {"version": "2.0", "generator": generator},
        "scene": 0,
        "scenes": [{"nodes": list(range(len(meshes)))}],
        "nodes": [{"name": m.name, "mesh": i} for i, m in enumerate(meshes)],
        "meshes": doc_meshes,
        "materials": materials,
        "accessors": blob.accessors,
        "bufferViews": blob.views,
        "buffers": [{"byteLength": blob.size}],
    }
    if quantized:
        doc["extensionsUsed"] = doc["extensionsRequired"] = ["KHR_mesh_quantization"]
    if extras:
        doc["extras"] = extras
    return doc, b"".join(blob.parts)
