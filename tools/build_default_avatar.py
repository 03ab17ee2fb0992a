"""Build the packaged default avatar from the upstream ICT-FaceKit files.

    .venv/bin/python tools/build_default_avatar.py [--shared ../shared]

Reads ../shared/assets/ict-facekit/{ict_face.npz, vertex_indices.json, LICENSE} and the
starting recipe ../shared/assets/visemes/oculus15_from_arkit.json; writes
src/avalips/data/avatars/{default.glb, oculus15_from_arkit.json, LICENSE-ICT-FaceKit.txt}.
Deterministic: the same inputs give the same bytes.

The avatar: four meshes sharing morph names, in metres (ICT's centimetres / 100), quads split
into counter-clockwise triangles:
  face   ICT face 0-9408 + mouth socket 11248-13293 + eye sockets 13294-14061 (the socket
         closes the open mouth, so it shows a dark mouth instead of the background; socket,
         gums, tongue and teeth darken with depth behind the lips, see MOUTH_SHADE);
  gums   gums and tongue 14062-17038;  teeth 17039-21450;  eyes 21451-24590.
Morph targets: ICT's expressions under ARKit's names (the _L/_R halves of browInnerUp and
cheekPuff summed; ICT has no tongueOut), then `viseme_sil` (zero: class 0 is the neutral
face) and the 14 other Oculus visemes as recipe mixes. The 68 landmark vertices and 9 rigid
landmarks of `vertex_indices.json` go in the face mesh's extras.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from avalips.avatar import ARKIT_NAMES, Mesh, vertex_normals, write_glb  # noqa: E402
from avalips.avatar.recipe import Recipe, mix_targets  # noqa: E402

OUT = ROOT / "src" / "avalips" / "data" / "avatars"
UNITS_TO_METRES = 0.01
PARTS = {  # mesh name: (vertex ranges, inclusive), material colour
    "face": ([(0, 9408), (11248, 14061)], (0.80, 0.60, 0.50, 1.0)),
    "gums": ([(14062, 17038)], (0.40, 0.12, 0.12, 1.0)),
    "teeth": ([(17039, 21450)], (0.92, 0.90, 0.84, 1.0)),
    "eyes": ([(21451, 24590)], (0.93, 0.93, 0.91, 1.0)),
}
MOUTH_SOCKET = (11248, 13293)
SOCKET_COLOR = (0.06, 0.02, 0.02, 1.0)
# Depth shading inside the mouth: colour * exp(-(depth behind the lips - start) / falloff),
# at least floor; depth is measured from the front-most lip landmark (metres).
MOUTH_SHADE = {  # part: (start, falloff, floor)
    "socket": (0.010, 0.030, 0.30),
    "gums": (0.011, 0.015, 0.06),
    "teeth": (0.012, 0.020, 0.08),
}
LIP_COLOR = (0.72, 0.42, 0.42, 1.0)
IRIS_RADIUS, IRIS_COLOR = 0.0058, (0.30, 0.20, 0.12, 1.0)  # metres
PUPIL_RADIUS, PUPIL_COLOR = 0.0025, (0.03, 0.03, 0.03, 1.0)

# Corrections to the starting recipe, made by rendering every viseme and looking
# (avalips avatar inspect). Each entry: viseme, {ARKit shape: new weight (0 removes it)}, why.
CORRECTIONS: list[tuple[str, dict[str, float], str]] = [
    (
        "PP",
        {
            "mouthPressLeft": 0.50,
            "mouthPressRight": 0.50,
            "mouthRollLower": 0.20,
            "mouthRollUpper": 0.50,
            "jawOpen": 0.149,
            "mouthClose": 0.115,
        },
        "the starting mix (press 0.45 each, roll lower 0.15) pushed the lips through each other"
        " (inner-lip landmarks 62/66 crossed by 0.76 mm in the side view), and pressing less"
        " left PP the neutral face with its small lip gap closed. Now the lips are pressed and"
        " rolled in (outer lip height 18.9 -> 13.3 mm) and sealed along the whole mouth: the"
        " rolls and press close the middle more than the corners, ARKit's jawOpen + mouthClose"
        " pair closes the corners more, solved so inner-lip landmarks 61/67, 62/66 and 63/65"
        " all just touch (gap 0.05 mm); no teeth show",
    ),
    (
        "FF",
        {
            "jawOpen": 0.04,
            "mouthRollLower": 0.60,
            "mouthUpperUpLeft": 0.50,
            "mouthUpperUpRight": 0.50,
            "mouthShrugLower": 0.15,
        },
        "the starting mix (jaw 0.08, upper up 0.25) left the lower lip down under the upper"
        " teeth with a dark gap between; less jaw and more upper lip raise bring the rolled-in"
        " lower lip up against the edge of the visible upper teeth (side view), as in /f/",
    ),
    (
        "TH",
        {
            "jawOpen": 0.20,
            "mouthLowerDownLeft": 0.35,
            "mouthLowerDownRight": 0.35,
        },
        "ICT has no tongueOut, so the starting TH was DD with the lips a little narrower; a"
        " larger jaw drop with the lower lip drawn down opens a gap between both rows of teeth"
        " where the tongue tip goes (tongueOut stays in the recipe for avatars that have it)",
    ),
    (
        "DD",
        {
            "jawOpen": 0.14,
            "mouthStretchLeft": 0.08,
            "mouthStretchRight": 0.08,
            "mouthLowerDownLeft": 0.25,
            "mouthLowerDownRight": 0.25,
            "mouthUpperUpLeft": 0.15,
            "mouthUpperUpRight": 0.15,
        },
        "DD, kk and nn rendered nearly alike; DD now shows both rows of teeth almost together"
        " behind lips drawn off them (less jaw, upper and lower lip apart)",
    ),
    (
        "kk",
        {"jawOpen": 0.30, "mouthStretchLeft": 0.30, "mouthStretchRight": 0.30},
        "told apart from DD/nn: the widest and most open of the three, the dark mouth showing"
        " between the teeth",
    ),
    (
        "nn",
        {
            "jawOpen": 0.10,
            "mouthStretchLeft": 0,
            "mouthStretchRight": 0,
            "mouthLowerDownLeft": 0.12,
            "mouthLowerDownRight": 0.12,
            "mouthPucker": 0.15,
        },
        "told apart from DD/kk: the least open and the narrowest (no stretch, a little pucker;"
        " mouth 48.7 mm wide against kk's 52.9 mm)",
    ),
]


# Appearance changes made the same way (not part of the recipe):
# - an open mouth was filled by a bright pink tongue and gums with no dark interior. The mouth
#   socket, gums, tongue and teeth are now darkened with depth behind the lips (a cheap baked
#   occlusion in the vertex colours: full colour at the lips, falling off over 1.5-3 cm), so
#   an open mouth reads as dark with the tongue tip and front teeth lit, as in real avatars.
def corrected_recipe(upstream: dict) -> dict:
    visemes = {k: dict(v) for k, v in upstream["visemes"].items()}
    for vis, changes, _why in CORRECTIONS:
        for shape, w in changes.items():
            if w == 0:
                visemes[vis].pop(shape, None)
            else:
                visemes[vis][shape] = w
    return {
        "name": "oculus15_from_arkit",
        "about": upstream["about"],
        "names_note": upstream.get("names_note", ""),
        "corrections": [{"viseme": v, "set": c, "why": w} for v, c, w in CORRECTIONS],
        "built_by": "tools/build_default_avatar.py",
        "visemes": visemes,
    }


def arkit_name(ict: str) -> str:
    """ICT writes the side as a suffix: mouthSmile_L == ARKit mouthSmileLeft."""
    for suffix, side in (("_L", "Left"), ("_R", "Right")):
        if ict.endswith(suffix):
            return ict[: -len(suffix)] + side
    return ict


def build(shared: Path, out: Path = OUT) -> None:
    ict = shared / "assets" / "ict-facekit"
    data = np.load(ict / "ict_face.npz", allow_pickle=False)
    indices = json.loads((ict / "vertex_indices.json").read_text())
    upstream = json.loads((shared / "assets" / "visemes" / "oculus15_from_arkit.json").read_text())
    recipe_doc = corrected_recipe(upstream)
    recipe = Recipe(name=recipe_doc["name"], visemes=recipe_doc["visemes"])

    neutral = data["neutral"].astype(np.float64) * UNITS_TO_METRES
    deltas = data["expression_deltas"].astype(np.float64) * UNITS_TO_METRES
    expressions = {str(n): deltas[i] for i, n in enumerate(data["expression_names"])}
    # ARKit's single browInnerUp and cheekPuff are ICT's two halves together.
    arkit: dict[str, np.ndarray] = {}
    for name in ARKIT_NAMES:
        ict_name = {"Left": "_L", "Right": "_R"}
        candidates = [name] + [name[: -len(s)] + ict_name[s] for s in ict_name if name.endswith(s)]
        found = [expressions[c] for c in candidates if c in expressions]
        if found:
            arkit[name] = found[0]
        elif name + "_L" in expressions:
            arkit[name] = expressions[name + "_L"] + expressions[name + "_R"]
    polygons = data["polygons"]
    landmark_verts = np.asarray(indices["idx_to_landmark_verts"], dtype=np.int64)
    lip_front = float(neutral[landmark_verts[48:68], 2].max())
    rigid = sorted(int(i) for i in indices["idx_to_rigid_landmark_idx"])

    meshes = []
    for name, (ranges, color) in PARTS.items():
        keep = np.concatenate([np.arange(a, b + 1) for a, b in ranges])
        remap = np.full(len(neutral), -1, np.int64)
        remap[keep] = np.arange(len(keep))
        faces = _triangles(polygons, remap)
        positions = neutral[keep]
        faces = _outward(faces, positions)
        targets = {k: d[keep].astype(np.float32) for k, d in arkit.items()}
        visemes = mix_targets(targets, recipe, len(keep))
        all_targets = {**targets, "viseme_sil": np.zeros((len(keep), 3), np.float32), **visemes}
        colors = None
        if name == "face":
            colors = _face_colors(positions, keep, remap[landmark_verts], lip_front)
        elif name == "eyes":
            colors = _eye_colors(positions)
        elif name in MOUTH_SHADE:
            colors = np.tile(np.asarray(color, np.float32), (len(keep), 1))
            colors[:, :3] *= _mouth_shade(positions[:, 2], lip_front, name)
        meshes.append(
            Mesh(
                name=name,
                positions=positions.astype(np.float32),
                faces=faces,
                normals=vertex_normals(positions, faces),
                colors=colors,
                color=color,
                targets=all_targets,
            )
        )
    face_landmarks = remap_landmarks(landmark_verts, PARTS["face"][0])
    out.mkdir(parents=True, exist_ok=True)
    write_glb(
        out / "default.glb",
        meshes,
        landmarks={"landmarks": face_landmarks.tolist(), "rigid": rigid, "mesh": "face"},
        generator="avalips tools/build_default_avatar.py from ICT-FaceKit (MIT)",
        extras={"license": "MIT, ICT-FaceKit (c) 2020 USC Institute for Creative Technologies"},
    )
    (out / "oculus15_from_arkit.json").write_text(json.dumps(recipe_doc, indent=1) + "\n")
    notice = (ict / "LICENSE").read_text()
    (out / "LICENSE-ICT-FaceKit.txt").write_text(
        "default.glb is built from ICT-FaceKit (https://github.com/ICT-VGL/ICT-FaceKit) by\n"
        "tools/build_default_avatar.py. Its licence:\n\n" + notice
    )
    size = (out / "default.glb").stat().st_size
    print(f"wrote {out / 'default.glb'}: {size / 1e6:.2f} MB, {len(meshes)} meshes, "
          f"{len(meshes[0].targets)} morph targets")  # fmt: skip


def remap_landmarks(verts: np.ndarray, ranges) -> np.ndarray:
    keep = np.concatenate([np.arange(a, b + 1) for a, b in ranges])
    lookup = {int(v): i for i, v in enumerate(keep)}
    return np.array([lookup[int(v)] for v in verts], dtype=np.int64)


def _triangles(polygons: np.ndarray, remap: np.ndarray) -> np.ndarray:
    """Polygons whose corners all survive, quads split along 0-2, in the new numbering."""
    quads = polygons[:, 3] >= 0
    tri = np.concatenate([polygons[:, [0, 1, 2]], polygons[quads][:, [0, 2, 3]]])
    tri = remap[tri]
    return tri[(tri >= 0).all(1)].astype(np.int32)


def _outward(faces: np.ndarray, positions: np.ndarray) -> np.ndarray:
    """Counter-clockwise seen from outside: ICT's winding, flipped if it points inwards."""
    p = positions[faces]
    normal = np.cross(p[:, 1] - p[:, 0], p[:, 2] - p[:, 0])
    outward = p.mean(1) - positions.mean(0)
    return faces if np.sum(normal * outward) >= 0 else faces[:, ::-1].copy()


