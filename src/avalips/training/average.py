"""An exponential moving average of a network's weights (Polyak averaging), for training.

The average is what a run validates, keeps as its best checkpoint and ships; the optimiser
steps the live weights. After step ``t`` (counted from 0) every floating-point entry of the
state (weights and batch-norm statistics) moves towards the live one by ``1 - d_t``, with
``d_t = min(decay, (1 + t) / (10 + t))``: the warm-up of TensorFlow's
``ExponentialMovingAverage(num_updates=t)``, so that the early average is not held to the
initialisation. Integer entries (batch norm's step count) are copied.
"""

from __future__ import annotations

from avalips.core.errors import require


def warmed_decay(decay: float, step: int) -> float:
    """The decay applied at update ``step`` (0-based)."""
    return min(decay, (1.0 + step) / (10.0 + step))


class WeightAverage:
    """The running average of ``net``'s state in ``average`` (a network of the same layout,
    never trained itself); :meth:`update` after every optimiser step."""

    def __init__(self, net, average, decay: float):
        average.load_state_dict(net.state_dict())
        average.requires_grad_(False)
        average.eval()
        self.net = average
        self.decay = decay
        self.steps = 0

    def update(self, net) -> None:
        torch = require("torch", "train")
        d = warmed_decay(self.decay, self.steps)
        self.steps += 1
        live = net.state_dict()
        with torch.no_grad():
            for name, kept in self.net.state_dict().items():
                if kept.dtype.is_floating_point:
                    kept.lerp_(live[name], 1.0 - d)
                else:
                    kept.copy_(live[name])

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.net.load_state_dict(state["net"])
        self.steps = int(state["steps"])
