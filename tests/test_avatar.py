"""Avatar core (DESIGN steps 4-5), the shipped default avatar, loaders and naming schemes."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import avalips
from avalips.avatar import (
    ARKIT_NAMES,
    Avatar,
    Mesh,
    blend,
    default_avatar_path,
    g,
    head_mesh_index,
    load_avatar,
    load_recipe,
    project,
    visemes_to_arkit,
)
from avalips.core.errors import AvalipsError
from avalips.core.phonemes import load_viseme_map

ROOT = Path(__file__).resolve().parents[1]
OCULUS = load_viseme_map("oculus15")
QUANT = 1.0 / 32767  # the default avatar's morph deltas are int16 steps of this (metres)


def _simplex(rng, n, k):
    return rng.dirichlet(np.ones(k), size=n)


def _random_avatar(rng, with_sil: bool) -> Avatar:
    v = 200
    names = [f"viseme_{c}" for c in OCULUS.classes[1:]]
    if with_sil:
        names = ["viseme_sil", *names]
    head = Mesh(
        "head",
        rng.normal(size=(v, 3)).astype(np.float32),
        rng.integers(0, v, size=(50, 3)).astype(np.int32),
        targets={n: rng.normal(size=(v, 3)).astype(np.float32) for n in names},
    )
    teeth = Mesh("teeth", rng.normal(size=(10, 3)).astype(np.float32), np.zeros((1, 3), np.int32),
                 targets={"viseme_aa": np.ones((10, 3), np.float32)})  # fmt: skip
    return Avatar("random", [head, teeth], landmark_mesh=0,
                  landmark_indices=rng.choice(v, 68, replace=False))  # fmt: skip


def _mouth_weights(avatar, alpha):
    """The engine's weights for alpha [F, N+1]: alpha_0 to viseme_sil (if any), alpha_j after."""
    names = avatar.viseme_shape_names(OCULUS)
    if avatar.silence_target:
        return [avatar.silence_target, *names], alpha
    return names, alpha[:, 1:]


@pytest.mark.parametrize("with_sil", [False, True])
def test_g_equals_projection_of_blended_mesh_in_memory(with_sil):
    rng = np.random.default_rng(0)
    avatar = _random_avatar(rng, with_sil)
    alpha = _simplex(rng, 20, OCULUS.n_classes)
    P = avatar.projection(OCULUS)
    assert P.shape == (15, 68, 2)
    blended = blend(avatar, _mouth_weights(avatar, alpha))[0]
    np.testing.assert_allclose(g(alpha, P), project(blended, avatar.landmark_indices), atol=1e-9)
    # Class 0 is the viseme_sil shape when present, else the base mesh.
    head = avatar.meshes[0]
    b0 = head.positions + (head.targets["viseme_sil"] if with_sil else 0)
    np.testing.assert_allclose(P[0], b0[avatar.landmark_indices, :2], atol=1e-6)


def test_default_avatar_loads_from_package_only():
    avatar = load_avatar()
    pkg = Path(avalips.__file__).parent
    assert Path(avatar.source) == default_avatar_path()
    assert Path(avatar.source).is_relative_to(pkg)
    assert [m.name for m in avatar.meshes] == ["face", "gums", "teeth", "eyes"]
    assert avatar.meshes[avatar.landmark_mesh].name == "face"
    assert avatar.viseme_shape_names(OCULUS) == [f"viseme_{c}" for c in OCULUS.classes[1:]]
    assert avatar.silence_target == "viseme_sil"
    assert avatar.synthesized == ()
    assert set(ARKIT_NAMES) - set(avatar.target_names) == {"tongueOut"}  # ICT has none
    import hashlib

    assert avatar.sha256 == hashlib.sha256(default_avatar_path().read_bytes()).hexdigest()
    size = default_avatar_path().stat().st_size
    assert size < 5.5e6, f"default.glb is {size / 1e6:.1f} MB"


