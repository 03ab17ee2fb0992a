"""Training (DESIGN steps 6-8): prepared records + an avatar → a checkpoint.

``train(prepared, run_dir, ...)`` builds the targets of step 6, splits the utterances
(speaker-disjoint with several speakers, utterance-disjoint and seeded with one), trains the
network of step 7 with the losses of step 8 and keeps in ``run_dir``:

- ``config.json``: the resolved training configuration (and the split),
- ``log.csv``: one row per epoch (losses, validation lip error, learning rate, seconds),
- ``last.pt``: model, optimiser, scheduler, the weights' average (``--ema-decay``) and
  counters after the last finished epoch, for ``--resume``,
- ``best/``: the best checkpoint on validation (of the average, with ``--ema-decay``), a
  checkpoint folder ``load_checkpoint`` reads.

Multi-process data parallel runs under ``torchrun`` (``LOCAL_RANK``/``WORLD_SIZE`` set):
NCCL on GPUs, gloo on CPUs; rank 0 writes the run folder.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import inspect
import io
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avalips.avatar import as_avatar
from avalips.core.audio import FEATURE_DIM
from avalips.core.errors import AvalipsError, require, write_atomic
from avalips.core.face68 import EYE_OUTER, MOUTH
from avalips.core.phonemes import DEFAULT_MAP, load_viseme_map
from avalips.core.streamnorm import apply_torch as stream_norm_torch
from avalips.core.streamnorm import parse as parse_stream_norm
from avalips.core.timebase import FPS, HOP_MS, LOOKAHEAD_MS
from avalips.network.checkpoint import ModelConfig, load_checkpoint, save_checkpoint
from avalips.training.augment import Augmenter
from avalips.training.average import WeightAverage
from avalips.training.dataset import check_store, open_store, record_meta, record_source
from avalips.training.derive import recipe_projection
from avalips.training.targets import ALIGN_SUBSETS, NORMALISATIONS, make_targets, rest_mask

# the forms of L_reg that losses.total_loss knows (its reg_form)
REG_FORMS = ("full", "shape", "mixed", "prior", "label", "xent")
PRIOR_FORMS = ("prior", "label", "xent")  # the forms with losses.OpeningPrior's opening
SCALED_FORMS = ("mixed", *PRIOR_FORMS)  # the forms that --reg-audio-scale weighs


@dataclass
class TrainConfig:
    """Every training number; each is an option of ``avalips train`` (add_options). A
    ``# ---`` comment opens a group of options; a field's comment is its help."""

    # --- optimiser (DESIGN step 8): Adam, its rate halved on validation plateaus
    lr: float = 1e-3  # Adam's learning rate (with --resume: the rate from the resumed epoch on)
    beta1: float = 0.9  # Adam's beta1
    beta2: float = 0.999  # Adam's beta2
    eps: float = 1e-8  # Adam's epsilon
    weight_decay: float = 1e-7  # Adam's weight decay
    lr_factor: float = 0.5  # the rate's factor when validation L_land stops improving
    lr_patience: int = 5  # epochs without validation improvement before the rate drops
    epochs: int = 400  # epochs at most
    early_stop: int = 20  # epochs without validation improvement before stopping
    batch_size: int = 16  # whole utterances per batch
    grad_clip: float = 0.0  # largest gradient norm (0: off)
    # the weights validated, kept as the best checkpoint and shipped: their exponential moving
    # average over the optimiser's steps with this decay (training/average.py; 0: the trained
    # weights themselves)
    ema_decay: float = 0.0
    # --- losses (DESIGN step 8): L_land + lambda1 L_ph + lambda2 L_reg
    phoneme_reg: bool = True  # the phoneme head and its losses (off: the seed's baseline)
    # L_land is in units of the avatar's inter-ocular distance (a lip error of 2 % IOD is ~0.2
    # of L_land: the 136-value norm sums 68 points), L_ph and L_reg in nats. On GRID s1
    # validation (val lip error % IOD / viseme agreement, 2-core runs of 10-16 epochs):
    # lambda2 = 0.1 pins alpha to the phoneme head (1.95 / 0.60, L_land stalls); 0.02 keeps
    # the landmarks (1.80 / 0.52). The old default, 0.001 in metres, is ~0.011 here (1.72 /
    # 0.33 on test). The multivoice model's recipe (its MODEL_CARD.md) uses these.
    lambda1: float = 0.1  # the weight of L_ph
    lambda2: float = 0.02  # the weight of L_reg
    # L_reg's form (REG_FORMS): "full" is DESIGN's; "shape" leaves the mouth's opening
    # to L_land and regularises only which visemes carry it (losses.reg_shape_loss); "mixed"
    # is "full" on frames with landmarks and "shape" on the others (losses.reg_mixed_loss);
    # "prior" is "mixed" with the opening on the others held to the one the network gives
    # each viseme on frames with landmarks (losses.reg_prior_loss); "label" is "prior" with
    # the aligned viseme in place of the phoneme head's p on the frames without landmarks;
    # "xent" is "label" with that viseme's cross-entropy (losses.label_xent_loss)
    reg_form: str = "full"
    # with --reg-form=mixed, the share of DESIGN's form on frames without landmarks (the rest
    # amplitude-free): 0 lets only L_land set the opening, 1 is "full"
    reg_full_share: float = 0.0
    # with --reg-form mixed, prior, label or xent, L_reg's weight on frames without landmarks as a
    # multiple of lambda2 (1: the same): there no L_land competes, and lambda2 is tuned on s1
    reg_audio_scale: float = 1.0
    # with --reg-form=xent, the aligned viseme's cross-entropy on frames with landmarks too,
    # added to DESIGN's form there with this weight (× lambda2; 0: none): the 2-D landmarks
    # cannot see rounding, so they leave O, U and CH to it
    reg_video_xent: float = 0.0
    # with --reg-video-xent, that term as a hinge instead (losses.label_margin_loss): zero once
    # the aligned viseme's share of the non-silent weights leads every other's by this log-ratio,
    # so it asks only for the largest weight and leaves the blend to L_land (0: the cross-entropy)
    reg_video_margin: float = 0.0
    # with --reg-video-margin, the silence weight is a rival too on s1's speech frames (as
    # --reg-audio-margin-sil), at this share of the margin (--reg-video-sil-share)
    reg_video_margin_sil: bool = False
    reg_video_sil_share: float = 1.0
    # with --reg-form=xent, the same hinge in place of the cross-entropy on frames without
    # landmarks (0: the cross-entropy)
    reg_audio_margin: float = 0.0
    # with --reg-audio-margin, the silence weight is a rival too on speech frames: the aligned
    # viseme must lead all the weights there (what "largest" counts), not only the non-silent
    reg_audio_margin_sil: bool = False
    # with --reg-audio-margin-sil, the margin against the silence weight as a share of
    # --reg-audio-margin's (1: the same; 0: the aligned viseme need only outweigh it)
    reg_audio_sil_share: float = 1.0
    # with --reg-form prior, label or xent, the label term on frames without landmarks weighted
    # per aligned viseme by its frame count there to the power −this (losses.class_balance_
    # weights; 0: unweighted, 0.5: inverse square root), so rare visemes (TH, PP) count more
    reg_audio_balance: float = 0.0
    # --- network (DESIGN step 7)
    conv_layers: int = 4  # causal convolution layers
    kernel_size: int = 3  # their kernel, in frames
    channels: int = 256  # their channels
    lstm_hidden: int = 256  # the LSTM's hidden size
    delay_frames: int = 0  # predict frame t from feature frames <= t - d: lookahead 130 - 40 d ms
    # start from this checkpoint's weights and feature normalisation (a run's best/ folder or
    # a packaged model's name) instead of a fresh initialisation: a fine-tuning run; its
    # network and classes must be this run's
    init_from: str = ""
    # --- targets (DESIGN step 6)
    normalisation: str = "rest"  # per-speaker normalisation: rest, mean or none
    align: str = "rigid"  # the landmarks the alignment fits: rigid or all
    # --- data
    seed: int = 0  # the split's, the initialisation's and the draws' seed
    # the initialisation's and the draws' seed alone (-1: --seed's): repeats a recipe on the
    # same split, for its spread over seeds
    init_seed: int = -1
    val_fraction: float = 0.1  # of utterances, when there is one speaker
    test_fraction: float = 0.1  # of utterances, when there is one speaker
    limit: int = 0  # use only the first N utterances (0: all)
    # several stores: "grid=1,speechocean762=0.5" weighs each source's share of an epoch's
    # draws (a source not named weighs 1); speakers are drawn uniformly within a source
    source_weights: str = ""
    balance_speakers: bool = True  # a source's draws shared by its speakers (off: utterances)
    epoch_utterances: int = 0  # draws per epoch (0: the number of training utterances)
    val_speakers: float = 0.1  # share of a corpus's own train speakers kept for validation
    threads: int = 2  # torch's CPU threads
    # --- augmentation (augment.py): each switchable
    aug_speed: bool = False  # speed-perturbed copies
    aug_noise: bool = False  # copies with added noise
    aug_silence: bool = False  # near-silent clips (faint noise) trained to the face at rest
    aug_pitch: bool = False  # pitch-shifted copies
    aug_formant: bool = False  # formant-shifted copies
    aug_copies: int = 2  # precomputed augmented copies per utterance and kind
    aug_prob: float = 0.5  # chance that an utterance is replaced by an augmented copy
    # random chains of voice/room/channel steps (augment.CHAIN_KINDS), comma-separated, e.g.
    # "pitch,formant,reverb,noise,gain,eq,band,codec"; empty: none
    augment_kinds: str = ""
    augment_copies: int = 4  # chain copies per utterance of a corpus with video
    augment_cache: str = ""  # folder shared by runs (default: the run's augment_cache)
    augment_workers: int = 2  # processes computing the copies
    # --- features and audio-only frames
    # DESIGN step 1's causal per-stream normalisation (streamnorm.parse), e.g. "ema:tau_s=3"
    stream_norm: str = ""
    # landmark targets for audio-only frames: "none" (DESIGN step 8: L_ph and L_reg only) or
    # "class_mean" (each frame's viseme class's mean target over the training video frames)
    audio_targets: str = "none"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @property
    def run_seed(self) -> int:
        """The initialisation's and the draws' seed: ``init_seed``, else ``seed``."""
        return self.seed if self.init_seed < 0 else self.init_seed

    def model_config(self, n_classes: int):
        return ModelConfig(
            conv_layers=self.conv_layers,
            kernel_size=self.kernel_size,
            channels=self.channels,
            lstm_hidden=self.lstm_hidden,
            n_classes=n_classes,
            phoneme_head=self.phoneme_reg,
            delay_frames=self.delay_frames,
            stream_norm=parse_stream_norm(self.stream_norm),
        )


