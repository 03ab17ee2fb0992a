"""The glTF reader's validation (malformed files fail with the file and the fault) and the
writer's round trip."""

from __future__ import annotations

import base64
import json
import struct
from pathlib import Path

import numpy as np
import pytest

from avalips.avatar import Mesh, load_avatar, read_gltf, write_glb
from avalips.core.errors import AvalipsError

POS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float32)
IDX = np.array([0, 1, 2, 2, 3, 0], np.uint16)
JAW = np.array([[0, 0, 0], [0, 0, 0], [0, -0.5, 0], [0, -0.5, 0]], np.float32)


def _tiny(pos=POS, idx=IDX, target=JAW):
    """A hand-made glTF: one quad, one dense float morph target 'jawOpen'."""
    blob = pos.tobytes() + target.tobytes() + idx.tobytes()
    doc = {
        "asset": {"version": "2.0"},
        "scene": 0,
        "scenes": [{"nodes": [0]}],
        "nodes": [{"mesh": 0, "translation": [0, 0, 2]}],
        "meshes": [{"name": "m", "extras": {"targetNames": ["jawOpen"]}, "primitives": [{
            "attributes": {"POSITION": 0}, "indices": 2, "targets": [{"POSITION": 1}]}]}],
        "accessors": [
            {"bufferView": 0, "componentType": 5126, "count": len(pos), "type": "VEC3"},
            {"bufferView": 1, "componentType": 5126, "count": len(target), "type": "VEC3"},
            {"bufferView": 2, "componentType": 5123, "count": len(idx), "type": "SCALAR"},
        ],
        "bufferViews": [
            {"buffer": 0, "byteOffset": 0, "byteLength": pos.nbytes},
            {"buffer": 0, "byteOffset": pos.nbytes, "byteLength": target.nbytes},
            {"buffer": 0, "byteOffset": pos.nbytes + target.nbytes, "byteLength": idx.nbytes},
        ],
        "buffers": [{"byteLength": len(blob)}],
    }  # fmt: skip
    return doc, blob


def _glb(path: Path, doc: dict, blob: bytes) -> Path:
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    blob += b"\0" * (-len(blob) % 4)
    total = 12 + 8 + len(text) + 8 + len(blob)
    data = struct.pack("<III", 0x46546C67, 2, total)
    data += struct.pack("<II", len(text), 0x4E4F534A) + text
    data += struct.pack("<II", len(blob), 0x004E4942) + blob
    path.write_bytes(data)
    return path


def test_the_glb_codec_matches_a_hand_made_container_and_refuses_a_broken_one(tmp_path):
    from avalips.avatar.gltf import glb_bytes, read_glb

    doc, blob = _tiny()
    data = glb_bytes(doc, blob)
    text = json.dumps(doc, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 4)  # 633 bytes of JSON: 3 spaces; the 108-byte BIN needs none
    assert data == (
        struct.pack("<III", 0x46546C67, 2, 12 + 8 + len(text) + 8 + len(blob))
        + struct.pack("<II", len(text), 0x4E4F534A) + text
        + struct.pack("<II", len(blob), 0x004E4942) + blob
    )  # fmt: skip
    (tmp_path / "ours.glb").write_bytes(data)
    assert read_glb(tmp_path / "ours.glb") == (doc, blob)
    assert read_glb(_glb(tmp_path / "hand.glb", doc, blob)) == (doc, blob)
    (tmp_path / "cut.glb").write_bytes(data[:-8])
    with pytest.raises(AvalipsError, match=r"cut\.glb: GLB declares \d+ bytes"):
        read_glb(tmp_path / "cut.glb")
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    with pytest.raises(AvalipsError, match=r"a\.gltf: not a binary glTF"):
        read_glb(tmp_path / "a.gltf")


def test_tiny_reads_with_node_transform(tmp_path):
    doc, blob = _tiny()
    content = read_gltf(_glb(tmp_path / "t.glb", doc, blob))
    (mesh,) = content.meshes
    np.testing.assert_array_equal(mesh.positions, POS + [0, 0, 2])  # translation applied
    np.testing.assert_array_equal(mesh.targets["jawOpen"], JAW)  # deltas are not translated
    np.testing.assert_array_equal(mesh.faces, IDX.reshape(-1, 3))


