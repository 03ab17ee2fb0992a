"""Video landmarks (DESIGN step 3): every decoded frame → 68 points in pixels, y down.

Every frame is decoded (PyAV); the face is detected with dlib's HOG detector (upsample 0)
on every ``DETECT_EVERY``-th frame and its box is reused in between (GRID heads barely move:
within 0.07 px mean of detecting every frame, at ~5× the speed). The 68-point predictor is
fitted on every frame. When the fit drifts from the box (its points' bounding box moves or
changes size too much), or the picture inside the box changes as it does at a cut, the face
is detected again on that frame. A detection that finds no
face makes the frame invalid, and the frames after it too until a detection succeeds (tried
on every frame while lost), so no stale box is carried across a cut or a grey, corrupt start.
"""

from __future__ import annotations

import importlib.util
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

from avalips.core.errors import AvalipsError, require
from avalips.core.face68 import N_LANDMARKS
from avalips.core.timebase import FPS

DETECT_EVERY = 10  # frames between scheduled detections
UPSAMPLE = 0  # dlib HOG upsampling: 0 finds every GRID face at ~10 ms, 1 costs 3-4x
MAX_CENTER_DRIFT = 0.25  # of the box width: the fit's centre may move this far from the box's
MAX_SIZE_RATIO = 1.6  # the fit's size may differ from the box's by this factor either way
MIN_VALID_FRACTION = 0.5  # an utterance with fewer valid frames is skipped
CUT_THRESHOLD = 20.0  # mean |grey change| inside the box since its detection that means a cut:
# a speaking GRID face stays under ~11 within 10 frames, a cut to grey or another shot is ~35

_models: dict[str, object] = {}


@dataclass
class LandmarkTrack:
    """Landmarks of one video.

    ``landmarks [T, 68, 2]`` float32 pixels (x right, y down), NaN where invalid;
    ``valid [T]`` bool; ``boxes [T, 4]`` float32 (left, top, right, bottom) of the face box
    used for each frame, NaN where invalid; ``size`` (width, height); ``detections``: how
    many times the detector ran, ``redetections`` how many of those a drifting fit caused.
    """

    landmarks: np.ndarray
    valid: np.ndarray
    boxes: np.ndarray
    size: tuple[int, int]
    detections: int
    redetections: int

    @property
    def n_frames(self) -> int:
        return len(self.valid)


def predictor_path() -> Path:
    """The 68-point model of ``face-recognition-models``, found without importing it
    (its ``__init__`` needs pkg_resources)."""
    spec = importlib.util.find_spec("face_recognition_models")
    if spec is None or spec.origin is None:
        require("face_recognition_models", "prepare")
    path = Path(spec.origin).parent / "models" / "shape_predictor_68_face_landmarks.dat"
    if not path.is_file():
        raise AvalipsError(f"{path}: the 68-point landmark model is missing")
    return path


def _dlib_models():
    if "detector" not in _models:
        dlib = require("dlib", "prepare")
        _models["detector"] = dlib.get_frontal_face_detector()
        _models["predictor"] = dlib.shape_predictor(str(predictor_path()))
        _models["rectangle"] = dlib.rectangle
    return _models["detector"], _models["predictor"], _models["rectangle"]


def expected_frame_count(path: str | Path) -> int | None:
    """The number of video frames the container declares: the stream's frame count, or its
    duration (the stream's, its ``DURATION`` tag, else the container's) times its rate."""
    av = require("av", "prepare")
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                return None
            s = c.streams.video[0]
            if s.frames:
                return int(s.frames)
            rate = Fraction(s.average_rate or FPS)
            seconds = None
            if s.duration is not None and s.time_base is not None:
                seconds = Fraction(s.duration) * s.time_base
            elif "DURATION" in (s.metadata or {}):
                h, m, sec = s.metadata["DURATION"].split(":")
                seconds = Fraction(int(h) * 3600 + int(m) * 60) + Fraction(sec)
            elif c.duration is not None:
                seconds = Fraction(c.duration, 1_000_000)
            return None if seconds is None else int(round(seconds * rate))
    except (av.error.FFmpegError, ValueError, OSError):
        return None


def iter_gray_frames(path: str | Path):
    """Yield ``(index, gray [H, W] uint8 C-contiguous)`` for every decoded frame.

    The copy matters: PyAV's arrays are padded views and dlib gives wrong, run-to-run
    different detections on them. Raises AvalipsError for a file with no video or one that
    cannot be opened; decode errors after the first frame end the iteration (the caller
    compares the count with the container's).
    """
    av = require("av", "prepare")
    try:
        container = av.open(str(path))
    except (av.error.FFmpegError, OSError) as exc:
        raise AvalipsError(f"{path}: cannot open video ({exc})") from None
    with container:
        if not container.streams.video:
            raise AvalipsError(f"{path}: no video stream")
        stream = container.streams.video[0]
        stream.thread_type = "SLICE"
        k = 0
        try:
            for frame in container.decode(stream):
                yield k, np.ascontiguousarray(frame.to_ndarray(format="gray"))
                k += 1
        except av.error.FFmpegError as exc:
            if k == 0:
                raise AvalipsError(f"{path}: cannot decode video ({exc})") from None


