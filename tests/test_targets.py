"""DESIGN step 6 targets: rest-shape normalisation and its fallback, on synthetic faces."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from avalips.training.targets import MIN_REST_FRAMES, make_targets, rest_mask


def _to_pixels(shape_up: np.ndarray, scale: float, angle: float, shift) -> np.ndarray:
    """A y-up face placed in an image: rotate, scale, translate, flip to y down."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, -s], [s, c]])
    return (scale * shape_up @ rot.T + shift) * np.array([1.0, -1.0])


def _speaker(rng, neutral, n_rest_each, speaker="s1", n_utt=3):
    identity = rng.normal(0, 0.05, neutral.shape)  # the speaker's own face vs the avatar's
    identity[[0, 16, 28, 31, 35, 36, 39, 42, 45]] = 0  # rigid points agree, so alignment is exact
    rest = neutral + identity
    records = []
    for i in range(n_utt):
        frames, phones = [], []
        for t in range(20):
            silent = t < n_rest_each or t >= 20 - 0  # leading silence only
            motion = np.zeros_like(neutral)
            if not silent:
                motion[48:68, 1] = -0.1 * abs(np.sin(t))  # mouth opens and closes
            frames.append(_to_pixels(rest + motion, 100 + 10 * i, 0.05 * i, [180, 140]))
            phones.append(0 if silent else 5)
        records.append(
            SimpleNamespace(
                id=f"{speaker}_{i}",
                speaker=speaker,
                landmarks=np.array(frames, dtype=np.float32),
                valid=np.ones(20, bool),
                phones=np.array(phones, np.int16),
            )
        )
    return records, rest


def test_rest_mask_keeps_80_ms_from_speech():
    phones = np.array([0, 0, 0, 0, 3, 0, 0, 0, 0, 0])
    # 80 ms = 2 frames: frames 2,3 and 5,6 are too close to the speech frame 4
    expect = np.array([1, 1, 0, 0, 0, 0, 0, 1, 1, 1], bool)
    np.testing.assert_array_equal(rest_mask(phones, np.ones(10, bool)), expect)


def test_rest_normalisation_maps_rest_frames_to_neutral():
    rng = np.random.default_rng(0)
    neutral = rng.normal(0, 1, (68, 2))
    records, _ = _speaker(rng, neutral, n_rest_each=6)
    targets, norms = make_targets(records, neutral, normalisation="rest")
    assert not norms["s1"].fallback
    assert norms["s1"].rest_frames == 3 * 4  # 6 silent frames, the last 2 within 80 ms
    for r in records:
        rest = rest_mask(r.phones, r.valid)
        np.testing.assert_allclose(
            targets[r.id][rest], np.broadcast_to(neutral, (rest.sum(), 68, 2)), atol=1e-5
        )
        # the motion survives: a speech frame differs from neutral by exactly the motion
        t = 10
        np.testing.assert_allclose(
            targets[r.id][t, 48:68, 1] - neutral[48:68, 1], -0.1 * abs(np.sin(t)), atol=1e-5
        )


def test_mean_normalisation_differs_and_none_keeps_identity():
    rng = np.random.default_rng(1)
    neutral = rng.normal(0, 1, (68, 2))
    records, rest = _speaker(rng, neutral, n_rest_each=6)
    mean_t, _ = make_targets(records, neutral, normalisation="mean")
    none_t, _ = make_targets(records, neutral, normalisation="none")
    r = records[0]
    # without normalisation a rest frame is the speaker's own face, aligned
    np.testing.assert_allclose(none_t[r.id][0], rest, atol=1e-5)
    # the mean over all frames includes the open mouth: a rest frame's mouth sits above neutral
    # by the mean opening (14 of 20 frames open, by 0.1 |sin t| on average)
    opening = np.mean([0.1 * abs(np.sin(t)) for t in range(6, 20)]) * 14 / 20
    np.testing.assert_allclose(mean_t[r.id][0, 48:68, 1] - neutral[48:68, 1], opening, atol=1e-5)


def test_fewer_than_five_rest_frames_falls_back_to_the_mean_and_says_so():
    rng = np.random.default_rng(2)
    neutral = rng.normal(0, 1, (68, 2))
    # 3 silent frames per utterance, the last 2 too close to speech: 1 rest frame each
    records, _ = _speaker(rng, neutral, n_rest_each=3)
    targets, norms = make_targets(records, neutral, normalisation="rest")
    assert norms["s1"].rest_frames == 3 < MIN_REST_FRAMES
    assert norms["s1"].fallback and norms["s1"].to_dict()["fallback"] is True
    allv = np.concatenate([targets[r.id] for r in records])
    np.testing.assert_allclose(allv.mean(axis=0), neutral, atol=1e-5)
