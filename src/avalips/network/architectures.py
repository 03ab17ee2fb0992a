"""The network architectures a checkpoint may name (``ModelConfig.architecture``).

An architecture is one module that offers, under its :data:`NAME`:

- ``tensor_layout(cfg) -> {name: shape}``: every tensor of its checkpoints (``checkpoint.py``
  validates against it and ``tiny_random`` fills it);
- ``state_names(cfg) -> [name, ...]``: its streaming state's arrays, batch first (the engines'
  state, the ONNX graph's state inputs);
- ``NumpyNet(cfg, tensors)``: ``init_state(batch)``, ``run(x [T, F], state, name, head)``
  and ``step(x [B, F], state)`` on normalised features (``engine.Engine`` wraps it);
- ``torch_net() -> nn.Module class``: ``forward``, ``init_state``, ``step``, ``run_stream``,
  ``lead_in``, ``state_tensors``, ``load_tensors`` (``model.py``, training, ONNX export).

A new architecture is one such module and its line in :data:`_MODULES`.
"""

from __future__ import annotations

from types import ModuleType

from avalips.core.errors import AvalipsError
from avalips.network import causal_conv_lstm

_MODULES = (causal_conv_lstm,)
ARCHITECTURES: dict[str, ModuleType] = {m.NAME: m for m in _MODULES}
DEFAULT = causal_conv_lstm.NAME  # DESIGN step 7's, and every checkpoint's that names none


def get(name: str) -> ModuleType:
    """The module of architecture ``name``; AvalipsError for a name this avalips lacks."""
    try:
        return ARCHITECTURES[name]
    except (KeyError, TypeError):
        raise AvalipsError(
            f"architecture {name!r} unknown (known: {', '.join(ARCHITECTURES)})"
        ) from None
