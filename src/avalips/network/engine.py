"""The light runtime's network: DESIGN step 7 in numpy, float32, no torch.

Same weights, same numbers as the torch model in eval mode (≤ 1e-5), from the same
checkpoint. The network itself is its architecture's (``architectures.get(name).NumpyNet``,
e.g. ``causal_conv_lstm.py``); the engine does what every architecture shares: the
checkpoint's normalisation, the stream normalisation, the delay and the lead-in.

Streaming state: a tuple of float32 arrays, batch first, the architecture's
(``state_names``: ``(conv_0, …, conv_{L-1}, h, c)`` for DESIGN's network, laid out as the
torch model's), so streams can be stacked or split along axis 0. A model with a per-stream
normalisation (``config.stream_norm``, streamnorm.py) adds its state at the end: ``(…, k [B]
int64, stats [B, 2F] float64)``; it is applied to the normalised features, before the delay.

Delay (``delay_frames = d``, as the torch model): ``run`` gives output frame ``t`` from
feature frames ``<= t - d``. In streaming, :meth:`Engine.lead_in` gives output frames
``0 … d-1`` and the state after them (``d`` steps of the features' mean, the zero vector
once normalised); from there ``step`` and ``run_stream`` consuming feature frame ``j`` yield
output frame ``j + d``.
"""

from __future__ import annotations

import os

import numpy as np

from avalips.core import streamnorm
from avalips.core.errors import AvalipsError
from avalips.network import architectures
from avalips.network.checkpoint import Checkpoint, load_checkpoint

State = tuple  # the network's arrays, then the stream normalisation's

_STEP_FRAMES = 2  # run_stream of at most this many frames goes frame by frame