def test_g_exact_on_default_avatar():
    avatar = load_avatar()
    rng = np.random.default_rng(1)
    alpha = _simplex(rng, 10, OCULUS.n_classes)
    P = avatar.projection(OCULUS)
    blended = blend(avatar, _mouth_weights(avatar, alpha))[avatar.landmark_mesh]
    np.testing.assert_allclose(g(alpha, P), project(blended, avatar.landmark_indices), atol=1e-12)
    assert np.ptp(P[:, 48:68], axis=0).max() > 5e-3  # the visemes move the mouth (metres)


def test_default_avatar_matches_ict_upstream(assets_dir):
    """Known answers: ICT's neutral, its 68 landmark vertices and its rigid set, and each
    viseme = the shipped recipe's mix of ICT's expressions (to the int16 quantisation)."""
    ict = assets_dir / "ict-facekit"
    data = np.load(ict / "ict_face.npz")
    idx = json.loads((ict / "vertex_indices.json").read_text())
    avatar = load_avatar()
    face = avatar.meshes[0]
    lm = np.asarray(idx["idx_to_landmark_verts"])
    np.testing.assert_allclose(
        face.positions[avatar.landmark_indices], data["neutral"][lm] * 0.01, atol=1e-7
    )
    assert avatar.rigid_landmarks == tuple(sorted(idx["idx_to_rigid_landmark_idx"]))
    names = list(data["expression_names"])
    deltas = data["expression_deltas"][:, :9409].astype(np.float64) * 0.01
    recipe = load_recipe()
    for cls in ("PP", "aa", "O"):
        want = np.zeros((9409, 3))
        for shape, w in recipe.visemes[cls].items():
            ict_name = shape.replace("Left", "_L").replace("Right", "_R")
            if ict_name in names:
                want += w * deltas[names.index(ict_name)]
        got = face.targets[f"viseme_{cls}"][:9409]
        assert np.abs(got - want).max() <= QUANT / 2 + 1e-7
    jaw = face.targets["jawOpen"][:9409]
    assert np.abs(jaw - deltas[names.index("jawOpen")]).max() <= QUANT / 2 + 1e-7


def test_default_pp_lips_do_not_pass_through_each_other():
    """The recorded PP correction: inner lips touch (upper not below lower by > 0.1 mm)."""
    avatar = load_avatar()
    face, lm = avatar.meshes[0], avatar.landmark_indices
    p = face.positions + face.targets["viseme_PP"]
    gaps = [p[lm[u], 1] - p[lm[lo], 1] for u, lo in ((61, 67), (62, 66), (63, 65))]
    assert min(gaps) > -1e-4
    assert max(gaps) < 1e-3


@pytest.mark.slow
def test_build_script_reproduces_shipped_files(shared, tmp_path):
    script = ROOT / "tools" / "build_default_avatar.py"
    cmd = [sys.executable, str(script), "--shared", str(shared), "--out", str(tmp_path)]
    subprocess.run(cmd, check=True, capture_output=True)
    pkg = default_avatar_path().parent
    for name in ("default.glb", "oculus15_from_arkit.json", "LICENSE-ICT-FaceKit.txt"):
        assert (tmp_path / name).read_bytes() == (pkg / name).read_bytes(), name


