"""Every writer: round trip or schema, the glb loaded back, atomic writes."""

from __future__ import annotations

import csv
import json

import numpy as np
import pytest
import soundfile as sf

from avalips import AvalipsError, export
from avalips.avatar import ARKIT_NAMES, read_gltf, visemes_to_arkit
from avalips.inference import Animation, animate

# The header of a Live Link Face recording (Epic's app), verbatim
LLF_HEADER = (
    "Timecode,BlendShapeCount,EyeBlinkLeft,EyeLookDownLeft,EyeLookInLeft,EyeLookOutLeft,"
    "EyeLookUpLeft,EyeSquintLeft,EyeWideLeft,EyeBlinkRight,EyeLookDownRight,EyeLookInRight,"
    "EyeLookOutRight,EyeLookUpRight,EyeSquintRight,EyeWideRight,JawForward,JawRight,JawLeft,"
    "JawOpen,MouthClose,MouthFunnel,MouthPucker,MouthRight,MouthLeft,MouthSmileLeft,"
    "MouthSmileRight,MouthFrownLeft,MouthFrownRight,MouthDimpleLeft,MouthDimpleRight,"
    "MouthStretchLeft,MouthStretchRight,MouthRollLower,MouthRollUpper,MouthShrugLower,"
    "MouthShrugUpper,MouthPressLeft,MouthPressRight,MouthLowerDownLeft,MouthLowerDownRight,"
    "MouthUpperUpLeft,MouthUpperUpRight,BrowDownLeft,BrowDownRight,BrowInnerUp,BrowOuterUpLeft,"
    "BrowOuterUpRight,CheekPuff,CheekSquintLeft,CheekSquintRight,NoseSneerLeft,NoseSneerRight,"
    "TongueOut,HeadYaw,HeadPitch,HeadRoll,LeftEyeYaw,LeftEyePitch,LeftEyeRoll,RightEyeYaw,"
    "RightEyePitch,RightEyeRoll"
).split(",")
OCULUS = "sil PP FF TH DD kk CH SS nn RR aa E I O U".split()


@pytest.fixture(scope="module")
def anim(speech_dir):
    return animate(speech_dir / "jfk.wav", model="tiny-random", silence_gate_db=None)


def test_json_contract_and_round_trip(tmp_path, anim):
    path = anim.save(tmp_path / "a.json")
    doc = json.loads(path.read_text())
    for key, kind in [
        ("format", str),
        ("version", int),
        ("fps", int),
        ("start_s", float),
        ("lookahead_ms", int),
        ("viseme_set", str),
        ("shapes", list),
        ("weights", list),
        ("model", dict),
        ("source", dict),
    ]:
        assert isinstance(doc[key], kind), key
    assert (doc["format"], doc["version"], doc["fps"], doc["lookahead_ms"]) == (
        "avalips.animation",
        1,
        25,
        130,
    )
    assert doc["viseme_set"] == "oculus15" and set(doc["model"]) == {"name", "sha256"}
    assert set(doc["source"]) == {"audio", "duration_s", "sample_rate"}
    w = np.asarray(doc["weights"])
    assert w.shape == (anim.n_frames, len(doc["shapes"])) and w.min() >= 0 and w.max() <= 1
    back = Animation.load(path)
    np.testing.assert_allclose(back.weights, anim.weights, atol=1e-6)
    assert back.shapes == anim.shapes and back.classes == anim.classes


def test_csv_round_trip(tmp_path, anim):
    rows = list(csv.reader(anim.save(tmp_path / "a.csv").open()))
    assert rows[0] == ["time_s", *anim.shapes]
    table = np.asarray(rows[1:], dtype=np.float64)
    np.testing.assert_allclose(table[:, 0], np.arange(anim.n_frames) / 25, atol=5e-4)
    np.testing.assert_allclose(table[:, 1:], anim.weights, atol=1e-6)


def test_arkit_csv_is_live_link_face_layout(tmp_path, anim):
    rows = list(csv.reader(anim.save(tmp_path / "a.arkit.csv").open()))
    assert rows[0] == LLF_HEADER and len(rows[0]) == 63
    assert [n[0].upper() + n[1:] for n in ARKIT_NAMES] == LLF_HEADER[2:54]
    assert len(rows) == anim.n_frames + 1
    assert rows[1][:2] == ["00:00:00:00.000", "61"] and rows[27][0] == "00:00:01:01.000"
    values = np.asarray([r[2:54] for r in rows[1:]], dtype=np.float64)
    _, want = visemes_to_arkit(anim.weights[:, 1:], anim.shapes[1:])  # sil's recipe is empty
    np.testing.assert_allclose(values, want, atol=1e-6)
    jaw = LLF_HEADER.index("JawOpen") - 2
    aa = anim.shapes.index("viseme_aa")
    assert values[:, jaw].max() > 0 and np.corrcoef(values[:, jaw], anim.weights[:, aa])[0, 1] > 0
    assert all(float(v) == 0.0 for r in rows[1:] for v in r[54:])


