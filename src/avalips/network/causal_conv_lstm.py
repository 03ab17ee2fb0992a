"""The network f_θ of DESIGN step 7: causal convolutions, one LSTM, two heads.

Everything this architecture is, in one place (``architectures.py`` registers it as
:data:`NAME`, the default of ``ModelConfig.architecture``):

- :func:`tensor_layout`: the name and shape of every tensor of its checkpoints;
- :func:`state_names`: its streaming state, as the engines and the ONNX graph carry it;
- :class:`NumpyNet`: the light runtime's forward pass and step (numpy, float32);
- :func:`torch_net`: the torch ``nn.Module`` (training, the reference; imports torch on
  its first call, so that this module stays torch-free).

Both take the network's inputs: features normalised by the checkpoint's mean and std (and
its stream normalisation, where it has one). The engines (``engine.py``, ``model.py``) do
that, the delay's padding and the lead-in, the same for every architecture.

Streaming state: a tuple ``(conv_0, …, conv_{L-1}, h, c)`` of arrays, batch first;
``conv_l [B, k-1, in_l]`` holds the last ``k-1`` inputs of conv layer ``l``, oldest first
(zeros at the start, as the left padding of ``forward``); ``h, c [B, H]`` are the LSTM's.

The numpy pass gives the torch model's numbers in eval mode (≤ 1e-5): batch norm is folded
into each convolution, and each convolution is one matrix product over the flattened window
of its last ``k`` inputs; offline, that and the LSTM's input projection run over blocks of
frames at once, so only the LSTM recurrence loops over frames.
"""

from __future__ import annotations

import functools
import os

import numpy as np

from avalips.core.errors import AvalipsError, require
from avalips.core.threads import thread_pool

NAME = "causal_conv_lstm"
BN_EPS = 1e-5  # the network's batch norm epsilon (torch's default), used again when folding it

State = tuple  # (conv_0, ..., conv_{L-1}, h, c), batch first

_AHEAD_FRAMES = 250  # offline: frames per block convolved ahead of the recurrence


def tensor_layout(cfg) -> dict[str, tuple[int, ...]]:
    """Name → shape of every tensor a checkpoint of ``cfg`` holds (torch's layouts).

    ``conv.l.weight [channels, in_l, kernel]`` (no bias: batch norm follows),
    ``bn.l.{weight,bias,running_mean,running_var} [channels]``, the LSTM's
    ``lstm.{weight_ih_l0 [4H, channels], weight_hh_l0 [4H, H], bias_ih_l0, bias_hh_l0 [4H]}``
    (gates i, f, g, o), ``alpha_head.{weight [C, H], bias [C]}`` and, with the phoneme head,
    ``phone_head.{weight, bias}``.
    """
    shapes: dict[str, tuple[int, ...]] = {}
    c, h, n = cfg.channels, cfg.lstm_hidden, cfg.n_classes
    for layer, n_in in enumerate(_inputs(cfg)):
        shapes[f"conv.{layer}.weight"] = (c, n_in, cfg.kernel_size)
        for stat in ("weight", "bias", "running_mean", "running_var"):
            shapes[f"bn.{layer}.{stat}"] = (c,)
    shapes["lstm.weight_ih_l0"] = (4 * h, c)
    shapes["lstm.weight_hh_l0"] = (4 * h, h)
    shapes["lstm.bias_ih_l0"] = (4 * h,)
    shapes["lstm.bias_hh_l0"] = (4 * h,)
    heads = ("alpha_head", "phone_head") if cfg.phoneme_head else ("alpha_head",)
    for head in heads:
        shapes[f"{head}.weight"] = (n, h)
        shapes[f"{head}.bias"] = (n,)
    return shapes


def state_names(cfg) -> list[str]:
    """Names of the streaming state's arrays, in order (the ONNX graph's state inputs)."""
    return [f"conv_{i}" for i in range(cfg.conv_layers)] + ["h", "c"]


def _inputs(cfg) -> list[int]:
    """Input channels of each conv layer."""
    return [cfg.n_features] + [cfg.channels] * (cfg.conv_layers - 1)


# --------------------------------------------------------------------------- numpy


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


def fold_conv(t: dict[str, np.ndarray], layer: int) -> tuple[np.ndarray, np.ndarray]:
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


