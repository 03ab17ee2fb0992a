"""Causal per-stream feature normalisation (DESIGN step 1's optional second stage).

The training set's mean and deviation normalise every feature first; this stage then
removes what is constant about one stream, its voice and its channel (a microphone's
colouring is a constant offset on the log filterbank energies), from the stream's own past:

    k_t = prior + t + 1            frames of evidence after frame t (the prior counts as
                                   ``prior`` frames of the training statistics)
    a_t = 1 / min(k_t, tau)        a running mean while k_t < tau, an exponential one after
    m_t = m_{t-1} + a_t (x_t − m_{t-1})        m_{-1} = 0 (the training mean, normalised)
    q_t = q_{t-1} + a_t (x_t² − q_{t-1})       q_{-1} = 1 (the training variance, normalised)
    y_t = (x_t − m_t) / sqrt(max(q_t − m_t², floor))     (``scale``; else y_t = x_t − m_t)

with ``x`` the normalised features ``[T, F]``, frame rate 25 fps, ``prior = prior_s · 25``
and ``tau = tau_s · 25`` frames. Frame ``t`` uses frames ``0 … t`` only: no latency.

Offline and streaming give the same numbers bit for bit, by construction: :func:`apply`
and :func:`step` run the same float64 element-wise operations, frame after frame, whatever
the chunking or the batch (element-wise IEEE arithmetic does not depend on an array's
length). :func:`apply_torch` is the training version (float32, the recursion as one
matrix product, ≤ 1e-5 from :func:`apply`); :func:`step_torch` is the ONNX graph's step.

A checkpoint records the stage in ``config.json`` as ``"stream_norm": {"kind": "ema",
"tau_s": …, "prior_s": …, "scale": …, "floor": …}``; without the key the stage is off.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import numpy as np

from avalips.core.errors import AvalipsError, from_json_object
from avalips.core.timebase import FPS

KINDS = ("ema",)

State = tuple  # (k [B] int64 frames seen, stats [B, 2F] float64: running mean, then x²)


@dataclass(frozen=True)
class StreamNorm:
    """The stage's settings (the defaults: 3 s time constant, a 1 s prior)."""

    kind: str = "ema"
    tau_s: float = 3.0  # time constant once warmed up, seconds
    prior_s: float = 1.0  # weight of the training statistics, seconds of frames
    scale: bool = True  # divide by the running deviation too (False: subtract the mean only)
    floor: float = 0.01  # least running variance, in training variances (gain ≤ 10)

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise AvalipsError(f"stream_norm: kind '{self.kind}' unknown ({', '.join(KINDS)})")
        for name in ("tau_s", "prior_s", "floor"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not np.isfinite(v):
                raise AvalipsError(f"stream_norm: {name} must be a number, not {v!r}")
        if self.tau_s * FPS < 1:
            raise AvalipsError(f"stream_norm: tau_s must be at least one frame, not {self.tau_s}")
        if self.prior_s < 0 or self.prior_s > self.tau_s:
            raise AvalipsError(
                f"stream_norm: prior_s must be in [0, tau_s = {self.tau_s}], not {self.prior_s}"
            )
        if self.floor <= 0:
            raise AvalipsError(f"stream_norm: floor must be positive, not {self.floor}")
        if not isinstance(self.scale, bool):
            raise AvalipsError(f"stream_norm: scale must be true or false, not {self.scale!r}")

    @property
    def tau_frames(self) -> float:
        return float(self.tau_s) * FPS

    @property
    def prior_frames(self) -> float:
        return float(self.prior_s) * FPS

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Any) -> StreamNorm:
        """From a checkpoint's or a training config's dict; refuses unknown keys."""
        return from_json_object(cls, d, "stream_norm")


def parse(value: Any) -> StreamNorm | None:
    """``None`` / ``{}`` / ``""`` → off; a dict or a StreamNorm → the stage; a string
    ``"ema"`` or ``"ema:tau_s=3,prior_s=1,scale=false"`` (a command line's) → the stage."""
    if value is None or value == {} or value == "":
        return None
    if isinstance(value, StreamNorm):
        return value
    if isinstance(value, str):
        kind, _, rest = value.partition(":")
        d: dict[str, Any] = {"kind": kind.strip()}
        for item in filter(None, (s.strip() for s in rest.split(","))):
            key, eq, v = item.partition("=")
            if not eq:
                raise AvalipsError(f"stream_norm '{value}': '{item}' is not KEY=VALUE")
            key = key.strip()
            if key == "scale":
                if v.strip().lower() not in ("true", "false"):
                    raise AvalipsError(f"stream_norm '{value}': scale must be true or false")
                d[key] = v.strip().lower() == "true"
            else:
                try:
                    d[key] = float(v)
                except ValueError:
                    raise AvalipsError(f"stream_norm '{value}': {key} must be a number") from None
        return StreamNorm.from_dict(d)
    return StreamNorm.from_dict(value)


# ---------------------------------------------------------------- numpy (inference)


def init_state(n_features: int, batch: int = 1) -> State:
    """The state before a stream's first frame: no frames seen, the training statistics."""
    stats = np.zeros((batch, 2 * n_features), np.float64)
    stats[:, n_features:] = 1.0
    return np.zeros(batch, np.int64), stats


def _rates(sn: StreamNorm, k: np.ndarray) -> np.ndarray:
    """``a`` for frames whose evidence count (after them) is ``k`` (int array)."""
    return 1.0 / np.minimum(sn.prior_frames + k, sn.tau_frames)