def test_glb_loads_back_with_its_animation(tmp_path, anim, speech_dir):
    pygltflib = pytest.importorskip("pygltflib")
    path = anim.save(tmp_path / "a.glb", audio=speech_dir / "jfk.wav")
    g = pygltflib.GLTF2().load(str(path))
    (a,) = [x for x in g.animations if x.name == "avalips"]
    assert a.channels and all(c.target.path == "weights" for c in a.channels)
    blob = g.binary_blob()

    def read(i):
        acc = g.accessors[i]
        view = g.bufferViews[acc.bufferView]
        off = (view.byteOffset or 0) + (acc.byteOffset or 0)
        return np.frombuffer(blob, "<f4", acc.count, off)

    checked = 0
    for c in a.channels:
        s = a.samplers[c.sampler]
        assert s.interpolation in ("LINEAR", "STEP")
        times = read(s.input)
        np.testing.assert_allclose(times, np.arange(anim.n_frames) / 25, atol=1e-6)
        mesh = g.meshes[g.nodes[c.target.node].mesh]
        names = mesh.extras["targetNames"]
        assert len(names) == len(mesh.primitives[0].targets)
        out = read(s.output).reshape(anim.n_frames, len(names))  # count == T * K
        assert g.accessors[s.output].count == anim.n_frames * len(names)
        for shape in ("viseme_aa", "viseme_sil"):
            if shape in names:
                k = anim.shapes.index(shape)
                np.testing.assert_allclose(
                    out[:, names.index(shape)], anim.weights[:, k], atol=1e-6
                )
                checked += 1
    assert checked >= 2  # the face mesh carries viseme_aa and viseme_sil
    assert read_gltf(path).meshes  # the avatar loader still reads it
    wav, rate = sf.read(tmp_path / "a.glb.wav")  # named after the .glb, never the input
    assert rate == 25000 and len(wav) / rate == pytest.approx(11.0, abs=0.01)


def _hand_animation(classes):
    # frames 0-1 silence, 2-4 PP, 5 aa, 6-7 U, 8 silence
    alpha = np.zeros((9, len(OCULUS)), np.float32)
    for t, c in enumerate(classes):
        alpha[t, OCULUS.index(c)] = 0.7
        alpha[t, 0 if c != "sil" else 1] += 0.3
    return Animation(
        weights=alpha[:, 1:],
        shapes=[f"viseme_{c}" for c in OCULUS[1:]],
        classes=tuple(OCULUS),
        source={"duration_s": 0.36},
    )


def test_rhubarb_tsv_and_json(tmp_path):
    anim = _hand_animation(["sil", "sil", "PP", "PP", "PP", "aa", "U", "U", "sil"])
    tsv = anim.save(tmp_path / "a.tsv").read_text().splitlines()
    assert tsv == ["0.00\tX", "0.08\tA", "0.20\tD", "0.24\tF", "0.32\tX"]
    doc = json.loads(anim.save(tmp_path / "a.rhubarb.json", audio="speech.wav").read_text())
    assert doc["metadata"]["duration"] == 0.36 and doc["metadata"]["soundFile"].endswith(
        "speech.wav"
    )
    assert doc["mouthCues"] == [
        {"start": 0.0, "end": 0.08, "value": "X"},
        {"start": 0.08, "end": 0.2, "value": "A"},
        {"start": 0.2, "end": 0.24, "value": "D"},
        {"start": 0.24, "end": 0.32, "value": "F"},
        {"start": 0.32, "end": 0.36, "value": "X"},
    ]
    assert set(export.RHUBARB_OCULUS) == set(OCULUS)
    assert set(export.RHUBARB_OCULUS.values()) <= set("ABCDEFGHX")


def test_formats_by_suffix_and_bad_outputs(tmp_path, anim, monkeypatch):
    for name, fmt in [
        ("a.json", "json"),
        ("a.csv", "csv"),
        ("a.arkit.csv", "arkit-csv"),
        ("a.glb", "glb"),
        ("a.tsv", "rhubarb-tsv"),
        ("a.rhubarb.json", "rhubarb-json"),
    ]:
        assert export.resolve_format(tmp_path / name) == fmt
    with pytest.raises(AvalipsError, match="suffix"):
        anim.save(tmp_path / "a.xyz")
    with pytest.raises(AvalipsError, match="format 'mp4'"):
        anim.save(tmp_path / "a.json", format="mp4")
    with pytest.raises(AvalipsError, match="does not exist"):
        anim.save(tmp_path / "missing" / "a.json")
    assert not (tmp_path / "missing").exists()

    def broken(*a, **k):
        raise AvalipsError("recipe exploded")

    monkeypatch.setattr(export, "arkit_weights", broken)
    with pytest.raises(AvalipsError, match="exploded"):
        anim.save(tmp_path / "b.arkit.csv")
    monkeypatch.setattr(export, "_glb_bytes", lambda *a: (_ for _ in ()).throw(OSError("disk")))
    with pytest.raises(AvalipsError, match=r"c\.glb: cannot write \(disk\)"):
        anim.save(tmp_path / "c.glb")
    assert sorted(p.name for p in tmp_path.iterdir()) == []  # nothing partial left


def test_unwritable_output_folder_is_one_error_naming_the_output(tmp_path, anim, monkeypatch):
    # an unwritable folder (root ignores chmod, so the OS's refusal is simulated)
    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(export.tempfile, "mkstemp", refuse)
    for name in ("a.json", "a.csv", "a.tsv", "a.rhubarb.json"):
        with pytest.raises(AvalipsError, match=rf"{name}: cannot write \(Permission denied\)"):
            anim.save(tmp_path / name)
    assert list(tmp_path.iterdir()) == []