def test_talkinghead_avatar(assets_dir, tmp_path):
    src = assets_dir / "talkinghead" / "brunette-t.glb"
    avatar = load_avatar(src)
    assert [m.name for m in avatar.meshes] == ["EyeLeft", "EyeRight", "Wolf3D_Head", "Wolf3D_Teeth"]
    assert len(avatar.target_names) == 67
    assert avatar.missing_shapes(OCULUS) == []
    assert avatar.silence_target == "viseme_sil"
    # Unannotated, the landmark mesh is the head (the largest with targets), not EyeLeft.
    assert avatar.meshes[avatar.landmark_mesh].name == "Wolf3D_Head"
    with pytest.raises(AvalipsError, match="no landmark annotation: run avalips avatar annotate"):
        avatar.projection(OCULUS)
    # With a landmark JSON beside it (as `avalips avatar annotate` writes it), it projects.
    copy = tmp_path / "brunette.glb"
    shutil.copy(src, copy)
    marks = list(range(0, 68 * 30, 30))
    (tmp_path / "brunette.landmarks.json").write_text(
        json.dumps({"landmarks": marks, "rigid": [0, 16, 36, 45], "mesh": "Wolf3D_Head"})
    )
    annotated = load_avatar(copy)
    assert annotated.meshes[annotated.landmark_mesh].name == "Wolf3D_Head"
    assert annotated.rigid_landmarks == (0, 16, 36, 45)
    assert annotated.sha256 != avatar.sha256  # the annotation is part of the identity
    P = annotated.projection(OCULUS)
    head = annotated.meshes[2]
    np.testing.assert_allclose(
        P[10], (head.positions + head.targets["viseme_aa"])[marks, :2], atol=1e-7
    )
    assert np.abs(P[10] - P[0]).max() > 1e-3  # aa opens the jaw


def _write_obj(path: Path, positions: np.ndarray, faces: np.ndarray | None = None) -> None:
    text = ("v %.7f %.7f %.7f\n" * len(positions)) % tuple(np.ravel(positions))
    if faces is not None:
        text += ("f %d %d %d\n" * len(faces)) % tuple(np.ravel(faces) + 1)
    path.write_text(text)


def _ict_obj_folder(folder: Path, assets: Path, identity: int | None, weight: float = 1.0):
    """An ARKit-only avatar: ICT's face (vertices 0-9408) with an identity mode applied and
    the recipe's ICT-named expressions (mouthSmile_L...) as OBJ files, in metres."""
    data = np.load(assets / "ict-facekit" / "ict_face.npz")
    idx = json.loads((assets / "ict-facekit" / "vertex_indices.json").read_text())
    v = 9409
    neutral = data["neutral"][:v].astype(np.float64)
    if identity is not None:
        neutral = neutral + weight * data["identity_deltas"][identity, :v]
    poly = data["polygons"]
    tri = np.concatenate([poly[:, [0, 1, 2]], poly[poly[:, 3] >= 0][:, [0, 2, 3]]])
    tri = tri[(tri < v).all(1)]
    folder.mkdir()
    _write_obj(folder / "neutral.obj", neutral * 0.01, tri)
    used = {s for mix in load_recipe().visemes.values() for s in mix}
    names = list(data["expression_names"])
    deltas = data["expression_deltas"]  # each NpzFile lookup decompresses the array again
    for shape in sorted(used):
        ict = shape.replace("Left", "_L").replace("Right", "_R")
        if ict in names:
            d = deltas[names.index(ict), :v].astype(np.float64)
            _write_obj(folder / f"{ict}.obj", (neutral + d) * 0.01)
    (folder / "landmarks.json").write_text(json.dumps({"landmarks": idx["idx_to_landmark_verts"]}))


@pytest.mark.slow
def test_ict_identity_variant_any_face(assets_dir, tmp_path):
    default_P = load_avatar().projection(OCULUS)
    _ict_obj_folder(tmp_path / "same", assets_dir, None)
    same = load_avatar(tmp_path / "same")
    assert same.synthesized and "viseme_PP" in same.synthesized  # built from the recipe
    # Identity 0 is the default face: the same P up to the glb's int16 quantisation.
    np.testing.assert_allclose(same.projection(OCULUS), default_P, atol=QUANT)
    _ict_obj_folder(tmp_path / "id3", assets_dir, 3, 1.0)
    variant = load_avatar(tmp_path / "id3")
    P = variant.projection(OCULUS)
    # Another face: its neutral landmarks are ICT's neutral plus identity mode 3.
    data = np.load(assets_dir / "ict-facekit" / "ict_face.npz")
    shift = data["identity_deltas"][3][variant.landmark_indices, :2] * 0.01
    np.testing.assert_allclose(P[0] - default_P[0], shift, atol=2e-6)
    assert np.abs(P - default_P).max() > 5e-4
    rng = np.random.default_rng(2)
    alpha = _simplex(rng, 5, OCULUS.n_classes)
    blended = blend(variant, _mouth_weights(variant, alpha))[0]
    np.testing.assert_allclose(g(alpha, P), project(blended, variant.landmark_indices), atol=1e-12)


