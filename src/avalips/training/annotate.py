"""Landmark annotation of a new avatar, and `avalips avatar inspect|annotate`.

The 68 landmark vertices are found the way the training video's landmarks are: the neutral face
is rendered frontally, dlib's frontal detector and 68-point predictor (DESIGN step 3) run on the
render, and each 2-D point is sent back to the nearest *visible* vertex of the landmark mesh
(visible: not behind another surface in the render's depth buffer), so a point on the lips never
lands on a tooth or on the far side of the face.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from avalips.avatar import landmarks_path, load_avatar
from avalips.core.errors import AvalipsError, check_output, require, write_atomic
from avalips.core.face68 import RIGID_LANDMARKS
from avalips.core.phonemes import DEFAULT_MAP, load_viseme_map, viseme_map_names
from avalips.runtime.render import (
    Renderer,
    contact_sheet,
    frame_camera,
    landmark_mesh_index,
    save_png,
)
from avalips.training.landmarks import predictor_path

ANNOTATION_SIZE = 1024  # render size for dlib: the face fills ~600 px, well above its 80 px window
# A vertex counts as visible when it lies at most this many pixel widths behind the rendered
# surface at its pixel: a surface at 75 degrees to the view changes depth by ~2 pixel widths
# across one pixel, while the inside of the lips or a tooth lies many widths further back.
DEPTH_TOLERANCE_PX = 2.0
# With the lips closed the upper and lower inner lip contours project onto the same pixels; an
# open-mouth target tells them apart (lower-lip vertices follow the jaw down).
UPPER_LIP = (49, 50, 51, 52, 53, 61, 62, 63)
LOWER_LIP = (55, 56, 57, 58, 59, 65, 66, 67)
OPEN_TARGETS = ("viseme_aa", "jawOpen", "viseme_O")
GRID_MARGIN = 1.25  # viseme grid: the landmark box times this, tighter than a video's framing


def neutral_weights(avatar) -> dict[str, float]:
    """The neutral face B_0: the `viseme_sil` target at 1 when the avatar has one."""
    sil = getattr(avatar, "silence_target", None)
    return {sil: 1.0} if sil else {}


def visible_vertices(positions: np.ndarray, camera, depth: np.ndarray) -> np.ndarray:
    """``[V]`` bool: which of ``positions [V, 3]`` the camera sees, given the rendered window
    ``depth [H, W]`` (0 nearest, 1 empty) of the whole avatar."""
    size = depth.shape[0]
    pix = camera.to_pixels(positions, size)
    col, row = np.rint(pix[:, 0]).astype(np.int64), np.rint(pix[:, 1]).astype(np.int64)
    inside = (col >= 0) & (col < size) & (row >= 0) & (row < size)
    surface = np.ones(len(positions))
    surface[inside] = depth[row[inside], col[inside]]
    pixel_depth = 2.0 * camera.half_size / size / (camera.z_near - camera.z_far)
    return inside & (pix[:, 2] <= surface + DEPTH_TOLERANCE_PX * pixel_depth)


def detect_landmarks(image: np.ndarray) -> np.ndarray | None:
    """``[68, 2]`` float64 dlib landmarks (pixels, y down) of the largest face in ``image
    [H, W, 3]`` uint8, or None when the detector finds no face (tried at upsample 0 and 1)."""
    dlib = require("dlib", "prepare")

    gray = np.ascontiguousarray(
        np.rint(image.astype(np.float32) @ np.array([0.299, 0.587, 0.114])).astype(np.uint8)
    )
    detector = dlib.get_frontal_face_detector()
    for upsample in (0, 1):
        dets = detector(gray, upsample)
        if len(dets):
            break
    else:
        return None
    box = max(dets, key=lambda r: r.width() * r.height())
    shape = dlib.shape_predictor(str(predictor_path()))(gray, box)
    return np.array([(p.x, p.y) for p in shape.parts()], dtype=np.float64)


def annotate(avatar, *, size: int = ANNOTATION_SIZE) -> tuple[np.ndarray, np.ndarray]:
    """Find the 68 landmark vertices of ``avatar`` on a frontal render of its neutral face.

    Returns ``(indices [68] int64, picture [size, size, 3] uint8)``: vertex indices into the
    landmark mesh (``render.landmark_mesh_index``), and the render with the detected points
    (red) and the chosen vertices (green) drawn on it. No face found → AvalipsError.
    """
    mesh_index = landmark_mesh_index(avatar)
    unannotated = _without_landmarks(avatar)
    weights = neutral_weights(avatar)
    with Renderer(unannotated, size=size, samples=4) as renderer:
        image, depth = renderer.render(weights, depth=True)
        positions = renderer.blended_positions(weights)[mesh_index]
        camera = renderer.camera
    points = detect_landmarks(image)
    if points is None:
        raise AvalipsError(
            f"{getattr(avatar, 'source', None) or avatar.name}: dlib found no face in the frontal "
            "render of the neutral mesh (is the face looking down -z, y up?)"
        )
    visible = np.flatnonzero(visible_vertices(positions, camera, depth))
    if len(visible) == 0:
        raise AvalipsError(f"{avatar.name}: no vertex of the landmark mesh is visible")
    pix = camera.to_pixels(positions[visible], size)[:, :2]
    d2 = ((points[:, None, :] - pix[None, :, :]) ** 2).sum(-1)
    drop = _jaw_drop(avatar, mesh_index, weights)
    if drop is not None:
        lower = drop[visible] > 0.5 * drop[visible].max()
        d2[list(UPPER_LIP)] += np.where(lower, np.inf, 0.0)
        d2[list(LOWER_LIP)] += np.where(lower, 0.0, np.inf)
    indices = visible[np.argmin(d2, axis=1)].astype(np.int64)
    chosen = camera.to_pixels(positions[indices], size)[:, :2]
    return indices, _draw_points(image, points, chosen)


def _jaw_drop(avatar, mesh_index: int, weights: dict) -> np.ndarray | None:
    """``[V]`` how far each landmark-mesh vertex moves down when the mouth opens (the first of
    OPEN_TARGETS the mesh has, relative to the neutral), or None when it has none."""
    targets = avatar.meshes[mesh_index].targets
    name = next((n for n in OPEN_TARGETS if n in targets), None)
    if name is None:
        return None
    base = sum((w * targets[n][:, 1] for n, w in weights.items() if n in targets), 0.0)
    return base - targets[name][:, 1].astype(np.float64)


def _without_landmarks(avatar):
    """The same avatar framed by its mesh bounds: an annotation must not depend on the
    (possibly wrong) landmarks it replaces."""
    import copy

    clone = copy.copy(avatar)
    clone.landmark_indices = None
    return clone


def _draw_points(image: np.ndarray, detected: np.ndarray, chosen: np.ndarray) -> np.ndarray:
    pil = require("PIL.Image", "render")
    draw_mod = require("PIL.ImageDraw", "render")
    im = pil.fromarray(image)
    draw = draw_mod.Draw(im)
    r = max(2, image.shape[0] // 256)
    for (x, y), (cx, cy) in zip(detected, chosen, strict=True):
        draw.line([(x, y), (cx, cy)], fill=(255, 255, 0))
        draw.ellipse([x - r, y - r, x + r, y + r], outline=(255, 40, 40))
        draw.ellipse([cx - r + 1, cy - r + 1, cx + r - 1, cy + r - 1], fill=(40, 220, 40))
    return np.asarray(im)


def write_landmarks(path: str | os.PathLike, indices: np.ndarray, mesh_name: str) -> None:
    """Write the landmark JSON (``landmarks`` [68], ``rigid``, ``mesh``) atomically."""
    path = Path(path)
    data = {
        "landmarks": [int(i) for i in indices],
        "rigid": list(RIGID_LANDMARKS),
        "mesh": mesh_name,
    }
    write_atomic(path, (json.dumps(data, indent=1) + "\n").encode())


def supported_viseme_sets(avatar) -> dict[str, list[str]]:
    """``{viseme map name: missing classes}`` for every registered map (empty list: supported)."""
    return {n: avatar.missing_shapes(load_viseme_map(n)) for n in viseme_map_names()}


def viseme_grid(avatar, viseme_set: str = DEFAULT_MAP, *, size: int = 320) -> np.ndarray:
    """A labelled PNG-ready grid ``[H, W, 3]`` uint8: the neutral face, then each viseme class
    of ``viseme_set`` at weight 1 (the others 0), framed closer than a video so the mouth
    shows."""
    vm = load_viseme_map(viseme_set)
    shapes = avatar.viseme_shape_names(vm)
    frames, labels = [], []
    camera = (
        frame_camera(avatar, margin=GRID_MARGIN) if avatar.landmark_indices is not None else None
    )
    with Renderer(avatar, size=size, samples=4, camera=camera) as renderer:
        frames.append(renderer.render(neutral_weights(avatar)))
        labels.append(f"{vm.classes[0]} (neutral)")
        for cls, shape in zip(vm.classes[1:], shapes, strict=True):
            frames.append(renderer.render({shape: 1.0}))
            labels.append(f"{cls}: {shape}" if shape != cls else cls)
    return contact_sheet(
        frames, labels, columns=5, tile=size, title=f"{avatar.name}: {vm.name} visemes"
    )


def _inspect(args) -> int:
    out = args.output or f"{Path(str(args.avatar)).name.rsplit('.', 1)[0]}_visemes.png"
    check_output(out)
    avatar = load_avatar(args.avatar)
    print(f"avatar {avatar.name}" + (f" ({avatar.source})" if avatar.source else ""))
    for i, m in enumerate(avatar.meshes):
        mark = "  [landmarks]" if i == landmark_mesh_index(avatar) else ""
        print(
            f"  mesh {i} {m.name}: {len(m.positions)} vertices, {len(m.faces)} triangles, "
            f"{len(m.targets)} morph targets{mark}"
        )
    names = avatar.target_names
    synthesized = set(getattr(avatar, "synthesized", ()))
    print(
        f"morph targets ({len(names)}): "
        + ", ".join(n + ("*" if n in synthesized else "") for n in names)
    )
    if synthesized:
        print("  * built at load time from the ARKit recipe")
    for name, missing in supported_viseme_sets(avatar).items():
        print(
            f"viseme set {name}: "
            + ("supported" if not missing else "missing " + ", ".join(missing))
        )
    if avatar.landmark_indices is None:
        print(f"landmarks: not annotated (run: avalips avatar annotate {args.avatar})")
    else:
        print(
            f"landmarks: 68 vertices on mesh {avatar.meshes[avatar.landmark_mesh].name}, "
            f"rigid {list(avatar.rigid_landmarks)}"
        )
    save_png(out, viseme_grid(avatar, args.viseme_set or DEFAULT_MAP))
    print(f"viseme grid: {out}")
    return 0


def landmarks_output(avatar, output: str | os.PathLike | None = None) -> Path:
    """Where `avalips avatar annotate` writes the landmark JSON: ``output`` when given; beside
    an avatar file (``<avatar>.landmarks.json``, which `load_avatar` then reads); for an
    avatar shipped inside the package (read-only where it is installed) the current folder,
    ``./<name>.landmarks.json``."""
    if output:
        return Path(output)
    source = Path(avatar.source) if avatar.source else None
    if source is None or not source.exists():
        raise AvalipsError(f"avatar {avatar.name}: not a file; give -o for the landmark JSON")
    package = Path(__file__).resolve().parents[1]
    if source.resolve().is_relative_to(package):
        return Path(f"{avatar.name}.landmarks.json")
    return landmarks_path(source)


def _annotate(args) -> int:
    avatar = load_avatar(args.avatar)
    out = check_output(landmarks_output(avatar, args.output))
    png = Path(args.png) if args.png else out.with_name(out.name.removesuffix(".json") + ".png")
    check_output(png)
    indices, picture = annotate(avatar)
    write_landmarks(out, indices, avatar.meshes[landmark_mesh_index(avatar)].name)
    try:
        save_png(png, picture)
    except BaseException:
        out.unlink(missing_ok=True)  # the command failed: no landmark JSON either
        raise
    print(f"wrote {out.resolve()}: 68 landmark vertices on mesh "
          f"{avatar.meshes[landmark_mesh_index(avatar)].name}")  # fmt: skip
    print(f"wrote {png.resolve()}: the detected points (red) and chosen vertices (green)")
    return 0


def cli_avatar(args) -> int:
    """``avalips avatar inspect|annotate``."""
    if args.avatar_command == "inspect":
        return _inspect(args)
    return _annotate(args)
