"""Convert an avalips checkpoint into the one-file model of the browser package (js/).

    .venv/bin/python tools/export_web_model.py         # default → js/models/default.avalips.bin
    .venv/bin/python tools/export_web_model.py --model fast -o x.bin --dtype float32
    .venv/bin/python tools/export_web_model.py --site OUT   # a static no-server viewer in OUT

The file: the 4 bytes ``AVLW``, a little-endian uint32 header length, the header (JSON,
sorted keys, padded with spaces so the tensors start on an 8-byte boundary), then the
tensors, each at its header offset (8-byte aligned), little-endian. Batch norm is folded
into the convolutions here (in float64, as ``engine.Engine`` folds it), so the browser does
no algebra on the weights. Matrices are stored as float16 by default (half the download:
the package stays under 3 MB gzipped; the outputs move by < 1e-3, which tests/test_web.py
checks against ``avalips.animate``), vectors always as float32. The same checkpoint gives
the same bytes on every run (tests/test_web.py re-runs it against the shipped file).
"""

from __future__ import annotations

import argparse
import json
import shutil
import struct
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))

from avalips.core import audio, timebase  # noqa: E402
from avalips.core.errors import AvalipsError  # noqa: E402
from avalips.network.causal_conv_lstm import BN_EPS  # noqa: E402
from avalips.network.checkpoint import load_checkpoint  # noqa: E402

MAGIC = b"AVLW"
FORMAT = "avalips.web-model"
VERSION = 1
# a model with a per-stream normalisation (header model.stream_norm, js/lib/streamnorm.js): a
# reader older than the stage refuses the file instead of animating it without the stage
STREAM_NORM_VERSION = 2
DTYPES = ("float16", "float32")
DEFAULT_OUT = ROOT / "js" / "models" / "default.avalips.bin"
_ALIGN = 8


def _fold_conv(t: dict[str, np.ndarray], layer: int) -> tuple[np.ndarray, np.ndarray]:
    """Conv weight [C, in, k] and its batch norm → (W [C, k*in] float64, b [C]).

    Row ``c`` multiplies the window of the last ``k`` inputs flattened oldest frame first
    (the engine's state layout); the arithmetic is ``causal_conv_lstm.fold_conv``'s."""
    w = t[f"conv.{layer}.weight"].astype(np.float64)
    gamma, beta = t[f"bn.{layer}.weight"], t[f"bn.{layer}.bias"]
    mean, var = t[f"bn.{layer}.running_mean"], t[f"bn.{layer}.running_var"]
    scale = gamma.astype(np.float64) / np.sqrt(var.astype(np.float64) + BN_EPS)
    w = w * scale[:, None, None]
    b = (beta - mean * scale).astype(np.float32)
    c_out, c_in, k = w.shape
    return w.transpose(0, 2, 1).reshape(c_out, k * c_in), b


def web_tensors(ckpt) -> dict[str, tuple[np.ndarray, bool]]:
    """``{name: (array, is_matrix)}`` in the order and layout js/lib/network.js reads."""
    cfg, t = ckpt.config, ckpt.tensors
    out: dict[str, tuple[np.ndarray, bool]] = {
        "feature_mean": (ckpt.feature_mean.astype(np.float32), False),
        # the engine's own float32 reciprocal, so the normalised inputs are its inputs
        "feature_inv_std": ((1.0 / ckpt.feature_std.astype(np.float64)).astype(np.float32), False),
    }
    for layer in range(cfg.conv_layers):
        w, b = _fold_conv(t, layer)
        out[f"conv.{layer}.w"] = (w, True)
        out[f"conv.{layer}.b"] = (b, False)
    # one matrix [4H, C + H] over [x, h], gates in torch's order (i, f, g, o)
    w_xh = np.concatenate([t["lstm.weight_ih_l0"], t["lstm.weight_hh_l0"]], axis=1)
    out["lstm.w"] = (w_xh.astype(np.float64), True)
    b = t["lstm.bias_ih_l0"].astype(np.float64) + t["lstm.bias_hh_l0"]
    out["lstm.b"] = (b.astype(np.float32), False)
    out["alpha.w"] = (t["alpha_head.weight"].astype(np.float64), True)
    out["alpha.b"] = (t["alpha_head.bias"].astype(np.float32), False)
    return out


