"""Similarity alignment of 2-D landmarks (DESIGN step 6).

Per frame, the translation ``b``, scale ``d`` and rotation ``R`` (a proper rotation, never a
reflection) that map a frame's chosen points onto the target's in the least-squares sense:
Kabsch/Umeyama with the determinant sign fixed. The transform is ``y = d * R @ x + b``, for
row vectors ``y = d * x @ R.T + b``. Frames with any NaN among the chosen points (no face)
give NaN transforms and NaN aligned points, without warnings.
"""

from __future__ import annotations

import numpy as np

from avalips.core.face68 import RIGID_LANDMARKS


def fit_similarity(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least-squares similarity from ``src [F, P, 2]`` onto ``dst [P, 2]`` or ``[F, P, 2]``.

    Returns ``(scale [F], rot [F, 2, 2], trans [F, 2])`` with ``det(rot) = +1``; minimises
    ``sum_p |scale * rot @ src[f, p] + trans - dst[f, p]|^2``. Frames whose points (or target)
    hold NaN, or whose points all coincide, get NaN.
    """
    src = np.asarray(src, dtype=np.float64)
    if src.ndim != 3 or src.shape[-1] != 2:
        raise ValueError(f"src must be [F, P, 2], got {src.shape}")
    dst = np.broadcast_to(np.asarray(dst, dtype=np.float64), src.shape)
    f = src.shape[0]
    scale = np.full(f, np.nan)
    rot = np.full((f, 2, 2), np.nan)
    trans = np.full((f, 2), np.nan)

    ok = np.isfinite(src).all(axis=(1, 2)) & np.isfinite(dst).all(axis=(1, 2))
    s, d = src[ok], dst[ok]
    mu_s, mu_d = s.mean(axis=1), d.mean(axis=1)
    xs, xd = s - mu_s[:, None], d - mu_d[:, None]
    var_s = (xs**2).sum(axis=(1, 2))
    ok_var = var_s > 0
    # Kabsch: SVD of the cross-covariance; flip the last singular direction if the best
    # orthogonal map would be a reflection
    cov = np.einsum("fpi,fpj->fij", xd, xs)  # [F, 2, 2] = sum_p xd_p xs_p^T
    u, sv, vt = np.linalg.svd(cov)
    sign = np.sign(np.linalg.det(u @ vt))
    sign[sign == 0] = 1.0
    fix = np.stack([np.ones_like(sign), sign], axis=1)  # diag(1, sign)
    r = (u * fix[:, None, :]) @ vt
    with np.errstate(divide="ignore", invalid="ignore"):
        sc = (sv * fix).sum(axis=1) / var_s
    b = mu_d - sc[:, None] * np.einsum("fij,fj->fi", r, mu_s)

    idx = np.flatnonzero(ok)[ok_var]
    scale[idx] = sc[ok_var]
    rot[idx] = r[ok_var]
    trans[idx] = b[ok_var]
    return scale, rot, trans


def apply_similarity(
    points: np.ndarray, scale: np.ndarray, rot: np.ndarray, trans: np.ndarray
) -> np.ndarray:
    """``scale * rot @ p + trans`` for every point ``p`` of ``points [F, P, 2]``: ``[F, P, 2]``."""
    points = np.asarray(points, dtype=np.float64)
    return scale[:, None, None] * np.einsum("fij,fpj->fpi", rot, points) + trans[:, None, :]


def align(
    src: np.ndarray, dst: np.ndarray, subset: tuple[int, ...] | None = RIGID_LANDMARKS
) -> np.ndarray:
    """Put every frame of ``src [F, 68, 2]`` in ``dst``'s frame: ``[F, 68, 2]`` float64.

    The similarity is estimated on the landmarks in ``subset`` (None: all of them) against
    the same landmarks of ``dst [68, 2]`` and applied to all. NaN frames stay NaN. A single
    frame ``[68, 2]`` gives ``[68, 2]``. Callers flip image y first (``src * [1, -1]``).
    """
    src = np.asarray(src, dtype=np.float64)
    single = src.ndim == 2
    if single:
        src = src[None]
    dst = np.asarray(dst, dtype=np.float64)
    if dst.shape != src.shape[1:]:
        raise ValueError(f"dst must be {src.shape[1:]}, got {dst.shape}")
    pick = slice(None) if subset is None else list(subset)
    scale, rot, trans = fit_similarity(src[:, pick], dst[pick])
    out = apply_similarity(src, scale, rot, trans)
    return out[0] if single else out
