"""A folder of Wavefront OBJ files as one morph-target mesh.

`neutral.obj` is the base mesh; every other `<name>.obj` is the whole mesh in shape `<name>`
(same vertices, same order), stored as the delta from neutral. Faces come from neutral.obj
(polygons fan-split into triangles); texture coordinates and normals are not read. Only
regular files inside the folder are read (a link that leads out of it is refused), each
charged to the avatar memory budget (:mod:`avalips.avatar.safety`) before it is parsed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avalips.avatar import safety
from avalips.avatar.core import Mesh, vertex_normals
from avalips.core.errors import AvalipsError

NEUTRAL = "neutral.obj"


def _read_text(path: Path, folder: Path, budget: safety.Budget) -> bytes:
    """The bytes of one OBJ file of ``folder``: a regular file inside it, within budget."""
    if not safety.file_inside(folder, path):
        raise AvalipsError(f"{path}: a link that leads out of the avatar's folder")
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read ({exc.strerror})") from None
    safety.charge_obj_text(size, budget, str(path))
    raw = safety.read_regular(path, budget, str(path))
    budget.release(len(raw))  # a passing cost: charge_obj_text checked it with the parse
    return raw


def read_obj(
    path: Path, *, faces: bool = True, raw: bytes | None = None
) -> tuple[np.ndarray, np.ndarray | None]:
    """(positions [V, 3] float64, faces [F, 3] int32 or None) of one OBJ file (its bytes
    ``raw`` when already read)."""
    verts, tris = [], []
    if raw is None:
        raw = _read_text(path, path.parent, safety.Budget(path))
    lines = raw.decode("utf-8", errors="replace").splitlines()
    if not faces:
        fast = _vertices_only(lines)
        if fast is not None:
            lines = []
            verts = fast
    for lineno, line in enumerate(lines, 1):
        parts = line.split()
        if not parts:
            continue
        try:
            if parts[0] == "v":
                verts.append([float(x) for x in parts[1:4]])
                if len(verts[-1]) != 3:
                    raise ValueError("a vertex needs x y z")
            elif parts[0] == "f" and faces:
                corner = [int(p.split("/")[0]) for p in parts[1:]]
                if len(corner) < 3:
                    raise ValueError("a face needs 3 corners")
                if not all(-(2**31) < c < 2**31 for c in corner):
                    raise ValueError("a face refers to a vertex beyond 2^31")
                n = len(verts)
                corner = [c - 1 if c > 0 else n + c for c in corner]
                tris += [[corner[0], corner[k], corner[k + 1]] for k in range(1, len(corner) - 1)]
        except ValueError as exc:
            raise AvalipsError(
                f"{path}: line {lineno}: cannot parse '{line.strip()[:80]}' ({str(exc)[:80]})"
            ) from None
    if not len(verts):
        raise AvalipsError(f"{path}: no vertices")
    pos = np.array(verts, dtype=np.float64)
    bad = ~np.isfinite(pos).all(1)
    if bad.any():
        raise AvalipsError(f"{path}: vertex {int(np.flatnonzero(bad)[0]) + 1} is NaN or infinite")
    if not faces:
        return pos, None
    f = np.array(tris, dtype=np.int64).reshape(-1, 3)
    if f.size and (f.min() < 0 or f.max() >= len(pos)):
        raise AvalipsError(f"{path}: a face refers to a vertex outside 1..{len(pos)}")
    return pos, f.astype(np.int32)


def _vertices_only(lines: list[str]) -> np.ndarray | None:
    """[V, 3] from the `v x y z` lines in one numpy parse; None if any is not that simple."""
    rows = [line[2:] for line in lines if line.startswith("v ")]
    try:
        values = np.array(" ".join(rows).split(), dtype=np.float64)
    except ValueError:
        return None
    return values.reshape(-1, 3) if values.size == 3 * len(rows) else None


def read_obj_folder(folder: Path, *, budget: safety.Budget | None = None, digest=None) -> Mesh:
    """The folder's neutral.obj plus one morph target per other .obj file. ``budget``: the
    memory budget to charge; ``digest``: a hashlib object to update with every file's bytes
    (in name order)."""
    budget = budget or safety.Budget(folder)
    neutral_path = folder / NEUTRAL
    if not neutral_path.is_file():
        raise AvalipsError(f"{folder}: an OBJ avatar folder needs {NEUTRAL}")
    neutral_raw = _read_text(neutral_path, folder, budget)
    base, faces = read_obj(neutral_path, raw=neutral_raw)
    if faces is None or not len(faces):
        raise AvalipsError(f"{neutral_path}: no faces")
    budget.charge(base.nbytes + faces.nbytes * 3, str(neutral_path))
    targets = {}
    for path in sorted(folder.glob("*.obj")):
        if path.name == NEUTRAL:
            if digest is not None:
                digest.update(neutral_raw)
            continue
        raw = _read_text(path, folder, budget)
        if digest is not None:
            digest.update(raw)
        pos, _ = read_obj(path, faces=False, raw=raw)
        if len(pos) != len(base):
            raise AvalipsError(
                f"{path}: {len(pos)} vertices, but {NEUTRAL} has {len(base)} (a shape must "
                "have the same vertices as the neutral mesh)"
            )
        budget.charge(pos.nbytes // 2, str(path))
        targets[path.stem] = (pos - base).astype(np.float32)
    del neutral_raw
    return Mesh(
        name=folder.name,
        positions=base.astype(np.float32),
        faces=faces,
        normals=vertex_normals(base, faces),
        color=(0.8, 0.64, 0.55, 1.0),
        targets=targets,
    )
