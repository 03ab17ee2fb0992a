"""Export the streaming step to ONNX (``avalips export-onnx MODEL -o model.onnx``).

The graph is one frame of the network's ``step`` with the checkpoint's normalisation inside:

    inputs   features [B, 65] (raw, as audio.features gives them), then the architecture's
             state (``state_names``; DESIGN's network: conv_0 … conv_{L-1} [B, k-1, in_l],
             h [B, H], c [B, H])
    outputs  alpha [B, C], then each state's ``*_out`` (conv_0_out … conv_{L-1}_out, h_out, c_out)

``B`` is dynamic. Feed zeros as the first state, then each step's ``*_out`` back in. The
model's name, sha256, viseme classes and the timing (fps, lookahead) are in the ONNX metadata.

A model with a per-stream normalisation (streamnorm.py; metadata ``avalips.stream_norm``)
has two more states at the end, ``sn_count [B, 1]`` (frames seen) and ``sn_stats [B, 2F]``
(running mean, then running second moment less 1, so that zeros are the start here too).
A delayed model's lead-in steps are no frames of the stream: keep ``sn_count`` and
``sn_stats`` as they were through them (feed the other ``*_out`` back as usual).
"""

from __future__ import annotations

import json
import os
import warnings
from pathlib import Path

from avalips.core.errors import atomic_output, check_output, require
from avalips.core.streamnorm import step_torch
from avalips.core.timebase import FPS
from avalips.network import architectures
from avalips.network.checkpoint import Checkpoint, ModelConfig, load_checkpoint

OPSET = 17


def state_names(cfg: ModelConfig) -> list[str]:
    """Names of the network's state inputs, in order (outputs add ``_out``): its
    architecture's ``state_names``."""
    return architectures.get(cfg.architecture).state_names(cfg)


def export_onnx(model: Checkpoint | str | os.PathLike, output: str | os.PathLike) -> Path:
    """Write the streaming step of ``model`` (a Checkpoint, folder or name) to ``output``."""
    torch = require("torch", "train")
    onnx = require("onnx", "onnx")
    from avalips.network.model import from_checkpoint

    output = check_output(output)
    ckpt = load_checkpoint(model)
    net = from_checkpoint(ckpt)

    sn = ckpt.config.stream_norm
    n_f = ckpt.config.n_features

    class _Step(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.net = net
            self.register_buffer("mean", torch.from_numpy(ckpt.feature_mean.copy()))
            self.register_buffer("inv_std", torch.from_numpy(1.0 / ckpt.feature_std))
            # the stage's second moments start at 1 (the training variance): the graph's state
            # holds them less 1, so that the first state is zeros like every other
            prior = torch.cat([torch.zeros(n_f), torch.ones(n_f)])[None]
            self.register_buffer("prior", prior)

        def forward(self, features, *state):
            x = (features - self.mean) * self.inv_std
            if sn is None:
                alpha, new_state = self.net.step(x, state)
                return (alpha, *new_state)

            k, stats = state[-2], state[-1] + self.prior
            x, k, stats = step_torch(sn, x, k, stats)
            alpha, new_state = self.net.step(x, state[:-2])
            return (alpha, *new_state, k, stats - self.prior)

    step = _Step().eval()
    names = state_names(ckpt.config)
    sn_state = ()
    if sn is not None:
        names += ["sn_count", "sn_stats"]
        sn_state = (torch.zeros(1, 1), torch.zeros(1, 2 * n_f))
    inputs = ["features", *names]
    outputs = ["alpha", *[n + "_out" for n in names]]
    args = (torch.zeros(1, n_f), *net.init_state(1), *sn_state)
    with atomic_output(output) as tmp:
        with warnings.catch_warnings(), torch.no_grad():
            # The TorchScript exporter: the torch.export one needs onnxscript, which the
            # 'onnx' extra does not pull in, and gives the same graph for this network.
            warnings.simplefilter("ignore")
            torch.onnx.export(
                step,
                args,
                tmp,
                input_names=inputs,
                output_names=outputs,
                dynamic_axes={n: {0: "batch"} for n in inputs + outputs},
                opset_version=OPSET,
                dynamo=False,
            )
        proto = onnx.load(tmp)
        meta = {
            "avalips.format": "avalips.step",
            "avalips.model": ckpt.name,
            "avalips.sha256": ckpt.sha256,
            "avalips.classes": json.dumps(list(ckpt.viseme_map.classes)),
            "avalips.fps": str(FPS),
            "avalips.lookahead_ms": str(ckpt.config.lookahead_ms),
            # A model with delay d emits frame j + d for feature frame j: its first d frames
            # come from d lead-in steps fed the feature mean (zero once normalised).
            "avalips.delay_frames": str(ckpt.config.delay_frames),
            "avalips.state": json.dumps(names),
        }
        if sn is not None:
            meta["avalips.stream_norm"] = json.dumps(sn.to_dict())
        for key, value in meta.items():
            prop = proto.metadata_props.add()
            prop.key, prop.value = key, value
        onnx.save(proto, tmp)
    return output


def cli_export_onnx(args) -> int:
    path = export_onnx(args.model, args.output)
    print(f"wrote {path}")
    return 0