def test_head_mesh_is_the_largest_with_targets():
    def mesh(name, v, targets):
        pos = np.zeros((v, 3), np.float32)
        return Mesh(name, pos, np.zeros((1, 3), np.int32),
                    targets={"jawOpen": pos} if targets else {})  # fmt: skip

    eye, head, teeth = mesh("eye", 50, True), mesh("head", 900, True), mesh("teeth", 300, True)
    body = mesh("body", 5000, False)  # does not move with speech
    assert head_mesh_index([eye, body, teeth, head]) == 3
    assert Avatar("a", [eye, body, teeth, head]).landmark_mesh == 3
    assert Avatar("a", [eye, head], landmark_mesh=0).landmark_mesh == 0  # an explicit choice
    assert head_mesh_index([mesh("a", 5, False), mesh("b", 9, False)]) == 1  # no targets at all
    assert head_mesh_index([]) == 0


def test_vrm_vowels_map_and_report_missing(tmp_path):
    rng = np.random.default_rng(3)
    base = rng.normal(size=(80, 3))
    faces = np.array([[0, 1, 2], [2, 3, 0]])
    folder = tmp_path / "vrm"
    folder.mkdir()
    _write_obj(folder / "neutral.obj", base, faces)
    for n in "AIUEO":
        _write_obj(folder / f"{n}.obj", base + rng.normal(size=base.shape) * 0.01)
    avatar = load_avatar(folder / "neutral.obj")
    vowels = SimpleNamespace(name="vowels", classes=("sil", "aa", "E", "I", "O", "U"))
    assert avatar.viseme_shape_names(vowels) == ["A", "E", "I", "O", "U"]
    with pytest.raises(AvalipsError, match=r"oculus15.*PP, FF, TH, DD, kk, CH, SS, nn, RR \("):
        avatar.viseme_shape_names(OCULUS)
    with pytest.raises(AvalipsError, match="no landmark annotation"):
        avatar.projection(vowels)


def test_other_maps_do_not_borrow_oculus_shapes_by_letter():
    # Jeffers-Barley's class "E" is not Oculus' viseme_E.
    avatar = load_avatar()
    missing = avatar.missing_shapes(load_viseme_map("jeffers_barley"))
    assert "E" in missing and "I" in missing


def test_obj_set_with_mismatched_vertex_count(tmp_path):
    base = np.zeros((5, 3))
    _write_obj(tmp_path / "neutral.obj", base, np.array([[0, 1, 2]]))
    _write_obj(tmp_path / "jawOpen.obj", np.zeros((4, 3)))
    with pytest.raises(AvalipsError, match=r"jawOpen\.obj: 4 vertices, but neutral\.obj has 5"):
        load_avatar(tmp_path)


def test_obj_nan_vertex_and_bad_face(tmp_path):
    (tmp_path / "a").mkdir()
    (tmp_path / "a" / "neutral.obj").write_text("v 0 0 0\nv 1 nan 0\nv 0 1 0\nf 1 2 3\n")
    with pytest.raises(AvalipsError, match=r"neutral\.obj: vertex 2 is NaN"):
        load_avatar(tmp_path / "a")
    (tmp_path / "b").mkdir()
    (tmp_path / "b" / "neutral.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 9\n")
    with pytest.raises(AvalipsError, match=r"neutral\.obj: a face refers to a vertex outside"):
        load_avatar(tmp_path / "b")
    (tmp_path / "b" / "neutral.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 " + "9" * 20)
    with pytest.raises(AvalipsError, match=r"neutral\.obj: line 4: .*beyond 2\^31"):
        load_avatar(tmp_path / "b")  # found by the fuzzer: numpy's int64 overflowed


