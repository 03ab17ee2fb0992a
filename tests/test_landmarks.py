"""Landmarks (DESIGN step 3) on real GRID video: frame counts, geometry, box reuse, cuts."""

from __future__ import annotations

import av
import numpy as np
import pytest

from avalips.core.errors import AvalipsError
from avalips.training.landmarks import expected_frame_count, iter_gray_frames, track_video

pytest.importorskip("dlib")


@pytest.fixture(scope="module")
def bbaf2n(grid_dir):
    return grid_dir / "s1" / "bbaf2n.mkv"


@pytest.fixture(scope="module")
def track(bbaf2n):
    return track_video(bbaf2n)


def test_every_frame_decoded_and_matches_container(grid_dir, track):
    # README of the data: 75 frames per clip, 74 for lrae3s (the container says the same)
    assert track.n_frames == 75 == expected_frame_count(grid_dir / "s1" / "bbaf2n.mkv")
    assert expected_frame_count(grid_dir / "s1" / "lrae3s.mkv") == 74
    assert track_video(grid_dir / "s1" / "lrae3s.mkv").n_frames == 74


def test_landmarks_fall_on_the_face(track):
    assert track.valid.all() and track.size == (360, 288)
    assert track.landmarks.shape == (75, 68, 2) and track.landmarks.dtype == np.float32
    lm, box = track.landmarks, track.boxes
    eyes_y = lm[:, 36:48, 1].mean(1)
    mouth_y = lm[:, 48:68, 1].mean(1)
    nose_y = lm[:, 27:36, 1].mean(1)
    chin_y = lm[:, 8, 1]
    assert (eyes_y < nose_y).all() and (nose_y < mouth_y).all() and (mouth_y < chin_y).all()
    # right eye (36-41, image left) left of the left eye (42-47): not mirrored
    assert (lm[:, 36:42, 0].mean(1) < lm[:, 42:48, 0].mean(1)).all()
    # eyes and mouth inside the detected box; mouth in its lower third
    for part in (slice(36, 48), slice(48, 68)):
        pts = lm[:, part]
        assert (pts[..., 0] > box[:, None, 0]).all() and (pts[..., 0] < box[:, None, 2]).all()
        assert (pts[..., 1] > box[:, None, 1]).all() and (pts[..., 1] < box[:, None, 3]).all()
    rel = (mouth_y - box[:, 1]) / (box[:, 3] - box[:, 1])
    assert (rel > 2 / 3).all()


def test_box_reuse_matches_detecting_every_frame(bbaf2n, track):
    # NOTES: box reuse every 10th frame is within 0.07 px mean (0.67 px max) of detecting on
    # every frame on GRID s1; allow a little for another clip
    every = track_video(bbaf2n, detect_every=1)
    d = np.linalg.norm(track.landmarks - every.landmarks, axis=-1)
    assert track.detections < every.detections / 5
    assert d.mean() < 0.3 and d.max() < 2.0


def test_corrupt_grey_frames_are_invalid(grid_dir):
    # bbizzn starts with 12 grey, damaged frames (NOTES)
    tr = track_video(grid_dir / "s1" / "bbizzn.mkv")
    assert not tr.valid[:12].any() and tr.valid[12:].all()
    assert np.isnan(tr.landmarks[:12]).all() and not np.isnan(tr.landmarks[12:]).any()


def _write_video(path, frames):
    with av.open(str(path), "w") as c:
        s = c.add_stream("mpeg4", rate=25)
        s.width, s.height, s.pix_fmt = frames[0].shape[1], frames[0].shape[0], "yuv420p"
        s.options = {"qscale": "2"}
        for g in frames:
            f = av.VideoFrame.from_ndarray(np.repeat(g[..., None], 3, axis=2), format="rgb24")
            for p in s.encode(f):
                c.mux(p)
        for p in s.encode():
            c.mux(p)


def test_no_stale_box_across_a_cut(tmp_path, bbaf2n):
    # a cut to grey at frame 23 (between scheduled detections at 20 and 30), back at 35
    frames = [g for _, g in iter_gray_frames(bbaf2n)][:50]
    frames = frames[:23] + [np.full_like(frames[0], 110)] * 12 + frames[35:]
    path = tmp_path / "cut.avi"
    _write_video(path, frames)
    tr = track_video(path)
    assert tr.n_frames == 50
    assert tr.valid[:23].all() and not tr.valid[23:35].any() and tr.valid[35:].all()


def test_bad_files(tmp_path, bbaf2n):
    junk = tmp_path / "junk.mkv"
    junk.write_bytes(b"not a video at all" * 100)
    with pytest.raises(AvalipsError, match="junk.mkv"):
        track_video(junk)
    cut = tmp_path / "truncated.mkv"
    cut.write_bytes(bbaf2n.read_bytes()[: bbaf2n.stat().st_size // 2])
    with pytest.raises(AvalipsError, match="truncated"):
        track_video(cut)
