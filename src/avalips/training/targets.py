"""Training targets from video landmarks (DESIGN step 6).

Per frame: flip image y (down) to avatar y (up), align to the avatar's projected neutral
``Pr(B_0)`` by a similarity transform estimated on the rigid landmarks (or all 68), then
normalise per speaker. The default normalisation subtracts the speaker's *rest shape* (the
mean aligned shape over frames at least 80 ms inside a silence, pooled over the speaker's
utterances) and adds ``Pr(B_0)``: the speaker's face at rest becomes the avatar's neutral,
the motion is kept. ``"mean"`` subtracts the mean over all valid frames instead, ``"none"``
keeps the aligned landmarks as they are.
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from avalips.core.errors import AvalipsError
from avalips.core.procrustes import RIGID_LANDMARKS, align
from avalips.core.timebase import HOP_MS

NORMALISATIONS = ("rest", "mean", "none")
ALIGN_SUBSETS = ("rigid", "all")
REST_MARGIN_MS = 80  # a rest frame lies at least this far from any speech
MIN_REST_FRAMES = 5  # fewer than this: fall back to the mean over all valid frames
SILENCE_ID = 0  # phonemes.PHONES[0] == "sil"


@dataclass(frozen=True)
class SpeakerNorm:
    """How one speaker's targets were normalised.

    ``offset [68, 2]`` is added to every aligned frame (``Pr(B_0) − reference``; zeros for
    ``"none"``). ``rest_frames`` counts the silent frames found; ``fallback`` is True when
    fewer than MIN_REST_FRAMES were found and the mean over all valid frames stood in.
    """

    speaker: str
    method: str
    offset: np.ndarray
    rest_frames: int
    valid_frames: int
    fallback: bool

    def to_dict(self) -> dict:
        return {
            "speaker": self.speaker,
            "method": self.method,
            "rest_frames": int(self.rest_frames),
            "valid_frames": int(self.valid_frames),
            "fallback": bool(self.fallback),
        }


def align_to_avatar(
    landmarks_px: np.ndarray, neutral: np.ndarray, subset: str = "rigid"
) -> np.ndarray:
    """Video landmarks ``[T, 68, 2]`` (pixels, y down) → the avatar's frame ``[T, 68, 2]``.

    ``neutral [68, 2]`` is ``Pr(B_0)`` (y up). Invalid (NaN) frames stay NaN.
    """
    if subset not in ALIGN_SUBSETS:
        raise AvalipsError(f"alignment subset '{subset}' is not one of {', '.join(ALIGN_SUBSETS)}")
    flipped = np.asarray(landmarks_px, dtype=np.float64) * np.array([1.0, -1.0])
    points = RIGID_LANDMARKS if subset == "rigid" else tuple(range(68))
    return align(flipped, np.asarray(neutral, dtype=np.float64), subset=points)


def rest_mask(
    phones: np.ndarray, valid: np.ndarray, margin_ms: float = REST_MARGIN_MS
) -> np.ndarray:
    """Frames ``[T] bool`` that lie in a silence, at least ``margin_ms`` from any speech.

    ``phones [T]`` are ids into ``phonemes.PHONES`` (0 is silence) at each frame's time; a
    frame is at rest when every frame within ``margin_ms`` of it (inside the clip) is silent.
    The clip's ends are not speech.
    """
    phones = np.asarray(phones)
    speech = phones != SILENCE_ID
    reach = int(np.ceil(margin_ms / HOP_MS - 1e-9))
    near = speech.copy()
    for k in range(1, reach + 1):
        near[k:] |= speech[:-k]
        near[:-k] |= speech[k:]
    return ~near & np.asarray(valid, dtype=bool)


def speaker_norm(
    speaker: str,
    aligned: Sequence[np.ndarray],
    phones: Sequence[np.ndarray],
    valid: Sequence[np.ndarray],
    neutral: np.ndarray,
    method: str = "rest",
) -> SpeakerNorm:
    """The normalisation of one speaker from all their aligned utterances ``[T_i, 68, 2]``."""
    if method not in NORMALISATIONS:
        raise AvalipsError(f"normalisation '{method}' is not one of {', '.join(NORMALISATIONS)}")
    valid_frames = [
        a[v & np.isfinite(a).all(axis=(1, 2))] for a, v in zip(aligned, valid, strict=True)
    ]
    all_valid = np.concatenate(valid_frames) if valid_frames else np.zeros((0, 68, 2))
    if len(all_valid) == 0:
        raise AvalipsError(f"speaker '{speaker}' has no valid landmark frames")
    rest = [
        a[rest_mask(p, v) & np.isfinite(a).all(axis=(1, 2))]
        for a, p, v in zip(aligned, phones, valid, strict=True)
    ]
    rest_frames = np.concatenate(rest)
    fallback = False
    if method == "none":
        offset = np.zeros((68, 2))
    elif method == "mean":
        offset = neutral - all_valid.mean(axis=0)
    else:
        if len(rest_frames) < MIN_REST_FRAMES:
            fallback = True
            reference = all_valid.mean(axis=0)
        else:
            reference = rest_frames.mean(axis=0)
        offset = neutral - reference
    return SpeakerNorm(speaker, method, offset, len(rest_frames), len(all_valid), fallback)


def make_targets(
    records: Iterable,
    neutral: np.ndarray,
    *,
    normalisation: str = "rest",
    subset: str = "rigid",
    norms: dict[str, SpeakerNorm] | None = None,
) -> tuple[dict[str, np.ndarray], dict[str, SpeakerNorm]]:
    """Targets ``l^t`` of DESIGN step 6 for prepared records.

    ``records`` carry ``id``, ``speaker``, ``landmarks [T, 68, 2]`` (pixels, y down),
    ``valid [T]`` and ``phones [T]``. Returns ``{id: targets [T, 68, 2] float32}`` (NaN
    where invalid) and ``{speaker: SpeakerNorm}``. The rest shape pools every utterance of
    a speaker that is passed in; give ``norms`` to reuse normalisations computed before.
    """
    records = list(records)
    neutral = np.asarray(neutral, dtype=np.float64)
    aligned = {r.id: align_to_avatar(r.landmarks, neutral, subset) for r in records}
    by_speaker: dict[str, list] = {}
    for r in records:
        by_speaker.setdefault(r.speaker, []).append(r)
    norms = dict(norms or {})
    for speaker, recs in by_speaker.items():
        if speaker not in norms:
            norms[speaker] = speaker_norm(
                speaker,
                [aligned[r.id] for r in recs],
                [np.asarray(r.phones) for r in recs],
                [np.asarray(r.valid, dtype=bool) for r in recs],
                neutral,
                normalisation,
            )
    targets = {}
    for r in records:
        t = aligned[r.id] + norms[r.speaker].offset
        t[~np.asarray(r.valid, dtype=bool)] = np.nan
        targets[r.id] = t.astype(np.float32)
    return targets, norms
