"""`load_avatar`: any avatar file people have, as an `Avatar` ready for the projection.

Naming schemes: Oculus `viseme_*` (Ready Player Me, TalkingHead), VRM vowels (`A I U E O` or
`aa ih ou ee oh`), and ARKit-52-only avatars, whose `viseme_*` targets are then mixed from
the ARKit recipe at load time (listed in `Avatar.synthesized`). Landmarks come from a JSON
beside the avatar (`<avatar>.landmarks.json`, as `avalips avatar annotate` writes it; for an
OBJ folder also `<folder>/landmarks.json`), else from glTF extras; the JSON wins. An
unannotated avatar's `landmark_mesh` is its head (`head_mesh_index`: the largest mesh with
morph targets), the mesh an annotation will put the landmarks on.
"""

from __future__ import annotations

import hashlib
import json
from importlib import resources
from pathlib import Path

import numpy as np

from avalips.avatar import safety
from avalips.avatar.core import Avatar, head_mesh_index
from avalips.avatar.gltf import read_gltf
from avalips.avatar.obj import read_obj_folder
from avalips.avatar.recipe import DEFAULT_RECIPE, Recipe, arkit_coverage, load_recipe, mix_targets
from avalips.core.errors import AvalipsError
from avalips.core.face68 import N_LANDMARKS, RIGID_LANDMARKS

DEFAULT_AVATAR = "default"
MAX_LANDMARK_JSON = 1 << 20  # bytes: 68 indices and a mesh name need a few hundred


def default_avatar_path() -> Path:
    """The ICT-FaceKit avatar shipped in the package."""
    return Path(str(resources.files("avalips") / "data" / "avatars" / "default.glb"))


def landmarks_path(path: Path) -> Path:
    """Where the landmark JSON of an avatar lives: `<avatar>.landmarks.json` beside it."""
    return (
        path.with_name(path.name + ".landmarks.json")
        if path.is_dir()
        else path.with_suffix(".landmarks.json")
    )


def as_avatar(avatar) -> Avatar:
    """``avatar`` itself when it is already loaded, else :func:`load_avatar` of the path or
    packaged name."""
    return load_avatar(avatar) if isinstance(avatar, (str, Path)) else avatar


def load_avatar(path_or_name: str | Path = DEFAULT_AVATAR, *, recipe=None) -> Avatar:
    """Load a .glb/.gltf, an OBJ folder (or its neutral.obj), or "default".

    recipe: the ARKit recipe used to build visemes for ARKit-only avatars (default: the
    shipped oculus15_from_arkit).
    """
    name = str(path_or_name)
    path = default_avatar_path() if name == DEFAULT_AVATAR else Path(path_or_name)
    if path.is_file() and path.suffix.lower() == ".obj":
        path = path.parent
    if not path.exists():
        raise AvalipsError(f"{path}: avatar not found")
    annotation, ann_file = None, None
    budget = safety.Budget(path)
    digest = hashlib.sha256()
    if path.is_dir():
        meshes = [read_obj_folder(path, budget=budget, digest=digest)]
        for cand in (path / "landmarks.json", landmarks_path(path)):
            if cand.is_file():
                ann_file = cand
                break
    elif path.suffix.lower() in (".glb", ".gltf"):
        content = read_gltf(path, budget=budget, digest=digest)
        meshes, annotation = content.meshes, content.landmarks
        cand = landmarks_path(path)
        ann_file = cand if cand.is_file() else None
    else:
        raise AvalipsError(f"{path}: not an avatar (expected .glb, .gltf or a folder of .obj)")
    if ann_file is not None:
        annotation = _read_annotation_json(ann_file, budget, digest)
    avatar = Avatar(
        name=DEFAULT_AVATAR if name == DEFAULT_AVATAR else path.stem,
        meshes=meshes,
        source=str(path),
        sha256=digest.hexdigest(),
    )
    if annotation is not None:
        _apply_annotation(avatar, annotation, ann_file or path)
    _synthesize_visemes(avatar, recipe)
    return avatar


def _read_annotation_json(path: Path, budget: safety.Budget, digest) -> dict:
    raw = safety.read_regular(path, budget, f"{path}: landmark JSON", limit=MAX_LANDMARK_JSON)
    digest.update(raw)
    safety.check_json(raw, budget, str(path))
    try:
        data = json.loads(raw)
    except (ValueError, RecursionError) as exc:
        raise AvalipsError(f"{path}: cannot read landmark JSON ({exc})") from None
    if not isinstance(data, dict):
        raise AvalipsError(f"{path}: landmark JSON must be an object with 'landmarks'")
    return {k: data.get(k) for k in ("landmarks", "rigid", "mesh")}


def _apply_annotation(avatar: Avatar, ann: dict, where: Path) -> None:
    names = [m.name for m in avatar.meshes]
    mesh_name = ann.get("mesh")
    if mesh_name is None:
        index = head_mesh_index(avatar.meshes)
    elif mesh_name in names:
        index = names.index(mesh_name)
    else:
        raise AvalipsError(f"{where}: landmark mesh '{mesh_name}' not in the avatar ({names})")
    marks = ann.get("landmarks")
    n = avatar.meshes[index].n_vertices
    if not isinstance(marks, list) or len(marks) != N_LANDMARKS:
        got = len(marks) if isinstance(marks, list) else type(marks).__name__
        raise AvalipsError(f"{where}: 'landmarks' must list {N_LANDMARKS} vertices, got {got}")
    if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < n for i in marks):
        raise AvalipsError(f"{where}: landmark vertex indices must be integers in 0..{n - 1}")
    rigid = ann.get("rigid") or list(RIGID_LANDMARKS)
    if (
        not isinstance(rigid, list)
        or len(rigid) < 2
        or not all(isinstance(i, int) and not isinstance(i, bool) for i in rigid)
        or not all(0 <= i < N_LANDMARKS for i in rigid)
    ):
        raise AvalipsError(f"{where}: 'rigid' must list at least 2 landmark numbers in 0..67")
    avatar.landmark_mesh = index
    avatar.landmark_indices = np.array(marks, dtype=np.int64)
    avatar.rigid_landmarks = tuple(sorted(int(i) for i in rigid))


def _synthesize_visemes(avatar: Avatar, recipe) -> None:
    """ARKit-only avatars: add `viseme_*` targets mixed from the recipe to every mesh."""
    names = avatar.target_names
    if any(n.lower().startswith("viseme_") for n in names):
        return
    if "jawOpen" not in arkit_coverage(names):
        return
    recipe = recipe if isinstance(recipe, Recipe) else load_recipe(recipe or DEFAULT_RECIPE)
    added: list[str] = []
    for mesh in avatar.meshes:
        mixed = mix_targets(mesh.targets, recipe, mesh.n_vertices)
        mesh.targets.update(mixed)
        added += [k for k in mixed if k not in added]
    avatar.synthesized = tuple(added)