# ---------------------------------------------------------------- options (from TrainConfig)

_KINDS = {int: "an integer", float: "a number", bool: "true or false", str: "a string"}
_TRUE, _FALSE = ("1", "true", "yes"), ("0", "false", "no")


def _fields() -> dict[str, dataclasses.Field]:
    return {f.name: f for f in dataclasses.fields(TrainConfig)}


def _kind(name: str) -> type:
    return type(getattr(TrainConfig(), name))


def _field_comments() -> list[tuple[str, dict[str, str]]]:
    """TrainConfig's ``# ---`` groups in order, each ``(title, {field: its comment})``: the
    comment on the field's line, else the comment lines right above it (``--help``'s text)."""
    groups: list[tuple[str, dict[str, str]]] = [("training options", {})]
    block: list[str] = []
    for line in inspect.getsource(TrainConfig).splitlines():
        text = line.strip()
        if text.startswith("# ---"):
            groups.append((text[5:].strip(), {}))
        elif text.startswith("#"):
            block.append(text.lstrip("# "))
            continue
        m = re.match(r"(\w+): [^=]+=[^#]*(?:#\s*(.*))?$", text)
        if m:
            groups[-1][1][m.group(1)] = m.group(2) or " ".join(block)
        block = []
    return [g for g in groups if g[1]]


def _converter(name: str, kind: type):
    """``--name``'s value parser: the one-line AvalipsError of a bad value (argparse lets
    anything but ValueError/TypeError through, so it reaches the user as it is)."""

    def convert(value: str):
        try:
            return kind(value)
        except ValueError:
            raise AvalipsError(f"option '--{name}': '{value}' is not {_KINDS[kind]}") from None

    convert.__name__ = kind.__name__
    return convert


def _bool_value(name: str, value: str) -> bool:
    if value.lower() not in _TRUE + _FALSE:
        raise AvalipsError(f"option '--{name}': '{value}' is not true or false")
    return value.lower() in _TRUE


class _Flag(argparse.Action):
    """``--flag`` sets a boolean option, ``--no-flag`` clears it."""

    def __init__(self, option_strings, dest, **kw):
        super().__init__(option_strings, dest, nargs=0, **kw)

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, not option_string.startswith("--no-"))


def add_options(parser: argparse.ArgumentParser) -> None:
    """Every TrainConfig field as an option of ``parser`` (``--kebab-name``; a boolean as
    ``--flag`` / ``--no-flag``), its help the field's comment with its type and default. An
    option not given is absent from the namespace. Other spellings (``--snake_name``,
    ``--flag=false``) are read by :func:`normalise_options` first."""
    groups = _field_comments()
    missing = set(_fields()) - {name for _, fields in groups for name in fields}
    assert not missing, f"TrainConfig fields the source reading missed: {missing}"
    for title, fields in groups:
        group = parser.add_argument_group(f"training: {title}")
        for name, comment in fields.items():
            _add_option(group, name, comment)


def _add_option(group, name: str, comment: str) -> None:
    kind, default = _kind(name), getattr(TrainConfig(), name)
    kebab = name.replace("_", "-")
    shown = f"'{default}'" if kind is str else default
    help_ = f"{comment.replace('%', '%%')} ({kind.__name__}, default: {shown})"
    if kind is bool:
        group.add_argument(f"--{kebab}", f"--no-{kebab}", dest=name, action=_Flag,
                           default=argparse.SUPPRESS, help=help_)  # fmt: skip
    else:
        group.add_argument(f"--{kebab}", dest=name, type=_converter(name, kind),
                           metavar=kind.__name__.upper(), default=argparse.SUPPRESS,
                           help=help_)  # fmt: skip


def normalise_options(tokens: list[str]) -> list[str]:
    """The spellings :func:`add_options` leaves out, in its own: ``--lstm_hidden=8`` →
    ``--lstm-hidden=8``, ``--no_aug_speed`` → ``--no-aug-speed``, ``--aug-speed=false`` →
    ``--no-aug-speed`` (a bad truth value is refused here). Other tokens pass unchanged."""
    fields = _fields()
    out = []
    for token in tokens:
        key, sep, value = token[2:].partition("=")
        name = key.replace("-", "_")
        negated = not sep and name.startswith("no_") and _kind_or_none(name[3:]) is bool
        if negated:
            name = name[3:]
        if not token.startswith("--") or name not in fields:
            out.append(token)
        elif _kind(name) is bool and (sep or negated):
            on = not negated and _bool_value(name, value)
            out.append(("--" if on else "--no-") + name.replace("_", "-"))
        else:
            out.append("--" + name.replace("_", "-") + sep + value)
    return out


def _kind_or_none(name: str) -> type | None:
    return _kind(name) if name in _fields() else None


class _OptionsParser(argparse.ArgumentParser):
    def error(self, message: str):
        raise AvalipsError(f"training options: {message}")


def parse_overrides(overrides: list[str], base: TrainConfig | None = None) -> TrainConfig:
    """``["--lr=3e-4", "--aug-speed", "--channels", "128"]`` → a TrainConfig (``base`` or the
    defaults, with these set), checked; the parser is :func:`add_options`'."""
    parser = _OptionsParser(prog="avalips train", add_help=False, allow_abbrev=False,
                            exit_on_error=False)  # fmt: skip
    add_options(parser)
    try:
        given, unknown = parser.parse_known_args(normalise_options(list(overrides)))
    except argparse.ArgumentError as exc:
        name = (exc.argument_name or "").split("/")[0][2:].replace("-", "_")
        if exc.message.startswith("expected one argument"):
            raise AvalipsError(f"option '--{name}' needs a value (--{name}=...)") from None
        raise AvalipsError(f"training options: {exc}") from None
    cfg = config_with(base or TrainConfig(), given, unknown)
    _check_config(cfg)
    return cfg