class NumpyNet:
    """The network of ``cfg`` with the weights ``tensors`` (:func:`tensor_layout`), numpy.

    ``run(x [T, F], state) -> (p [T, C], state)`` one stream, offline (a head's softmax);
    ``step(x [B, F], state) -> (alpha [B, C], state)`` one frame of each stream;
    ``init_state(batch)``. Inputs are the network's (normalised features).
    """

    def __init__(self, cfg, tensors: dict[str, np.ndarray]) -> None:
        t = tensors
        self._k = cfg.kernel_size
        self._n_in = _inputs(cfg)
        self._conv = [fold_conv(t, layer) for layer in range(cfg.conv_layers)]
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
        self._heads = {"alpha": (_aligned(t["alpha_head.weight"].T), t["alpha_head.bias"].copy())}
        if cfg.phoneme_head:
            self._heads["phone"] = (_aligned(t["phone_head.weight"].T), t["phone_head.bias"].copy())

    def init_state(self, batch: int) -> State:
        """Zeros: the state before the first frame (forward's left padding)."""
        k, h = self._k, self._hidden
        bufs = [np.zeros((batch, k - 1, n), np.float32) for n in self._n_in]
        return (*bufs, np.zeros((batch, h), np.float32), np.zeros((batch, h), np.float32))

    # ------------------------------------------------------------------ offline

    def run(
        self, x: np.ndarray, state: State, name: str, head: str = "alpha"
    ) -> tuple[np.ndarray, State]:
        """x [T, F] of one stream, its state → (the ``head``'s softmax [T, C], the state
        after frame T-1). ``name`` is the caller's, for errors.

        The convolutions and the LSTM's input products run over all frames at once (over
        blocks of :data:`_AHEAD_FRAMES`, one block ahead in a second thread, when there are
        two blocks or more and a second core: 33 vs 46 ms for 60 s); only the recurrence
        loops frame by frame.
        """
        if state[-1].shape[0] != 1:
            raise ValueError(f"{name} runs one stream; the state holds {state[-1].shape[0]}")
        n_t = x.shape[0]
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
                block = self._conv_block(x[s : s + _AHEAD_FRAMES], conv_bufs)
                self._recurrence(block, out[s : s + len(block) + 1], cell)
        else:
            # Blocks of frames: a second thread convolves block j + 1 while this one runs
            # the recurrence over block j. The convolutions are a few large BLAS products,
            # which release the GIL; the calls, their shapes and their order are the
            # one-thread ones, so the numbers are too, bit for bit.
            ahead = pool.submit(self._conv_block, x[:_AHEAD_FRAMES], conv_bufs)
            for s in starts:
                gates_x = ahead.result()
                if s + _AHEAD_FRAMES < n_t:
                    nxt = x[s + _AHEAD_FRAMES : s + 2 * _AHEAD_FRAMES]
                    ahead = pool.submit(self._conv_block, nxt, conv_bufs)
                self._recurrence(gates_x, out[s : s + len(gates_x) + 1], cell)
        new_state = [buf[None].copy() for buf in conv_bufs]
        new_state += [out[n_t][None].copy(), cell[None]]
        w, b = self._heads[head]
        return _softmax(out[1:] @ w + b), tuple(new_state)

    def _conv_block(self, x: np.ndarray, bufs: list[np.ndarray]) -> np.ndarray:
        """Convolve and project the network inputs ``x [n, F]``: the LSTM input gates
        ``[n, 4H]``. ``bufs`` (each layer's last k-1 inputs) is advanced in place."""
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

    # ---------------------------------------------------------------- streaming

    def step(self, y: np.ndarray, state: State) -> tuple[np.ndarray, State]:
        """One frame of each stream: ``y [B, F]`` → (alpha [B, C], new state); the input
        state is not modified."""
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
        w, b = self._heads["alpha"]
        return _softmax(h @ w + b), tuple(new_state)


def _softmax(z: np.ndarray) -> np.ndarray:
    z = z - z.max(axis=-1, keepdims=True)
    np.exp(z, out=z)
    z /= z.sum(axis=-1, keepdims=True)
    return z


# --------------------------------------------------------------------------- torch