def test_gltf_with_data_uri_and_external_buffer(tmp_path):
    doc, blob = _tiny()
    doc["buffers"][0]["uri"] = (
        "data:application/octet-stream;base64," + base64.b64encode(blob).decode()
    )
    (tmp_path / "a.gltf").write_text(json.dumps(doc))
    assert read_gltf(tmp_path / "a.gltf").meshes[0].n_vertices == 4
    doc["buffers"][0]["uri"] = "a.bin"
    (tmp_path / "b.gltf").write_text(json.dumps(doc))
    with pytest.raises(AvalipsError, match=r"b\.gltf: buffers\[0\] file 'a\.bin': cannot read"):
        read_gltf(tmp_path / "b.gltf")
    (tmp_path / "a.bin").write_bytes(blob)
    assert read_gltf(tmp_path / "b.gltf").meshes[0].n_vertices == 4


def _broken(tmp_path, mutate, pos=POS, idx=IDX, target=JAW):
    doc, blob = _tiny(pos, idx, target)
    mutate(doc)
    return _glb(tmp_path / "bad.glb", doc, blob)


@pytest.mark.parametrize(
    "mutate, fault",
    [
        (lambda d: d["accessors"][0].update(count=40), r"accessors\[0\].*past the end"),
        (lambda d: d["accessors"][0].update(byteOffset=8), r"accessors\[0\].*past the end"),
        (lambda d: d["bufferViews"][2].update(byteLength=4000), r"bufferViews\[2\].*past the end"),
        (lambda d: d["buffers"][0].update(byteLength=10**6), r"declares 1000000 bytes but holds"),
        (lambda d: d["bufferViews"][0].update(buffer=3), r"refers to buffers\[3\]"),
        (lambda d: d["accessors"][0].update(bufferView=9), r"refers to bufferViews\[9\]"),
        (lambda d: d["meshes"][0]["primitives"][0].update(indices=7), r"refers to accessors\[7\]"),
        (lambda d: d["accessors"][0].update(componentType=5130), r"invalid componentType 5130"),
        (lambda d: d["accessors"][0].update(type="VEC2"), r"has type 'VEC2', expected VEC3"),
        (lambda d: d["accessors"][2].update(componentType=5122), r"must be unsigned integers"),
        (lambda d: d["accessors"][2].update(normalized=True), r"must hold plain integers"),
        (lambda d: d["accessors"][1].update(count=3), r"morph target 'jawOpen' has 3 vertices"),
        (lambda d: d["meshes"][0]["extras"].update(targetNames=["a", "b"]), r"targetNames lists"),
        (lambda d: d["asset"].update(version="1.0"), r"glTF version '1.0'"),
        (lambda d: d.update(extensionsRequired=["KHR_draco_mesh_compression"]), r"unsupported"),
        (lambda d: d["bufferViews"][0].update(byteStride=2), r"invalid byteStride"),
        # the fuzzer's finds, each once a raw traceback
        (lambda d: d["meshes"][0].update(primitives=[[0]]), r"primitives\[0\] is not an object"),
        (lambda d: d["nodes"][0].update(translation=[0, 0]), r"translation must be 3 finite"),
        (lambda d: d["nodes"][0].update(scale=[0, 0, 0]), None),  # singular: loads
        (lambda d: d["nodes"][0].update(scale=[1e300] * 3), r"POSITION \(in world space\)"),
        (lambda d: d.update(extras=[1]), None),
    ],
)
def test_malformed_gltf_names_file_and_fault(tmp_path, mutate, fault):
    path = _broken(tmp_path, mutate)
    if fault is None:  # odd but loadable
        assert read_gltf(path).meshes
        return
    with pytest.raises(AvalipsError, match=r"bad\.glb: .*" + fault):
        load_avatar(path)


def test_nan_vertex_and_bad_index(tmp_path):
    pos = POS.copy()
    pos[2, 1] = np.nan
    with pytest.raises(AvalipsError, match=r"bad\.glb: .*POSITION has a NaN or infinite value"):
        read_gltf(_broken(tmp_path, lambda d: None, pos=pos))
    jaw = JAW.copy()
    jaw[1, 0] = np.inf
    with pytest.raises(AvalipsError, match=r"morph target 'jawOpen' has a NaN or infinite"):
        read_gltf(_broken(tmp_path, lambda d: None, target=jaw))
    idx = np.array([0, 1, 2, 2, 3, 9], np.uint16)
    with pytest.raises(AvalipsError, match=r"bad\.glb: .*index 9 out of range \(4 vertices\)"):
        read_gltf(_broken(tmp_path, lambda d: None, idx=idx))