def config_with(base: TrainConfig, given, unknown: list[str] = ()) -> TrainConfig:
    """``base`` with the options an :func:`add_options` parser found in ``given`` (a
    namespace); the first of ``unknown`` (tokens no option took) is refused."""
    fields = _fields()
    for item in unknown:
        if not item.startswith("--"):
            raise AvalipsError(f"override '{item}' is not of the form --key=value")
        key = item[2:].partition("=")[0].replace("-", "_")
        raise AvalipsError(f"unknown training option '--{key}' (known: {', '.join(fields)})")
    return dataclasses.replace(base, **{k: v for k, v in vars(given).items() if k in fields})


def _check_margin_sil(cfg: TrainConfig, frames: str) -> None:
    """``--reg-{frames}-margin-sil`` and ``--reg-{frames}-sil-share`` (frames: video or audio)."""
    margin, sil = getattr(cfg, f"reg_{frames}_margin"), getattr(cfg, f"reg_{frames}_margin_sil")
    share = getattr(cfg, f"reg_{frames}_sil_share")
    if sil and margin == 0.0:
        raise AvalipsError(f"--reg-{frames}-margin-sil needs --reg-{frames}-margin > 0")
    if not 0.0 <= share <= 1.0:
        raise AvalipsError(f"--reg-{frames}-sil-share={share}: must be in [0, 1]")
    if share != 1.0 and not sil:
        raise AvalipsError(f"--reg-{frames}-sil-share needs --reg-{frames}-margin-sil")


def _check_config(cfg: TrainConfig) -> None:
    parse_stream_norm(cfg.stream_norm)  # refuses a malformed one with its own message
    parse_source_weights(cfg.source_weights)
    if cfg.init_seed < -1:
        raise AvalipsError(f"--init-seed={cfg.init_seed}: must be -1 (--seed's) or a seed ≥ 0")
    if cfg.reg_form not in REG_FORMS:
        raise AvalipsError(f"--reg-form must be one of {', '.join(REG_FORMS)}")
    if not 0.0 <= cfg.reg_full_share <= 1.0:
        raise AvalipsError(f"--reg-full-share={cfg.reg_full_share}: must be between 0 and 1")
    if not 0.0 <= cfg.ema_decay < 1.0:
        raise AvalipsError(f"--ema-decay={cfg.ema_decay}: must lie in [0, 1) (0: off)")
    if not cfg.reg_video_xent >= 0.0:
        raise AvalipsError(f"--reg-video-xent={cfg.reg_video_xent}: must be 0 or more")
    if cfg.reg_video_xent != 0.0 and cfg.reg_form != "xent":
        raise AvalipsError(f"--reg-video-xent applies to --reg-form=xent, not {cfg.reg_form}")
    if not cfg.reg_video_margin >= 0.0:
        raise AvalipsError(f"--reg-video-margin={cfg.reg_video_margin}: must be 0 or more")
    if cfg.reg_video_margin != 0.0 and cfg.reg_video_xent == 0.0:
        raise AvalipsError("--reg-video-margin needs --reg-video-xent > 0 (the term's weight)")
    _check_margin_sil(cfg, "video")
    if not cfg.reg_audio_margin >= 0.0:
        raise AvalipsError(f"--reg-audio-margin={cfg.reg_audio_margin}: must be 0 or more")
    if cfg.reg_audio_margin != 0.0 and cfg.reg_form != "xent":
        raise AvalipsError(f"--reg-audio-margin applies to --reg-form=xent, not {cfg.reg_form}")
    _check_margin_sil(cfg, "audio")
    if not 0.0 <= cfg.reg_audio_balance <= 1.0:
        raise AvalipsError(f"--reg-audio-balance={cfg.reg_audio_balance}: must be in [0, 1]")
    if cfg.reg_audio_balance != 0.0 and cfg.reg_form not in PRIOR_FORMS:
        forms = f"{', '.join(PRIOR_FORMS[:-1])} or {PRIOR_FORMS[-1]}"
        raise AvalipsError(f"--reg-audio-balance applies to --reg-form {forms}, not {cfg.reg_form}")
    if not cfg.reg_audio_scale >= 0.0:
        raise AvalipsError(f"--reg-audio-scale={cfg.reg_audio_scale}: must be 0 or more")
    if cfg.reg_audio_scale != 1.0 and cfg.reg_form not in SCALED_FORMS:
        forms = f"{', '.join(SCALED_FORMS[:-1])} or {SCALED_FORMS[-1]}"
        raise AvalipsError(f"--reg-audio-scale applies to --reg-form {forms}, not {cfg.reg_form}")
    if cfg.audio_targets not in ("none", "class_mean"):
        raise AvalipsError("--audio-targets must be none or class_mean")
    if cfg.normalisation not in NORMALISATIONS:
        raise AvalipsError(f"--normalisation must be one of {', '.join(NORMALISATIONS)}")
    if cfg.align not in ALIGN_SUBSETS:
        raise AvalipsError(f"--align must be one of {', '.join(ALIGN_SUBSETS)}")
    for name in ("lr", "batch_size", "epochs", "channels", "lstm_hidden", "conv_layers"):
        if getattr(cfg, name) <= 0:
            raise AvalipsError(f"--{name}={getattr(cfg, name)}: must be positive")
    if not 0 <= HOP_MS * cfg.delay_frames <= LOOKAHEAD_MS:
        raise AvalipsError(
            f"--delay-frames must lie in [0, {LOOKAHEAD_MS // HOP_MS}] "
            f"(each frame takes {HOP_MS} ms off the {LOOKAHEAD_MS} ms lookahead)"
        )
    if not (0 <= cfg.val_fraction < 1 and 0 <= cfg.test_fraction < 1):
        raise AvalipsError("--val-fraction and --test-fraction must lie in [0, 1)")


# options a resumed run may change: they do not alter what was learnt so far (``lr``: the
# rate from the resumed epoch on, as when a schedule lowers it by hand)
RESUMABLE = frozenset({"epochs", "early_stop", "threads", "augment_workers", "augment_cache", "lr"})


# ---------------------------------------------------------------- splits


def split_ids(
    utterances: list[tuple[str, str]],
    seed: int,
    val_fraction: float = 0.1,
    test_fraction: float = 0.1,
) -> dict[str, list[str]]:
    """``[(id, speaker)]`` → ``{"train", "val", "test": [ids]}``, seeded.

    With three or more speakers the split is speaker-disjoint in GRID's proportions
    (24/6/4 of 34 speakers); otherwise utterance-disjoint with the given fractions.
    """
    rng = np.random.default_rng(seed)
    speakers = sorted({s for _, s in utterances})
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    if len(speakers) >= 3:
        order = [speakers[i] for i in rng.permutation(len(speakers))]
        n_test = max(1, round(len(speakers) * 4 / 34))
        n_val = max(1, round(len(speakers) * 6 / 34))
        part = {s: "test" for s in order[:n_test]}
        part.update({s: "val" for s in order[n_test : n_test + n_val]})
        for uid, s in sorted(utterances):
            out[part.get(s, "train")].append(uid)
        return out
    ids = sorted(uid for uid, _ in utterances)
    order = [ids[i] for i in rng.permutation(len(ids))]
    n_test = int(round(len(ids) * test_fraction))
    n_val = int(round(len(ids) * val_fraction))
    out["test"] = sorted(order[:n_test])
    out["val"] = sorted(order[n_test : n_test + n_val])
    out["train"] = sorted(order[n_test + n_val :])
    return out


# ---------------------------------------------------------------- data


@dataclass
class Utterance:
    """One training item: raw features, targets and masks, all per frame."""

    id: str
    speaker: str
    features: np.ndarray  # [T, 65] raw (not normalised)
    targets: np.ndarray  # [T, 68, 2] avatar units, NaN where invalid
    valid: np.ndarray  # [T] bool: landmarks usable
    classes: np.ndarray  # [T] int64 viseme class of the aligned phone
    source: str | None = None
    extra: dict = field(default_factory=dict)
    corpus: str = "grid"  # the store's corpus: sampling weights and per-source validation
    video: bool = True  # False: an audio-only record (its frames feed L_ph and L_reg only)


