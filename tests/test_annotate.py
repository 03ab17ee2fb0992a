"""Landmark annotation (dlib on a render, back-projected to visible vertices) and
`avalips avatar inspect|annotate`."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from avalips.core.errors import AvalipsError

pytest.importorskip("moderngl")
pytest.importorskip("dlib")

from avalips.runtime.render import Camera, Renderer  # noqa: E402
from avalips.training.annotate import (  # noqa: E402
    LOWER_LIP,
    RIGID_LANDMARKS,
    UPPER_LIP,
    annotate,
    cli_avatar,
    landmarks_output,
    visible_vertices,
    write_landmarks,
)

JAW = list(range(17))


@pytest.fixture(scope="module")
def avatar():
    from avalips.avatar import load_avatar

    return load_avatar("default")


@pytest.fixture(scope="module")
def annotation(avatar):
    return annotate(avatar)


def _mesh(name, positions, faces, targets=None):
    return SimpleNamespace(
        name=name,
        positions=np.asarray(positions, np.float32),
        faces=np.asarray(faces, np.int32),
        normals=None,
        colors=None,
        color=(0.8, 0.6, 0.5, 1.0),
        targets=targets or {},
    )


def _avatar(*meshes):
    return SimpleNamespace(
        name="synthetic", meshes=list(meshes), landmark_mesh=0, landmark_indices=None,
        silence_target=None, source=None,
    )  # fmt: skip


def _quad(z: float, half: float):
    p = [[-half, -half, z], [half, -half, z], [half, half, z], [-half, half, z]]
    return p, [[0, 1, 2], [0, 2, 3]]


@pytest.mark.slow
def test_annotation_lands_near_ict_ground_truth(avatar, annotation):
    """Known answer: ICT-FaceKit's own 68 landmark vertices (carried by the default avatar).

    Compared where the method uses them, in the frontal projection (DESIGN step 5), and in 3-D.
    dlib's 68-point model has a mean error of ~5 % of the inter-ocular distance on photographs
    (Kazemi & Sullivan 2014), and a markup convention differs from ICT's on the jaw line
    (dlib traces the silhouette, ICT marks the cheek surface) and the brows (no brow hair in
    the render), so: mean < 5 % IOD in projection, the 20 mouth points < 4 %, no point beyond
    15 %; in 3-D, off the jaw line, mean < 5 %. Measured: 3.7 %, 2.4 %, 13 %, 3.5 %.
    """
    indices, picture = annotation
    mesh = avatar.meshes[avatar.landmark_mesh]
    p = mesh.positions.astype(np.float64)
    truth = np.asarray(avatar.landmark_indices)
    iod = np.linalg.norm(p[truth[36]] - p[truth[45]])
    d2 = np.linalg.norm(p[indices, :2] - p[truth, :2], axis=1) / iod
    d3 = np.linalg.norm(p[indices] - p[truth], axis=1) / iod
    print(
        f"annotation vs ICT: projected mean {100 * d2.mean():.1f} % IOD "
        f"({d2.mean() * iod:.3f} avatar units), max {100 * d2.max():.1f} %, "
        f"mouth {100 * d2[48:].mean():.1f} %; 3-D mean {100 * d3.mean():.1f} %, "
        f"off-jaw {100 * d3[17:].mean():.1f} %, max {100 * d3.max():.1f} % (IOD {iod:.2f})"
    )
    assert d2.mean() < 0.05 and d2[48:].mean() < 0.04 and d2.max() < 0.15
    assert d3[17:].mean() < 0.05
    assert picture.shape[2] == 3 and picture.dtype == np.uint8


def test_inner_lips_are_told_apart(avatar, annotation):
    """With the lips closed, upper and lower inner-lip points must still be different vertices,
    the lower ones those that follow the jaw down."""
    indices, _ = annotation
    mesh = avatar.meshes[avatar.landmark_mesh]
    upper, lower = indices[list(UPPER_LIP)], indices[list(LOWER_LIP)]
    assert not set(upper) & set(lower)
    drop = -mesh.targets["viseme_aa"][:, 1]
    assert drop[lower].min() > drop[upper].max()


def test_visible_vertices_respect_occlusion():
    front_p, front_f = _quad(1.0, 0.5)
    back_p, back_f = _quad(0.0, 1.0)
    # The back quad's corners stick out beyond the front one; its centre vertex is hidden.
    back_p = back_p + [[0.0, 0.0, 0.0]]
    av = _avatar(_mesh("front", front_p, front_f), _mesh("back", back_p, back_f))
    cam = Camera((0.0, 0.0), 1.2, 2.0, -1.0)
    with Renderer(av, size=64, camera=cam) as r:
        _, depth = r.render({}, depth=True)
    assert visible_vertices(np.asarray(front_p), cam, depth).all()
    assert visible_vertices(np.asarray(back_p), cam, depth).tolist() == [True] * 4 + [False]
    # Outside the picture counts as not visible.
    assert not visible_vertices(np.array([[5.0, 0.0, 3.0]]), cam, depth).any()


def test_no_face_is_refused():
    p, f = _quad(0.0, 1.0)
    with pytest.raises(AvalipsError, match="no face"):
        annotate(_avatar(_mesh("plate", p, f)), size=256)


def test_write_landmarks_json(tmp_path):
    out = tmp_path / "face.landmarks.json"
    write_landmarks(out, np.arange(68) * 3, "head")
    data = json.loads(out.read_text())
    assert data == {
        "landmarks": list(range(0, 204, 3)),
        "rigid": list(RIGID_LANDMARKS),
        "mesh": "head",
    }
    assert [p.name for p in tmp_path.iterdir()] == ["face.landmarks.json"]


@pytest.mark.slow
def test_cli_annotate_writes_json_and_png(tmp_path, capsys):
    out = tmp_path / "default.landmarks.json"
    args = SimpleNamespace(avatar_command="annotate", avatar="default", output=str(out), png=None)
    assert cli_avatar(args) == 0
    data = json.loads(out.read_text())
    assert len(data["landmarks"]) == 68 and data["rigid"] == list(RIGID_LANDMARKS)
    assert (tmp_path / "default.landmarks.png").is_file()


def test_annotate_output_never_inside_the_package(avatar, assets_dir, tmp_path):
    """A packaged avatar's landmark JSON goes to the current folder, a file's beside it."""
    import avalips

    out = landmarks_output(avatar)
    assert out == Path("default.landmarks.json") and not out.is_absolute()
    assert not out.resolve().is_relative_to(Path(avalips.__file__).parent)
    assert landmarks_output(avatar, tmp_path / "x.json") == tmp_path / "x.json"
    th = SimpleNamespace(name="brunette-t", source=str(assets_dir / "talkinghead/brunette-t.glb"))
    assert landmarks_output(th) == assets_dir / "talkinghead" / "brunette-t.landmarks.json"
    with pytest.raises(AvalipsError, match="give -o"):
        landmarks_output(SimpleNamespace(name="mem", source=None))


def test_cli_inspect_default(tmp_path, capsys):
    out = tmp_path / "grid.png"
    args = SimpleNamespace(
        avatar_command="inspect", avatar="default", output=str(out), viseme_set="oculus15"
    )
    assert cli_avatar(args) == 0
    text = capsys.readouterr().out
    assert "viseme set oculus15: supported" in text and "landmarks: 68 vertices" in text
    from PIL import Image

    w, h = Image.open(out).size
    assert w == 5 * 320 and h > 3 * 320  # 15 tiles: neutral + 14 visemes, 5 columns


def test_cli_inspect_third_party(tmp_path, assets_dir, capsys):
    out = tmp_path / "th.png"
    glb = assets_dir / "talkinghead" / "brunette-t.glb"
    args = SimpleNamespace(avatar_command="inspect", avatar=str(glb), output=str(out),
                           viseme_set="oculus15")  # fmt: skip
    assert cli_avatar(args) == 0
    text = capsys.readouterr().out
    assert "Wolf3D_Head" in text and "viseme set oculus15: supported" in text
    assert "not annotated" in text and out.is_file()


def test_cli_inspect_unknown_avatar(tmp_path):
    args = SimpleNamespace(avatar_command="inspect", avatar=str(tmp_path / "nope.glb"),
                           output=str(tmp_path / "g.png"), viseme_set="oculus15")  # fmt: skip
    with pytest.raises(AvalipsError, match="nope.glb"):
        cli_avatar(args)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    "argv, named",
    [
        (["avatar", "inspect", "default", "-o", "{tmp}/missing/g.png"], "missing/g.png"),
        (["avatar", "annotate", "default", "-o", "{tmp}/missing/a.json"], "missing/a.json"),
        (
            ["avatar", "annotate", "default", "-o", "{tmp}/a.json", "--png", "{tmp}/no/a.png"],
            "a.png",
        ),
    ],
)
def test_cli_avatar_missing_output_folder_fails_first_in_one_line(tmp_path, capsys, argv, named):
    from avalips.cli import main

    assert main([a.format(tmp=tmp_path) for a in argv]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and "does not exist" in err[0], err
    assert list(tmp_path.iterdir()) == []


def test_write_landmarks_unwritable_is_one_error(tmp_path, monkeypatch):
    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    import os

    monkeypatch.setattr(os, "replace", refuse)  # the rename that publishes the file fails
    out = tmp_path / "face.landmarks.json"
    with pytest.raises(AvalipsError, match=r"face\.landmarks\.json: cannot write \(Permission"):
        write_landmarks(out, np.arange(68), "head")
    assert list(tmp_path.iterdir()) == []