def _face_colors(
    positions: np.ndarray, keep: np.ndarray, landmarks: np.ndarray, lip_front: float
) -> np.ndarray:
    """Skin, redder lips (inside the outer lip contour, seen from the front), dark socket."""
    from matplotlib.path import Path as Polygon

    colors = np.tile(np.asarray(PARTS["face"][1], np.float32), (len(keep), 1))
    lips = Polygon(positions[landmarks[48:60], :2])
    front = positions[:, 2] > positions[landmarks[48:60], 2].min() - 0.01
    inside = lips.contains_points(positions[:, :2], radius=1e-4) & front
    colors[inside] = LIP_COLOR
    socket = (keep >= MOUTH_SOCKET[0]) & (keep <= MOUTH_SOCKET[1])
    colors[socket] = SOCKET_COLOR
    colors[socket, :3] *= _mouth_shade(positions[socket, 2], lip_front, "socket")
    return colors


def _mouth_shade(z: np.ndarray, lip_front: float, part: str) -> np.ndarray:
    """``[V, 1]`` float32 brightness of mouth-interior vertices at depth ``z`` (MOUTH_SHADE)."""
    start, falloff, floor = MOUTH_SHADE[part]
    depth = np.maximum(lip_front - z - start, 0.0)
    return np.clip(np.exp(-depth / falloff), floor, 1.0).astype(np.float32)[:, None]


def _eye_colors(positions: np.ndarray) -> np.ndarray:
    """White eyeballs with an iris and pupil around each eye's front-most point."""
    colors = np.tile(np.asarray(PARTS["eyes"][1], np.float32), (len(positions), 1))
    for side in (positions[:, 0] > 0, positions[:, 0] <= 0):
        idx = np.flatnonzero(side)
        apex = positions[idx[np.argmax(positions[idx, 2])]]
        r = np.linalg.norm(positions[idx, :2] - apex[:2], axis=1)
        front = positions[idx, 2] > apex[2] - IRIS_RADIUS
        colors[idx[front & (r < IRIS_RADIUS)]] = IRIS_COLOR
        colors[idx[front & (r < PUPIL_RADIUS)]] = PUPIL_COLOR
    return colors


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--shared", type=Path, default=ROOT.parent / "shared")
    ap.add_argument("--out", type=Path, default=OUT, help="output folder (default: the package)")
    args = ap.parse_args()
    build(args.shared, args.out)


if __name__ == "__main__":
    main()