def record_corpus(record) -> str:
    """The corpus a record comes from: meta ``corpus``, else ``grid`` (the first stores)."""
    name = record_meta(record).get("corpus")
    return name if isinstance(name, str) and name else "grid"


def is_audio_only(record) -> bool:
    """True for a record made without video (meta ``video`` false, or no landmark frame)."""
    meta = record_meta(record)
    if meta.get("video") is False:
        return True
    return not bool(np.asarray(record.valid, bool).any())


def load_utterances(store, vmap, neutral, cfg: TrainConfig) -> tuple[list[Utterance], dict]:
    """Records of a store → Utterances with DESIGN step 6 targets, and the speaker norms.

    Audio-only records get no targets (NaN, every frame invalid) and no speaker norm.
    """
    records = list(store.records)
    if cfg.limit:
        records = records[: cfg.limit]
    if not records:
        raise AvalipsError(f"{store.path}: the store holds no usable records")
    video = [r for r in records if not is_audio_only(r)]
    targets, norms = {}, {}
    if video:
        try:
            targets, norms = make_targets(
                video, neutral, normalisation=cfg.normalisation, subset=cfg.align
            )
        except AvalipsError as exc:  # e.g. a speaker without one valid landmark frame
            raise AvalipsError(f"{store.path}: {exc}") from None
    out = []
    for r in records:
        n = len(r.phones)
        t = targets.get(r.id)
        if t is None:
            t = np.full((n, 68, 2), np.nan, np.float32)
        valid = np.asarray(r.valid, bool) & np.isfinite(t).all(axis=(1, 2))
        meta = record_meta(r)
        out.append(
            Utterance(
                id=r.id,
                speaker=r.speaker,
                features=np.asarray(r.features, np.float32),
                targets=np.nan_to_num(t),
                valid=valid,
                classes=vmap.phone_ids_to_classes(np.asarray(r.phones)).astype(np.int64),
                source=record_source(r),
                # prepare writes null where a corpus gives none (GRID has no split of its
                # own): such a key is absent here, so split_sources splits it by utterance
                extra={
                    k: meta[k] for k in ("corpus_split", "gender", "age") if meta.get(k) is not None
                },
                corpus=record_corpus(r),
                video=r.id in targets,
            )
        )
    return out, norms


def split_sources(utts: list[Utterance], cfg: TrainConfig) -> dict[str, list[str]]:
    """The train / val / test ids of utterances from one or more corpora.

    Each corpus is split on its own, so adding a corpus leaves the others' splits as they
    were: a corpus that ships its own split (records' ``corpus_split``: train / test, by
    speaker) keeps it, its test speakers never trained on and ``val_speakers`` of its train
    speakers (seeded) held for validation; any other corpus gets :func:`split_ids`.
    """
    out: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for corpus in sorted({u.corpus for u in utts}):
        mine = [u for u in utts if u.corpus == corpus]
        if all("corpus_split" in u.extra for u in mine):
            speakers = sorted({u.speaker for u in mine if u.extra["corpus_split"] != "test"})
            rng = np.random.default_rng(cfg.seed)
            n_val = int(round(len(speakers) * cfg.val_speakers)) if len(speakers) > 1 else 0
            held = {speakers[i] for i in rng.permutation(len(speakers))[:n_val]}
            for u in sorted(mine, key=lambda u: u.id):
                if u.extra["corpus_split"] == "test":
                    out["test"].append(u.id)
                else:
                    out["val" if u.speaker in held else "train"].append(u.id)
        else:
            part = split_ids(
                [(u.id, u.speaker) for u in mine], cfg.seed, cfg.val_fraction, cfg.test_fraction
            )
            for k in out:
                out[k] += part[k]
    return out


def class_mean_targets(utts: list[Utterance], n_classes: int, neutral: np.ndarray) -> np.ndarray:
    """``[C, 68, 2]``: per viseme class, the mean target over the valid video frames of
    ``utts`` (the neutral shape for a class no frame shows)."""
    sums = np.zeros((n_classes, 68, 2))
    counts = np.zeros(n_classes)
    for u in utts:
        if u.video:
            keep = u.valid
            np.add.at(sums, u.classes[keep], u.targets[keep])
            counts += np.bincount(u.classes[keep], minlength=n_classes)
    out = np.repeat(np.asarray(neutral, np.float64)[None], n_classes, axis=0)
    seen = counts > 0
    out[seen] = sums[seen] / counts[seen, None, None]
    return out.astype(np.float32)


def with_class_targets(u: Utterance, templates: np.ndarray) -> Utterance:
    """An audio-only utterance with its classes' mean targets on every frame (video ones
    unchanged)."""
    if u.video:
        return u
    return dataclasses.replace(u, targets=templates[u.classes], valid=np.ones(len(u.classes), bool))


def parse_source_weights(text: str) -> dict[str, float]:
    """``"grid=1,speechocean762=0.5"`` → ``{"grid": 1.0, "speechocean762": 0.5}``."""
    weights: dict[str, float] = {}
    for item in filter(None, (p.strip() for p in text.split(","))):
        name, sep, value = item.partition("=")
        try:
            w = float(value) if sep else float("nan")
        except ValueError:
            w = float("nan")
        if not name or not math.isfinite(w) or w < 0:
            raise AvalipsError(f"--source-weights: '{item}' is not NAME=WEIGHT with a weight >= 0")
        weights[name.strip()] = w
    return weights


def draw_weights(utts: list[Utterance], cfg: TrainConfig) -> np.ndarray:
    """Each training utterance's chance of a draw: the source's weight, shared by its
    speakers equally (``balance_speakers``) or by its utterances, then by the speaker's
    utterances. Sums to 1."""
    weights = parse_source_weights(cfg.source_weights)
    by_corpus: dict[str, list[int]] = {}
    for i, u in enumerate(utts):
        by_corpus.setdefault(u.corpus, []).append(i)
    unknown = set(weights) - set(by_corpus)
    if unknown:
        raise AvalipsError(
            f"--source-weights names {', '.join(sorted(unknown))}: the stores hold "
            f"{', '.join(sorted(by_corpus))}"
        )
    p = np.zeros(len(utts))
    for corpus, idx in by_corpus.items():
        share = weights.get(corpus, 1.0)
        if cfg.balance_speakers:
            count: dict[str, int] = {}
            for i in idx:
                count[utts[i].speaker] = count.get(utts[i].speaker, 0) + 1
            for i in idx:
                p[i] = share / len(count) / count[utts[i].speaker]
        else:
            p[idx] = share / len(idx)
    if p.sum() <= 0:
        raise AvalipsError("--source-weights: every source weighs 0")
    return p / p.sum()


def rest_mask_of(u: Utterance) -> np.ndarray:
    """The rest frames (step 6) of an utterance, from its viseme classes (0 = silence)."""
    return rest_mask(np.where(u.classes == 0, 0, 1), u.valid)


def _check_utterances(utts: list[Utterance], split: dict, prepared) -> None:
    for u in utts:
        if u.features.ndim != 2 or u.features.shape[1] != FEATURE_DIM:
            raise AvalipsError(
                f"{prepared}: record {u.id} has features of shape {u.features.shape}, "
                f"expected [T, {FEATURE_DIM}]: another feature configuration"
            )
        if len(u.targets) != len(u.features):
            raise AvalipsError(
                f"{prepared}: record {u.id} has {len(u.targets)} landmark frames for "
                f"{len(u.features)} feature frames"
            )
        if not np.isfinite(u.features).all():
            raise AvalipsError(f"{prepared}: record {u.id} has non-finite features")
    by_id = {u.id: u for u in utts}
    for name in ("train", "val"):
        if not split[name]:
            raise AvalipsError(f"{prepared}: the {name} split is empty ({len(utts)} utterances)")
        if sum(int(by_id[i].valid.sum()) for i in split[name]) == 0:
            raise AvalipsError(f"{prepared}: no valid landmarks in the {name} split (all NaN)")


