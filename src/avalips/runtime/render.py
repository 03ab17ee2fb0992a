"""Headless OpenGL rendering of an avatar speaking: frames, H.264 video, contact sheets.

moderngl over EGL (Mesa's llvmpipe on a CPU machine, the GPU's driver where there is one). Every
mesh of the avatar (head, teeth, eyes) is blended per frame with its morph targets on the CPU
and drawn with a fixed frontal orthographic camera and a key + fill light. Normals are blended
like positions from precomputed per-target normal deltas (recomputing them costs ~6 ms a frame).

Frames are ``[H, W, 3]`` uint8 RGB, row 0 at the top. Weights are either a dict
``{target name: weight}`` or a vector in the order of :attr:`Renderer.target_names`.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from avalips.avatar import load_avatar
from avalips.avatar.core import head_mesh_index
from avalips.core.audio import load_audio
from avalips.core.errors import AvalipsError, atomic_output, check_output, require
from avalips.core.face68 import N_LANDMARKS
from avalips.core.timebase import FPS
from avalips.runtime import inference

SKIN = (0.80, 0.58, 0.47)  # linear RGB of a mesh that carries no colour of its own
TEETH = (0.90, 0.87, 0.80)
EYE = (0.85, 0.85, 0.85)
BACKGROUND = (0.20, 0.21, 0.23)
KEY_LIGHT = (-0.45, 0.55, 0.70)  # towards the light: upper left, in front
FILL_LIGHT = (0.60, -0.10, 0.80)  # lower right, in front, weaker
AUDIO_RATE = 48_000  # AAC has no 25 kHz mode
TEXTURE_SIDE = 64  # textures are sampled per vertex from a box-filtered copy this wide
VIDEO_FORMATS = {".mp4": "mp4", ".mov": "mov", ".mkv": "matroska"}

_VERTEX_SHADER = """
#version 330
uniform mat4 mvp;
in vec3 in_pos;
in vec3 in_normal;
in vec3 in_color;
out vec3 v_normal;
out vec3 v_color;
void main() {
    gl_Position = mvp * vec4(in_pos, 1.0);
    v_normal = in_normal;
    v_color = in_color;
}
"""

_FRAGMENT_SHADER = """
#version 330
uniform vec3 key_dir;
uniform vec3 fill_dir;
in vec3 v_normal;
in vec3 v_color;
out vec4 f_color;
void main() {
    vec3 n = normalize(v_normal);
    if (!gl_FrontFacing) n = -n;
    float key = max(dot(n, key_dir), 0.0);
    float fill = max(dot(n, fill_dir), 0.0);
    vec3 h = normalize(key_dir + vec3(0.0, 0.0, 1.0));
    float spec = 0.10 * pow(max(dot(n, h), 0.0), 24.0);
    vec3 c = v_color * (0.20 + 0.70 * key + 0.30 * fill) + spec;
    f_color = vec4(pow(clamp(c, 0.0, 1.0), vec3(1.0 / 2.2)), 1.0);
}
"""


@dataclass(frozen=True)
class Camera:
    """Frontal orthographic camera looking down -z (x right, y up), a square view.

    ``center`` (x, y) is the middle of the image and ``half_size`` half its width, in avatar
    units; ``z_near > z_far`` bound the depth range (larger z is closer to the viewer).
    """

    center: tuple[float, float]
    half_size: float
    z_near: float
    z_far: float

    def matrix(self) -> np.ndarray:
        """``[4, 4]`` float32 clip-from-avatar matrix (column-major for OpenGL: transpose)."""
        s = 1.0 / self.half_size
        depth = self.z_near - self.z_far
        return np.array(
            [
                [s, 0, 0, -self.center[0] * s],
                [0, s, 0, -self.center[1] * s],
                [0, 0, -2.0 / depth, (self.z_near + self.z_far) / depth],
                [0, 0, 0, 1],
            ],
            dtype=np.float32,
        )

    def to_pixels(self, points: np.ndarray, size: int) -> np.ndarray:
        """``[..., 3]`` avatar points → ``[..., 3]``: pixel column, pixel row (y down, pixel
        centres at integers, as dlib counts), window depth in [0, 1] (0 nearest)."""
        p = np.asarray(points, dtype=np.float64)
        scale = size / (2.0 * self.half_size)
        col = (p[..., 0] - self.center[0]) * scale + size / 2 - 0.5
        row = (self.center[1] - p[..., 1]) * scale + size / 2 - 0.5
        depth = (self.z_near - p[..., 2]) / (self.z_near - self.z_far)
        return np.stack([col, row, depth], axis=-1)


def frame_camera(avatar, margin: float = 1.7) -> Camera:
    """The camera framing the face: the landmark box (``margin`` times its larger side, raised
    to show the forehead) where the avatar has landmarks, else the bounds of its landmark mesh."""
    points = np.concatenate([np.asarray(m.positions, dtype=np.float64) for m in avatar.meshes])
    z_lo, z_hi = float(points[:, 2].min()), float(points[:, 2].max())
    z_pad = 0.5 * (z_hi - z_lo) + 1e-6
    indices = getattr(avatar, "landmark_indices", None)
    mesh = avatar.meshes[landmark_mesh_index(avatar)]
    if indices is not None and len(indices) == N_LANDMARKS:
        lm = np.asarray(mesh.positions, dtype=np.float64)[np.asarray(indices)]
        lo, hi = lm[:, :2].min(0), lm[:, :2].max(0)
        side = float(max(hi - lo))
        center = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2 + 0.12 * side)
        half = margin * side / 2
    else:
        pos = np.asarray(mesh.positions, dtype=np.float64)
        lo, hi = pos[:, :2].min(0), pos[:, :2].max(0)
        center = (float(lo[0] + hi[0]) / 2, float(lo[1] + hi[1]) / 2)
        half = 0.52 * float(max(hi - lo))
    return Camera(center, half, z_hi + z_pad, z_lo - z_pad)


def landmark_mesh_index(avatar) -> int:
    """The mesh that carries (or should carry) the landmarks: the avatar's own choice when it
    is annotated, else its head by the loader's rule (`avatar.head_mesh_index`: the largest
    mesh with morph targets, not an eye)."""
    if getattr(avatar, "landmark_indices", None) is not None:
        return int(avatar.landmark_mesh)
    return head_mesh_index(avatar.meshes)


def _vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """``[V, 3]`` unit area-weighted vertex normals of a triangle mesh (``faces [F, 3]``)."""
    p = np.asarray(positions, dtype=np.float64)
    f = np.asarray(faces)
    face_n = np.cross(p[f[:, 1]] - p[f[:, 0]], p[f[:, 2]] - p[f[:, 0]])
    n = np.zeros_like(p)
    for corner in range(3):
        for axis in range(3):
            n[:, axis] += np.bincount(f[:, corner], face_n[:, axis], minlength=len(p))
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return n / np.where(length > 0, length, 1.0)


def _mesh_colors(mesh) -> np.ndarray:
    """``[V, 3]`` float32 linear RGB: the mesh's vertex colours, else its base colour texture
    sampled at each vertex's UV (or its mean colour without UVs) times the material colour,
    else the material colour (``color``). Pure white without a texture is glTF's "untinted"
    default, so such a mesh gets a colour by its name instead (teeth, eyes, else skin)."""
    n = len(mesh.positions)
    colors = getattr(mesh, "colors", None)
    if colors is not None:
        c = np.asarray(colors, dtype=np.float32)
        if c.ndim == 2 and c.shape[0] == n and c.shape[1] in (3, 4):
            return np.ascontiguousarray(c[:, :3])
    c = np.asarray(getattr(mesh, "color", None) or (1.0, 1.0, 1.0), dtype=np.float32)[:3]
    textured = _texture_colors(mesh)
    if textured is not None:
        return np.ascontiguousarray(textured * c, dtype=np.float32)
    if np.all(c == 1.0):
        name = str(getattr(mesh, "name", "")).lower()
        c = np.asarray(
            TEETH if "teeth" in name or "tooth" in name else EYE if "eye" in name else SKIN,
            dtype=np.float32,
        )
    return np.tile(c, (n, 1))


def _texture_colors(mesh, side: int = TEXTURE_SIDE) -> np.ndarray | None:
    """``[V, 3]`` linear RGB of the mesh's base colour texture at each vertex's UV (glTF: v
    down from the image's top, repeating), from the image box-filtered to ``side`` pixels so a
    vertex gets its neighbourhood's colour, not one texel's; the image's mean colour for every
    vertex when the mesh has no UVs. None without a texture, or one that does not decode."""
    data = getattr(mesh, "texture", None)
    if not data:
        return None
    pil = require("PIL.Image", "render")
    try:
        with pil.open(io.BytesIO(data)) as im:
            small = im.convert("RGB").resize((side, side), pil.BOX)
    except (OSError, ValueError, pil.DecompressionBombError):
        return None  # an undecodable texture leaves the mesh its material colour
    linear = (np.asarray(small, dtype=np.float32) / 255.0) ** 2.2  # sRGB-encoded image
    n = len(mesh.positions)
    uvs = getattr(mesh, "uvs", None)
    if uvs is None or np.shape(uvs) != (n, 2) or not np.all(np.isfinite(uvs)):
        return np.tile(linear.reshape(-1, 3).mean(0), (n, 1))
    uv = np.asarray(uvs, dtype=np.float64)
    col = np.floor(uv[:, 0] * side).astype(np.int64) % side
    row = np.floor(uv[:, 1] * side).astype(np.int64) % side
    return linear[row, col]


class _MeshBuffers:
    """One mesh's static data and GPU buffers; :meth:`blend` writes a frame's positions."""

    def __init__(self, ctx, program, mesh, columns: dict[str, int]):
        faces = np.asarray(mesh.faces, dtype=np.int32)
        self.base = np.asarray(mesh.positions, dtype=np.float32)
        normals = getattr(mesh, "normals", None)
        computed = _vertex_normals(self.base, faces)
        self.base_normals = (
            np.asarray(normals, dtype=np.float32) if normals is not None else computed
        ).astype(np.float32)
        self.columns, deltas, normal_deltas = [], [], []
        for name, delta in mesh.targets.items():
            delta = np.asarray(delta, dtype=np.float32)
            if not np.any(delta):
                continue
            self.columns.append(columns[name])
            deltas.append(delta)
            normal_deltas.append(_vertex_normals(self.base + delta, faces) - computed)
        self.columns = np.asarray(self.columns, dtype=np.int64)
        self.deltas = np.asarray(deltas, dtype=np.float32).reshape(-1, *self.base.shape)
        self.normal_deltas = np.asarray(normal_deltas, dtype=np.float32).reshape(self.deltas.shape)
        self.positions = self.base.copy()
        self.normals = self.base_normals.copy()
        self._last: np.ndarray | None = None
        self.vbo_pos = ctx.buffer(self.positions.tobytes(), dynamic=True)
        self.vbo_normal = ctx.buffer(self.normals.tobytes(), dynamic=True)
        self.vbo_color = ctx.buffer(_mesh_colors(mesh).astype(np.float32).tobytes())
        self.ibo = ctx.buffer(faces.tobytes())
        self.vao = ctx.vertex_array(
            program,
            [
                (self.vbo_pos, "3f", "in_pos"),
                (self.vbo_normal, "3f", "in_normal"),
                (self.vbo_color, "3f", "in_color"),
            ],
            index_buffer=self.ibo,
            index_element_size=4,
        )

    def blend(self, weights: np.ndarray) -> None:
        """Set positions and normals for the global weight vector ``weights [K]``."""
        w = weights[self.columns]
        if self._last is not None and np.array_equal(w, self._last):
            return  # unchanged (eyes under visemes, silent stretches): no blend, no upload
        self._last = w.copy()
        self.positions[:] = self.base
        self.normals[:] = self.base_normals
        # Elementwise accumulation over the active targets only: no BLAS threads to fight
        # llvmpipe's, and a viseme frame has a handful of non-zero weights.
        for k in np.flatnonzero(w):
            self.positions += w[k] * self.deltas[k]
            self.normals += w[k] * self.normal_deltas[k]
        self.vbo_pos.write(self.positions)
        self.vbo_normal.write(self.normals)

    def release(self) -> None:
        for obj in (self.vao, self.vbo_pos, self.vbo_normal, self.vbo_color, self.ibo):
            obj.release()


class Renderer:
    """Offscreen renderer of one avatar at ``size × size`` pixels.

    ``samples`` is the MSAA sample count (0: none, the fastest; 4 smooths edges at about half
    the frame rate on llvmpipe). ``camera`` defaults to :func:`frame_camera`. ``cull`` drops
    back faces (glTF and ICT wind front faces counter-clockwise).
    """

    def __init__(
        self,
        avatar,
        size: int = 512,
        *,
        samples: int = 0,
        camera: Camera | None = None,
        cull: bool = True,
    ):
        if size < 16 or size > 4096:
            raise AvalipsError(f"render size {size}: must be 16 to 4096 pixels")
        moderngl = require("moderngl", "render")
        self.avatar = avatar
        self.size = int(size)
        self.samples = int(samples)
        self.camera = camera or frame_camera(avatar)
        names: list[str] = []
        for mesh in avatar.meshes:
            names += [n for n in mesh.targets if n not in names]
        self.target_names: tuple[str, ...] = tuple(names)
        self._columns = {n: i for i, n in enumerate(names)}
        try:
            self.ctx = moderngl.create_standalone_context(backend="egl")
        except Exception as exc:  # the driver's own exception types vary
            raise AvalipsError(
                f"no headless OpenGL (EGL) context: {exc}; install libegl1 libgl1 libgl1-mesa-dri"
            ) from None
        ctx = self.ctx
        self.program = ctx.program(vertex_shader=_VERTEX_SHADER, fragment_shader=_FRAGMENT_SHADER)
        self.program["mvp"].write(self.camera.matrix().T.copy())
        for key, light in (("key_dir", KEY_LIGHT), ("fill_dir", FILL_LIGHT)):
            v = np.asarray(light, dtype=np.float32)
            self.program[key].value = tuple(v / np.linalg.norm(v))
        self._meshes = [_MeshBuffers(ctx, self.program, m, self._columns) for m in avatar.meshes]
        wh = (self.size, self.size)
        self._depth = ctx.depth_texture(wh)
        self._fbo = ctx.framebuffer([ctx.renderbuffer(wh)], self._depth)
        self._msaa = None
        if self.samples:
            self._msaa = ctx.framebuffer(
                [ctx.renderbuffer(wh, samples=self.samples)],
                ctx.depth_renderbuffer(wh, samples=self.samples),
            )
        ctx.enable(moderngl.DEPTH_TEST | (moderngl.CULL_FACE if cull else 0))
        ctx.front_face = "ccw"

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc) -> None:
        self.release()

    def release(self) -> None:
        """Free the GL context and buffers (also done on leaving a ``with`` block)."""
        if getattr(self, "ctx", None) is None:
            return
        with self.ctx:  # GL object names belong to this context, whichever is current now
            for m in self._meshes:
                m.release()
        self.ctx.release()
        self.ctx = None

    def columns(self, names: Sequence[str]) -> np.ndarray:
        """Indices into :attr:`target_names` of ``names``; unknown names are refused, listed."""
        missing = [n for n in names if n not in self._columns]
        if missing:
            raise AvalipsError(
                f"avatar {getattr(self.avatar, 'name', '?')}: no morph target named "
                f"{', '.join(missing)} (it has {len(self.target_names)}: "
                f"{_preview(self.target_names)})"
            )
        return np.asarray([self._columns[n] for n in names], dtype=np.int64)

    def weight_vector(self, weights) -> np.ndarray:
        """``[K]`` float32 in :attr:`target_names` order from a dict or a ``[K]`` vector."""
        if isinstance(weights, dict):
            vec = np.zeros(len(self.target_names), dtype=np.float32)
            vec[self.columns(list(weights))] = np.asarray(list(weights.values()), np.float32)
            return vec
        vec = np.asarray(weights, dtype=np.float32).reshape(-1)
        if vec.shape != (len(self.target_names),):
            raise AvalipsError(
                f"weight vector of length {vec.size}: the avatar has {len(self.target_names)} "
                "morph targets"
            )
        return vec

    def blended_positions(self, weights=None) -> list[np.ndarray]:
        """``[V, 3]`` float32 positions of every mesh under ``weights`` (None: the base mesh),
        exactly as the next :meth:`render` draws them."""
        vec = self.weight_vector({} if weights is None else weights)
        with self.ctx:
            for m in self._meshes:
                m.blend(vec)
        return [m.positions.copy() for m in self._meshes]

    def render(self, weights=None, *, depth: bool = False):
        """One frame ``[H, W, 3]`` uint8 for ``weights`` (dict or ``[K]`` vector; None: the base
        mesh). With ``depth=True`` also the ``[H, W]`` float32 window depth (0 nearest, 1 empty),
        always from a single-sample pass."""
        vec = self.weight_vector({} if weights is None else weights)
        # Make this renderer's context current: another Renderer made or released since
        # (a second avatar, a contact sheet) leaves its own, or none, current.
        with self.ctx:
            for m in self._meshes:
                m.blend(vec)
            target = self._msaa or self._fbo
            self._draw(target)
            if self._msaa is not None:
                self.ctx.copy_framebuffer(self._fbo, self._msaa)
            image = self._read()
            if not depth:
                return image
            if self._msaa is not None:
                self._draw(self._fbo)
            raw = np.frombuffer(self._depth.read(alignment=1), dtype=np.float32)
        return image, raw.reshape(self.size, self.size)[::-1].copy()

    def render_sequence(self, names: Sequence[str], weights: np.ndarray) -> Iterator[np.ndarray]:
        """Frames for ``weights [T, len(names)]`` whose columns are the morph targets ``names``
        (any subset of :attr:`target_names`, others stay 0); a generator, one frame at a time."""
        w = np.asarray(weights, dtype=np.float32)
        if w.ndim != 2 or w.shape[1] != len(names):
            raise AvalipsError(f"weights of shape {w.shape}: expected [T, {len(names)}]")
        cols = self.columns(names)
        vec = np.zeros(len(self.target_names), dtype=np.float32)
        for row in w:
            vec[:] = 0
            vec[cols] = row
            yield self.render(vec)

    def _draw(self, fbo) -> None:
        fbo.use()
        fbo.clear(*BACKGROUND, 1.0, depth=1.0)
        for m in self._meshes:
            m.vao.render()

    def _read(self) -> np.ndarray:
        raw = self._fbo.read(components=3, alignment=1)
        # OpenGL's rows run bottom-up.
        return np.frombuffer(raw, dtype=np.uint8).reshape(self.size, self.size, 3)[::-1].copy()


def _preview(names: Sequence[str], n: int = 12) -> str:
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "")


def write_video(
    path: str | os.PathLike,
    frames: Iterable[np.ndarray],
    *,
    fps: int = FPS,
    audio: str | os.PathLike | np.ndarray | None = None,
    crf: int = 18,
) -> int:
    """Encode ``frames`` (``[H, W, 3]`` uint8, even H and W) as H.264 at ``fps`` into ``path``
    (.mp4, .mov or .mkv), with ``audio`` (a file, or mono float32 samples at AUDIO_RATE) muxed
    in as AAC. Written through :func:`errors.atomic_output`, so nothing partial is left.
    Returns the number of frames."""
    av = require("av", "render")
    path = Path(path)
    fmt = VIDEO_FORMATS.get(path.suffix.lower())
    if fmt is None:
        raise AvalipsError(f"{path}: video must end in {', '.join(VIDEO_FORMATS)}")
    samples = None
    if audio is not None:
        if isinstance(audio, np.ndarray):
            samples = np.asarray(audio, dtype=np.float32).reshape(-1)
        else:
            samples = load_audio(audio, sample_rate=AUDIO_RATE)
    n = 0
    # PyAV's errors are OSErrors too (a full disk): atomic_output names the output
    with atomic_output(path) as tmp:
        with av.open(tmp, mode="w", format=fmt) as container:
            video = None
            astream = None
            if samples is not None:
                astream = container.add_stream("aac", rate=AUDIO_RATE, layout="mono")
            audio_done = 0
            for image in frames:
                image = np.ascontiguousarray(image, dtype=np.uint8)
                if video is None:
                    h, w = image.shape[:2]
                    if h % 2 or w % 2:
                        raise AvalipsError(f"{path}: H.264 needs even frame sizes, got {w}x{h}")
                    video = container.add_stream(
                        "libx264",
                        rate=Fraction(fps),
                        options={"crf": str(crf), "preset": "veryfast"},
                    )
                    video.width, video.height, video.pix_fmt = w, h, "yuv420p"
                frame = av.VideoFrame.from_ndarray(image, format="rgb24")
                frame.pts = n
                container.mux(video.encode(frame))
                n += 1
                if astream is not None:
                    # Interleave: audio up to the end of this frame, so the muxer never holds
                    # the whole clip in memory.
                    until = min(len(samples), n * AUDIO_RATE // fps)
                    audio_done = _encode_audio(av, container, astream, samples, audio_done, until)
            if video is None:
                raise AvalipsError(f"{path}: no frames to write")
            container.mux(video.encode())
            if astream is not None:
                _encode_audio(av, container, astream, samples, audio_done, len(samples))
                container.mux(astream.encode())
    return n


def _encode_audio(av, container, stream, samples, start: int, end: int, chunk: int = 1024) -> int:
    """Encode ``samples[start:end]`` in whole chunks (the last partial one only at the end)."""
    while start < end and (end - start >= chunk or end == len(samples)):
        piece = samples[start : min(start + chunk, end)]
        frame = av.AudioFrame.from_ndarray(piece[None, :].copy(), format="fltp", layout="mono")
        frame.sample_rate = AUDIO_RATE
        frame.pts = start
        container.mux(stream.encode(frame))
        start += len(piece)
    return start


def contact_sheet(
    frames: Sequence[np.ndarray],
    labels: Sequence[str],
    path: str | os.PathLike | None = None,
    *,
    columns: int | None = None,
    tile: int = 256,
    title: str | None = None,
) -> np.ndarray:
    """A labelled grid ``[H, W, 3]`` uint8 of ``frames`` (each scaled to ``tile`` pixels wide),
    written as PNG to ``path`` (atomically) when given."""
    pil = require("PIL.Image", "render")
    draw_mod = require("PIL.ImageDraw", "render")
    font_mod = require("PIL.ImageFont", "render")
    if not frames:
        raise AvalipsError("contact sheet: no frames")
    cols = columns or int(np.ceil(np.sqrt(len(frames))))
    rows = -(-len(frames) // cols)
    label_h = max(14, tile // 10)
    head = label_h + 6 if title else 0
    font = font_mod.load_default(size=label_h - 4)
    sheet = pil.new("RGB", (cols * tile, head + rows * (tile + label_h)), (255, 255, 255))
    draw = draw_mod.Draw(sheet)
    if title:
        draw.text((4, 3), title, fill=(0, 0, 0), font=font)
    for i, (image, label) in enumerate(zip(frames, labels, strict=True)):
        r, c = divmod(i, cols)
        h, w = image.shape[:2]
        im = pil.fromarray(np.ascontiguousarray(image)).resize(
            (tile, max(1, round(tile * h / w))), pil.LANCZOS
        )
        x, y = c * tile, head + r * (tile + label_h)
        sheet.paste(im, (x, y + label_h))
        draw.text((x + 3, y + 1), str(label), fill=(0, 0, 0), font=font)
    out = np.asarray(sheet)
    if path is not None:
        save_png(path, out)
    return out


def save_png(path: str | os.PathLike, image: np.ndarray) -> None:
    """Write ``image [H, W, 3]`` uint8 as PNG through :func:`errors.atomic_output`."""
    pil = require("PIL.Image", "render")
    with atomic_output(path) as tmp:
        pil.fromarray(np.ascontiguousarray(image)).save(tmp, format="PNG")


def _read_animation(path: str | os.PathLike) -> tuple[list[str], np.ndarray, int]:
    """``(shapes, weights [T, K], fps)`` of an animation JSON (DESIGN "Animation JSON")."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise AvalipsError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AvalipsError(f"{path}: not an animation JSON ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != "avalips.animation":
        raise AvalipsError(f"{path}: not an animation JSON (format is not 'avalips.animation')")
    if data.get("version") != 1:
        raise AvalipsError(f"{path}: animation version {data.get('version')!r}, this reads 1")
    shapes = data.get("shapes")
    if not isinstance(shapes, list) or not shapes or not all(isinstance(s, str) for s in shapes):
        raise AvalipsError(f"{path}: 'shapes' must be a non-empty list of names")
    fps = data.get("fps", FPS)
    if not isinstance(fps, int) or isinstance(fps, bool) or fps <= 0:
        raise AvalipsError(f"{path}: 'fps' must be a positive integer, got {fps!r}")
    try:
        weights = np.asarray(data.get("weights"), dtype=np.float64)
    except (TypeError, ValueError):
        raise AvalipsError(
            f"{path}: 'weights' is not a T x {len(shapes)} table of numbers"
        ) from None
    if weights.ndim != 2 or weights.shape[1] != len(shapes) or weights.shape[0] == 0:
        raise AvalipsError(
            f"{path}: 'weights' has shape {list(weights.shape)}, expected [T, {len(shapes)}]"
        )
    if not np.all(np.isfinite(weights)) or weights.min() < 0 or weights.max() > 1:
        raise AvalipsError(f"{path}: weights must be finite and within [0, 1]")
    return shapes, weights.astype(np.float32), fps


def _sheet_frames(spec: str, n: int, count: int = 8) -> list[int]:
    if not spec:
        return sorted({int(round(i)) for i in np.linspace(0, n - 1, min(count, n))})
    try:
        chosen = [int(s) for s in spec.split(",") if s.strip()]
    except ValueError:
        raise AvalipsError(
            f"--sheet-frames {spec!r}: expected frame numbers like 0,10,20"
        ) from None
    bad = [t for t in chosen if not 0 <= t < n]
    if bad:
        raise AvalipsError(f"--sheet-frames: {bad} outside the clip's {n} frames")
    return chosen


def cli_render(args) -> int:
    """``avalips render``: an animation JSON (``--weights``) or an audio file through the model,
    rendered on the avatar to H.264 with the audio muxed in, optionally a contact sheet."""
    # Outputs first, so a typo fails before the model or the renderer runs.
    if Path(args.output).suffix.lower() not in VIDEO_FORMATS:
        raise AvalipsError(f"{args.output}: video must end in {', '.join(VIDEO_FORMATS)}")
    inputs = (args.audio, args.weights, args.avatar)  # an output never replaces an input
    video = check_output(args.output, inputs=inputs)
    if args.sheet:
        check_output(args.sheet, inputs=(*inputs, video))
    if not 16 <= args.size <= 4096:
        raise AvalipsError(f"--size {args.size}: must be 16 to 4096 pixels")
    if args.size % 2:
        raise AvalipsError(f"--size {args.size}: H.264 needs an even frame size")
    if args.weights:
        names, weights, fps = _read_animation(args.weights)
    elif args.audio:
        anim = inference.animate(args.audio, model=args.model, avatar=args.avatar)
        names, weights, fps = list(anim.shapes), np.asarray(anim.weights), int(anim.fps)
    else:
        raise AvalipsError("give an AUDIO file to animate, or --weights anim.json")
    chosen = _sheet_frames(args.sheet_frames, len(weights)) if args.sheet else []
    avatar = load_avatar(args.avatar)
    with Renderer(avatar, size=args.size) as renderer:
        try:
            renderer.columns(names)
        except AvalipsError as exc:
            raise AvalipsError(f"{args.weights or args.audio}: {exc}") from None
        n = write_video(
            args.output, renderer.render_sequence(names, weights), fps=fps, audio=args.audio
        )
        if args.sheet:
            frames = [renderer.render(dict(zip(names, weights[t], strict=True))) for t in chosen]
            labels = [
                f"{t}  {t / fps:.2f} s  {names[int(np.argmax(weights[t]))]}"
                if weights[t].max() > 0
                else f"{t}  {t / fps:.2f} s  neutral"
                for t in chosen
            ]
            try:
                contact_sheet(frames, labels, args.sheet, columns=min(4, len(frames)))
            except BaseException:
                Path(args.output).unlink(missing_ok=True)  # the command failed: no video either
                raise
    print(f"{args.output}: {n} frames at {fps} fps ({n / fps:.2f} s)")
    return 0