def test_obj_shapes_only_from_regular_files_inside_the_folder(tmp_path):
    folder = tmp_path / "a"
    folder.mkdir()
    (folder / "neutral.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    (tmp_path / "outside.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 2 0\n")
    (folder / "jawOpen.obj").symlink_to(tmp_path / "outside.obj")
    with pytest.raises(AvalipsError, match=r"jawOpen\.obj: a link that leads out of the avatar"):
        load_avatar(folder)
    (folder / "jawOpen.obj").unlink()
    (folder / "jawOpen.obj").symlink_to("/dev/zero")  # read whole, it would never end
    with pytest.raises(AvalipsError, match=r"jawOpen\.obj: a link that leads out"):
        load_avatar(folder)
    (folder / "jawOpen.obj").unlink()
    import os

    os.mkfifo(folder / "jawOpen.obj")
    with pytest.raises(AvalipsError, match=r"jawOpen\.obj: not a regular file"):
        load_avatar(folder)
    (folder / "jawOpen.obj").unlink()
    (folder / "jawOpen.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 2 0\n")
    assert load_avatar(folder).meshes[0].targets["jawOpen"][2, 1] == 1.0


def test_landmark_json_is_validated(tmp_path):
    folder = tmp_path / "x"
    folder.mkdir()
    _write_obj(folder / "neutral.obj", np.zeros((10, 3)), np.array([[0, 1, 2]]))
    (folder / "landmarks.json").write_text(json.dumps({"landmarks": [0, 1, 2]}))
    with pytest.raises(AvalipsError, match="landmarks.json: 'landmarks' must list 68"):
        load_avatar(folder)
    (folder / "landmarks.json").write_text(json.dumps({"landmarks": [20] * 68}))
    with pytest.raises(AvalipsError, match=r"integers in 0\.\.9"):
        load_avatar(folder)


def test_missing_and_unknown_avatar(tmp_path):
    with pytest.raises(AvalipsError, match="avatar not found"):
        load_avatar(tmp_path / "nope.glb")
    (tmp_path / "a.fbx").write_bytes(b"x")
    with pytest.raises(AvalipsError, match="not an avatar"):
        load_avatar(tmp_path / "a.fbx")


def test_visemes_to_arkit_known_answer():
    recipe = load_recipe()
    names = ["viseme_sil", "viseme_PP", "viseme_aa"]
    w = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, 0.5, 0.5], [0, 0, 3.0]])
    arkit_names, arkit = visemes_to_arkit(w, names, recipe)
    assert arkit_names == list(ARKIT_NAMES) and len(arkit_names) == 52
    assert arkit.shape == (4, 52)
    assert not arkit[0].any()  # silence is the neutral face
    for shape, value in recipe.visemes["PP"].items():
        assert arkit[1, ARKIT_NAMES.index(shape)] == pytest.approx(value)
    jaw = ARKIT_NAMES.index("jawOpen")
    both = recipe.visemes["PP"].get("jawOpen", 0.0) + recipe.visemes["aa"]["jawOpen"]
    assert arkit[2, jaw] == pytest.approx(0.5 * both)
    assert arkit[3, jaw] == 1.0  # clipped
    with pytest.raises(AvalipsError, match="no viseme 'viseme_XX'"):
        visemes_to_arkit(np.zeros((1, 1)), ["viseme_XX"], recipe)


def test_recipe_rejects_unknown_shape(tmp_path):
    bad = tmp_path / "r.json"
    bad.write_text(json.dumps({"visemes": {"PP": {"mouthSquash": 1.0}}}))
    with pytest.raises(AvalipsError, match="'mouthSquash', not an ARKit name"):
        load_recipe(bad)
    assert "corrections" in json.loads((default_avatar_path().parent / "oculus15_from_arkit.json")
                                       .read_text())  # fmt: skip
