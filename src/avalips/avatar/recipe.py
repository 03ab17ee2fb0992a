"""Visemes as mixes of ARKit blendshapes: the recipe, and its expansion for ARKit engines.

A recipe gives each Oculus viseme as non-negative weights of ARKit's 52 canonical shapes. It
builds viseme targets for ARKit-only avatars, and turns viseme weights into ARKit weights for
exporters (Live Link Face CSV). The shipped recipe is `data/avatars/oculus15_from_arkit.json`,
written by tools/build_default_avatar.py (the upstream starting recipe plus the corrections
made by eye, each recorded in that script).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from avalips.core.errors import AvalipsError

# ARKit's 52 blendshapes in the order Live Link Face writes its CSV columns.
ARKIT_NAMES = (
    "eyeBlinkLeft", "eyeLookDownLeft", "eyeLookInLeft", "eyeLookOutLeft", "eyeLookUpLeft",
    "eyeSquintLeft", "eyeWideLeft", "eyeBlinkRight", "eyeLookDownRight", "eyeLookInRight",
    "eyeLookOutRight", "eyeLookUpRight", "eyeSquintRight", "eyeWideRight", "jawForward",
    "jawRight", "jawLeft", "jawOpen", "mouthClose", "mouthFunnel", "mouthPucker", "mouthRight",
    "mouthLeft", "mouthSmileLeft", "mouthSmileRight", "mouthFrownLeft", "mouthFrownRight",
    "mouthDimpleLeft", "mouthDimpleRight", "mouthStretchLeft", "mouthStretchRight",
    "mouthRollLower", "mouthRollUpper", "mouthShrugLower", "mouthShrugUpper", "mouthPressLeft",
    "mouthPressRight", "mouthLowerDownLeft", "mouthLowerDownRight", "mouthUpperUpLeft",
    "mouthUpperUpRight", "browDownLeft", "browDownRight", "browInnerUp", "browOuterUpLeft",
    "browOuterUpRight", "cheekPuff", "cheekSquintLeft", "cheekSquintRight", "noseSneerLeft",
    "noseSneerRight", "tongueOut",
)  # fmt: skip
DEFAULT_RECIPE = "oculus15_from_arkit"


@dataclass(frozen=True)
class Recipe:
    """name; visemes: viseme class -> {ARKit name: weight >= 0} ('sil' is empty); source."""

    name: str
    visemes: dict[str, dict[str, float]]
    source: str = ""

    def to_dict(self) -> dict:
        return {"name": self.name, "source": self.source, "visemes": self.visemes}


def load_recipe(name_or_path: str | Path = DEFAULT_RECIPE) -> Recipe:
    """A packaged recipe by name, or a recipe JSON file; validated (names, weights)."""
    path = Path(name_or_path)
    if path.suffix == ".json" or path.exists():
        try:
            text = path.read_text()
        except OSError as exc:
            raise AvalipsError(f"{path}: cannot read recipe ({exc.strerror})") from None
        where = str(path)
    else:
        res = resources.files("avalips") / "data" / "avatars" / f"{name_or_path}.json"
        if not res.is_file():
            raise AvalipsError(f"unknown recipe '{name_or_path}' (known: {DEFAULT_RECIPE})")
        text, where = res.read_text(), str(name_or_path)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise AvalipsError(f"{where}: recipe is not valid JSON ({exc})") from None
    visemes = data.get("visemes") if isinstance(data, dict) else None
    if not isinstance(visemes, dict):
        raise AvalipsError(f"{where}: recipe has no 'visemes' object")
    clean: dict[str, dict[str, float]] = {}
    for vis, mix in visemes.items():
        if not isinstance(mix, dict):
            raise AvalipsError(f"{where}: viseme '{vis}' is not an object of ARKit weights")
        for shape, w in mix.items():
            if shape not in ARKIT_NAMES:
                raise AvalipsError(f"{where}: viseme '{vis}' uses '{shape}', not an ARKit name")
            if not isinstance(w, (int, float)) or not np.isfinite(w) or w < 0:
                raise AvalipsError(f"{where}: viseme '{vis}' weight of '{shape}' is {w!r}")
        clean[vis] = {s: float(w) for s, w in mix.items()}
    return Recipe(
        name=str(data.get("name", path.stem)), visemes=clean, source=data.get("about", "")
    )


def recipe_matrix(viseme_names: list[str], recipe: Recipe) -> np.ndarray:
    """[N, 52] weights of ARKIT_NAMES per viseme; names may carry the `viseme_` prefix."""
    m = np.zeros((len(viseme_names), len(ARKIT_NAMES)))
    for i, name in enumerate(viseme_names):
        cls = name[len("viseme_") :] if name.startswith("viseme_") else name
        if cls not in recipe.visemes:
            raise AvalipsError(f"recipe '{recipe.name}' has no viseme '{name}'")
        for shape, w in recipe.visemes[cls].items():
            m[i, ARKIT_NAMES.index(shape)] = w
    return m


def visemes_to_arkit(
    weights: np.ndarray, viseme_names: list[str], recipe: Recipe | str | None = None
) -> tuple[list[str], np.ndarray]:
    """Viseme weights [T, N] -> (ARKIT_NAMES, [T, 52]) = weights @ recipe, clipped to [0, 1]."""
    recipe = load_recipe(recipe or DEFAULT_RECIPE) if not isinstance(recipe, Recipe) else recipe
    weights = np.asarray(weights, dtype=np.float64)
    if weights.ndim != 2 or weights.shape[1] != len(viseme_names):
        raise AvalipsError(
            f"visemes_to_arkit: weights of shape {weights.shape} for {len(viseme_names)} names"
        )
    arkit = np.clip(weights @ recipe_matrix(viseme_names, recipe), 0.0, 1.0)
    return list(ARKIT_NAMES), arkit.astype(np.float32)


def arkit_delta(targets: dict[str, np.ndarray], name: str) -> np.ndarray | None:
    """The delta of ARKit shape `name` among `targets`, under ARKit or ICT-FaceKit naming.

    ICT writes the side as a suffix (mouthSmile_L == mouthSmileLeft) and splits browInnerUp
    and cheekPuff into halves (summed here). None when the avatar lacks the shape.
    """
    if name in targets:
        return targets[name]
    for side, suffix in (("Left", "_L"), ("Right", "_R")):
        if name.endswith(side) and name[: -len(side)] + suffix in targets:
            return targets[name[: -len(side)] + suffix]
    halves = [targets.get(name + s) for s in ("_L", "_R")]
    if all(h is not None for h in halves):
        return halves[0] + halves[1]
    return None


def mix_targets(
    targets: dict[str, np.ndarray], recipe: Recipe, n_vertices: int
) -> dict[str, np.ndarray]:
    """`viseme_<cls>` deltas [V, 3] float32 as the recipe's mixes of one mesh's ARKit targets.

    Shapes the mesh lacks are dropped from a mix (ICT has no tongueOut); 'sil' and other
    empty mixes give no target (class 0 is the base mesh).
    """
    out = {}
    for cls, mix in recipe.visemes.items():
        if not mix:
            continue
        delta = np.zeros((n_vertices, 3))
        for shape, w in mix.items():
            d = arkit_delta(targets, shape)
            if d is not None:
                delta += w * d
        out[f"viseme_{cls}"] = delta.astype(np.float32)
    return out


def arkit_coverage(names: list[str]) -> list[str]:
    """The ARKit shapes present among `names` (canonical or ICT-style)."""
    dummy = dict.fromkeys(names, 0)
    return [a for a in ARKIT_NAMES if arkit_delta(dummy, a) is not None]