def _corpus_counts(utts: list[Utterance], split: dict) -> dict:
    """``{corpus: {"train"|"val"|"test": [utterances, speakers], "video": bool}}``."""
    part = {i: k for k, ids in split.items() for i in ids}
    out: dict[str, dict] = {}
    for u in utts:
        c = out.setdefault(u.corpus, {"video": False})
        c["video"] = c["video"] or u.video
        k = part.get(u.id)
        if k:
            c.setdefault(k, [0, set()])
            c[k][0] += 1
            c[k][1].add(u.speaker)
    return {
        name: {k: ([v[0], len(v[1])] if isinstance(v, list) else v) for k, v in c.items()}
        for name, c in out.items()
    }


def _check_unique(utts: list[Utterance], paths) -> None:
    seen: set[str] = set()
    for u in utts:
        if u.id in seen:
            raise AvalipsError(
                f"{', '.join(map(str, paths))}: utterance id {u.id} is in more than one store"
            )
        seen.add(u.id)


def feature_stats(utts: list[Utterance]) -> tuple[np.ndarray, np.ndarray]:
    """Per-dimension mean and standard deviation over every frame of ``utts``."""
    x = np.concatenate([u.features for u in utts]).astype(np.float64)
    mean, std = x.mean(axis=0), x.std(axis=0)
    return mean.astype(np.float32), np.maximum(std, 1e-6).astype(np.float32)


def pad_batch(items: list[Utterance], mean: np.ndarray, std: np.ndarray):
    """Whole utterances → padded torch tensors ``x [B,T,65]``, ``target [B,T,68,2]``,
    ``valid [B,T]``, ``classes [B,T]``, ``mask [B,T]`` (real frames)."""
    import torch

    T = max(len(u.features) for u in items)
    B = len(items)
    x = np.zeros((B, T, mean.shape[0]), np.float32)
    tgt = np.zeros((B, T, 68, 2), np.float32)
    valid = np.zeros((B, T), bool)
    mask = np.zeros((B, T), bool)
    cls = np.zeros((B, T), np.int64)
    for b, u in enumerate(items):
        n = len(u.features)
        x[b, :n] = (u.features - mean) / std
        tgt[b, :n] = u.targets
        valid[b, :n] = u.valid
        mask[b, :n] = True
        cls[b, :n] = u.classes
    return tuple(torch.from_numpy(a) for a in (x, tgt, valid, cls, mask))


# ---------------------------------------------------------------- metrics


def lip_error_parts(pred, target, valid):
    """Sum over valid frames of the per-frame lip error (fraction of IOD) and their count.

    torch tensors ``pred, target [B,T,68,2]``, ``valid [B,T]``.
    """
    d = (pred[..., MOUTH, :] - target[..., MOUTH, :]).norm(dim=-1).mean(dim=-1)
    iod = (target[..., EYE_OUTER[0], :] - target[..., EYE_OUTER[1], :]).norm(dim=-1)
    e = d / iod.clamp_min(1e-9)
    v = valid.float()
    return float((e * v).sum()), float(v.sum())


# ---------------------------------------------------------------- the loop


class NonFiniteLoss(AvalipsError):
    """The loss became NaN or infinite."""


def _dist():
    """(rank, world, local_rank) under torchrun, else (0, 1, 0)."""
    if "LOCAL_RANK" in os.environ and int(os.environ.get("WORLD_SIZE", "1")) > 1:
        return int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"]), int(os.environ["LOCAL_RANK"])
    return 0, 1, 0


@dataclass
class TrainData:
    """What a run learns from: the map, the avatar's projection, the split utterances and
    the training split's feature statistics (everything that can refuse, checked)."""

    vmap: object  # the VisemeMap
    avatar: object
    shapes: dict | None  # a derived map's per-class ARKit mixes (projection_for)
    P: np.ndarray  # [C, 68, 2] float64 projection of the avatar's viseme shapes
    prepared: object  # the store's path, or the list of paths of several stores
    utts: list[Utterance]
    norms: dict  # speaker -> step-6 normalisation
    split: dict[str, list[str]]
    train_u: list[Utterance]  # audio-only ones with class targets under --audio-targets
    val_u: list[Utterance]
    mean: np.ndarray  # [65] over the training utterances' frames
    std: np.ndarray

    @property
    def iod(self) -> float:
        """The avatar's inter-ocular distance ‖Pr(B_0)_36 − Pr(B_0)_45‖ (L_land's unit)."""
        return float(np.linalg.norm(self.P[0, EYE_OUTER[0]] - self.P[0, EYE_OUTER[1]]))


def load_train_data(prepared, cfg: TrainConfig, avatar, viseme_set, store=None) -> TrainData:
    """Stores, avatar and map → :class:`TrainData`; refuses bad data before any training."""
    vmap = _viseme_map(viseme_set)
    av = as_avatar(avatar)
    shapes = map_shapes(viseme_set)
    P = np.asarray(projection_for(av, vmap, shapes), np.float64)
    paths = list(prepared) if isinstance(prepared, (list, tuple)) else [prepared]
    stores = store if isinstance(store, (list, tuple)) else [store] if store else []
    stores = stores or [open_store(p) for p in paths]
    utts, norms = [], {}
    for st, path in zip(stores, paths, strict=False):
        check_store(st, path, av)
        more, more_norms = load_utterances(st, vmap, P[0], cfg)
        utts += more
        norms.update(more_norms)
    _check_unique(utts, paths)
    split = split_sources(utts, cfg)
    prepared = paths[0] if len(paths) == 1 else [str(p) for p in paths]
    _check_utterances(utts, split, prepared)
    by_id = {u.id: u for u in utts}
    train_u = [by_id[i] for i in split["train"]]
    val_u = [by_id[i] for i in split["val"]]
    mean, std = feature_stats(train_u)
    if cfg.audio_targets == "class_mean":
        templates = class_mean_targets(train_u, vmap.n_classes, P[0])
        train_u = [with_class_targets(u, templates) for u in train_u]
    return TrainData(vmap, av, shapes, P, prepared, utts, norms, split, train_u, val_u, mean, std)


def start_checkpoint(cfg: TrainConfig, data: TrainData):
    """``--init-from``'s checkpoint, refused unless its network and classes are the run's."""
    where = f"--init-from={cfg.init_from}"
    try:
        ck = load_checkpoint(cfg.init_from)
    except AvalipsError as exc:
        raise AvalipsError(f"{where}: {exc}") from None
    if ck.viseme_map.classes != data.vmap.classes:
        raise AvalipsError(f"{where}: its viseme classes are not the run's ({data.vmap.name})")
    want = cfg.model_config(data.vmap.n_classes)
    if ck.config != want:
        diff = [
            f"{f.name} {getattr(ck.config, f.name)} (the run's: {getattr(want, f.name)})"
            for f in dataclasses.fields(want)
            if getattr(ck.config, f.name) != getattr(want, f.name)
        ]
        raise AvalipsError(f"{where}: its network differs from the run's: {', '.join(diff)}")
    return ck


def run_config(data: TrainData, cfg: TrainConfig) -> dict:
    """The run's ``config.json``: the resolved configuration and the split."""
    return {
        "format": "avalips.run",
        "prepared": str(data.prepared),
        "avatar": {"name": data.avatar.name, "sha256": data.avatar.sha256},
        "viseme_map": data.vmap.to_dict(),
        "train": cfg.to_dict(),
        "split": data.split,
        "speaker_norms": {s: n.to_dict() for s, n in data.norms.items()},
    }


def check_run_folder(run_dir: Path, resolved: dict, resume: bool) -> dict | None:
    """A new run needs a folder without one; a resumed one, its ``last.pt`` and the same
    avatar, split, map and options (but the RESUMABLE ones) → the resumed run's
    ``config.json`` as it was (None for a new run)."""
    if not resume:
        if (run_dir / "last.pt").exists():
            raise AvalipsError(f"{run_dir}: already holds a run; use --resume or another folder")
        return None
    old = _read_json(run_dir / "config.json")
    for key in ("avatar", "split", "viseme_map"):
        if old.get(key) != json.loads(json.dumps(resolved[key])):
            raise AvalipsError(
                f"{run_dir}: cannot resume: the run was started with another "
                f"{key.replace('_', ' ')}"
            )
    diff = [
        k
        for k in resolved["train"]
        if k not in RESUMABLE
        and old.get("train", {}).get(k, getattr(TrainConfig(), k)) != resolved["train"][k]
    ]
    if diff:
        raise AvalipsError(f"{run_dir}: cannot resume with other options ({', '.join(diff)})")
    if not (run_dir / "last.pt").exists():
        raise AvalipsError(f"{run_dir}: nothing to resume (no last.pt)")
    return old


