"""Post-processing of the network's weights (DESIGN step 9), shared by offline and streaming.

The network gives ``alpha [T, C]`` on the simplex (class 0 = silence / neutral face). Per frame,
in this order:

1. **silence gate**: the frame's window RMS in dB relative to full scale
   (``20 log10(rms)``, a full-scale square wave is 0 dBFS) opens the gate at
   ``silence_gate_db`` and closes it ``hysteresis_db`` below; the gate's openness ``g`` ramps
   linearly to 1 in ``attack_ms`` and to 0 in ``release_ms``, and the weights become
   ``g * alpha + (1 - g) * neutral`` (neutral: ``alpha_0 = 1``);
2. **smoothing** (optional): a causal one-pole low-pass with time constant ``smoothing_ms``
   (``y_t = a y_{t-1} + (1 - a) x_t``, ``a = exp(-40 ms / smoothing_ms)``), starting at rest;
3. **per-viseme gain**: ``alpha_j *= gain_j`` for ``j >= 1``; ``alpha_0`` takes up the rest
   so rows still sum to 1;
4. **clamp**: every weight into [0, 1] and the visemes' sum to at most 1 (scaled down if over),
   ``alpha_0 = 1 - sum``.

Each step is a convex mix or a clamp, so a simplex row stays on the simplex. The state (gate,
filter) carries across calls: processing a clip in pieces equals processing it whole.
"""

from __future__ import annotations

import math

import numpy as np

from avalips.core.errors import AvalipsError
from avalips.core.timebase import HOP_MS

SILENCE_GATE_DB = -40.0  # dBFS: speech windows sit around -35..-15, room noise below -50
HYSTERESIS_DB = 6.0  # the gate closes this far below where it opens
ATTACK_MS = 40.0  # open fully within one frame: onsets must not be late
RELEASE_MS = 120.0  # close over three frames: no snapping shut between words
_FLOOR = 1e-10  # RMS of digital silence, in place of log(0)
_ZERO, _ONE = np.float32(0.0), np.float32(1.0)