def test_truncated_and_missing_bin(tmp_path):
    doc, blob = _tiny()
    path = _glb(tmp_path / "bad.glb", doc, blob)
    path.write_bytes(path.read_bytes()[:-10])
    with pytest.raises(AvalipsError, match=r"bad\.glb: GLB declares \d+ bytes but the file has"):
        read_gltf(path)
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    path.write_bytes(struct.pack("<IIIII", 0x46546C67, 2, 20 + len(text), len(text), 0x4E4F534A)
                     + text)  # fmt: skip
    with pytest.raises(AvalipsError, match=r"buffers\[0\] has no uri and there is no GLB binary"):
        read_gltf(path)
    (tmp_path / "junk.glb").write_bytes(b"hello")
    with pytest.raises(AvalipsError, match=r"junk\.glb: not a glTF file"):
        read_gltf(tmp_path / "junk.glb")


def test_sparse_index_out_of_range(tmp_path):
    def mutate(d):
        d["accessors"][1] = {"componentType": 5126, "count": 4, "type": "VEC3",
                             "sparse": {"count": 1, "indices": {"bufferView": 1, "byteOffset": 30,
                                                                "componentType": 5123},
                                        "values": {"bufferView": 1}}}  # fmt: skip

    # The upper half of JAW's float -0.5 (0xBF000000), read as uint16, is 48896.
    with pytest.raises(AvalipsError, match=r"bad\.glb: .*sparse index 48896 >= count 4"):
        read_gltf(_broken(tmp_path, mutate))


def test_writer_round_trip_quantised_sparse(tmp_path):
    rng = np.random.default_rng(0)
    v = 300
    pos = rng.normal(size=(v, 3)).astype(np.float32) * 0.1
    big = np.zeros((v, 3), np.float32)
    big[:10] = rng.normal(size=(10, 3)) * 0.01
    meshes = [
        Mesh("head", pos, rng.integers(0, v, (100, 3)).astype(np.int32),
             targets={"jawOpen": big, "viseme_sil": np.zeros((v, 3), np.float32)}),
        Mesh("teeth", pos[:20], np.array([[0, 1, 2]], np.int32), color=(1, 1, 1, 1),
             targets={"jawOpen": big[:20] * 2}),
    ]  # fmt: skip
    marks = list(range(68))
    path = tmp_path / "w.glb"
    write_glb(path, meshes, landmarks={"landmarks": marks, "rigid": [0, 16], "mesh": "head"})
    avatar = load_avatar(path)
    assert [m.name for m in avatar.meshes] == ["head", "teeth"]
    head, teeth = avatar.meshes
    np.testing.assert_array_equal(head.positions, pos)
    assert np.abs(head.targets["jawOpen"] - big).max() <= 0.5 / 32767 + 1e-9
    assert not head.targets["viseme_sil"].any()
    assert "viseme_sil" in teeth.targets  # every mesh carries every name
    np.testing.assert_array_equal(avatar.landmark_indices, marks)
    assert avatar.rigid_landmarks == (0, 16)
    assert teeth.color == (1.0, 1.0, 1.0, 1.0)
    doc = json.loads(
        path.read_bytes()[20 : 20 + struct.unpack_from("<I", path.read_bytes(), 12)[0]]
    )
    assert doc["extensionsRequired"] == ["KHR_mesh_quantization"]
    jaw = doc["accessors"][doc["meshes"][0]["primitives"][0]["targets"][0]["POSITION"]]
    assert jaw["sparse"]["count"] == 10 and jaw["normalized"] and jaw["componentType"] == 5122


# ---- hostile files (issue 16): the sandbox and the memory budget ------------------------


def _crafted(folder: Path, uri: str) -> Path:
    """A .gltf whose one buffer is the file ``uri`` names (the tiny quad's bytes there)."""
    doc, _ = _tiny()
    doc["buffers"][0]["uri"] = uri
    folder.mkdir(exist_ok=True)
    (folder / "crafted.gltf").write_text(json.dumps(doc))
    return folder / "crafted.gltf"


def _message(path: Path) -> str:
    with pytest.raises(AvalipsError) as err:
        load_avatar(path)
    return str(err.value)


