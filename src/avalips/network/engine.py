"""The light runtime's network: DESIGN step 7 in numpy, float32, no torch.

Same weights, same numbers as ``model.AvalipsNet`` in eval mode (≤ 1e-5), from the same
checkpoint. Batch norm is folded into each convolution, and each convolution is one matrix
product over the flattened window of its last ``k`` inputs; the offline pass does that and the
LSTM's input projection for all frames at once, so only the LSTM recurrence loops over frames.

Streaming state: a tuple ``(conv_0, …, conv_{L-1}, h, c)`` of float32 arrays, batch first,
laid out as the torch model's (``conv_l [B, k-1, in_l]`` oldest first, ``h, c [B, H]``), so
streams can be stacked or split along axis 0. A model with a per-stream normalisation
(``config.stream_norm``, streamnorm.py) adds its state at the end: ``(…, h, c, k [B] int64,
stats [B, 2F] float64)``; it is applied to the normalised features, before the delay.

Delay (``delay_frames = d``, as ``model.AvalipsNet``): ``run`` gives output frame ``t`` from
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
from avalips.core.threads import thread_pool
from avalips.network.checkpoint import BN_EPS, Checkpoint, load_checkpoint

State = tuple  # (conv_0, ..., conv_{L-1}, h, c) float32 arrays

_STEP_FRAMES = 2  # run_stream of at most this many frames goes frame by frame
_AHEAD_FRAMES = 250  # offline: frames per block convolved ahead of the recurrence


def _conv_pool():
    """The thread that convolves ahead of the recurrence, where a second core exists
    (``AVALIPS_ENGINE_THREADS=1`` keeps the engine to one thread)."""
    if (os.cpu_count() or 1) < 2 or os.environ.get("AVALIPS_ENGINE_THREADS") == "1":
        return None

    return thread_pool("avalips-conv")


def _aligned(a: np.ndarray, order: str = "C") -> np.ndarray:
    """A float32 copy of ``a`` starting on a page boundary. numpy's large arrays start 16
    bytes into a page, off the 64-byte cache lines, and OpenBLAS's matrix-vector products
    then run ~40 % slower (measured: 13.3 vs 9.4 µs for the LSTM's [1024, 256] product)."""
    a = np.asarray(a, dtype=np.float32)
    buf = np.empty(a.nbytes + 4096, np.uint8)
    start = -buf.ctypes.data % 4096
    flat = buf[start : start + a.nbytes].view(np.float32)
    if order == "F":
        out = flat.reshape(a.shape[::-1]).T
    else:
        out = flat.reshape(a.shape)
    out[...] = a
    return out


def _fold_conv(t: dict[str, np.ndarray], layer: int) -> tuple[np.ndarray, np.ndarray]:
    """Conv weight [C, in, k] and the batch norm after it → (W [k*in, C], b [C]).

    ``W`` multiplies the window flattened oldest frame first, as the state buffers hold it.
    """
    w = t[f"conv.{layer}.weight"].astype(np.float64)
    gamma, beta = t[f"bn.{layer}.weight"], t[f"bn.{layer}.bias"]
    mean, var = t[f"bn.{layer}.running_mean"], t[f"bn.{layer}.running_var"]
    scale = gamma.astype(np.float64) / np.sqrt(var.astype(np.float64) + BN_EPS)
    w = w * scale[:, None, None]
    b = beta - mean * scale
    c_out, c_in, k = w.shape
    wm = w.transpose(2, 1, 0).reshape(k * c_in, c_out)
    return _aligned(wm), b.astype(np.float32)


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
        t = self.ckpt.tensors
        self.config = cfg
        self.n_classes = cfg.n_classes
        self.delay_frames = cfg.delay_frames
        self._k = cfg.kernel_size
        self._mean = self.ckpt.feature_mean.astype(np.float32)
        self._inv_std = (1.0 / self.ckpt.feature_std.astype(np.float64)).astype(np.float32)
        self._conv = [_fold_conv(t, layer) for layer in range(cfg.conv_layers)]
        self._sn = cfg.stream_norm
        self._n_net = cfg.conv_layers + 2  # the network's part of the state, then streamnorm's
        self._n_in = [cfg.n_features] + [cfg.channels] * (cfg.conv_layers - 1)
        h = cfg.lstm_hidden
        self._hidden = h
        # Gates reordered from torch's (i, f, g, o) to (i, f, o, g), and the sigmoid gates'
        # rows halved: sigmoid(z) = 0.5 * tanh(z / 2) + 0.5, so one tanh covers all four.
        order = np.r_[0:h, h : 2 * h, 3 * h : 4 * h, 2 * h : 3 * h]
        half = np.r_[np.full(3 * h, 0.5), np.ones(h)]
        w_ih = t["lstm.weight_ih_l0"].astype(np.float64)[order] * half[:, None]
        w_hh = t["lstm.weight_hh_l0"].astype(np.float64)[order] * half[:, None]
        b = (t["lstm.bias_ih_l0"].astype(np.float64) + t["lstm.bias_hh_l0"])[order] * half
        self._w_ih = _aligned(w_ih.T)  # [channels, 4H]
        # [4H, H] in column-major order: OpenBLAS's W @ h is then ~15 % faster than from
        # the row-major [4H, H] or with h @ W.T (measured: 11.8 vs 14.1 and 13.5 µs at H=256).
        self._w_hh_rows = _aligned(w_hh, "F")
        self._half = np.full(3 * h, 0.5, np.float32)
        # Streaming does the input and recurrent products in one: [x, h] @ [W_ih; W_hh].
        self._w_xh = _aligned(np.concatenate([w_ih.T, w_hh.T]))
        self._b_lstm = b.astype(np.float32)
        self._w_alpha = _aligned(t["alpha_head.weight"].T)
        self._b_alpha = t["alpha_head.bias"].copy()
        self._w_phone = None
        if cfg.phoneme_head:
            self._w_phone = _aligned(t["phone_head.weight"].T)
            self._b_phone = t["phone_head.bias"].copy()

    # ------------------------------------------------------------------ offline

    def _check_raw(self, raw: np.ndarray, ndim: int, name: str) -> np.ndarray:
        raw = np.asarray(raw, dtype=np.float32)
        n = self.config.n_features
        if raw.ndim != ndim or raw.shape[-1] != n:
            want = f"[B, {n}]" if name.endswith("step") else f"[T, {n}]"
            raise AvalipsError(f"{name}: features of shape {list(raw.shape)}, expected {want}")
        return raw

    def _sequence(self, raw: np.ndarray, state: State, name: str) -> tuple[np.ndarray, State]:
        """raw [T, F] of one stream, its state → (LSTM outputs [T, H], state after frame T-1).

        The convolutions and the LSTM's input products run over all frames at once (over
        blocks of :data:`_AHEAD_FRAMES`, one block ahead in a second thread, when there are
        two blocks or more and a second core: 33 vs 46 ms for 60 s); only the recurrence
        loops frame by frame.
        """
        raw = self._check_raw(raw, 2, name)
        if state[-1].shape[0] != 1:
            raise ValueError(f"{name} runs one stream; the state holds {state[-1].shape[0]}")
        n_t = raw.shape[0]
        conv_bufs = [buf[0] for buf in state[:-2]]  # the last k-1 inputs of each layer
        out = np.empty((n_t + 1, self._hidden), np.float32)  # row 0: h before the first frame
        out[0] = state[-2][0]
        cell = state[-1][0].copy()
        pool = _conv_pool() if n_t >= 2 * _AHEAD_FRAMES else None
        starts = range(0, n_t, _AHEAD_FRAMES)
        if pool is None:
            # The same blocks as with the second thread, not one product over all frames:
            # how a BLAS kernel orders the sums of one row can depend on how many rows the
            # product has (OpenBLAS's Haswell kernels: 4e-7 apart on 550 frames), so only
            # equal blocks give the two-thread numbers bit for bit, on every CPU.
            for s in starts:
                block = self._conv_block(raw[s : s + _AHEAD_FRAMES], conv_bufs)
                self._recurrence(block, out[s : s + len(block) + 1], cell)
        else:
            # Blocks of frames: a second thread convolves block j + 1 while this one runs
            # the recurrence over block j. The convolutions are a few large BLAS products,
            # which release the GIL; the calls, their shapes and their order are the
            # one-thread ones, so the numbers are too, bit for bit.
            ahead = pool.submit(self._conv_block, raw[:_AHEAD_FRAMES], conv_bufs)
            for s in starts:
                gates_x = ahead.result()
                if s + _AHEAD_FRAMES < n_t:
                    nxt = raw[s + _AHEAD_FRAMES : s + 2 * _AHEAD_FRAMES]
                    ahead = pool.submit(self._conv_block, nxt, conv_bufs)
                self._recurrence(gates_x, out[s : s + len(gates_x) + 1], cell)
        new_state = [buf[None].copy() for buf in conv_bufs]
        new_state += [out[n_t][None].copy(), cell[None]]
        return out[1:], tuple(new_state)

    def _conv_block(self, x: np.ndarray, bufs: list[np.ndarray]) -> np.ndarray:
        """Convolve and project the network inputs ``x [n, F]`` (:meth:`_input`'s): the LSTM
        input gates ``[n, 4H]``. ``bufs`` (each layer's last k-1 inputs) is advanced in place."""
        n = len(x)
        k = self._k
        y = x
        for layer, (w, b) in enumerate(self._conv):
            n_in = y.shape[1]
            padded = np.concatenate([bufs[layer], y])  # the last k-1 inputs, then these frames
            bufs[layer] = padded[n:]
            z = padded[0:n] @ w[0:n_in]
            for j in range(1, k):
                z += padded[j : j + n] @ w[j * n_in : (j + 1) * n_in]
            z += b
            y = np.maximum(z, 0.0, out=z)
        gates_x = y @ self._w_ih
        gates_x += self._b_lstm
        return gates_x

    def _recurrence(self, gates_x: np.ndarray, h: np.ndarray, cell: np.ndarray) -> None:
        """The LSTM over ``gates_x [n, 4H]``: ``h [n+1, H]`` holds h before the first frame in
        row 0 and receives the outputs in rows 1..n; ``cell [H]`` is updated in place.

        Fixed buffers and views, every op in place and no Python scalars (a scalar operand
        costs a conversion per call), because at this size Python's per-call overhead is a
        good part of the cost. The gates (i, f, o, g) are followed by c in one buffer so that
        [i, f] * [g, c] is one product."""
        h_n = self._hidden
        buf = np.empty(5 * h_n, np.float32)
        buf[4 * h_n :] = cell
        gates, sig, o = buf[: 4 * h_n], buf[: 3 * h_n], buf[2 * h_n : 3 * h_n]
        i_f, g_c, c = buf[: 2 * h_n], buf[3 * h_n :], buf[4 * h_n :]
        prod = np.empty(2 * h_n, np.float32)
        p_i, p_f = prod[:h_n], prod[h_n:]
        tc = np.empty(h_n, np.float32)
        half = self._half
        w_hh = self._w_hh_rows
        dot, add, tanh, mul = np.dot, np.add, np.tanh, np.multiply
        # Outputs are passed by position: a keyword ``out=`` costs ~0.25 µs more per call.
        for gx, h_prev, h_next in zip(gates_x, h[:-1], h[1:], strict=True):
            dot(w_hh, h_prev, gates)
            add(gates, gx, gates)
            tanh(gates, gates)
            mul(sig, half, sig)  # sigmoid(z) = 0.5 * tanh(z / 2) + 0.5
            add(sig, half, sig)
            mul(i_f, g_c, prod)  # [i * g, f * c]
            add(p_i, p_f, c)
            tanh(c, tc)
            mul(o, tc, h_next)
        cell[:] = c

    def run(self, raw_features: np.ndarray) -> np.ndarray:
        """raw_features [T, n_features] (unnormalised) → alpha [T, C] on the simplex."""
        x, _ = self._input(raw_features, None, "Engine.run")
        h, _ = self._sequence(self._delayed(x), self._net_init(1), "Engine.run")
        return _softmax(h @ self._w_alpha + self._b_alpha)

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
        h, net = self._sequence(x, net, "Engine.run_stream")
        return _softmax(h @ self._w_alpha + self._b_alpha), (*net, *sn)

    def phone_probs(self, raw_features: np.ndarray) -> np.ndarray:
        """raw_features [T, n_features] → the phoneme head's probabilities p [T, C]."""
        if self._w_phone is None:
            raise AvalipsError(f"model {self.ckpt.name}: has no phoneme head")
        x, _ = self._input(raw_features, None, "Engine.phone_probs")
        h, _ = self._sequence(self._delayed(x), self._net_init(1), "Engine.phone_probs")
        return _softmax(h @ self._w_phone + self._b_phone)

    # ---------------------------------------------------------------- streaming

    def init_state(self, batch: int = 1) -> State:
        """Zeros: the state before the first frame (forward's left padding), and the stream
        normalisation's start where the model has one."""
        sn = () if self._sn is None else streamnorm.init_state(self.config.n_features, batch)
        return (*self._net_init(batch), *sn)

    def _net_init(self, batch: int) -> State:
        k, h = self._k, self._hidden
        bufs = [np.zeros((batch, k - 1, n), np.float32) for n in self._n_in]
        return (*bufs, np.zeros((batch, h), np.float32), np.zeros((batch, h), np.float32))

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
            alpha[:, i], net = self._net_step(zeros, net)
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
        alpha, net = self._net_step(y, net)
        return alpha, (*net, *sn)

    def _net_step(self, y: np.ndarray, state: State) -> tuple[np.ndarray, State]:
        """The network's step on its inputs ``y [B, F]`` (normalised), its state only."""
        n_b = y.shape[0]
        new_state = []
        for (w, b), buf in zip(self._conv, state, strict=False):
            window = np.concatenate([buf.reshape(n_b, -1), y], axis=1)  # [B, k*in]
            new_state.append(window[:, y.shape[1] :].reshape(buf.shape))
            z = window @ w
            z += b
            y = np.maximum(z, 0.0, out=z)
        h, c = state[-2], state[-1]
        h_n = self._hidden
        gates = np.concatenate([y, h], axis=1) @ self._w_xh
        gates += self._b_lstm
        np.tanh(gates, out=gates)
        sig = gates[:, : 3 * h_n] * 0.5 + 0.5
        c = sig[:, h_n : 2 * h_n] * c + sig[:, :h_n] * gates[:, 3 * h_n :]
        h = sig[:, 2 * h_n :] * np.tanh(c)
        new_state += [h, c]
        return _softmax(h @ self._w_alpha + self._b_alpha), tuple(new_state)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z
