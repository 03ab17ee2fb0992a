"""The result of animating a clip: :class:`Animation`, viseme weights per frame in the
avatar's morph-target names, and its JSON (DESIGN "Animation JSON") read back.

Writing it in every format is :mod:`avalips.runtime.export`'s; :meth:`Animation.save` goes
through there.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avalips.core.errors import AvalipsError
from avalips.core.phonemes import DEFAULT_MAP
from avalips.core.timebase import FPS, LOOKAHEAD_MS
from avalips.runtime import export
from avalips.runtime.export import JSON_FORMAT, JSON_VERSION


@dataclass
class Animation:
    """Viseme weights of a clip: ``weights [T, K]`` float32 in [0, 1], row ``t`` at time
    ``start_s + t / fps``, column ``k`` driving morph target ``shapes[k]``.

    ``classes`` are the viseme set's classes (``classes[0]`` silence); ``shapes`` are the
    avatar's targets for classes 1..N in class order, preceded by the silence target
    (``viseme_sil``, receiving alpha_0) when the avatar has one. ``model_info`` is
    ``{"name", "sha256"}``; ``source`` ``{"audio", "duration_s", "sample_rate"}``.
    """

    weights: np.ndarray
    shapes: list[str]
    fps: int = FPS
    start_s: float = 0.0
    viseme_set: str = DEFAULT_MAP
    classes: tuple[str, ...] = ()
    lookahead_ms: int = LOOKAHEAD_MS
    model_info: dict[str, str] = field(default_factory=dict)
    source: dict[str, Any] = field(default_factory=dict)
    avatar: Any = field(default=None, repr=False)  # the Avatar it was made for (glb export)

    @property
    def n_frames(self) -> int:
        return int(self.weights.shape[0])

    @property
    def times(self) -> np.ndarray:
        """``[T]`` seconds of each row."""
        return self.start_s + np.arange(self.n_frames) / self.fps

    @property
    def duration_s(self) -> float:
        return float(self.source.get("duration_s") or self.n_frames / self.fps)

    def alpha(self) -> np.ndarray:
        """``[T, N+1]`` weights of every class (alpha_0 rebuilt when no shape carries it)."""
        n = len(self.classes)
        if n == 0:
            raise AvalipsError("animation does not record its viseme classes")
        if len(self.shapes) == n:
            return self.weights.astype(np.float32)
        if len(self.shapes) != n - 1:
            raise AvalipsError(f"animation has {len(self.shapes)} shapes for {n} classes")
        rest = np.clip(1.0 - self.weights.sum(axis=1, keepdims=True), 0.0, 1.0)
        return np.concatenate([rest, self.weights], axis=1).astype(np.float32)

    def save(
        self, path, format: str | None = None, avatar=None, audio=None, audio_out=None
    ) -> Path:
        """Write to ``path`` in ``format`` (default: from the suffix; see
        :mod:`avalips.runtime.export`).

        ``avatar`` (an Avatar or name) and ``audio`` (source file) are used by the ``glb``
        format; they default to what the animation was made from. ``glb`` writes the audio
        to ``audio_out`` (default ``<path>.wav``, e.g. ``talk.glb.wav``).
        """
        return export.save(
            self, path, format=format, avatar=avatar, audio_path=audio, audio_out=audio_out
        )

    @classmethod
    def load(cls, path) -> Animation:
        """Read an animation JSON written by :meth:`save`."""
        return load_json(path)


def load_json(path):
    """An Animation from its JSON (as :func:`export.to_json` writes it), validated."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except OSError as exc:
        raise AvalipsError(f"{path}: cannot read ({exc.strerror})") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise AvalipsError(f"{path}: not valid JSON ({exc})") from None
    if not isinstance(doc, dict) or doc.get("format") != JSON_FORMAT:
        raise AvalipsError(f"{path}: not an avalips animation (format is not '{JSON_FORMAT}')")
    if doc.get("version", 0) > JSON_VERSION:
        raise AvalipsError(f"{path}: animation version {doc['version']} is newer than this avalips")
    shapes = doc.get("shapes")
    try:
        weights = np.asarray(doc.get("weights"), dtype=np.float32).reshape(-1, len(shapes))
    except (TypeError, ValueError):
        raise AvalipsError(f"{path}: 'weights' is not a frames x shapes table") from None
    return Animation(
        weights=weights,
        shapes=list(shapes),
        fps=int(doc.get("fps", FPS)),
        start_s=float(doc.get("start_s", 0.0)),
        viseme_set=doc.get("viseme_set", ""),
        classes=tuple(doc.get("classes", ())),
        lookahead_ms=int(doc.get("lookahead_ms", LOOKAHEAD_MS)),
        model_info=dict(doc.get("model", {})),
        source=dict(doc.get("source", {})),
    )