@pytest.mark.parametrize("how", ["absolute", "dotdot", "encoded", "link", "file-scheme"])
def test_uris_resolve_only_inside_the_avatars_folder(tmp_path, how):
    _, blob = _tiny()
    secret = tmp_path / "secret.bin"
    secret.write_bytes(blob)  # a valid buffer: the old loader read it as the mesh
    folder = tmp_path / "avatar"
    folder.mkdir()
    uri = {
        "absolute": str(secret),
        "dotdot": "../secret.bin",
        "encoded": "%2E%2E/secret.bin",
        "link": "inside.bin",
        "file-scheme": "file://" + str(secret),
    }[how]
    if how == "link":
        (folder / "inside.bin").symlink_to(secret)
    path = _crafted(folder, uri)
    message = _message(path)
    assert "inside the avatar's folder" in message or "out of the avatar's folder" in message
    # nothing about the outside file: the same words whether it is there or not
    secret.unlink()
    assert _message(path) == message
    assert str(len(blob)) not in message
    # the same buffer inside the folder loads: the refusal is about where, not what
    (folder / "ok.bin").write_bytes(blob)
    assert load_avatar(_crafted(folder, "ok.bin")).meshes[0].n_vertices == 4


def test_crafted_gltf_exports_no_byte_of_an_outside_file(tmp_path):
    from avalips.cli import main

    marker = b"SECRET-avalips-issue16-" * 8
    secret = tmp_path / "secret.txt"
    pos = np.frombuffer(marker[: POS.nbytes].ljust(POS.nbytes, b"\0"), np.float32).reshape(4, 3)
    _, blob = _tiny(pos=np.nan_to_num(pos))
    secret.write_bytes(blob + marker)
    folder = tmp_path / "avatar"
    path = _crafted(folder, str(secret))
    out = tmp_path / "out"
    out.mkdir()
    wav = tmp_path / "speech.wav"
    import soundfile

    soundfile.write(wav, np.zeros(2500, np.float32), 25000)
    code = main(["animate", str(wav), "--avatar", str(path), "-o", str(out / "x.glb"),
                 "--no-progress"])  # fmt: skip
    assert code == 1
    for f in out.iterdir():
        assert marker[:16] not in f.read_bytes()
    assert list(out.iterdir()) == []


@pytest.mark.parametrize("kind", ["fifo", "folder"])
def test_special_files_are_not_read(tmp_path, kind):
    import os

    folder = tmp_path / "avatar"
    folder.mkdir()
    if kind == "fifo":
        os.mkfifo(folder / "buf.bin")  # opening it for reading would wait for ever
    else:
        (folder / "buf.bin").mkdir()
    with pytest.raises(AvalipsError, match=r"buffers\[0\] file 'buf\.bin'.*not a regular file"):
        load_avatar(_crafted(folder, "buf.bin"))


def test_a_link_loop_is_refused_in_one_line(tmp_path):
    folder = tmp_path / "a"
    folder.mkdir()
    (folder / "x.bin").symlink_to(folder / "y.bin")
    (folder / "y.bin").symlink_to(folder / "x.bin")
    with pytest.raises(AvalipsError, match=r"buffers\[0\].*'x\.bin'"):
        load_avatar(_crafted(folder, "x.bin"))


def test_dev_zero_is_refused(tmp_path):
    with pytest.raises(AvalipsError, match="not a file inside the avatar's folder"):
        load_avatar(_crafted(tmp_path / "a", "/dev/zero"))
    (tmp_path / "a" / "zero.bin").symlink_to("/dev/zero")
    with pytest.raises(AvalipsError, match="leads out of the avatar's folder"):
        load_avatar(_crafted(tmp_path / "a", "zero.bin"))


def _bombs(folder: Path) -> dict[str, Path]:
    """Avatars declaring far more than they hold; each a small file."""
    out = {}
    doc, blob = _tiny()
    doc["accessors"][1] = {"componentType": 5126, "count": 300_000_000, "type": "VEC3"}
    doc["accessors"][0] = {"componentType": 5126, "count": 300_000_000, "type": "VEC3"}
    out["count-300M"] = _glb(folder / "count.glb", doc, blob)
    doc, blob = _tiny()
    doc["accessors"][0] = {"componentType": 5126, "count": 2**31, "type": "VEC3"}
    out["count-2^31"] = _glb(folder / "count31.glb", doc, blob)
    doc, blob = _tiny()
    doc["accessors"][0] = {
        "componentType": 5126, "count": 250_000_000, "type": "VEC3",
        "sparse": {"count": 1, "indices": {"bufferView": 2, "componentType": 5123},
                   "values": {"bufferView": 0}},
    }  # fmt: skip
    out["sparse"] = _glb(folder / "sparse.glb", doc, blob)
    depth = 100_000
    text = '{"asset": {"version": "2.0"}, "extras": ' + "[" * depth + "]" * depth + "}"
    (folder / "deep.gltf").write_text(text)
    out["deep-json"] = folder / "deep.gltf"
    return out


