"""The avatar as the method sees it (DESIGN steps 4-5): meshes, morph targets, landmarks, `g`.

An avatar is one or more meshes that share morph-target names (head, teeth, eyes...). One of
them, the landmark mesh, carries the 68 landmark vertices. A morph target is stored as
per-vertex deltas; the shape `B_j` of viseme class j is the base mesh plus target j at weight
1, and class 0 is the `viseme_sil` shape when the avatar has one (the base mesh otherwise).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from avalips.core.errors import AvalipsError
from avalips.core.face68 import RIGID_LANDMARKS

SILENCE_TARGET = "viseme_sil"
OCULUS_CLASSES = (
    "sil",
    "PP",
    "FF",
    "TH",
    "DD",
    "kk",
    "CH",
    "SS",
    "nn",
    "RR",
    "aa",
    "E",
    "I",
    "O",
    "U",
)
# VRM's vowel expressions (0.x "A I U E O", 1.0 "aa ih ou ee oh") as Oculus vowel visemes.
VRM_VOWELS = {
    "aa": ("A", "aa"),
    "I": ("I", "ih"),
    "U": ("U", "ou"),
    "E": ("E", "ee"),
    "O": ("O", "oh"),
}


@dataclass
class Mesh:
    """One triangle mesh with morph targets, in avatar units (metres for glTF).

    positions [V, 3] float32 base vertices; faces [F, 3] int32, counter-clockwise seen from
    outside; normals [V, 3] or None; uvs [V, 2] or None; colors [V, 4] vertex colours or None;
    color: the material's base colour RGBA; targets: name -> [V, 3] float32 deltas;
    texture: the encoded image (PNG/JPEG bytes) of the base colour texture, or None.
    """

    name: str
    positions: np.ndarray
    faces: np.ndarray
    normals: np.ndarray | None = None
    uvs: np.ndarray | None = None
    colors: np.ndarray | None = None
    color: tuple[float, float, float, float] = (0.8, 0.8, 0.8, 1.0)
    targets: dict[str, np.ndarray] = field(default_factory=dict)
    texture: bytes | None = None

    @property
    def n_vertices(self) -> int:
        return int(self.positions.shape[0])


@dataclass
class Avatar:
    """Meshes sharing morph names, plus the landmark annotation the projection needs.

    landmark_mesh: the mesh that carries (or, unannotated, should carry) the landmarks;
    None at construction picks the head by `head_mesh_index`.
    landmark_indices [68] int (vertex indices into `meshes[landmark_mesh]`) or None when the
    avatar is not annotated; rigid_landmarks: landmark numbers used for alignment;
    synthesized: target names built at load time from the ARKit recipe (not in the file:
    an engine driving the file must expand them with `visemes_to_arkit`).
    """

    name: str
    meshes: list[Mesh]
    landmark_mesh: int | None = None
    landmark_indices: np.ndarray | None = None
    rigid_landmarks: tuple[int, ...] = RIGID_LANDMARKS
    source: str | None = None
    sha256: str = ""
    synthesized: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if self.landmark_mesh is None:
            self.landmark_mesh = head_mesh_index(self.meshes)

    @property
    def target_names(self) -> list[str]:
        """Every morph-target name, in first-seen order over the meshes."""
        names: dict[str, None] = {}
        for mesh in self.meshes:
            names.update(dict.fromkeys(mesh.targets))
        return list(names)

    @property
    def silence_target(self) -> str | None:
        """The target that receives alpha_0 (`viseme_sil`), or None when there is none."""
        return _find_target(self.target_names, SILENCE_TARGET)

    def missing_shapes(self, viseme_map) -> list[str]:
        """Classes 1..N of `viseme_map` that no morph target of this avatar realises."""
        names = self.target_names
        return [c for c in viseme_map.classes[1:] if _class_target(names, c, viseme_map) is None]

    def viseme_shape_names(self, viseme_map) -> list[str]:
        """The morph-target names that receive alpha_1..alpha_N, in class order."""
        names = self.target_names
        found = [_class_target(names, c, viseme_map) for c in viseme_map.classes[1:]]
        missing = [c for c, t in zip(viseme_map.classes[1:], found, strict=True) if t is None]
        if missing:
            raise AvalipsError(
                f"{self.source or self.name}: avatar cannot realise viseme set "
                f"'{viseme_map.name}': no morph target for {', '.join(missing)}"
                f" (it has {len(names)} targets: {_preview(names)})"
            )
        return found

    def landmark_vertices(self) -> np.ndarray:
        """[68] vertex indices into the landmark mesh; refuses an unannotated avatar."""
        if self.landmark_indices is None:
            raise AvalipsError(
                f"{self.source or self.name}: no landmark annotation: run "
                f"avalips avatar annotate {self.source or self.name}"
            )
        return self.landmark_indices

    def shape_positions(self, name: str | None) -> np.ndarray:
        """[V, 3] float64 landmark-mesh vertices of `base + target` (the base mesh for None)."""
        mesh = self.meshes[self.landmark_mesh]
        base = mesh.positions.astype(np.float64)
        if name is None or name not in mesh.targets:
            return base
        return base + mesh.targets[name]

    def projection(self, viseme_map) -> np.ndarray:
        """P [N+1, 68, 2] float64: Pr(B_j) for classes 0..N (DESIGN steps 4-5).

        B_0 is the `viseme_sil` shape when present, else the base mesh; B_j (j >= 1) is the
        base mesh plus the class's target at weight 1.
        """
        idx = self.landmark_vertices()
        shapes = [self.silence_target, *self.viseme_shape_names(viseme_map)]
        return np.stack([project(self.shape_positions(s), idx) for s in shapes])


def head_mesh_index(meshes: Sequence) -> int:
    """The head among an avatar's meshes: the largest one that carries morph targets (not an
    eye or the teeth, which share the head's target names but have far fewer vertices); the
    largest mesh when none has targets; 0 for no meshes."""
    if not meshes:
        return 0
    sizes = [len(m.positions) for m in meshes]
    moving = [i for i, m in enumerate(meshes) if getattr(m, "targets", None)]
    return max(moving or range(len(meshes)), key=lambda i: (sizes[i], -i))


def project(vertices: np.ndarray, landmark_indices: np.ndarray) -> np.ndarray:
    """Pr: [..., V, 3] vertices -> [..., 68, 2] frontal orthographic (x right, y up).

    The camera looks down -z, so the projection keeps x and y of the landmark vertices.
    """
    return np.asarray(vertices)[..., np.asarray(landmark_indices), :2]


def blend(
    avatar: Avatar, weights: Mapping[str, float] | tuple[Sequence[str], np.ndarray]
) -> list[np.ndarray]:
    """Mesh positions with morph targets applied: base + sum_k w_k delta_k.

    weights: {name: w}, or (names [K], array [..., K]); returns one [..., V, 3] float64 array
    per mesh. A name no mesh has raises AvalipsError; a mesh lacking a name is unmoved by it.
    """
    if isinstance(weights, Mapping):
        names, w = list(weights), np.array([float(v) for v in weights.values()])
    else:
        names, w = list(weights[0]), np.asarray(weights[1], dtype=np.float64)
    if w.shape[-1:] != (len(names),):
        raise AvalipsError(f"blend: {len(names)} names but weights of shape {w.shape}")
    unknown = sorted(set(names) - set(avatar.target_names))
    if unknown:
        raise AvalipsError(f"{avatar.source or avatar.name}: no morph target {', '.join(unknown)}")
    out = []
    for mesh in avatar.meshes:
        pos = np.broadcast_to(
            mesh.positions.astype(np.float64), w.shape[:-1] + mesh.positions.shape
        )
        pos = pos.copy()
        for k, name in enumerate(names):
            if name in mesh.targets:
                pos += w[..., k, None, None] * mesh.targets[name]
        out.append(pos)
    return out


def vertex_normals(positions: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[V, 3] float32 unit normals: area-weighted sum of the counter-clockwise face normals."""
    p = positions.astype(np.float64)
    fn = np.cross(p[faces[:, 1]] - p[faces[:, 0]], p[faces[:, 2]] - p[faces[:, 0]])
    n = np.zeros_like(p)
    for k in range(3):
        np.add.at(n, faces[:, k], fn)
    length = np.linalg.norm(n, axis=1, keepdims=True)
    return (n / np.where(length > 0, length, 1.0)).astype(np.float32)


def _find_target(names: Sequence[str], wanted: str) -> str | None:
    if wanted in names:
        return wanted
    lower = {n.lower(): n for n in names}
    return lower.get(wanted.lower())


def _class_target(names: Sequence[str], cls: str, viseme_map) -> str | None:
    # A target named exactly as the class realises it. For maps whose classes are Oculus
    # visemes, so does `viseme_<class>` (any case) or a VRM vowel; a class of another map
    # that happens to share a letter with an Oculus viseme (Jeffers-Barley's "E") does not.
    if cls in names:
        return cls
    if not set(viseme_map.classes) <= set(OCULUS_CLASSES):
        return None
    for c in (f"viseme_{cls}", *VRM_VOWELS.get(cls, ())):
        found = _find_target(names, c)
        if found is not None:
            return found
    return None


def _preview(names: Sequence[str], n: int = 8) -> str:
    return ", ".join(names[:n]) + (", ..." if len(names) > n else "") if names else "none"
