"""Checkpoints: save, load and validate a trained model (torch-free).

A checkpoint is a folder holding ``model.safetensors`` (the weights, float32) and
``config.json``::

    {"format": "avalips.model", "version": 1,
     "model": {ModelConfig fields, "stream_norm": {...} only where the model has one},
     "viseme_map": {VisemeMap dict},
     "feature_mean": [65 floats], "feature_std": [65 floats],
     "avatar": {"name": ..., "sha256": ...},
     "training": {...}}

:func:`load_checkpoint` checks everything (format, version, config, every tensor's name and
shape, finite values, the normalisation) before any audio is read, and refuses a bad
checkpoint with one :class:`AvalipsError` naming the file. ``ModelConfig`` lives here, not
in ``model.py``, because loading a checkpoint must not import torch; ``avalips.network.model``
re-exports it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from avalips.core.errors import AvalipsError, from_json_object, write_folder_atomic
from avalips.core.phonemes import DEFAULT_MAP, VisemeMap, load_viseme_map
from avalips.core.streamnorm import StreamNorm
from avalips.core.streamnorm import parse as parse_stream_norm
from avalips.core.timebase import HOP_MS, LOOKAHEAD_MS
from avalips.network import architectures

FORMAT = "avalips.model"
VERSION = 1
WEIGHTS_FILE = "model.safetensors"
CONFIG_FILE = "config.json"

DATA_MODELS = Path(__file__).resolve().parents[1] / "data" / "models"
DEFAULT_MODEL_DIR = DATA_MODELS / "default"

TINY_SEED = 20240611  # fixed: "tiny-random" is the same model on every machine


@dataclass(frozen=True)
class ModelConfig:
    """Shape of the network of DESIGN step 7 (the defaults are the DESIGN's).

    ``architecture`` names the module that computes it (``architectures.py``); absent from
    config.json where it is the default, so that such a checkpoint reads as before it."""

    n_features: int = 65  # audio features per frame (DESIGN step 1)
    conv_layers: int = 4
    kernel_size: int = 3
    channels: int = 256
    lstm_hidden: int = 256
    n_classes: int = 15  # N + 1 viseme classes, class 0 silence
    phoneme_head: bool = True
    # Frame t is predicted from feature frames <= t - delay_frames only: each frame of delay
    # buys one hop (40 ms) of latency off the 130 ms lookahead. 0 in checkpoints without it.
    delay_frames: int = 0
    # DESIGN step 1's causal per-stream normalisation (streamnorm.py) on the normalised
    # features before the network; None (absent from config.json): off, as before it.
    stream_norm: StreamNorm | None = None
    architecture: str = architectures.DEFAULT

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name == "stream_norm":
                # a dict (config.json's) or a string ("ema:tau_s=3", a command line's) is
                # parsed; "" and {} are off
                if not isinstance(value, (StreamNorm, type(None))):
                    try:
                        object.__setattr__(self, f.name, parse_stream_norm(value))
                    except AvalipsError as exc:
                        raise AvalipsError(f"model config: {exc}") from None
            elif f.name == "architecture":
                try:
                    architectures.get(value)
                except AvalipsError as exc:
                    raise AvalipsError(f"model config: {exc}") from None
            elif f.name == "phoneme_head":
                if not isinstance(value, bool):
                    raise AvalipsError(
                        f"model config: {f.name} must be true or false, not {value!r}"
                    )
            elif f.name == "delay_frames":
                if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                    raise AvalipsError(
                        f"model config: delay_frames must be a non-negative integer, not {value!r}"
                    )
            elif isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise AvalipsError(
                    f"model config: {f.name} must be a positive integer, not {value!r}"
                )
        if self.n_classes < 2:
            raise AvalipsError(f"model config: n_classes must be at least 2, not {self.n_classes}")
        if LOOKAHEAD_MS - HOP_MS * self.delay_frames < 0:
            raise AvalipsError(
                f"model config: delay_frames {self.delay_frames} exceeds the {LOOKAHEAD_MS} ms "
                f"lookahead (at most {LOOKAHEAD_MS // HOP_MS} frames of {HOP_MS} ms)"
            )

    @property
    def context_frames(self) -> int:
        """Frames the convolutions see: the current one and ``L * (k - 1)`` before it.

        The LSTM carries state from further back; there are no future frames (the only
        lookahead is inside each feature window, :attr:`lookahead_ms`).
        """
        return self.conv_layers * (self.kernel_size - 1) + 1

    @property
    def lookahead_ms(self) -> int:
        """Audio after a frame's time that its output depends on: the feature window's 130 ms
        less one hop per frame of :attr:`delay_frames`."""
        return LOOKAHEAD_MS - HOP_MS * self.delay_frames

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        if self.stream_norm is None:
            # absent, not null: a checkpoint without the stage reads as before it, and an
            # avalips that predates the stage refuses one with it (an unknown key)
            del d["stream_norm"]
        if self.architecture == architectures.DEFAULT:
            del d["architecture"]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ModelConfig:
        """Build from a dict, refusing keys this version does not know."""
        return from_json_object(cls, d, "model config")


def expected_tensors(cfg: ModelConfig) -> dict[str, tuple[int, ...]]:
    """Name → shape of every tensor a checkpoint of ``cfg`` holds: its architecture's
    ``tensor_layout`` (e.g. ``causal_conv_lstm.tensor_layout``)."""
    return architectures.get(cfg.architecture).tensor_layout(cfg)


@dataclass
class Checkpoint:
    """A validated model: config, weights and everything inference needs with them.

    ``tensors`` are float32 numpy arrays named as in :func:`expected_tensors`;
    ``feature_mean``/``feature_std`` ``[n_features]`` normalise raw features;
    ``sha256`` is the digest of the safetensors bytes (the model's identity in outputs).
    """

    path: Path | None
    config: ModelConfig
    viseme_map: VisemeMap
    feature_mean: np.ndarray
    feature_std: np.ndarray
    tensors: dict[str, np.ndarray]
    sha256: str
    name: str
    avatar: dict[str, Any] = field(default_factory=dict)
    training: dict[str, Any] = field(default_factory=dict)

    def info(self) -> dict[str, str]:
        """``{"name", "sha256"}`` as recorded in animation files."""
        return {"name": self.name, "sha256": self.sha256}


def _viseme_map_to_dict(vm: VisemeMap | dict[str, Any]) -> dict[str, Any]:
    return vm.to_dict() if isinstance(vm, VisemeMap) else VisemeMap.from_dict(vm).to_dict()


def _check_vector(name: str, value: Any, n: int, where: str) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise AvalipsError(f"{where}: {name} must be a list of {n} numbers") from None
    if v.shape != (n,):
        raise AvalipsError(f"{where}: {name} has shape {list(v.shape)}, expected [{n}]")
    if not np.all(np.isfinite(v)):
        raise AvalipsError(f"{where}: {name} holds NaN or infinite values")
    return v.astype(np.float32)


def _check_tensors(
    tensors: dict[str, np.ndarray], cfg: ModelConfig, where: str
) -> dict[str, np.ndarray]:
    expected = expected_tensors(cfg)
    missing = sorted(set(expected) - set(tensors))
    extra = sorted(set(tensors) - set(expected))
    if missing:
        raise AvalipsError(f"{where}: missing tensor(s) {', '.join(missing)} for its config")
    if extra:
        raise AvalipsError(f"{where}: unexpected tensor(s) {', '.join(extra)} for its config")
    out = {}
    for name, shape in expected.items():
        t = np.asarray(tensors[name])
        if tuple(t.shape) != shape:
            raise AvalipsError(
                f"{where}: tensor {name} has shape {list(t.shape)}, its config needs {list(shape)}"
            )
        if not np.issubdtype(t.dtype, np.floating):
            raise AvalipsError(f"{where}: tensor {name} has dtype {t.dtype}, expected float32")
        if not np.all(np.isfinite(t)):
            raise AvalipsError(f"{where}: tensor {name} holds NaN or infinite values")
        if name.endswith("running_var") and np.any(t < 0):
            raise AvalipsError(f"{where}: tensor {name} has negative variances")
        out[name] = np.ascontiguousarray(t, dtype=np.float32)
    return out


def _parse_config(cfg_json: Any, where: str) -> dict[str, Any]:
    """Validate a parsed config.json into the Checkpoint fields other than the tensors."""
    if not isinstance(cfg_json, dict):
        raise AvalipsError(f"{where}: not a JSON object")
    fmt = cfg_json.get("format")
    if fmt != FORMAT:
        raise AvalipsError(f"{where}: not an avalips model (format {fmt!r}, expected {FORMAT!r})")
    version = cfg_json.get("version")
    if not isinstance(version, int) or isinstance(version, bool) or version < 1:
        raise AvalipsError(f"{where}: bad format version {version!r}")
    if version > VERSION:
        raise AvalipsError(
            f"model {where} was written by a newer avalips (format version {version}); "
            f"this one reads version {VERSION}"
        )
    for key in ("model", "viseme_map", "feature_mean", "feature_std"):
        if key not in cfg_json:
            raise AvalipsError(f"{where}: missing {key!r}")
    try:
        cfg = ModelConfig.from_dict(cfg_json["model"])
    except AvalipsError as exc:
        raise AvalipsError(f"{where}: {exc}") from None
    vm_dict = cfg_json["viseme_map"]
    if not isinstance(vm_dict, dict):
        raise AvalipsError(f"{where}: viseme_map must be a JSON object")
    viseme_map = VisemeMap.from_dict(vm_dict, origin=f"{where}: viseme map")
    if viseme_map.n_classes != cfg.n_classes:
        raise AvalipsError(
            f"{where}: viseme map has {viseme_map.n_classes} classes, the model {cfg.n_classes}"
        )
    mean = _check_vector("feature_mean", cfg_json["feature_mean"], cfg.n_features, where)
    std = _check_vector("feature_std", cfg_json["feature_std"], cfg.n_features, where)
    if np.any(std <= 0):
        raise AvalipsError(f"{where}: feature_std must be positive")
    avatar = cfg_json.get("avatar") or {}
    training = cfg_json.get("training") or {}
    if not isinstance(avatar, dict) or not isinstance(training, dict):
        raise AvalipsError(f"{where}: 'avatar' and 'training' must be JSON objects")
    return {
        "config": cfg,
        "viseme_map": viseme_map,
        "feature_mean": mean,
        "feature_std": std,
        "avatar": avatar,
        "training": training,
    }


def _build(
    path: Path | None, name: str, cfg_json: Any, blob: bytes, where: str, weights_where: str
) -> Checkpoint:
    """Validate config.json's content and the safetensors bytes into a Checkpoint."""
    fields = _parse_config(cfg_json, where)
    from safetensors.numpy import load

    try:
        tensors = load(blob)
    except Exception as exc:  # safetensors raises its own error types for corrupt headers
        raise AvalipsError(f"{weights_where}: not a readable safetensors file ({exc})") from None
    return Checkpoint(
        path=path,
        tensors=_check_tensors(tensors, fields["config"], weights_where),
        sha256=hashlib.sha256(blob).hexdigest(),
        name=name,
        **fields,
    )


def _config_json(
    config: ModelConfig,
    viseme_map: VisemeMap | dict[str, Any],
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    avatar: dict[str, Any] | None,
    training: dict[str, Any] | None,
) -> dict[str, Any]:
    return {
        "format": FORMAT,
        "version": VERSION,
        "model": config.to_dict(),
        "viseme_map": _viseme_map_to_dict(viseme_map),
        "feature_mean": [float(v) for v in np.asarray(feature_mean, dtype=np.float64)],
        "feature_std": [float(v) for v in np.asarray(feature_std, dtype=np.float64)],
        "avatar": dict(avatar or {}),
        "training": dict(training or {}),
    }


def _weights_bytes(tensors: dict[str, np.ndarray]) -> bytes:
    from safetensors.numpy import save

    return save({k: np.ascontiguousarray(v, dtype=np.float32) for k, v in tensors.items()})


def save_checkpoint(
    path: str | os.PathLike,
    config: ModelConfig,
    tensors: dict[str, np.ndarray],
    *,
    viseme_map: VisemeMap | dict[str, Any],
    feature_mean: np.ndarray,
    feature_std: np.ndarray,
    avatar: dict[str, Any] | None = None,
    training: dict[str, Any] | None = None,
) -> Checkpoint:
    """Write a checkpoint folder at ``path`` atomically and return it as loaded.

    ``tensors`` as :func:`expected_tensors` names them (``AvalipsNet.state_tensors()``);
    ``viseme_map`` a VisemeMap (or its dict); ``avatar`` ``{"name", "sha256"}``; ``training``
    a JSON-able summary. The folder is built beside ``path`` and renamed into place, replacing
    an older checkpoint there; a failure leaves nothing behind.
    """
    path = Path(path)
    cfg_json = _config_json(config, viseme_map, feature_mean, feature_std, avatar, training)
    blob = _weights_bytes(tensors)
    # Validate before writing, so that nothing unloadable is ever saved.
    ckpt = _build(path, path.name, cfg_json, blob, str(path), str(path))
    config_bytes = (json.dumps(cfg_json, indent=1) + "\n").encode()
    write_folder_atomic(path, {WEIGHTS_FILE: blob, CONFIG_FILE: config_bytes})
    return ckpt


def _load_folder(folder: Path, name: str) -> Checkpoint:
    if not folder.exists():
        hint = "" if len(folder.parts) > 1 else f" (names: {', '.join(MODEL_NAMES)})"
        raise AvalipsError(f"model {folder}: no such file or folder{hint}")
    if folder.is_file():
        if folder.name in (CONFIG_FILE, WEIGHTS_FILE):
            folder = folder.parent
        else:
            raise AvalipsError(f"model {folder}: expected a checkpoint folder with {CONFIG_FILE}")
    cfg_path, weights_path = folder / CONFIG_FILE, folder / WEIGHTS_FILE
    for p in (cfg_path, weights_path):
        if not p.is_file():
            raise AvalipsError(f"model {folder}: missing {p.name}")
    try:
        cfg_json = json.loads(cfg_path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AvalipsError(f"{cfg_path}: cannot read config ({exc})") from None
    try:
        blob = weights_path.read_bytes()
    except OSError as exc:
        raise AvalipsError(f"{weights_path}: cannot read ({exc.strerror})") from None
    # The config (and its version) is checked before the tensors: a newer format is refused
    # as such, not as a tensor mismatch.
    return _build(folder, name, cfg_json, blob, str(cfg_path), str(weights_path))


_TINY: Checkpoint | None = None
_warned_default = False


def tiny_random() -> Checkpoint:
    """A small random model (2 conv layers, 16 channels, LSTM 16, oculus15), always the same.

    Built with numpy from :data:`TINY_SEED`, so every command runs end to end without a trained
    model or torch. Its normalisation is the rough scale of speech features (MFCC ±15, log
    filterbank −5 ± 2, subband centroids at their band centres ± 50 Hz) so that the random
    net's outputs move with the audio instead of saturating.
    """
    global _TINY
    if _TINY is None:
        cfg = ModelConfig(conv_layers=2, kernel_size=3, channels=16, lstm_hidden=16, n_classes=15)
        rng = np.random.default_rng(TINY_SEED)
        tensors = {}
        for name, shape in expected_tensors(cfg).items():
            if name.endswith("running_mean"):
                t = rng.normal(0.0, 0.2, shape)
            elif name.endswith("running_var"):
                t = rng.uniform(0.5, 1.5, shape)
            elif name.startswith("bn.") and name.endswith("weight"):
                t = rng.uniform(0.5, 1.5, shape)
            else:  # torch's default init: uniform(±1/sqrt(fan_in)), heads scaled up
                fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else cfg.lstm_hidden
                scale = 4.0 if "head" in name else 1.0
                t = rng.uniform(-1.0, 1.0, shape) * scale / math.sqrt(fan_in)
            tensors[name] = t.astype(np.float32)
        mean = np.concatenate([np.zeros(13), np.full(26, -5.0), np.geomspace(110, 11000, 26)])
        std = np.concatenate([np.full(13, 15.0), np.full(26, 2.0), np.full(26, 50.0)])
        cfg_json = _config_json(
            cfg, load_viseme_map(DEFAULT_MAP), mean, std, {}, {"note": "random weights, untrained"}
        )
        _TINY = _build(
            None, "tiny-random", cfg_json, _weights_bytes(tensors), "tiny-random", "tiny-random"
        )
    return _TINY


def _default() -> Checkpoint:
    """The shipped trained model; until one ships, "tiny-random" with a one-time warning.

    This is the only place that decides what "default" means.
    """
    global _warned_default
    if (DEFAULT_MODEL_DIR / CONFIG_FILE).is_file():
        return _load_folder(DEFAULT_MODEL_DIR, "default")
    if not _warned_default:
        print(
            "avalips: warning: no trained default model is installed; using 'tiny-random' "
            "(random weights, the animation will not follow the speech)",
            file=sys.stderr,
        )
        _warned_default = True
    return tiny_random()


FAST_MODEL_DIR = DATA_MODELS / "fast"  # the smaller GRID model: 3 x 128 channels, LSTM 128
LOWLAT50_MODEL_DIR = DATA_MODELS / "lowlat50"  # "fast" trained with delay_frames=2: 50 ms
# default's network trained on GRID video + speechocean762 audio with voice/channel augmentation
MULTIVOICE_MODEL_DIR = DATA_MODELS / "multivoice"
# the DESIGN model trained on GRID s1 alone (the default until issue 19's), with its ablation
GRID_S1_MODEL_DIR = DATA_MODELS / "grid-s1"
NAMED_MODEL_DIRS = {
    "fast": FAST_MODEL_DIR,
    "lowlat50": LOWLAT50_MODEL_DIR,
    "multivoice": MULTIVOICE_MODEL_DIR,
    "grid-s1": GRID_S1_MODEL_DIR,
}
MODEL_NAMES = ("default", "fast", "lowlat50", "multivoice", "grid-s1", "tiny-random")


def model_folder(name: str) -> Path | None:
    """The folder of a packaged model's name (None for another name, and for tiny-random)."""
    if name == "default":
        return DEFAULT_MODEL_DIR
    return NAMED_MODEL_DIRS.get(name)


def load_checkpoint(path_or_name: str | os.PathLike | Checkpoint = "default") -> Checkpoint:
    """Load and validate a checkpoint folder, or one of :data:`MODEL_NAMES`.

    Raises AvalipsError naming the file for anything missing, unreadable, from a newer format
    version, or whose tensors do not match its config.
    """
    if isinstance(path_or_name, Checkpoint):
        return path_or_name
    if path_or_name == "tiny-random":
        return tiny_random()
    if path_or_name == "default":
        return _default()
    if isinstance(path_or_name, str) and path_or_name in NAMED_MODEL_DIRS:
        return _load_folder(NAMED_MODEL_DIRS[path_or_name], path_or_name)
    path = Path(path_or_name)
    return _load_folder(path, path.name)