def audio_class_weights(data: TrainData, power: float):
    """``--reg-audio-balance``'s weights: :func:`losses.class_balance_weights` of the viseme
    classes' frame counts over the training utterances without video (the frames the weighted
    term is on)."""
    from avalips.training.losses import class_balance_weights

    n = data.vmap.n_classes
    counts = np.zeros(n, np.int64)
    for u in data.train_u:
        if not u.video:
            counts += np.bincount(u.classes, minlength=n)[:n]
    return class_balance_weights(counts, power)


@dataclass
class Learner:
    """One process's model, optimiser and loss constants (DESIGN steps 7-8)."""

    net: object  # the AvalipsNet: its parameters and its checkpoint
    model: object  # net, or its DistributedDataParallel wrapper: what the forward runs
    model_cfg: ModelConfig
    optimizer: object  # Adam
    scheduler: object  # ReduceLROnPlateau on the validation L_land
    device: object
    Pt: object  # [C, 68, 2] float32 tensor of TrainData.P
    iod: float
    lam: tuple[float, float]  # (lambda1, lambda2); zeros without the phoneme head
    prior: object = None  # losses.OpeningPrior with --reg-form=prior
    average: object = None  # average.WeightAverage with --ema-decay
    class_weight: object = None  # [C] tensor of --reg-audio-balance's weights, or None

    @property
    def kept(self):
        """The network validated and saved: the weights' average, else the net itself."""
        return self.net if self.average is None else self.average.net

    @classmethod
    def build(cls, cfg: TrainConfig, data: TrainData, world: int, local_rank: int):
        """Device (a process group under torchrun), seeded network, Adam and its schedule."""
        torch = require("torch", "train")
        from avalips.network.model import AvalipsNet

        device = torch.device(f"cuda:{local_rank}" if torch.cuda.is_available() else "cpu")
        if world > 1:
            torch.distributed.init_process_group("nccl" if device.type == "cuda" else "gloo")
        torch.manual_seed(cfg.run_seed)
        model_cfg = cfg.model_config(data.vmap.n_classes)
        net = AvalipsNet(model_cfg).to(device)
        model = net
        if world > 1:
            model = torch.nn.parallel.DistributedDataParallel(
                net, device_ids=[local_rank] if device.type == "cuda" else None
            )
        opt = torch.optim.Adam(
            net.parameters(),
            lr=cfg.lr,
            betas=(cfg.beta1, cfg.beta2),
            eps=cfg.eps,
            weight_decay=cfg.weight_decay,
        )
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, mode="min", factor=cfg.lr_factor, patience=cfg.lr_patience
        )
        Pt = torch.tensor(data.P, dtype=torch.float32, device=device)
        lam = (cfg.lambda1, cfg.lambda2) if cfg.phoneme_reg else (0.0, 0.0)
        prior = None
        if cfg.reg_form in PRIOR_FORMS:
            from avalips.training.losses import OpeningPrior

            prior = OpeningPrior(data.vmap.n_classes)
        average = None
        if cfg.ema_decay > 0:
            average = WeightAverage(net, AvalipsNet(model_cfg).to(device), cfg.ema_decay)
        class_weight = None
        if cfg.reg_audio_balance > 0:
            class_weight = audio_class_weights(data, cfg.reg_audio_balance).to(device)
        return cls(
            net, model, model_cfg, opt, sched, device, Pt, data.iod, lam, prior, average,
            class_weight,
        )  # fmt: skip

    def start_from(self, tensors: dict[str, np.ndarray], where: str) -> None:
        """Load a checkpoint's weights (``--init-from``) into the net and its average."""
        self.net.load_tensors(tensors, where)  # batch norm's step counts stay 0
        if self.average is not None:
            self.average.net.load_state_dict(self.net.state_dict())

    def restore(self, path: Path, lr: float, was: float) -> tuple[int, float, int]:
        """Load ``last.pt`` into the model, optimiser, schedule and torch's RNG; returns
        ``(first epoch to run, best validation L_land, its epoch)``. ``lr``: the ``--lr`` of
        this run; where it is not the one the checkpoint was trained with (recorded in it;
        ``was`` for a checkpoint without the record), the rate from here on."""
        torch = require("torch", "train")
        state = torch.load(path, map_location=self.device, weights_only=False)
        self.net.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        if lr != state.get("lr_option", was):  # a new --lr (the plateau schedule goes on)
            for group in self.optimizer.param_groups:
                group["lr"] = lr
        self.scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["torch_rng"])
        if self.prior is not None:
            self.prior.load_state_dict(state["opening_prior"])
        if self.average is not None:
            self.average.load_state_dict(state["weight_average"])
        return state["epoch"] + 1, state["best"], state["best_epoch"]

    def save(self, path: Path, epoch: int, best: float, best_epoch: int, lr: float) -> None:
        """``last.pt``, written whole or not at all: what :meth:`restore` reads (``lr``: the
        run's ``--lr``, which a resumed run compares its own with)."""
        torch = require("torch", "train")
        state = {
            "model": self.net.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "lr_option": lr,
            "scheduler": self.scheduler.state_dict(),
            "epoch": epoch,
            "best": best,
            "best_epoch": best_epoch,
            "torch_rng": torch.get_rng_state(),
        }
        if self.prior is not None:
            state["opening_prior"] = self.prior.state_dict()
        if self.average is not None:
            state["weight_average"] = self.average.state_dict()
        buf = io.BytesIO()
        torch.save(state, buf)
        write_atomic(path, buf.getvalue())

    def losses(self, items: list[Utterance], data: TrainData, cfg: TrainConfig):
        """The training forward pass on a batch: ``(loss, its parts, real frames)``; ``cfg``
        gives L_reg's form and its options."""
        from avalips.training.losses import PRIOR_OPTIONS, total_loss

        x, tgt, valid, cls, mask = (
            a.to(self.device) for a in pad_batch(items, data.mean, data.std)
        )
        if self.model_cfg.stream_norm is not None:
            x = stream_norm_torch(self.model_cfg.stream_norm, x)
        alpha, logp = self.model(x)
        opening = None
        if self.prior is not None:
            self.prior.update(alpha, cls, valid & mask)
            opening = self.prior.opening.to(alpha.device)
        options = {name: getattr(cfg, f"reg_{name}") for name in PRIOR_OPTIONS}
        loss, parts = total_loss(
            alpha, logp, tgt, valid, cls, mask, self.Pt, lambda1=self.lam[0],
            lambda2=self.lam[1], iod=self.iod, reg_form=cfg.reg_form,
            reg_full_share=cfg.reg_full_share, opening=opening, class_weight=self.class_weight,
            **options,
        )  # fmt: skip
        return loss, parts, int(mask.sum())

    def step(self, loss, grad_clip: float) -> None:
        """Back-propagate ``loss`` and take one optimiser step (gradients clipped if > 0)."""
        torch = require("torch", "train")
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.net.parameters(), grad_clip)
        self.optimizer.step()
        if self.average is not None:
            self.average.update(self.net)

    def validate(self, data: TrainData, batch_size: int) -> dict:
        return evaluate_split(
            self.kept, data.val_u, data.mean, data.std, self.Pt, self.lam, batch_size,
            self.device, self.iod,
        )  # fmt: skip


def build_augmenter(cfg: TrainConfig, data: TrainData, run_dir: Path, progress: bool):
    """The Augmenter of the switched-on kinds with its copies made (None when none is on).

    Copies of the utterances with video only: they carry what the augmentation is for
    (landmark targets under another voice and channel); audio-only corpora bring voices."""
    singles = (cfg.aug_speed, cfg.aug_noise, cfg.aug_silence, cfg.aug_pitch, cfg.aug_formant)
    if not (any(singles) or cfg.augment_kinds):
        return None
    video_u = [u for u in data.train_u if u.video]
    rest = [u.targets[rest_mask_of(u) & u.valid] for u in video_u]
    rest_target = np.concatenate(rest).mean(axis=0) if sum(map(len, rest)) else data.P[0]
    cache = Path(cfg.augment_cache) if cfg.augment_cache else run_dir / "augment_cache"
    augmenter = Augmenter(cfg, cache, rest_target=rest_target)
    augmenter.prepare(video_u, progress=progress, workers=max(1, cfg.augment_workers))
    return augmenter