def _largest(dets):
    return max(dets, key=lambda r: r.width() * r.height()) if len(dets) else None


def _drifted(pts: np.ndarray, box) -> bool:
    """Whether the fitted points have left the box they were fitted in."""
    w = box.right() - box.left()
    h = box.bottom() - box.top()
    lo, hi = pts.min(0), pts.max(0)
    centre = (lo + hi) / 2
    box_centre = np.array([(box.left() + box.right()) / 2, (box.top() + box.bottom()) / 2])
    if np.abs(centre - box_centre).max() > MAX_CENTER_DRIFT * w:
        return True
    ratio = (hi[0] - lo[0]) / max(w, 1), (hi[1] - lo[1]) / max(h, 1)
    return any(r > MAX_SIZE_RATIO or r < 1 / MAX_SIZE_RATIO for r in ratio)


def track_video(path: str | Path, *, detect_every: int = DETECT_EVERY) -> LandmarkTrack:
    """Landmarks of every frame of the video at ``path`` (see the module docstring).

    Raises AvalipsError when the video cannot be read or when the decoded frame count does
    not match the count the container declares (a truncated or corrupt file).
    """
    detector, predictor, _ = _dlib_models()
    pts_all, boxes, valid = [], [], []
    box, since, ref = None, 0, None
    detections = redetections = 0
    size = (0, 0)
    for _, gray in iter_gray_frames(path):
        size = (gray.shape[1], gray.shape[0])
        detected_now = False
        if box is None or since >= detect_every or _cut(gray, box, ref):
            redetections += box is not None and since < detect_every
            box = _largest(detector(gray, UPSAMPLE))
            detections += 1
            detected_now, since = True, 0
            ref = _crop(gray, box) if box is not None else None
        pts = None
        if box is not None:
            pts = _fit(predictor, gray, box)
            if _drifted(pts, box) and not detected_now:
                box = _largest(detector(gray, UPSAMPLE))
                detections += 1
                redetections += 1
                since = 0
                ref = _crop(gray, box) if box is not None else None
                pts = _fit(predictor, gray, box) if box is not None else None
            if pts is not None and _drifted(pts, box):
                pts = None
        since += 1
        if pts is None:
            pts_all.append(np.full((N_LANDMARKS, 2), np.nan, np.float32))
            boxes.append(np.full(4, np.nan, np.float32))
            valid.append(False)
        else:
            pts_all.append(pts)
            boxes.append(np.array([box.left(), box.top(), box.right(), box.bottom()], np.float32))
            valid.append(True)
    n = len(valid)
    if n == 0:
        raise AvalipsError(f"{path}: no video frames could be decoded")
    expected = expected_frame_count(path)
    if expected is not None and abs(expected - n) > 0:
        raise AvalipsError(
            f"{path}: decoded {n} video frames but the container declares {expected}"
            " (truncated or corrupt file)"
        )
    return LandmarkTrack(
        landmarks=np.stack(pts_all),
        valid=np.array(valid, bool),
        boxes=np.stack(boxes),
        size=size,
        detections=detections,
        redetections=redetections,
    )


def _crop(gray: np.ndarray, box) -> np.ndarray:
    """Every 4th pixel of the box's picture, float32 (the cut detector's reference)."""
    top, left = max(box.top(), 0), max(box.left(), 0)
    return gray[top : max(box.bottom(), top + 1) : 4, left : max(box.right(), left + 1) : 4].astype(
        np.float32
    )


def _cut(gray: np.ndarray, box, ref: np.ndarray | None) -> bool:
    if box is None or ref is None:
        return False
    cur = _crop(gray, box)
    return cur.shape == ref.shape and float(np.abs(cur - ref).mean()) > CUT_THRESHOLD


def _fit(predictor, gray: np.ndarray, box) -> np.ndarray:
    shape = predictor(gray, box)
    return np.array([(p.x, p.y) for p in shape.parts()], np.float32)


def video_fps(path: str | Path) -> float:
    """The video stream's average frame rate."""
    av = require("av", "prepare")
    try:
        with av.open(str(path)) as c:
            if not c.streams.video:
                raise AvalipsError(f"{path}: no video stream")
            rate = c.streams.video[0].average_rate
            return float(rate) if rate else float(FPS)
    except av.error.FFmpegError as exc:
        raise AvalipsError(f"{path}: cannot open video ({exc})") from None
