"""Renderer, video writer and `avalips render` on the shipped ICT avatar and tiny synthetic ones."""

from __future__ import annotations

import json
from fractions import Fraction
from types import SimpleNamespace

import av
import numpy as np
import pytest

from avalips.core.errors import AvalipsError

pytest.importorskip("moderngl")

from avalips.runtime.render import (  # noqa: E402
    BACKGROUND,
    Camera,
    Renderer,
    cli_render,
    contact_sheet,
    write_video,
)

SIZE = 256


@pytest.fixture(scope="module")
def avatar():
    from avalips.avatar import load_avatar

    return load_avatar("default")


@pytest.fixture(scope="module")
def renderer(avatar):
    with Renderer(avatar, size=SIZE) as r:
        yield r


def _landmark_pixels(renderer, avatar) -> np.ndarray:
    mesh = avatar.meshes[avatar.landmark_mesh]
    return renderer.camera.to_pixels(mesh.positions[avatar.landmark_indices], renderer.size)


def _box(image: np.ndarray, pix: np.ndarray, landmarks, pad: int = 4) -> np.ndarray:
    lo = np.floor(pix[landmarks, :2].min(0)).astype(int) - pad
    hi = np.ceil(pix[landmarks, :2].max(0)).astype(int) + pad
    return image[lo[1] : hi[1], lo[0] : hi[0]]


MOUTH = list(range(48, 68))
EYES = list(range(36, 48))
BROWS = list(range(17, 27))