def test_a_deep_node_chain_loads_without_recursion(tmp_path):
    doc, blob = _tiny()
    depth = 20_000  # Python's recursion limit is 1000
    doc["nodes"] = [{"children": [i + 1], "translation": [0, 0, 0.5]} for i in range(depth)]
    doc["nodes"].append({"mesh": 0})
    doc["scenes"] = [{"nodes": [0]}]
    (mesh,) = read_gltf(_glb(tmp_path / "deep.glb", doc, blob)).meshes
    np.testing.assert_allclose(mesh.positions, POS + [0, 0, depth * 0.5])
    doc["nodes"][-1]["children"] = [0]  # a cycle
    with pytest.raises(AvalipsError, match="not a tree|a cycle"):
        read_gltf(_glb(tmp_path / "cycle.glb", doc, blob))


# The child's own peak: /proc's VmHWM (this program's memory since exec). getrusage's
# ru_maxrss would not do: Linux carries the pre-exec peak over, and subprocess execs from a
# vfork of pytest, whose own peak (1.3 GB late in the suite) it then reports.
_PEAK = """
import re, resource, sys
from avalips.cli import main
code = main(sys.argv[1:])
try:
    kb = int(re.search(r"VmHWM:\\s+(\\d+)", open("/proc/self/status").read()).group(1))
except OSError:
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
print(kb // 1024, code)
"""


def test_bomb_avatars_fail_in_one_line_in_bounded_memory(tmp_path):
    import subprocess
    import sys

    for name, path in _bombs(tmp_path).items():
        runs = [["avatar", "inspect", str(path), "-o", str(tmp_path / "grid.png")]]
        if name == "count-300M":  # the second victim: animate --avatar
            out = str(tmp_path / "grid.png")
            fast = ["--format", "json", "--model", "tiny-random", "--no-progress"]
            runs.append(["animate", "--avatar", str(path), "-o", out, *fast])
        for argv in runs:
            run = subprocess.run(
                [sys.executable, "-c", _PEAK, *argv], capture_output=True, text=True, timeout=120
            )
            peak_mb, code = map(int, run.stdout.split()[-2:])
            lines = run.stderr.strip().splitlines()
            assert code == 1, (name, run.stderr[-2000:])
            assert len(lines) == 1 and lines[0].startswith(f"avalips {argv[0]}: error: "), lines
            assert str(path) in lines[0]
            assert peak_mb < 200, (name, peak_mb)
            assert not (tmp_path / "grid.png").exists()


def test_texture_dimensions_and_data_uris_are_bounded(tmp_path, monkeypatch):
    import zlib

    from avalips.avatar import safety

    def png(w, h):  # a header that declares the size; the pixels are not needed to refuse
        ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
        chunk = b"IHDR" + ihdr
        crc = struct.pack(">I", zlib.crc32(chunk))
        return b"\x89PNG\r\n\x1a\n" + struct.pack(">I", len(ihdr)) + chunk + crc

    def textured(image: bytes):
        doc, blob = _tiny()
        doc["bufferViews"].append({"buffer": 0, "byteOffset": len(blob), "byteLength": len(image)})
        doc["buffers"][0]["byteLength"] = len(blob) + len(image)
        doc["images"] = [{"bufferView": 3, "mimeType": "image/png"}]
        doc["textures"] = [{"source": 0}]
        doc["materials"] = [{"pbrMetallicRoughness": {"baseColorTexture": {"index": 0}}}]
        doc["meshes"][0]["primitives"][0]["material"] = 0
        return _glb(tmp_path / "tex.glb", doc, blob + image)

    assert read_gltf(textured(png(64, 32))).meshes[0].texture[:4] == b"\x89PNG"
    with pytest.raises(AvalipsError, match=r"images\[0\] is 100000 x 100000 pixels"):
        read_gltf(textured(png(100_000, 100_000)))  # a decompression bomb for the renderer
    doc, blob = _tiny()
    doc["buffers"][0]["uri"] = (
        "data:application/octet-stream;base64," + base64.b64encode(blob * 2000).decode()
    )
    doc["buffers"][0]["byteLength"] = len(blob)
    (tmp_path / "big.gltf").write_text(json.dumps(doc))
    assert read_gltf(tmp_path / "big.gltf").meshes
    monkeypatch.setattr(safety, "MEMORY_BUDGET", 500_000)  # text, parse, 240 kB decoded: ~1.2 MB
    with pytest.raises(AvalipsError, match=r"big\.gltf: .*over the avatar memory budget"):
        read_gltf(tmp_path / "big.gltf")
