"""Avatars: meshes with morph targets, the landmark projection `g`, loaders (DESIGN 4-5).

numpy only: no renderer, no torch.
"""

from avalips.avatar.core import (
    OCULUS_CLASSES,
    SILENCE_TARGET,
    Avatar,
    Mesh,
    blend,
    head_mesh_index,
    project,
    vertex_normals,
)
from avalips.avatar.gltf import read_gltf, write_glb
from avalips.avatar.load import (
    DEFAULT_AVATAR,
    as_avatar,
    default_avatar_path,
    landmarks_path,
    load_avatar,
)
from avalips.avatar.recipe import (
    ARKIT_NAMES,
    DEFAULT_RECIPE,
    Recipe,
    load_recipe,
    mix_targets,
    visemes_to_arkit,
)
from avalips.core.face68 import N_LANDMARKS, RIGID_LANDMARKS, g

__all__ = [
    "ARKIT_NAMES",
    "Avatar",
    "DEFAULT_AVATAR",
    "DEFAULT_RECIPE",
    "Mesh",
    "N_LANDMARKS",
    "OCULUS_CLASSES",
    "RIGID_LANDMARKS",
    "Recipe",
    "SILENCE_TARGET",
    "as_avatar",
    "blend",
    "default_avatar_path",
    "g",
    "head_mesh_index",
    "landmarks_path",
    "load_avatar",
    "load_recipe",
    "mix_targets",
    "project",
    "read_gltf",
    "vertex_normals",
    "visemes_to_arkit",
    "write_glb",
]