def test_mouth_moves_rest_of_face_does_not(renderer, avatar):
    neutral = renderer.render({})
    pp = renderer.render({"viseme_PP": 1.0})
    aa = renderer.render({"viseme_aa": 1.0})
    pix = _landmark_pixels(renderer, avatar)
    for shape in (pp, aa):
        diff = np.abs(shape.astype(int) - neutral.astype(int)).max(-1)
        mouth = _box(diff, pix, MOUTH)
        # The lips move: most mouth-box pixels change, a good share by a visible amount.
        assert (mouth > 0).mean() > 0.5
        assert (mouth > 8).mean() > 0.1
        # Eyes and forehead hold still. ICT's expression deltas are non-zero (tiny) over the
        # whole face, so allow a grey level of shading change, and edge pixels flipping.
        eyes = _box(diff, pix, EYES)
        assert eyes.mean() < 1.0 and (eyes > 8).mean() < 0.02
        top = int(pix[BROWS, 1].min()) - 6
        forehead = diff[top // 2 : top, int(pix[BROWS, 0].min()) : int(pix[BROWS, 0].max())]
        assert forehead.size and forehead.max() <= 2
    # The open jaw changes far more of the mouth box than the pressed lips.
    d_aa = np.abs(aa.astype(int) - neutral.astype(int)).max(-1)
    d_pp = np.abs(pp.astype(int) - neutral.astype(int)).max(-1)
    assert (_box(d_aa, pix, MOUTH) > 8).mean() > (_box(d_pp, pix, MOUTH) > 8).mean()


def test_equal_weights_give_identical_frames(renderer):
    w = {"viseme_aa": 0.4, "viseme_O": 0.3}
    first = renderer.render(w)
    renderer.render({"viseme_PP": 1.0})  # state of the previous frame must not leak
    again = renderer.render(w)
    assert np.array_equal(first, again)
    vec = np.zeros(len(renderer.target_names), np.float32)
    vec[renderer.columns(list(w))] = list(w.values())
    assert np.array_equal(renderer.render(vec), first)


def test_frame_shows_the_face_and_background(renderer, avatar):
    image, depth = renderer.render({}, depth=True)
    assert image.shape == (SIZE, SIZE, 3) and image.dtype == np.uint8
    pix = _landmark_pixels(renderer, avatar)
    # Every landmark is inside the picture, face framed with a margin.
    assert pix[:, :2].min() > 0.05 * SIZE and pix[:, :2].max() < 0.95 * SIZE
    # Nose tip (landmark 30): the depth buffer there is the vertex's own depth (the camera
    # maths annotation relies on), and it is the nearest surface around.
    col, row, z = pix[30]
    assert abs(depth[round(row), round(col)] - z) < 0.01
    # The top-left corner is the cleared background colour.
    bg = np.round(255 * np.asarray(BACKGROUND))
    assert np.abs(image[0, 0].astype(float) - bg).max() <= 1


def test_camera_maps_view_square_onto_pixels():
    cam = Camera(center=(1.0, 2.0), half_size=0.5, z_near=1.0, z_far=-1.0)
    corners = np.array([[0.5, 2.5, 1.0], [1.5, 1.5, -1.0], [1.0, 2.0, 0.0]])
    px = cam.to_pixels(corners, 100)
    # Pixel centres at integers: the view's left edge is column -0.5, top edge row -0.5.
    np.testing.assert_allclose(px, [[-0.5, -0.5, 0.0], [99.5, 99.5, 1.0], [49.5, 49.5, 0.5]])
    clip = cam.matrix() @ np.c_[corners, np.ones(3)].T
    np.testing.assert_allclose(clip[:3].T, [[-1, 1, -1], [1, -1, 1], [0, 0, 0]], atol=1e-6)


def test_unknown_target_is_refused(renderer):
    with pytest.raises(AvalipsError, match="viseme_XX"):
        renderer.render({"viseme_XX": 1.0})
    with pytest.raises(AvalipsError, match="weight vector"):
        renderer.render(np.zeros(3))


def _clip(n: int, names: list[str]) -> np.ndarray:
    """Neutral for the first third, the mouth open for the rest: [n, len(names)]."""
    w = np.zeros((n, len(names)), np.float32)
    w[n // 3 :, names.index("viseme_aa")] = 1.0
    return w


def _decode(path) -> tuple[list[np.ndarray], av.video.stream.VideoStream, list]:
    with av.open(str(path)) as c:
        vs = c.streams.video[0]
        rate = vs.average_rate
        audio = [(s.codec_context.name, s.sample_rate) for s in c.streams.audio]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]
    return frames, rate, audio


def test_video_has_frames_rate_audio_and_mouth_motion(renderer, avatar, tmp_path):
    names = ["viseme_sil", "viseme_PP", "viseme_aa"]
    names = [n for n in names if n in renderer.target_names]
    weights = _clip(30, names)
    tone = (0.1 * np.sin(2 * np.pi * 220 * np.arange(48_000 * 30 // 25) / 48_000)).astype(
        np.float32
    )
    out = tmp_path / "clip.mp4"
    n = write_video(out, renderer.render_sequence(names, weights), audio=tone)
    assert n == 30 and sorted(p.name for p in tmp_path.iterdir()) == ["clip.mp4"]
    frames, rate, audio = _decode(out)
    assert len(frames) == 30 and rate == Fraction(25) and audio == [("aac", 48_000)]
    pix = _landmark_pixels(renderer, avatar)
    f = [x.astype(int) for x in frames]
    # Within the neutral stretch and within the open stretch the frames match (up to H.264);
    # across them the mouth box differs and the eye box does not.
    assert np.abs(_box(f[2], pix, MOUTH) - _box(f[5], pix, MOUTH)).mean() < 2
    assert np.abs(_box(f[15], pix, MOUTH) - _box(f[25], pix, MOUTH)).mean() < 2
    assert np.abs(_box(f[5], pix, MOUTH) - _box(f[15], pix, MOUTH)).mean() > 10
    assert np.abs(_box(f[5], pix, EYES) - _box(f[15], pix, EYES)).mean() < 2


def test_video_write_is_atomic(renderer, tmp_path):
    def frames():
        yield renderer.render({})
        raise RuntimeError("renderer died")

    out = tmp_path / "broken.mp4"
    with pytest.raises(RuntimeError):
        write_video(out, frames())
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(AvalipsError, match="even"):
        write_video(tmp_path / "odd.mp4", [np.zeros((15, 16, 3), np.uint8)])
    with pytest.raises(AvalipsError, match="must end in"):
        write_video(tmp_path / "x.gif", [np.zeros((16, 16, 3), np.uint8)])
    assert list(tmp_path.iterdir()) == []


def test_contact_sheet_tiles_and_labels(tmp_path):
    frames = [np.full((32, 32, 3), v, np.uint8) for v in (0, 100, 200)]
    sheet = contact_sheet(frames, ["a", "b", "c"], tmp_path / "s.png", columns=2, tile=64)
    label_h = 14
    assert sheet.shape == (2 * (64 + label_h), 128, 3)
    # Each tile's interior carries its frame's grey level, the empty fourth cell stays white.
    assert (sheet[label_h + 32, 32] == 0).all() and (sheet[label_h + 32, 96] == 100).all()
    assert (sheet[64 + 2 * label_h + 32, 32] == 200).all()
    assert (sheet[64 + 2 * label_h + 32, 96] == 255).all()
    assert (tmp_path / "s.png").is_file()


def _args(**kw):
    base = dict(
        audio=None, output=None, weights=None, model="default", avatar="default", size=128,
        sheet=None, sheet_frames="",
    )  # fmt: skip
    return SimpleNamespace(**{**base, **kw})


def _anim(path, shapes, weights, **extra):
    data = {
        "format": "avalips.animation", "version": 1, "fps": 25, "start_s": 0.0,
        "lookahead_ms": 130, "viseme_set": "oculus15", "shapes": shapes,
        "weights": np.asarray(weights).tolist(), **extra,
    }  # fmt: skip
    path.write_text(json.dumps(data))
    return path


def test_cli_render_weights_json(tmp_path, speech_dir, capsys):
    names = ["viseme_PP", "viseme_aa", "viseme_O"]
    w = np.zeros((40, 3))
    w[10:20, 0], w[20:30, 1], w[30:, 2] = 1.0, 0.8, 0.6
    anim = _anim(tmp_path / "anim.json", names, w)
    out, sheet = tmp_path / "out.mp4", tmp_path / "sheet.png"
    args = _args(weights=str(anim), output=str(out), audio=str(speech_dir / "jfk.wav"),
                 sheet=str(sheet), sheet_frames="0,15,25,35")  # fmt: skip
    assert cli_render(args) == 0
    frames, rate, audio = _decode(out)
    assert len(frames) == 40 and rate == 25 and audio == [("aac", 48_000)]
    from PIL import Image

    assert Image.open(sheet).size == (4 * 256, 256 + 25)
    assert "40 frames" in capsys.readouterr().out


@pytest.mark.parametrize(
    "shapes, weights, message",
    [
        (["viseme_PP", "mouthNope"], [[0.1, 0.2]], "mouthNope"),
        (["viseme_PP"], [[0.1, 0.2]], r"shape \[1, 2\]"),
        (["viseme_PP"], [[1.5]], "within"),
        (["viseme_PP"], [[float("nan")]], "finite"),
        ([], [], "shapes"),
    ],
)
def test_cli_render_refuses_bad_animation(tmp_path, shapes, weights, message):
    anim = _anim(tmp_path / "anim.json", shapes, weights)
    out = tmp_path / "out.mp4"
    with pytest.raises(AvalipsError, match=message):
        cli_render(_args(weights=str(anim), output=str(out)))
    assert not out.exists()


def test_cli_render_refuses_bad_inputs(tmp_path):
    anim = _anim(tmp_path / "anim.json", ["viseme_PP"], [[0.5]])
    with pytest.raises(AvalipsError):
        cli_render(_args(weights=str(anim), output=str(tmp_path / "o.mp4"), avatar="no-such"))
    with pytest.raises(AvalipsError, match="no such file"):
        cli_render(_args(weights=str(tmp_path / "missing.json"), output=str(tmp_path / "o.mp4")))
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(AvalipsError, match="bad.json"):
        cli_render(_args(weights=str(tmp_path / "bad.json"), output=str(tmp_path / "o.mp4")))
    with pytest.raises(AvalipsError, match="AUDIO"):
        cli_render(_args(output=str(tmp_path / "o.mp4")))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.json", "bad.json"]


@pytest.mark.parametrize(
    "extra, named, fault",
    [
        (["-o", "{tmp}/missing/o.mp4"], "missing/o.mp4", "does not exist"),
        (["-o", "{tmp}/o.mp4", "--sheet", "{tmp}/missing/s.png"], "s.png", "does not exist"),
        (["-o", "{tmp}/o.mp4", "--size", "101"], "--size 101", "even"),
        (["-o", "{tmp}/o.mp4", "--size", "0"], "--size 0", "16 to 4096"),
        (["-o", "{tmp}/o.mp4", "--sheet", "{tmp}/s.png", "--sheet-frames", "99"], "99", "outside"),
    ],
)
def test_cli_render_bad_outputs_fail_before_work_in_one_line(tmp_path, capsys, extra, named, fault):
    from avalips.cli import main

    anim = _anim(tmp_path / "anim.json", ["viseme_PP"], [[0.5], [0.0]])
    argv = ["render", "--weights", str(anim)] + [a.format(tmp=tmp_path) for a in extra]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0] and fault in err[0], err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.json"]


def test_cli_render_never_writes_over_an_input(tmp_path, capsys):
    """An output that is the input (the audio muxed in, the animation, by any name) or the
    other output is refused before any work, and the file is left byte for byte."""
    from avalips.cli import main

    anim = _anim(tmp_path / "anim.json", ["viseme_PP"], [[0.5], [0.0]])
    talk = tmp_path / "talk.mp4"  # a video whose sound track is the audio to mux
    talk.write_bytes(b"not touched")
    (tmp_path / "link.mp4").symlink_to(talk)
    for argv, fault in [
        ([str(talk), "-o", str(talk)], "is the input"),
        ([str(talk), "-o", str(tmp_path / "link.mp4")], "is the input"),
        (["-o", str(tmp_path / "o.mp4"), "--sheet", str(tmp_path / "o.mp4")], "is the input"),
        (["-o", str(tmp_path / "o.mp4"), "--sheet", str(anim)], "is the input"),
    ]:
        assert main(["render", "--weights", str(anim), "--size", "32", *argv]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and fault in err[0], err
        assert talk.read_bytes() == b"not touched"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.json", "link.mp4", "talk.mp4"]


def test_cli_render_unwritable_video_is_one_error(tmp_path, capsys, monkeypatch):
    from avalips.cli import main

    anim = _anim(tmp_path / "anim.json", ["viseme_PP"], [[0.5], [0.0]])
    av = pytest.importorskip("av")

    def refuse(*a, **k):
        raise av.error.PermissionError(13, "Permission denied")

    monkeypatch.setattr(av, "open", refuse)
    out = tmp_path / "o.mp4"
    assert main(["render", "--weights", str(anim), "-o", str(out), "--size", "32"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"avalips render: error: {out}: cannot write (Permission denied)"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["anim.json"]


@pytest.mark.slow
def test_cli_render_audio_runs_the_model(tmp_path, speech_dir):
    """`avalips render AUDIO`: one video frame per audio frame (DESIGN step 1), audio muxed."""
    from avalips.core.audio import load_audio
    from avalips.core.timebase import n_frames

    wav = speech_dir / "arctic_a0009.wav"
    expected = n_frames(len(load_audio(wav)))
    out = tmp_path / "speech.mp4"
    assert cli_render(_args(audio=str(wav), output=str(out), model="tiny-random")) == 0
    frames, rate, audio = _decode(out)
    assert len(frames) == expected and rate == 25 and audio == [("aac", 48_000)]


def test_open_mouth_is_dark_inside(renderer, avatar):
    """The mouth interior (inside the inner lip contour under aa) renders dark, far darker than
    the cheeks: the socket, tongue and gums are shaded by depth, not a bright pink."""
    from matplotlib.path import Path as Polygon

    image = renderer.render({"viseme_aa": 1.0}).astype(float).mean(-1)
    face = avatar.meshes[avatar.landmark_mesh]
    lm = (face.positions + face.targets["viseme_aa"])[avatar.landmark_indices]
    pix = renderer.camera.to_pixels(lm, renderer.size)[:, :2]
    rows, cols = np.mgrid[: renderer.size, : renderer.size]
    inside = Polygon(pix[60:68]).contains_points(np.c_[cols.ravel(), rows.ravel()], radius=-2)
    mouth = image.ravel()[inside]
    cheek = _box(image, pix, [2, 3, 4, 31], pad=0)  # between the jaw line and the nose
    assert mouth.size > 100
    assert np.median(mouth) < 0.4 * np.median(cheek)


def test_texture_colours_per_vertex_and_mean():
    import io

    from PIL import Image

    from avalips.runtime.render import _mesh_colors

    # A 2x2 texture, top row red | green, bottom row blue | white (sRGB 255 = linear 1).
    texels = np.array([[[255, 0, 0], [0, 255, 0]], [[0, 0, 255], [255, 255, 255]]], np.uint8)
    buf = io.BytesIO()
    Image.fromarray(texels).save(buf, format="PNG")
    uvs = np.array([[0.25, 0.25], [0.75, 0.25], [0.25, 0.75], [0.75, 0.75]], np.float32)
    mesh = SimpleNamespace(name="eye", positions=np.zeros((4, 3), np.float32), colors=None,
                           color=(1.0, 0.5, 1.0, 1.0), texture=buf.getvalue(), uvs=uvs)  # fmt: skip
    # glTF's v runs down from the image's top; colour = texel (linear) * base colour factor.
    want = np.array([[1, 0, 0], [0, 0.5, 0], [0, 0, 1], [1, 0.5, 1]], np.float32)
    np.testing.assert_allclose(_mesh_colors(mesh), want, atol=1e-6)
    # Without UVs every vertex gets the image's mean colour.
    mesh.uvs = None
    np.testing.assert_allclose(_mesh_colors(mesh), np.tile([0.5, 0.25, 0.5], (4, 1)), atol=1e-6)
    # An undecodable texture leaves the material colour.
    mesh.texture = b"not an image"
    np.testing.assert_allclose(_mesh_colors(mesh), np.tile([1.0, 0.5, 1.0], (4, 1)))


def test_talkinghead_textures_and_head_mesh(assets_dir):
    """The TalkingHead avatar's materials are texture-only: its eyes get an iris (dark
    vertices among light ones), not plain white; the unannotated landmark mesh is the head."""
    from avalips.avatar import load_avatar
    from avalips.runtime.render import _mesh_colors, landmark_mesh_index

    avatar = load_avatar(assets_dir / "talkinghead" / "brunette-t.glb")
    assert avatar.meshes[landmark_mesh_index(avatar)].name == "Wolf3D_Head"
    eye = next(m for m in avatar.meshes if m.name == "EyeLeft")
    assert eye.colors is None and tuple(eye.color[:3]) == (1.0, 1.0, 1.0) and eye.texture
    lum = _mesh_colors(eye).mean(1)
    assert lum.max() > 0.3 and lum.min() < 0.1  # sclera and iris/pupil


def test_renderer_survives_another_renderer_released(renderer, avatar):
    """Each frame makes the renderer's own GL context current: releasing a second renderer
    (as `avalips render` and the viseme grid do) must not leave this one drawing nothing."""
    before = renderer.render({"viseme_aa": 1.0})
    with Renderer(avatar, size=64) as other:
        other.render({})
    assert np.array_equal(renderer.render({"viseme_aa": 1.0}), before)