class PostProcess:
    """Stateful clamp, silence gate, smoothing and per-viseme gain of ``alpha [T, C]``.

    ``silence_gate_db=None`` switches the gate off; ``smoothing_ms=0`` the smoothing;
    ``gains`` is ``[C]`` (entry 0, the neutral class, is ignored) or None.
    """

    def __init__(
        self,
        *,
        clamp: bool = True,
        silence_gate_db: float | None = SILENCE_GATE_DB,
        hysteresis_db: float = HYSTERESIS_DB,
        attack_ms: float = ATTACK_MS,
        release_ms: float = RELEASE_MS,
        smoothing_ms: float = 0.0,
        gains=None,
    ) -> None:
        for name, value in (
            ("hysteresis_db", hysteresis_db),
            ("attack_ms", attack_ms),
            ("release_ms", release_ms),
            ("smoothing_ms", smoothing_ms),
        ):
            if not (math.isfinite(value) and value >= 0):
                raise AvalipsError(f"{name} {value!r}: must be a finite number >= 0")
        if silence_gate_db is not None and not math.isfinite(silence_gate_db):
            raise AvalipsError(f"silence_gate_db {silence_gate_db!r}: must be finite or None")
        self.clamp = clamp
        self.silence_gate_db = silence_gate_db
        self.hysteresis_db = hysteresis_db
        # Per-frame ramp steps of the gate (an instant ramp when the time is 0).
        self._up = HOP_MS / attack_ms if attack_ms > 0 else 1.0
        self._down = HOP_MS / release_ms if release_ms > 0 else 1.0
        self._a = math.exp(-HOP_MS / smoothing_ms) if smoothing_ms > 0 else 0.0
        self.smoothing_ms = smoothing_ms
        if gains is not None:
            gains = np.asarray(gains, dtype=np.float32)
            if gains.ndim != 1 or not np.isfinite(gains).all() or (gains < 0).any():
                raise AvalipsError("gains: expected one finite gain >= 0 per viseme class")
        self.gains = gains
        self.reset()

    def reset(self) -> None:
        """Forget the past: gate closed, filter at rest."""
        self._open = False
        self._g = 0.0
        self._y: np.ndarray | None = None

    def __call__(self, alpha: np.ndarray, rms: np.ndarray) -> np.ndarray:
        """The next frames: ``alpha [T, C]`` and window RMS ``rms [T]`` → ``[T, C]`` float32."""
        alpha = np.asarray(alpha, dtype=np.float32)
        rms = np.asarray(rms, dtype=np.float32)
        t, c = alpha.shape
        if rms.shape != (t,):
            raise ValueError(f"rms shape {rms.shape} does not match alpha {alpha.shape}")
        if t == 0:
            return alpha.copy()
        if t == 1 and self._a == 0 and self.gains is None and self.clamp:
            return self._one(alpha, float(rms[0]))
        out = alpha.copy()
        if self.silence_gate_db is not None:
            g = self._gate(rms)
            out *= g[:, None]
            out[:, 0] += 1.0 - g
        if self._a > 0:
            out = self._smooth(out)
        if self.gains is not None:
            if self.gains.shape != (c,):
                raise AvalipsError(
                    f"gains: expected {c} values (one per class), got {self.gains.size}"
                )
            out[:, 1:] *= self.gains[1:]
            out[:, 0] = 1.0 - out[:, 1:].sum(axis=1)
        if self.clamp:
            out = clamp_simplex(out)
        return out

    def _one(self, alpha: np.ndarray, rms: float) -> np.ndarray:
        """:meth:`__call__` of one frame without smoothing or gains (a live stream's): the
        same arithmetic on Python floats where the array calls would cost more."""
        if self.silence_gate_db is None:
            out = alpha.copy()
        else:
            g = self._gate_level(20.0 * math.log10(max(rms, _FLOOR)))
            g32 = np.float32(g)
            out = alpha * g32
            out[0, 0] += _ONE - g32
        return clamp_simplex(out)

    def _gate_level(self, db: float) -> float:
        """One step of the gate's recurrence (as :meth:`_gate`): its openness after a frame
        at ``db``."""
        if self._open and db < self.silence_gate_db - self.hysteresis_db:
            self._open = False
        elif not self._open and db >= self.silence_gate_db:
            self._open = True
        self._g = min(1.0, self._g + self._up) if self._open else max(0.0, self._g - self._down)
        return self._g

    def _gate(self, rms: np.ndarray) -> np.ndarray:
        open_db = self.silence_gate_db
        close_db = open_db - self.hysteresis_db
        level = 20.0 * np.log10(np.maximum(rms.astype(np.float64), _FLOOR))
        g = np.empty(len(rms), np.float32)
        is_open, gv = self._open, self._g
        for i, db in enumerate(level.tolist()):  # a scalar recurrence: plain floats are fastest
            if is_open and db < close_db:
                is_open = False
            elif not is_open and db >= open_db:
                is_open = True
            gv = min(1.0, gv + self._up) if is_open else max(0.0, gv - self._down)
            g[i] = gv
        self._open, self._g = is_open, gv
        return g

    def _smooth(self, x: np.ndarray) -> np.ndarray:
        a = np.float32(self._a)
        y = self._y
        if y is None:
            y = np.zeros(x.shape[1], np.float32)
            y[0] = 1.0  # start from the neutral face
        out = np.empty_like(x)
        for i in range(len(x)):
            y = a * y + (1 - a) * x[i]
            out[i] = y
        self._y = y
        return out


def clamp_simplex(alpha: np.ndarray) -> np.ndarray:
    """Rows of ``[T, C]`` onto the simplex: visemes (classes >= 1) into [0, 1], their sum capped
    at 1 (scaled down when over), class 0 the rest."""
    # ufuncs, not np.clip: its Python wrapper costs more than the work on a streamed frame
    out = np.maximum(np.asarray(alpha, dtype=np.float32), _ZERO)
    np.minimum(out, _ONE, out=out)
    s = out[:, 1:].sum(axis=1)
    if s.max(initial=0.0) > 1.0:
        over = s > 1.0
        out[over, 1:] /= s[over, None]
        s = np.minimum(s, _ONE)
    np.subtract(_ONE, s, out=out[:, 0])
    np.maximum(out[:, 0], _ZERO, out=out[:, 0])
    return out