def epoch_batches(
    n_train: int, cfg: TrainConfig, draws, order_rng, rank: int = 0, world: int = 1
) -> list[np.ndarray]:
    """This rank's batches of training indices for one epoch: a permutation of every
    utterance, or ``epoch_utterances`` draws with the probabilities ``draws``."""
    if draws is None:
        order = order_rng.permutation(n_train)
    else:
        order = order_rng.choice(n_train, size=cfg.epoch_utterances or n_train, p=draws)
    batches = [order[i : i + cfg.batch_size] for i in range(0, len(order), cfg.batch_size)]
    if world > 1:
        # DDP all-reduces every backward pass: ranks must run equally many batches, so the
        # shards are padded with the epoch's first batches (as DistributedSampler pads).
        batches += batches[: -len(batches) % world]
        batches = batches[rank::world]
    return batches


def train_epoch(
    learner: Learner, data: TrainData, train_u, batches, cfg: TrainConfig, *, augmenter, rng,
    epoch: int, run_dir: Path,
) -> tuple[dict, int]:  # fmt: skip
    """One pass over ``batches`` (indices into ``train_u``, an iterable such as a progress
    bar): the item-weighted sums of the loss and its parts, and the real frames seen. A
    non-finite loss stops the run (NonFiniteLoss) before its step."""
    learner.model.train()
    sums = {"loss": 0.0, "land": 0.0, "phone": 0.0, "reg": 0.0}
    frames = 0
    for b, idx in enumerate(batches):
        items = [train_u[i] for i in idx]
        if augmenter is not None:
            items = [augmenter.pick(u, rng) for u in items]
        loss, parts, n_frames = learner.losses(items, data, cfg)
        if not math.isfinite(float(loss.detach())):
            raise NonFiniteLoss(
                f"{run_dir}: the loss became {float(loss.detach())} at epoch {epoch}, "
                f"batch {b}; the last good checkpoint is {run_dir / 'last.pt'}"
            )
        learner.step(loss, cfg.grad_clip)
        sums["loss"] += float(loss.detach()) * len(items)
        for k in ("land", "phone", "reg"):
            if k in parts:
                sums[k] += float(parts[k]) * len(items)
        frames += n_frames
        if hasattr(batches, "set_postfix"):
            batches.set_postfix(land=f"{float(parts.get('land', loss)):.4f}")
    return sums, frames


def log_row(epoch, sums, n_train, val, lr, seconds, frames_per_s) -> dict:
    """One ``log.csv`` row: the epoch's mean training losses and its validation."""
    return {
        "epoch": epoch,
        "train_loss": sums["loss"] / n_train,
        "train_land": sums["land"] / n_train,
        "train_phone": sums["phone"] / n_train,
        "train_reg": sums["reg"] / n_train,
        "val_loss": val["loss"],
        "val_land": val["land"],
        "val_lip_error_pct": val["lip_error_pct"],
        "val_class_acc": val["class_acc"],
        "val_agreement": val["agreement"],
        **{f"val_agreement_{c}": a for c, a in val["agreement_by_corpus"].items()},
        "lr": lr,
        "seconds": seconds,
        "frames_per_s": frames_per_s,
    }


def training_summary(data: TrainData, cfg: TrainConfig) -> dict:
    """The ``training`` record a best checkpoint carries (with its epoch and validation)."""
    return {
        "prepared": str(data.prepared),
        "utterances": {k: len(v) for k, v in data.split.items()},
        "corpora": _corpus_counts(data.utts, data.split),
        "split_seed": cfg.seed,
        "test_ids": data.split["test"],
        "val_ids": data.split["val"],
        "normalisation": cfg.normalisation,
        "align": cfg.align,
        "speakers": sorted(data.norms),
        "speaker_norms": {s: n.to_dict() for s, n in data.norms.items()},
        "config": cfg.to_dict(),
        "viseme_shapes": data.shapes,
    }


def train(
    prepared,
    run_dir,
    *,
    config: TrainConfig | None = None,
    avatar="default",
    viseme_set=DEFAULT_MAP,
    resume: bool = False,
    progress: bool = True,
    store=None,
    bar: bool | None = None,
) -> Path:
    """Train a model; returns the path of the best checkpoint folder (``run_dir/best``)."""
    torch = require("torch", "train")
    run_dir = Path(run_dir)
    cfg = config or TrainConfig()
    _check_config(cfg)
    rank, world, local_rank = _dist()
    torch.set_num_threads(max(1, cfg.threads))

    # --- everything that can refuse happens before the first step
    data = load_train_data(prepared, cfg, avatar, viseme_set, store)
    resolved = run_config(data, cfg)
    old_config = check_run_folder(run_dir, resolved, resume)

    start = None
    if cfg.init_from:
        start = start_checkpoint(cfg, data)
        data = dataclasses.replace(data, mean=start.feature_mean, std=start.feature_std)
    learner = Learner.build(cfg, data, world, local_rank)
    if start is not None and not resume:
        learner.start_from(start.tensors, f"--init-from={cfg.init_from}")
    augmenter = build_augmenter(cfg, data, run_dir, progress and rank == 0)
    train_u = data.train_u + (augmenter.extra if augmenter is not None else [])
    # Several corpora (or set weights): draws by source weight and speaker, with replacement;
    # one corpus keeps the plain permutation of every utterance once an epoch.
    several = len({u.corpus for u in train_u}) > 1
    draws = (
        draw_weights(train_u, cfg)
        if several or cfg.source_weights or cfg.epoch_utterances
        else None
    )
    start_epoch, best, best_epoch = 0, math.inf, -1
    if resume:
        # every rank decides from last.pt (config.json is rewritten by rank 0 below)
        was = old_config.get("train", {}).get("lr", TrainConfig().lr)
        start_epoch, best, best_epoch = learner.restore(run_dir / "last.pt", cfg.lr, was)
    if rank == 0:
        run_dir.mkdir(parents=True, exist_ok=True)
        _write_json(run_dir / "config.json", resolved)
        _truncate_log(run_dir / "log.csv", start_epoch)

    tqdm = require("tqdm", "train").tqdm
    writer = _tensorboard(run_dir) if rank == 0 else None
    summary = training_summary(data, cfg)
    show_bar = (progress if bar is None else bar) and rank == 0

    if progress and rank == 0 and learner.class_weight is not None:
        pairs = zip(data.vmap.classes, learner.class_weight.tolist(), strict=True)
        print("--reg-audio-balance weights: " + ", ".join(f"{c} {w:.2f}" for c, w in pairs))
    t_start = time.perf_counter()
    epoch = start_epoch - 1
    for epoch in range(start_epoch, cfg.epochs):
        t0 = time.perf_counter()
        # Each epoch's draws are seeded by the epoch, so a resumed run draws what the run
        # without a stop would have. Every rank must see the same order, or their shards
        # overlap and miss utterances; the augmentation draws are each rank's own.
        order_rng = np.random.default_rng((cfg.run_seed, epoch))
        rng = np.random.default_rng((cfg.run_seed, epoch, rank + 1))
        batches = epoch_batches(len(train_u), cfg, draws, order_rng, rank, world)
        pbar = tqdm(batches, desc=f"epoch {epoch}", leave=False, disable=not show_bar)
        sums, frames = train_epoch(
            learner, data, train_u, pbar, cfg, augmenter=augmenter, rng=rng, epoch=epoch,
            run_dir=run_dir,
        )  # fmt: skip
        val = learner.validate(data, cfg.batch_size)
        learner.scheduler.step(val["land"])
        seconds = time.perf_counter() - t0
        n_train = sum(len(b) for b in batches)
        lr = learner.optimizer.param_groups[0]["lr"]
        row = log_row(epoch, sums, n_train, val, lr, seconds, frames * world / seconds)
        improved = val["land"] < best
        if improved:
            best, best_epoch = val["land"], epoch
        if rank == 0:
            if improved:
                _save_best(run_dir / "best", learner, data, summary, epoch, val)
            _append_log(run_dir / "log.csv", row)
            if writer is not None:
                for k, v in row.items():
                    if k != "epoch":
                        writer.add_scalar(k, v, epoch)
            learner.save(run_dir / "last.pt", epoch, best, best_epoch, cfg.lr)
            if progress:
                print(
                    f"epoch {epoch}: train land {row['train_land']:.4f}  "
                    f"val land {val['land']:.4f}  "
                    f"val lip {val['lip_error_pct']:.3f}%  agree {val['agreement']:.3f}  "
                    f"lr {row['lr']:.2g}  {seconds:.1f}s" + ("  *" if improved else ""),
                    flush=True,
                )
        if epoch - best_epoch >= cfg.early_stop:
            break
    if writer is not None:
        writer.close()
    if rank == 0:
        _finish(run_dir, time.perf_counter() - t_start, epoch, best_epoch)
    if world > 1:
        torch.distributed.destroy_process_group()
    return run_dir / "best"


