"""procrustes: similarity alignment recovers known transforms and never reflects."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from avalips.core.procrustes import RIGID_LANDMARKS, align, apply_similarity, fit_similarity


def _rot(theta):
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


def _random_similarities(rng, f):
    scale = rng.uniform(0.3, 3.0, f)
    theta = rng.uniform(-np.pi, np.pi, f)
    trans = rng.uniform(-50, 50, (f, 2))
    return scale, theta, trans


def test_random_similarity_plus_noise_is_recovered():
    rng = np.random.default_rng(7)
    f, p = 40, 68
    src = rng.normal(size=(f, p, 2)) * 10
    scale, theta, trans = _random_similarities(rng, f)
    clean = apply_similarity(src, scale, _rot(theta), trans)
    for noise, tol in [(0.0, 1e-9), (0.05, 2e-2)]:
        dst = clean + rng.normal(size=clean.shape) * noise * scale[:, None, None]
        s, r, b = fit_similarity(src, dst)
        np.testing.assert_allclose(s, scale, rtol=tol)
        got = np.arctan2(r[:, 1, 0], r[:, 0, 0])
        np.testing.assert_allclose(np.angle(np.exp(1j * (got - theta))), 0, atol=tol)
        np.testing.assert_allclose(b, trans, atol=tol * 50)
        np.testing.assert_allclose(np.linalg.det(r), 1.0, atol=1e-12)


def _best_rotation_residual(src, dst):
    """Least-squares residual of the best proper similarity, by the 2-D closed form
    (rotation angle = atan2 of the summed cross and dot products)."""
    xs, xd = src - src.mean(0), dst - dst.mean(0)
    dot = (xs * xd).sum()
    cross = (xs[:, 0] * xd[:, 1] - xs[:, 1] * xd[:, 0]).sum()
    scale = np.hypot(dot, cross) / (xs**2).sum()
    fitted = scale * xs @ _rot(np.arctan2(cross, dot)).T
    return ((fitted - xd) ** 2).sum()


def test_reflected_input_is_not_answered_with_a_reflection():
    rng = np.random.default_rng(3)
    dst = rng.normal(size=(9, 2)) * 5
    # a mirror image of dst, then moved: the best orthogonal map back is a reflection
    src = (dst * [-1, 1]) @ _rot(0.7).T * 1.8 + [3.0, -2.0]
    s, r, b = fit_similarity(src[None], dst)
    assert np.linalg.det(r[0]) == pytest.approx(1.0)
    residual = ((apply_similarity(src[None], s, r, b)[0] - dst) ** 2).sum()
    assert residual == pytest.approx(_best_rotation_residual(src, dst), rel=1e-9)
    assert residual > 1.0  # a reflection would have fitted exactly; we did not use one
    # and no rotation angle does better than the one found
    for theta in np.linspace(-np.pi, np.pi, 721):
        rt = _rot(theta)
        xs = src - src.mean(0)
        xd = dst - dst.mean(0)
        y = xs @ rt.T
        k = (y * xd).sum() / (y**2).sum()
        assert ((k * y - xd) ** 2).sum() >= residual - 1e-9


def test_nan_frames_stay_nan_and_others_are_aligned():
    rng = np.random.default_rng(11)
    f = 6
    dst = rng.normal(size=(68, 2)) * 20
    scale, theta, trans = _random_similarities(rng, f)
    # src = the inverse transform of dst, so aligning it must give dst back
    inv_r = _rot(-theta)
    src = np.einsum("fij,fpj->fpi", inv_r, dst[None] - trans[:, None]) / scale[:, None, None]
    src[[1, 4]] = np.nan
    src[2, 5] = np.nan  # a NaN outside the rigid set: only that point is NaN
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        out = align(src, dst)
        s, r, b = fit_similarity(src[:, list(RIGID_LANDMARKS)], dst[list(RIGID_LANDMARKS)])
    assert np.isnan(out[[1, 4]]).all() and np.isnan(s[[1, 4]]).all() and np.isnan(r[[1, 4]]).all()
    good = [0, 3, 5]
    np.testing.assert_allclose(out[good], np.broadcast_to(dst, (3, 68, 2)), atol=1e-9)
    assert np.isnan(out[2, 5]).all()
    np.testing.assert_allclose(np.delete(out[2], 5, axis=0), np.delete(dst, 5, axis=0), atol=1e-9)


def test_estimated_on_the_subset_applied_to_all():
    rng = np.random.default_rng(5)
    dst = rng.normal(size=(68, 2)) * 10
    scale, theta, trans = 1.7, 0.4, np.array([5.0, -1.0])
    src = (dst - trans) @ _rot(-theta).T / scale
    moved = src.copy()
    moved[48:68] += rng.normal(size=(20, 2))  # the mouth moves; the rigid points do not
    out = align(moved, dst)  # single frame in, single frame out
    rigid = list(RIGID_LANDMARKS)
    np.testing.assert_allclose(out[rigid], dst[rigid], atol=1e-9)
    expect_mouth = scale * moved[48:68] @ _rot(theta).T + trans
    np.testing.assert_allclose(out[48:68], expect_mouth, atol=1e-9)
    # on all 68 the mouth's motion pulls the fit: the rigid points no longer land exactly
    loose = align(moved, dst, subset=None)
    assert np.abs(loose[rigid] - dst[rigid]).max() > 1e-3


def test_degenerate_frames_give_nan():
    src = np.zeros((2, 9, 2))
    src[1] = np.random.default_rng(0).normal(size=(9, 2))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        s, r, b = fit_similarity(src, src[1])
    assert np.isnan(s[0]) and np.isnan(r[0]).all() and np.isnan(b[0]).all()
    assert s[1] == pytest.approx(1.0) and np.allclose(r[1], np.eye(2))
    empty = fit_similarity(np.full((3, 9, 2), np.nan), src[1])
    assert all(np.isnan(a).all() for a in empty)
