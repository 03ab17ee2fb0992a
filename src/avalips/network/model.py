"""The network f_θ of DESIGN step 7 (torch): causal convolutions, an LSTM, two heads.

``forward`` runs whole sequences (training, the reference); ``step`` runs one frame with an
explicit state, a pure function of its inputs (so it exports to ONNX) that gives the same
numbers as ``forward`` in eval mode. The torch-free engine (``avalips.network.engine``) computes the
same network with numpy from the same checkpoint.

Streaming state: a tuple ``(conv_0, …, conv_{L-1}, h, c)``; ``conv_l [B, k-1, in_l]`` holds the
last ``k-1`` inputs of conv layer ``l``, oldest first (zeros at the start, as the left padding
of ``forward``); ``h, c [B, H]`` are the LSTM's.

Delay (``cfg.delay_frames = d``, the low-latency models): output frame ``t`` sees feature
frames ``<= t - d`` only. ``forward`` puts ``d`` zero frames (normalised space) in front of
the input and drops its last ``d`` frames, so the output keeps the input's length. In
streaming, :meth:`AvalipsNet.lead_in` gives output frames ``0 … d-1`` (``d`` steps of zero
vectors) and the state after them; then consuming feature frame ``j`` yields output frame
``j + d``.
"""

from __future__ import annotations

from avalips.core.errors import AvalipsError, require
from avalips.network.checkpoint import (
    BN_EPS,
    Checkpoint,
    ModelConfig,
    expected_tensors,
    load_checkpoint,
)

torch = require("torch", "train")
nn = torch.nn
F = torch.nn.functional

__all__ = ["BN_EPS", "AvalipsNet", "ModelConfig", "State"]

State = tuple  # (conv_0, ..., conv_{L-1}, h, c) tensors, see the module docstring


class AvalipsNet(nn.Module):
    """Causal Conv1d + BatchNorm + ReLU (× conv_layers), one LSTM, alpha and phoneme heads."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or ModelConfig()
        self.cfg = cfg
        n_in = [cfg.n_features] + [cfg.channels] * (cfg.conv_layers - 1)
        # No conv bias: the batch norm after each conv has its own.
        self.conv = nn.ModuleList(
            nn.Conv1d(i, cfg.channels, cfg.kernel_size, bias=False) for i in n_in
        )
        self.bn = nn.ModuleList(nn.BatchNorm1d(cfg.channels, eps=BN_EPS) for _ in n_in)
        self.lstm = nn.LSTM(cfg.channels, cfg.lstm_hidden, batch_first=True)
        self.alpha_head = nn.Linear(cfg.lstm_hidden, cfg.n_classes)
        self.phone_head = nn.Linear(cfg.lstm_hidden, cfg.n_classes) if cfg.phoneme_head else None

    def _hidden(self, x: torch.Tensor) -> torch.Tensor:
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

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x [B, T, n_features] normalised → (alpha [B, T, C] softmax, phone_logp [B, T, C]
        log-softmax, or None without the phoneme head)."""
        h = self._hidden(x)
        alpha = torch.softmax(self.alpha_head(h), dim=-1)
        if self.phone_head is None:
            return alpha, None
        return alpha, torch.log_softmax(self.phone_head(h), dim=-1)

    def init_state(self, batch: int = 1) -> State:
        """The state before the first frame: zeros (the same as forward's padding)."""
        p = self.alpha_head.weight
        k, cfg = self.cfg.kernel_size, self.cfg
        n_in = [cfg.n_features] + [cfg.channels] * (cfg.conv_layers - 1)
        bufs = [p.new_zeros(batch, k - 1, i) for i in n_in]
        return (*bufs, p.new_zeros(batch, cfg.lstm_hidden), p.new_zeros(batch, cfg.lstm_hidden))

    def lead_in(self, batch: int = 1) -> tuple[torch.Tensor, State]:
        """The first ``delay_frames`` outputs ``[B, d, C]`` (``d`` steps of zero vectors, as
        ``forward``'s delay padding) and the state after them; ``init_state`` when ``d = 0``."""
        state = self.init_state(batch)
        zero = self.alpha_head.weight.new_zeros(batch, self.cfg.n_features)
        alphas = []
        for _ in range(self.cfg.delay_frames):
            alpha, state = self.step(zero, state)
            alphas.append(alpha)
        if not alphas:
            return zero.new_zeros(batch, 0, self.cfg.n_classes), state
        return torch.stack(alphas, dim=1), state

    def step(self, x: torch.Tensor, state: State) -> tuple[torch.Tensor, State]:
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

    def state_tensors(self) -> dict:
        """The weights as float32 numpy arrays, named as ``checkpoint.expected_tensors``."""
        sd = self.state_dict()
        return {
            name: sd[name].detach().cpu().float().numpy().copy()
            for name in expected_tensors(self.cfg)
        }

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint | str) -> AvalipsNet:
        """The network of a checkpoint (or checkpoint path/name), in eval mode on the CPU."""
        ckpt = load_checkpoint(ckpt)
        net = cls(ckpt.config)
        state = {k: torch.from_numpy(v.copy()) for k, v in ckpt.tensors.items()}
        result = net.load_state_dict(state, strict=False)
        missing = [k for k in result.missing_keys if not k.endswith("num_batches_tracked")]
        if missing or result.unexpected_keys:  # load_checkpoint validated the names already
            raise AvalipsError(f"model {ckpt.name}: tensors do not fit the network: {missing}")
        return net.eval()
