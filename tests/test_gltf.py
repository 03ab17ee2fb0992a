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
from avalips.errors import AvalipsError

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
    ],
)
def test_malformed_gltf_names_file_and_fault(tmp_path, mutate, fault):
    path = _broken(tmp_path, mutate)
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