class Engine:
    """The network of a checkpoint (a Checkpoint, a folder, or a name), run with numpy.

    ``run(raw [T, 65]) -> alpha [T, C]`` offline (``run_stream`` continues a state, for
    audio taken in chunks); ``init_state(batch)`` and ``step(raw [B, 65], state) ->
    (alpha [B, C], state)`` for streaming. Inputs are raw
    features (``audio.features``); the checkpoint's mean and std normalise them here.
    """

    def __init__(self, ckpt: Checkpoint | str | os.PathLike = "default") -> None:
        self.ckpt = load_checkpoint(ckpt)
        cfg = self.ckpt.config
        self.config = cfg
        self.n_classes = cfg.n_classes
        self.delay_frames = cfg.delay_frames
        self._mean = self.ckpt.feature_mean.astype(np.float32)
        self._inv_std = (1.0 / self.ckpt.feature_std.astype(np.float64)).astype(np.float32)
        self._sn = cfg.stream_norm
        arch = architectures.get(cfg.architecture)
        self.net = arch.NumpyNet(cfg, self.ckpt.tensors)
        # the network's part of the state, then streamnorm's
        self._n_net = len(arch.state_names(cfg))

    # ------------------------------------------------------------------ offline

    def _check_raw(self, raw: np.ndarray, ndim: int, name: str) -> np.ndarray:
        raw = np.asarray(raw, dtype=np.float32)
        n = self.config.n_features
        if raw.ndim != ndim or raw.shape[-1] != n:
            want = f"[B, {n}]" if name.endswith("step") else f"[T, {n}]"
            raise AvalipsError(f"{name}: features of shape {list(raw.shape)}, expected {want}")
        return raw

    def run(self, raw_features: np.ndarray) -> np.ndarray:
        """raw_features [T, n_features] (unnormalised) → alpha [T, C] on the simplex."""
        x, _ = self._input(raw_features, None, "Engine.run")
        alpha, _ = self.net.run(self._delayed(x), self.net.init_state(1), "Engine.run")
        return alpha

    def _input(self, raw: np.ndarray, sn_state, name: str) -> tuple[np.ndarray, tuple]:
        """Raw features ``[T, F]`` of one stream → the network's inputs: normalised by the
        checkpoint's mean and std, then by the stream's own statistics where the model has
        them (continuing ``sn_state``; None: the stream's start). → (inputs, sn state)."""
        x = (self._check_raw(raw, 2, name) - self._mean) * self._inv_std
        if self._sn is None:
            return x, ()
        x, sn_state = streamnorm.apply(self._sn, x, sn_state or None)
        return x, sn_state

    def _delayed(self, x: np.ndarray) -> np.ndarray:
        """Network inputs ``x`` shifted right by ``delay_frames`` (zeros, the features' mean
        once normalised, in front), length kept."""
        d = self.delay_frames
        if not d:
            return x
        return np.concatenate([np.zeros((d, x.shape[1]), np.float32), x])[: len(x)]

    def run_stream(self, raw_features: np.ndarray, state: State) -> tuple[np.ndarray, State]:
        """Like ``run`` but continuing a one-stream ``state`` (batch 1): → (alpha [T, C],
        the state after the last frame). Equal to ``step`` frame by frame, at ``run``'s speed:
        for offline audio taken in chunks."""
        if len(raw_features) <= _STEP_FRAMES:  # live streams: step has less overhead
            raw = self._check_raw(raw_features, 2, "Engine.run_stream")
            alpha = np.empty((len(raw), self.n_classes), np.float32)
            for i in range(len(raw)):
                a, state = self.step(raw[i : i + 1], state)
                alpha[i] = a[0]
            return alpha, state
        net, sn = state[: self._n_net], state[self._n_net :]
        x, sn = self._input(raw_features, sn, "Engine.run_stream")
        alpha, net = self.net.run(x, net, "Engine.run_stream")
        return alpha, (*net, *sn)

    def phone_probs(self, raw_features: np.ndarray) -> np.ndarray:
        """raw_features [T, n_features] → the phoneme head's probabilities p [T, C]."""
        if not self.config.phoneme_head:
            raise AvalipsError(f"model {self.ckpt.name}: has no phoneme head")
        x, _ = self._input(raw_features, None, "Engine.phone_probs")
        start = self.net.init_state(1)
        return self.net.run(self._delayed(x), start, "Engine.phone_probs", head="phone")[0]

    # ---------------------------------------------------------------- streaming

    def init_state(self, batch: int = 1) -> State:
        """Zeros: the state before the first frame (forward's left padding), and the stream
        normalisation's start where the model has one."""
        sn = () if self._sn is None else streamnorm.init_state(self.config.n_features, batch)
        return (*self.net.init_state(batch), *sn)

    def lead_in(self, batch: int = 1) -> tuple[np.ndarray, State]:
        """The first ``delay_frames`` outputs ``[B, d, C]`` of every stream and the state
        after them: where a stream starts (``init_state`` when ``d = 0``). The lead-in's
        inputs are zeros after all normalisation, as ``run``'s delay padding: they are no
        frames of the stream and leave its statistics alone."""
        state = self.init_state(batch)
        net, sn = state[: self._n_net], state[self._n_net :]
        alpha = np.empty((batch, self.delay_frames, self.n_classes), np.float32)
        zeros = np.zeros((batch, self.config.n_features), np.float32)
        for i in range(self.delay_frames):
            alpha[:, i], net = self.net.step(zeros, net)
        return alpha, (*net, *sn)

    def step(self, raw: np.ndarray, state: State) -> tuple[np.ndarray, State]:
        """One frame per stream: raw [B, n_features] → (alpha [B, C], new state).

        The input state is not modified.
        """
        raw = self._check_raw(raw, 2, "Engine.step")
        y = (raw - self._mean) * self._inv_std
        net, sn = state[: self._n_net], state[self._n_net :]
        if self._sn is not None:
            y, sn = streamnorm.step(self._sn, y, sn)
        alpha, net = self.net.step(y, net)
        return alpha, (*net, *sn)
