"""The network f_θ of DESIGN step 7 in torch (imports torch when loaded): training, the
reference, the ONNX graph.

The module of each architecture is its architecture's (``architectures.get(name).torch_net()``;
DESIGN's, ``causal_conv_lstm.py``, documents forward, step and the state); this module builds
it from a config or a checkpoint, and runs it behind the numpy engine's interface
(:class:`TorchEngine`, ``animate(engine="torch")``).

Delay (``cfg.delay_frames = d``, the low-latency models): output frame ``t`` sees feature
frames ``<= t - d`` only. ``forward`` puts ``d`` zero frames (normalised space) in front of
the input and drops its last ``d`` frames, so the output keeps the input's length. In
streaming, ``lead_in`` gives output frames ``0 … d-1`` (``d`` steps of zero vectors) and the
state after them; then consuming feature frame ``j`` yields output frame ``j + d``.
"""

from __future__ import annotations

import numpy as np

from avalips.core import streamnorm
from avalips.core.errors import require
from avalips.network import architectures, causal_conv_lstm
from avalips.network.causal_conv_lstm import BN_EPS
from avalips.network.checkpoint import Checkpoint, ModelConfig, load_checkpoint

torch = require("torch", "train")

__all__ = ["BN_EPS", "AvalipsNet", "ModelConfig", "State", "TorchEngine", "from_checkpoint"]

State = tuple  # the architecture's state tensors, batch first


def network(cfg: ModelConfig) -> torch.nn.Module:
    """A new (randomly initialised) network of ``cfg``'s architecture."""
    return architectures.get(cfg.architecture).torch_net()(cfg)


def from_checkpoint(ckpt: Checkpoint | str) -> torch.nn.Module:
    """The network of a checkpoint (or checkpoint path/name), in eval mode on the CPU."""
    ckpt = load_checkpoint(ckpt)
    return network(ckpt.config).load_tensors(ckpt.tensors, ckpt.name)


class AvalipsNet(causal_conv_lstm.torch_net()):
    """DESIGN's network (``causal_conv_lstm``), by the name training and the tests build it."""

    def __init__(self, cfg: ModelConfig | None = None) -> None:
        super().__init__(cfg or ModelConfig())

    @classmethod
    def from_checkpoint(cls, ckpt: Checkpoint | str) -> AvalipsNet:
        """The network of a checkpoint (or checkpoint path/name), in eval mode on the CPU."""
        ckpt = load_checkpoint(ckpt)
        return cls(ckpt.config).load_tensors(ckpt.tensors, ckpt.name)


class TorchEngine:
    """The torch reference network behind the numpy engine's interface (``--engine torch``).

    A model's per-stream normalisation (streamnorm.py) runs in numpy here as in the numpy
    engine; its state follows the network's: ``(*net state, k, stats)``."""

    def __init__(self, ckpt: Checkpoint) -> None:
        self.net = from_checkpoint(ckpt)
        self.mean = ckpt.feature_mean.astype(np.float32)
        self.std = ckpt.feature_std.astype(np.float32)
        self.sn = ckpt.config.stream_norm
        self.n_classes = ckpt.config.n_classes
        self._n_net = len(architectures.get(ckpt.config.architecture).state_names(ckpt.config))

    def _norm(self, raw: np.ndarray, sn_state=None, step: bool = False):
        """Raw features → (the network's inputs as torch, the stream normalisation's state)."""
        x = ((raw - self.mean) / self.std).astype(np.float32)
        if self.sn is not None:
            if step:
                x, sn_state = streamnorm.step(self.sn, x, sn_state)
            else:
                x, sn_state = streamnorm.apply(self.sn, x, sn_state)
        return torch.from_numpy(x), sn_state

    def _sn_init(self, batch: int) -> tuple:
        return () if self.sn is None else streamnorm.init_state(len(self.mean), batch)

    def run(self, raw: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return self.net(self._norm(raw)[0][None])[0][0].numpy()

    def init_state(self, batch: int = 1):
        return (*self.net.init_state(batch), *self._sn_init(batch))

    def lead_in(self, batch: int = 1):
        with torch.no_grad():
            alpha, state = self.net.lead_in(batch)
        return alpha.numpy(), (*state, *self._sn_init(batch))

    def step(self, raw: np.ndarray, state):
        net, sn = tuple(state[: self._n_net]), state[self._n_net :]
        x, sn = self._norm(raw, sn or None, step=True)
        with torch.no_grad():
            alpha, net = self.net.step(x, net)
        return alpha.numpy(), (*net, *(sn or ()))

    def run_stream(self, raw: np.ndarray, state):
        """``raw [T, F]`` continuing a one-stream ``state``: (alpha [T, C], state), equal to
        ``step`` frame by frame, at ``forward``'s speed (the network's ``run_stream``)."""
        if len(raw) <= 2:
            out = np.empty((len(raw), self.n_classes), np.float32)
            for i in range(len(raw)):
                a, state = self.step(raw[i : i + 1], state)
                out[i] = a[0]
            return out, state
        x, sn = self._norm(raw, state[self._n_net :] or None)
        with torch.no_grad():
            alpha, net = self.net.run_stream(x, tuple(state[: self._n_net]))
        return alpha.numpy(), (*net, *(sn or ()))
