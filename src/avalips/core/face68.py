"""The 68-point face (iBUG / Multi-PIE markup, 0-based): the landmark numbers every DESIGN
step uses, the projection ``g`` of step 5 and the lip error of step 10.

Arrays of landmarks are ``[..., 68, 2]``: pixels with y down from the video (step 3), avatar
units with y up once aligned (step 6).
"""

from __future__ import annotations

import numpy as np

from avalips.core.errors import AvalipsError

N_LANDMARKS = 68
# ICT-FaceKit's nine rigid landmarks (jaw ends, nose bridge and base, eye corners), the
# default subset of the alignment (DESIGN step 6)
RIGID_LANDMARKS: tuple[int, ...] = (0, 16, 28, 31, 35, 36, 39, 42, 45)
MOUTH = slice(48, 68)  # the 20 mouth landmarks the lip error is measured on (step 10)
EYE_OUTER = (36, 45)  # outer eye corners: the inter-ocular distance (the seed's 37 and 46)
# upper and lower inner-lip points facing each other (61-67, 62-66, 63-65): the mouth opening
INNER_LIP_PAIRS = ((61, 67), (62, 66), (63, 65))


def g(alpha: np.ndarray, P: np.ndarray) -> np.ndarray:
    """``g(α) = P_0 + Σ_{j≥1} α_j (P_j − P_0)`` (DESIGN step 5): ``alpha [..., N+1]``,
    ``P [N+1, 68, 2]`` → ``[..., 68, 2]``."""
    alpha = np.asarray(alpha)
    return P[0] + np.einsum("...j,jlc->...lc", alpha[..., 1:], P[1:] - P[0])


def iod(landmarks: np.ndarray) -> np.ndarray:
    """Inter-ocular distance ``‖l_36 − l_45‖`` of ``[..., 68, 2]`` → ``[...]``."""
    pts = np.asarray(landmarks)
    return np.linalg.norm(pts[..., EYE_OUTER[0], :] - pts[..., EYE_OUTER[1], :], axis=-1)


def lip_error_frames(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Per-frame lip error in percent of IOD: ``pred, truth [F, 68, 2]`` → ``[F]``."""
    d = np.linalg.norm(pred[:, MOUTH] - truth[:, MOUTH], axis=-1).mean(axis=-1)
    return 100.0 * d / iod(truth)


def seed_lip_error_frames(pred: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """The seed's literal form per frame: ``‖l − l̂‖_2`` over the 40 mouth values / IOD, %."""
    diff = (pred[:, MOUTH] - truth[:, MOUTH]).reshape(len(truth), -1)
    return 100.0 * np.linalg.norm(diff, axis=-1) / iod(truth)


def lip_error(pred: np.ndarray, truth: np.ndarray, valid: np.ndarray | None = None) -> float:
    """Mean lip error (% IOD) over the valid frames of ``[F, 68, 2]`` arrays."""
    e = lip_error_frames(pred, truth)
    v = np.isfinite(e) if valid is None else (np.asarray(valid, bool) & np.isfinite(e))
    if not v.any():
        raise AvalipsError("no valid frames to measure the lip error on")
    return float(e[v].mean())