@functools.cache
def torch_net() -> type:
    """The torch ``nn.Module`` of this architecture (imports torch, once).

    ``Net(cfg)``: ``forward(x [B, T, F]) -> (alpha [B, T, C] softmax, phone_logp [B, T, C]
    log-softmax or None)``; ``init_state(batch)``; ``step(x [B, F], state) -> (alpha [B, C],
    state)`` equal to ``forward`` frame by frame in eval mode, a pure function of its inputs
    (so it exports to ONNX); ``run_stream(x [T, F], state) -> (alpha [T, C], state)`` one
    stream continuing its state at ``forward``'s speed; ``lead_in(batch)``;
    ``state_tensors()`` the weights as :func:`tensor_layout` names them.
    """
    torch = require("torch", "train")
    nn, F = torch.nn, torch.nn.functional

    class CausalConvLSTM(nn.Module):
        """Causal Conv1d + BatchNorm + ReLU (× conv_layers), one LSTM, alpha and phoneme
        heads."""

        def __init__(self, cfg) -> None:
            super().__init__()
            self.cfg = cfg
            # No conv bias: the batch norm after each conv has its own.
            self.conv = nn.ModuleList(
                nn.Conv1d(i, cfg.channels, cfg.kernel_size, bias=False) for i in _inputs(cfg)
            )
            self.bn = nn.ModuleList(nn.BatchNorm1d(cfg.channels, eps=BN_EPS) for _ in _inputs(cfg))
            self.lstm = nn.LSTM(cfg.channels, cfg.lstm_hidden, batch_first=True)
            self.alpha_head = nn.Linear(cfg.lstm_hidden, cfg.n_classes)
            self.phone_head = (
                nn.Linear(cfg.lstm_hidden, cfg.n_classes) if cfg.phoneme_head else None
            )

        def _hidden(self, x):
            """x [B, T, F] normalised features → LSTM outputs [B, T, H]."""
            d = self.cfg.delay_frames
            if d:
                x = torch.cat([x.new_zeros(x.shape[0], d, x.shape[2]), x], dim=1)[:, : x.shape[1]]
            y = x.transpose(1, 2)
            for conv, bn in zip(self.conv, self.bn, strict=True):
                # Left padding only: frame t sees frames t-k+1..t, never later ones.
                y = torch.relu(bn(conv(F.pad(y, (self.cfg.kernel_size - 1, 0)))))
            h, _ = self.lstm(y.transpose(1, 2))
            return h

        def forward(self, x):
            """x [B, T, n_features] normalised → (alpha [B, T, C] softmax, phone_logp
            [B, T, C] log-softmax, or None without the phoneme head)."""
            h = self._hidden(x)
            alpha = torch.softmax(self.alpha_head(h), dim=-1)
            if self.phone_head is None:
                return alpha, None
            return alpha, torch.log_softmax(self.phone_head(h), dim=-1)

        def init_state(self, batch: int = 1) -> State:
            """The state before the first frame: zeros (the same as forward's padding)."""
            p, cfg = self.alpha_head.weight, self.cfg
            bufs = [p.new_zeros(batch, cfg.kernel_size - 1, i) for i in _inputs(cfg)]
            h = cfg.lstm_hidden
            return (*bufs, p.new_zeros(batch, h), p.new_zeros(batch, h))

        def lead_in(self, batch: int = 1):
            """The first ``delay_frames`` outputs ``[B, d, C]`` (``d`` steps of zero
            vectors, as ``forward``'s delay padding) and the state after them;
            ``init_state`` when ``d = 0``."""
            state = self.init_state(batch)
            zero = self.alpha_head.weight.new_zeros(batch, self.cfg.n_features)
            alphas = []
            for _ in range(self.cfg.delay_frames):
                alpha, state = self.step(zero, state)
                alphas.append(alpha)
            if not alphas:
                return zero.new_zeros(batch, 0, self.cfg.n_classes), state
            return torch.stack(alphas, dim=1), state

        def step(self, x, state: State):
            """One frame: x [B, n_features] normalised, state → (alpha [B, C], new state).

            Equal to ``forward`` frame by frame in eval mode (batch norm uses its running
            statistics); the input state is not modified.
            """
            *bufs, h, c = state
            y = x
            new_bufs = []
            for conv, bn, buf in zip(self.conv, self.bn, bufs, strict=True):
                window = torch.cat([buf, y[:, None, :]], dim=1)  # [B, k, in], oldest first
                new_bufs.append(window[:, 1:])
                y = torch.relu(bn(conv(window.transpose(1, 2))))[:, :, 0]
            out, (h, c) = self.lstm(y[:, None, :], (h[None], c[None]))
            alpha = torch.softmax(self.alpha_head(out[:, 0]), dim=-1)
            return alpha, (*new_bufs, h[0], c[0])

        def run_stream(self, x, state: State):
            """``x [T, F]`` of one stream continuing its ``state`` → (alpha [T, C], state),
            equal to ``step`` frame by frame: the convolutions left-padded with the state's
            buffers, the LSTM started from its h and c."""
            *bufs, h, c = state
            y = x[None].transpose(1, 2)  # [1, F, T]
            new_bufs = []
            for conv, bn, buf in zip(self.conv, self.bn, bufs, strict=True):
                padded = torch.cat([buf.transpose(1, 2), y], dim=2)  # the last k-1 inputs first
                new_bufs.append(padded[:, :, padded.shape[2] - buf.shape[1] :].transpose(1, 2))
                y = torch.relu(bn(conv(padded)))
            out, (h, c) = self.lstm(y.transpose(1, 2), (h[None], c[None]))
            alpha = torch.softmax(self.alpha_head(out[0]), dim=-1)
            return alpha, (*[b.contiguous() for b in new_bufs], h[0], c[0])

        def state_tensors(self) -> dict:
            """The weights as float32 numpy arrays, named as :func:`tensor_layout`."""
            sd = self.state_dict()
            return {
                name: sd[name].detach().cpu().float().numpy().copy()
                for name in tensor_layout(self.cfg)
            }

        def load_tensors(self, tensors: dict[str, np.ndarray], where: str):
            """Load a checkpoint's validated ``tensors``; → self in eval mode on the CPU."""
            state = {k: torch.from_numpy(v.copy()) for k, v in tensors.items()}
            result = self.load_state_dict(state, strict=False)
            missing = [k for k in result.missing_keys if not k.endswith("num_batches_tracked")]
            if missing or result.unexpected_keys:  # the checkpoint validated the names already
                raise AvalipsError(f"model {where}: tensors do not fit the network: {missing}")
            return self.eval()

    return CausalConvLSTM