def _mel_edges() -> list[int]:
    """psf's filter edges in FFT bins, from the Python features (JS then floors nothing)."""
    edges, _ = audio._segments()
    return [int(e) for e in edges]


def export(model="default", dtype: str = "float16") -> bytes:
    """The web model file of checkpoint ``model`` (a name or folder) as bytes."""
    if dtype not in DTYPES:
        raise AvalipsError(f"dtype {dtype!r}: expected one of {', '.join(DTYPES)}")
    ckpt = load_checkpoint(model)
    cfg = ckpt.config
    vm = ckpt.viseme_map
    classes = list(vm["classes"] if isinstance(vm, dict) else vm.classes)
    vm_name = vm["name"] if isinstance(vm, dict) else vm.name
    blobs, index, offset = [], {}, 0
    for name, (a, is_matrix) in web_tensors(ckpt).items():
        kind = dtype if is_matrix else "float32"
        data = np.ascontiguousarray(a.astype("<f2" if kind == "float16" else "<f4")).tobytes()
        pad = -len(data) % _ALIGN
        index[name] = {"dtype": kind, "shape": list(a.shape), "offset": offset}
        blobs.append(data + b"\0" * pad)
        offset += len(data) + pad
    header = {
        "format": FORMAT,
        "version": VERSION if cfg.stream_norm is None else STREAM_NORM_VERSION,
        "name": ckpt.name,
        "source_sha256": ckpt.sha256,
        "model": cfg.to_dict(),
        "lookahead_ms": cfg.lookahead_ms,
        "viseme_set": vm_name,
        "classes": classes,
        "features": {
            "sample_rate": timebase.SAMPLE_RATE,
            "hop": timebase.HOP,
            "window": timebase.WINDOW,
            "history": timebase.HISTORY,
            "nfft": audio.NFFT,
            "n_mfcc": audio.N_MFCC,
            "n_filt": audio.N_FILT,
            "preemph": audio.PREEMPH,
            "ceplifter": audio.CEPLIFTER,
            "mel_edges": _mel_edges(),
        },
        "tensors": index,
    }
    text = json.dumps(header, sort_keys=True, separators=(",", ":")).encode()
    text += b" " * (-(len(MAGIC) + 4 + len(text)) % _ALIGN)
    return MAGIC + struct.pack("<I", len(text)) + text + b"".join(blobs)


def write_site(out: Path, model_bytes: bytes) -> None:
    """A static folder serving the no-server viewer: any web server (``python -m
    http.server``) can host it. Holds the viewer, three.js, the avalips-web package with
    ``model_bytes`` as its default model, and the default avatar."""
    web = ROOT / "src" / "avalips" / "web"
    js = ROOT / "js"
    if out.exists() and any(out.iterdir()):
        raise AvalipsError(f"{out}: exists and is not empty")
    out.mkdir(parents=True, exist_ok=True)
    shutil.copytree(web / "vendor", out / "vendor")
    shutil.copy(web / "standalone.html", out / "index.html")
    for name in ("standalone.js", "stage.js", "ui.js", "viewer.css"):
        shutil.copy(web / name, out / name)
    pkg = out / "avalips-web"
    pkg.mkdir()
    for name in ("index.js", "worklet.js", "package.json", "LICENSE"):
        shutil.copy(js / name, pkg / name)
    shutil.copytree(js / "lib", pkg / "lib")
    (pkg / "models").mkdir()
    (pkg / "models" / DEFAULT_OUT.name).write_bytes(model_bytes)
    shutil.copy(ROOT / "src" / "avalips" / "data" / "avatars" / "default.glb", out / "avatar.glb")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--model", default="default", help="checkpoint name or folder")
    p.add_argument("-o", "--output", type=Path, default=None, help=f"default {DEFAULT_OUT}")
    p.add_argument("--dtype", default="float16", choices=DTYPES, help="storage of the matrices")
    p.add_argument("--site", type=Path, default=None, help="write a static viewer folder here")
    args = p.parse_args(argv)
    try:
        data = export(args.model, args.dtype)
        if args.site is not None:
            write_site(args.site, data)
            print(f"{args.site}: static no-server viewer ({len(data)} byte model)")
        if args.output is not None or args.site is None:
            out = args.output or DEFAULT_OUT
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(data)
            print(f"{out}: {len(data)} bytes ({args.model}, {args.dtype})")
    except AvalipsError as exc:
        print(f"avalips: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