def _output(sn: StreamNorm, x: np.ndarray, stats: np.ndarray) -> np.ndarray:
    """``y`` from ``x [.., F]`` (float64) and the statistics after it ``[.., 2F]``."""
    f = x.shape[-1]
    m = stats[..., :f]
    y = x - m
    if sn.scale:
        var = stats[..., f:] - m * m
        np.maximum(var, sn.floor, out=var)
        y /= np.sqrt(var)
    return y.astype(np.float32)


def apply(sn: StreamNorm, x: np.ndarray, state: State | None = None) -> tuple[np.ndarray, State]:
    """One stream's normalised features ``x [T, F]`` → (``y [T, F]`` float32, the state
    after its last frame). ``state``: the stream's so far (batch 1; None: its start)."""
    x = np.asarray(x, np.float64)
    n_t, f = x.shape
    k0, stats = init_state(f) if state is None else state
    if len(k0) != 1:
        raise ValueError(f"streamnorm.apply runs one stream; the state holds {len(k0)}")
    z = np.concatenate([x, x * x], axis=1)
    a = _rates(sn, k0[0] + 1 + np.arange(n_t))
    run = np.empty((n_t, 2 * f), np.float64)
    prev = stats[0]
    tmp = np.empty(2 * f, np.float64)
    sub, mul, add = np.subtract, np.multiply, np.add
    for t in range(n_t):  # the recursion: the same three operations as step's, per frame
        sub(z[t], prev, tmp)
        mul(tmp, a[t], tmp)
        add(prev, tmp, run[t])
        prev = run[t]
    new = (k0 + n_t, (run[-1:] if n_t else stats).copy())
    return _output(sn, x, run), new


def step(sn: StreamNorm, x: np.ndarray, state: State) -> tuple[np.ndarray, State]:
    """One frame of each of ``B`` streams: ``x [B, F]`` → (``y [B, F]``, new state); the
    input state is not modified."""
    x = np.asarray(x, np.float64)
    k, stats = state
    k = k + 1
    z = np.concatenate([x, x * x], axis=1)
    tmp = np.subtract(z, stats)
    np.multiply(tmp, _rates(sn, k)[:, None], tmp)
    stats = np.add(stats, tmp)
    return _output(sn, x, stats), (k, stats)


def network_inputs(ckpt, features: np.ndarray) -> np.ndarray:
    """A checkpoint's network inputs for one stream's raw ``features [T, F]``, offline: the
    training mean and std, then the checkpoint's stage where it has one (float32), what a
    torch ``AvalipsNet`` of ``ckpt`` is fed (evaluation, validation)."""
    x = ((np.asarray(features) - ckpt.feature_mean) / ckpt.feature_std).astype(np.float32)
    sn = ckpt.config.stream_norm
    return x if sn is None else apply(sn, x)[0]


# ---------------------------------------------------------------- torch (training, ONNX)


@functools.lru_cache(maxsize=16)
def _weights(sn: StreamNorm, n_t: int) -> tuple[np.ndarray, np.ndarray]:
    """The recursion from a stream's start as a linear map: ``stats_t = Σ_j W[t, j] z_j +
    p_t stats_{-1}`` with ``W [T, T]`` lower triangular, ``p [T]`` (float64)."""
    a = _rates(sn, np.arange(1, n_t + 1))
    W = np.zeros((n_t, n_t))
    p = np.empty(n_t)
    row, keep = np.zeros(n_t), 1.0
    for t in range(n_t):
        row *= 1.0 - a[t]
        row[t] = a[t]
        keep *= 1.0 - a[t]
        W[t], p[t] = row, keep
    return W, p


def apply_torch(sn: StreamNorm, x):
    """Training's version of :func:`apply` over a batch of streams from their start:
    ``x [B, T, F]`` torch (normalised features, padding after each stream's end is harmless:
    the stage is causal) → ``y [B, T, F]``, differentiable, on ``x``'s device and dtype."""
    import torch

    n_t, f = x.shape[1], x.shape[2]
    W, p = _weights(sn, n_t)
    W = torch.as_tensor(W, dtype=x.dtype, device=x.device)
    p = torch.as_tensor(p, dtype=x.dtype, device=x.device)
    z = torch.cat([x, x * x], dim=-1)
    stats = torch.matmul(W, z)  # [T, T] @ [B, T, 2F]
    stats[..., f:] += p[:, None]  # the prior's share: mean 0, second moment 1
    return _output_torch(sn, x, stats)


def _output_torch(sn: StreamNorm, x, stats):
    import torch

    f = x.shape[-1]
    m = stats[..., :f]
    y = x - m
    if sn.scale:
        var = torch.clamp(stats[..., f:] - m * m, min=sn.floor)
        y = y / torch.sqrt(var)
    return y


def init_state_torch(n_features: int, batch: int = 1) -> tuple:
    """:func:`init_state` as float32 torch tensors ``(k [B, 1], stats [B, 2F])``, as the
    ONNX graph carries them."""
    import torch

    k, stats = init_state(n_features, batch)
    return (
        torch.from_numpy(k[:, None].astype(np.float32)),
        torch.from_numpy(stats.astype(np.float32)),
    )


def step_torch(sn: StreamNorm, x, k, stats) -> tuple:
    """:func:`step` in torch (float32, for the ONNX graph): ``x [B, F]``, ``k [B, 1]``
    frames seen, ``stats [B, 2F]`` → ``(y, k, stats)``."""
    import torch

    k = k + 1.0
    a = 1.0 / torch.clamp(k + sn.prior_frames, max=sn.tau_frames)
    z = torch.cat([x, x * x], dim=-1)
    stats = stats + (z - stats) * a
    return _output_torch(sn, x, stats), k, stats