def evaluate_split(net, utts, mean, std, Pt, lam, batch_size, device, iod: float = 1.0) -> dict:
    """``net`` in eval mode over ``utts``: the mean losses and lip error (% IOD) over the
    utterances with video, the phoneme head's class accuracy, and the viseme agreement
    (speech frames whose largest weight ``argmax_{j≥1} α_j`` is the aligned class), pooled and
    per corpus."""
    import torch

    from avalips.training.losses import g, total_loss

    net.eval()
    sums = {"loss": 0.0, "land": 0.0}
    n_video = 0
    err, nerr, correct, total = 0.0, 0.0, 0, 0
    agree: dict[str, list[int]] = {}
    with torch.no_grad():
        for i in range(0, len(utts), batch_size):
            items = utts[i : i + batch_size]
            x, tgt, valid, cls, mask = (a.to(device) for a in pad_batch(items, mean, std))
            sn = getattr(getattr(net, "cfg", None), "stream_norm", None)
            if sn is not None:
                x = stream_norm_torch(sn, x)
            alpha, logp = net(x)
            has = torch.tensor([u.video for u in items], device=device)
            if bool(has.any()):
                loss, parts = total_loss(
                    alpha[has],
                    None if logp is None else logp[has],
                    tgt[has],
                    valid[has],
                    cls[has],
                    mask[has],
                    Pt,
                    lambda1=lam[0],
                    lambda2=lam[1],
                    iod=iod,
                )
                k = int(has.sum())
                sums["loss"] += float(loss.detach()) * k
                sums["land"] += float(parts.get("land", loss)) * k
                n_video += k
                e, n = lip_error_parts(g(alpha, Pt), tgt, valid)
                err, nerr = err + e, nerr + n
            if logp is not None:
                correct += int(((logp.argmax(-1) == cls) & mask).sum())
                total += int(mask.sum())
            speech = mask & (cls > 0)
            hit = (alpha[..., 1:].argmax(-1) + 1 == cls) & speech
            for b, u in enumerate(items):
                tally = agree.setdefault(u.corpus, [0, 0])
                tally[0] += int(hit[b].sum())
                tally[1] += int(speech[b].sum())
    net.train()
    hits, frames = sum(t[0] for t in agree.values()), sum(t[1] for t in agree.values())
    return {
        "loss": sums["loss"] / max(n_video, 1),
        "land": sums["land"] / max(n_video, 1),
        "lip_error_pct": 100.0 * err / max(nerr, 1.0),
        "class_acc": correct / total if total else float("nan"),
        "agreement": hits / frames if frames else float("nan"),
        "agreement_by_corpus": {c: t[0] / t[1] if t[1] else float("nan") for c, t in agree.items()},
    }


# ---------------------------------------------------------------- helpers


def projection_for(avatar, vmap, shapes: dict | None = None) -> np.ndarray:
    """``P [N+1, 68, 2]`` of the avatar for the map: its own viseme shapes, or, for a derived
    map carrying per-class ``shapes`` (ARKit mixes), those mixes of the avatar's shapes."""
    if shapes and avatar.missing_shapes(vmap):
        return recipe_projection(avatar, vmap, shapes)
    return avatar.projection(vmap)


def map_shapes(name_or_path) -> dict | None:
    """The per-class ARKit mixes of a derived map file (``"shapes"``), if it has them."""
    p = Path(str(name_or_path))
    if p.suffix == ".json" and p.is_file():
        try:
            return json.loads(p.read_text()).get("shapes")
        except ValueError:
            return None
    return None


def _viseme_map(name_or_path):
    if hasattr(name_or_path, "phone_ids_to_classes"):
        return name_or_path

    return load_viseme_map(str(name_or_path))


def _save_best(path: Path, learner: Learner, data: TrainData, summary, epoch, val) -> None:
    save_checkpoint(
        path,
        learner.model_cfg,
        learner.kept.state_tensors(),
        viseme_map=data.vmap,
        feature_mean=data.mean,
        feature_std=data.std,
        avatar={"name": data.avatar.name, "sha256": data.avatar.sha256},
        training=dict(summary, best_epoch=epoch, val=val),
    )


def _finish(run_dir: Path, seconds: float, last_epoch: int, best_epoch: int) -> None:
    """Record the run's totals in ``summary.json`` and in the best checkpoint's training info
    (seconds accumulate over resumed sessions)."""
    path = run_dir / "summary.json"
    before = json.loads(path.read_text()).get("train_seconds", 0.0) if path.exists() else 0.0
    summary = {
        "train_seconds": round(before + seconds, 1),
        "epochs_run": last_epoch + 1,
        "best_epoch": best_epoch,
    }
    _write_json(path, summary)
    best = run_dir / "best"
    if (best / "config.json").exists():
        ck = load_checkpoint(best)
        same = {k: getattr(ck, k) for k in ("viseme_map", "feature_mean", "feature_std", "avatar")}
        save_checkpoint(best, ck.config, ck.tensors, training=dict(ck.training, **summary), **same)


def _tensorboard(run_dir: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    try:
        return SummaryWriter(str(run_dir / "tb"))
    except Exception:  # tensorboard installed but unusable: the CSV log is enough
        return None


def _csv_rows(f, rows: list[dict], header: bool) -> None:
    w = csv.DictWriter(f, fieldnames=list(rows[0]))
    if header:
        w.writeheader()
    for row in rows:
        w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})


def _append_log(path: Path, row: dict) -> None:
    new = not path.exists()
    with path.open("a", newline="") as f:
        _csv_rows(f, [row], header=new)


def _truncate_log(path: Path, start_epoch: int) -> None:
    """On resume, drop log rows of epochs after the checkpoint (a run killed mid-epoch)."""
    if not path.exists():
        return
    keep = [r for r in read_log(path) if int(r["epoch"]) < start_epoch]
    if not keep:
        path.unlink()
        return
    text = io.StringIO(newline="")
    _csv_rows(text, keep, header=True)
    write_atomic(path, text.getvalue().encode())


def read_log(path) -> list[dict]:
    """The rows of a run's ``log.csv``, numbers as floats (epoch as int)."""
    with Path(path).open() as f:
        rows = list(csv.DictReader(f))
    out = []
    for r in rows:
        out.append({k: (int(v) if k == "epoch" else float(v)) for k, v in r.items()})
    return out


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise AvalipsError(f"{path}: cannot read the run's config ({exc})") from None


def _write_json(path: Path, obj) -> None:
    write_atomic(path, json.dumps(obj, indent=1, default=_json_default).encode())


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    raise TypeError(type(o))


def cli_train(args) -> int:
    """``avalips train``: ``args`` holds the options :func:`add_options` declared (those
    given) and ``overrides``, the tokens no option took."""
    cfg = config_with(TrainConfig(), args, list(getattr(args, "overrides", []) or []))
    _check_config(cfg)
    prepared = args.prepared
    if isinstance(prepared, list) and len(prepared) == 1:
        prepared = prepared[0]
    best = train(
        prepared,
        args.output,
        config=cfg,
        avatar=args.avatar,
        viseme_set=args.viseme_set or DEFAULT_MAP,
        resume=args.resume,
        progress=True,
        bar=sys.stderr.isatty(),
    )
    if _dist()[0] == 0:
        print(f"best checkpoint: {best}")
    return 0


__all__ = [
    "TrainConfig",
    "add_options",
    "normalise_options",
    "parse_overrides",
    "split_ids",
    "train",
    "cli_train",
    "FPS",
]
