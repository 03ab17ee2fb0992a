"""Checkpoint format: round trip, and one clear error naming the file for every fault."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import subprocess
import sys

import numpy as np
import pytest
from safetensors.numpy import load_file, save_file

from avalips.core.errors import AvalipsError
from avalips.network import checkpoint
from avalips.network.checkpoint import (
    CONFIG_FILE,
    WEIGHTS_FILE,
    Checkpoint,
    ModelConfig,
    expected_tensors,
    load_checkpoint,
    save_checkpoint,
    tiny_random,
)

CFG = ModelConfig(conv_layers=2, kernel_size=3, channels=8, lstm_hidden=6, n_classes=15)


def _tensors(cfg: ModelConfig = CFG, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    out = {}
    for name, shape in expected_tensors(cfg).items():
        t = rng.standard_normal(shape)
        out[name] = (np.abs(t) + 0.1 if name.endswith("running_var") else t).astype(np.float32)
    return out


def _save(path, cfg: ModelConfig = CFG, tensors=None, **overrides) -> Checkpoint:
    kw = dict(
        viseme_map=tiny_random().viseme_map,
        feature_mean=np.linspace(-1, 1, 65),
        feature_std=np.linspace(0.5, 2, 65),
        avatar={"name": "ict", "sha256": "ab" * 32},
        training={"epochs": 3, "corpus": "GRID s1"},
    )
    kw.update(overrides)
    return save_checkpoint(path, cfg, tensors if tensors is not None else _tensors(cfg), **kw)


def test_round_trip(tmp_path):
    tensors = _tensors()
    saved = _save(tmp_path / "m", tensors=tensors)
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == [CONFIG_FILE, WEIGHTS_FILE]
    ck = load_checkpoint(tmp_path / "m")
    assert ck.config == CFG
    assert ck.name == "m"
    assert ck.sha256 == saved.sha256
    assert ck.sha256 == hashlib.sha256((tmp_path / "m" / WEIGHTS_FILE).read_bytes()).hexdigest()
    assert set(ck.tensors) == set(tensors)
    for k, v in tensors.items():
        np.testing.assert_array_equal(ck.tensors[k], v)
        assert ck.tensors[k].dtype == np.float32
    np.testing.assert_allclose(ck.feature_mean, np.linspace(-1, 1, 65), rtol=1e-6)
    np.testing.assert_allclose(ck.feature_std, np.linspace(0.5, 2, 65), rtol=1e-6)
    assert ck.avatar == {"name": "ict", "sha256": "ab" * 32}
    assert ck.training == {"epochs": 3, "corpus": "GRID s1"}
    cfg_json = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())
    assert cfg_json["format"] == "avalips.model" and cfg_json["version"] == 1
    assert cfg_json["model"] == CFG.to_dict()
    classes = cfg_json["viseme_map"]["classes"]
    assert classes[0] == "sil" and len(classes) == 15
    # a path to either file of the folder is accepted too
    assert load_checkpoint(tmp_path / "m" / CONFIG_FILE).sha256 == saved.sha256


def test_save_replaces_atomically(tmp_path):
    _save(tmp_path / "m")
    second = _save(tmp_path / "m", tensors=_tensors(seed=1))
    assert load_checkpoint(tmp_path / "m").sha256 == second.sha256
    assert [p.name for p in tmp_path.iterdir()] == ["m"]  # no temp or backup folder left


def test_save_refuses_bad_tensors_and_leaves_nothing(tmp_path):
    bad = _tensors()
    del bad["lstm.bias_hh_l0"]
    with pytest.raises(AvalipsError, match="missing tensor.*lstm.bias_hh_l0"):
        _save(tmp_path / "m", tensors=bad)
    assert list(tmp_path.iterdir()) == []
    with pytest.raises(AvalipsError, match="does not exist"):
        _save(tmp_path / "no" / "m")


def test_failed_save_keeps_the_old_checkpoint(tmp_path, monkeypatch):
    """The rename of the new folder into place fails (a full disk, say): the old checkpoint
    is there as it was, no temporary folder is left, and the error is one line naming it."""
    from avalips.core import errors

    first = _save(tmp_path / "m")
    real, failed = errors.os.replace, []

    def fail_into_place(src, dst):  # the first rename onto "m": the new folder's
        if str(dst) == str(tmp_path / "m") and not failed:
            failed.append(src)
            raise OSError(28, "No space left on device")
        return real(src, dst)

    monkeypatch.setattr(errors.os, "replace", fail_into_place)
    with pytest.raises(AvalipsError, match=r"m: cannot write \(No space left on device\)$"):
        _save(tmp_path / "m", tensors=_tensors(seed=1))
    monkeypatch.undo()
    assert failed and load_checkpoint(tmp_path / "m").sha256 == first.sha256
    assert [p.name for p in tmp_path.iterdir()] == ["m"]


def test_architecture_is_the_default_unless_named(tmp_path):
    """A checkpoint names its architecture only when it is not DESIGN's (config.json as it
    was before the field, so older checkpoints and readers agree); an unknown name is refused
    in one line naming the file, before the tensors."""
    from avalips.network import architectures, causal_conv_lstm

    assert CFG.architecture == architectures.DEFAULT == causal_conv_lstm.NAME
    assert "architecture" not in CFG.to_dict()
    assert architectures.get(CFG.architecture) is causal_conv_lstm
    assert expected_tensors(CFG) == causal_conv_lstm.tensor_layout(CFG)
    _save(tmp_path / "m")
    cfg_json = json.loads((tmp_path / "m" / CONFIG_FILE).read_text())
    assert "architecture" not in cfg_json["model"]
    cfg_json["model"]["architecture"] = "causal_conv_lstm"
    assert ModelConfig.from_dict(cfg_json["model"]) == CFG
    cfg_json["model"]["architecture"] = "transformer9"
    (tmp_path / "m" / CONFIG_FILE).write_text(json.dumps(cfg_json))
    with pytest.raises(AvalipsError) as err:
        load_checkpoint(tmp_path / "m")
    msg = str(err.value)
    assert CONFIG_FILE in msg and "architecture 'transformer9' unknown" in msg, msg
    assert "causal_conv_lstm" in msg and "\n" not in msg


def _corrupt(tmp_path, *, config=None, tensors=None):
    """A saved checkpoint with its config.json edited by ``config`` and/or its tensors by
    ``tensors`` (functions that change the dict in place)."""
    folder = tmp_path / "m"
    _save(folder)
    if config is not None:
        cfg_json = json.loads((folder / CONFIG_FILE).read_text())
        config(cfg_json)
        (folder / CONFIG_FILE).write_text(json.dumps(cfg_json))
    if tensors is not None:
        t = load_file(folder / WEIGHTS_FILE)
        tensors(t)
        save_file(t, folder / WEIGHTS_FILE)
    return folder


def _set(key, value):
    return lambda d: d.__setitem__(key, value)


FAULTS = {
    "shape": (
        dict(tensors=_set("conv.1.weight", np.zeros((8, 8, 2), np.float32))),
        r"model\.safetensors: tensor conv\.1\.weight has shape \[8, 8, 2\], its config needs "
        r"\[8, 8, 3\]",
    ),
    "missing": (
        dict(tensors=lambda t: t.pop("alpha_head.bias")),
        r"model\.safetensors: missing tensor\(s\) alpha_head\.bias",
    ),
    "extra": (
        dict(tensors=_set("conv.2.weight", np.zeros((8, 8, 3), np.float32))),
        r"model\.safetensors: unexpected tensor\(s\) conv\.2\.weight",
    ),
    "nan": (
        dict(tensors=_set("bn.0.bias", np.full(8, np.nan, np.float32))),
        r"bn\.0\.bias holds NaN",
    ),
    "config_says_more_layers": (
        dict(config=lambda d: d["model"].__setitem__("conv_layers", 3)),
        r"missing tensor\(s\) bn\.2\.bias",
    ),
    "newer": (
        dict(config=_set("version", 2)),
        r"model .*config\.json was written by a newer avalips \(format version 2\); "
        r"this one reads version 1",
    ),
    "format": (dict(config=_set("format", "something.else")), r"not an avalips model"),
    "unknown_key": (
        dict(config=lambda d: d["model"].__setitem__("dropout", 0.5)),
        r"config\.json: model config: unknown key\(s\) dropout",
    ),
    "mean_length": (
        dict(config=_set("feature_mean", [0.0] * 64)),
        r"feature_mean has shape \[64\], expected \[65\]",
    ),
    "std_zero": (dict(config=_set("feature_std", [0.0] * 65)), r"feature_std must be positive"),
    "std_nan": (dict(config=_set("feature_std", [float("nan")] * 65)), r"feature_std holds NaN"),
    "viseme_map": (
        dict(config=lambda d: d["viseme_map"].pop("classes")),
        r"config\.json: viseme map: ",
    ),
    "classes": (
        dict(config=lambda d: d["model"].__setitem__("n_classes", 13)),
        r"viseme map has 15 classes, the model 13",
    ),
}


@pytest.mark.parametrize("fault", list(FAULTS))
def test_bad_checkpoint_is_refused_naming_the_file(tmp_path, fault):
    edits, message = FAULTS[fault]
    folder = _corrupt(tmp_path, **edits)
    with pytest.raises(AvalipsError, match=message) as info:
        load_checkpoint(folder)
    assert str(folder) in str(info.value)
    assert "\n" not in str(info.value)


def test_newer_version_is_refused_before_tensors_are_checked(tmp_path):
    def newer(d):
        d["version"] = 2
        d["model"]["channels"] = 99  # a newer format might lay tensors out differently

    with pytest.raises(AvalipsError, match="newer avalips"):
        load_checkpoint(_corrupt(tmp_path, config=newer))


def test_unreadable_files(tmp_path):
    with pytest.raises(AvalipsError, match=r"no such file or folder") as info:
        load_checkpoint(tmp_path / "nothing")
    assert str(tmp_path / "nothing") in str(info.value)
    with pytest.raises(
        AvalipsError,
        match=r"model defualt: .*names: default, fast, lowlat50, multivoice, grid-s1, tiny-random",
    ):
        load_checkpoint("defualt")
    folder = _corrupt(tmp_path)
    (folder / CONFIG_FILE).write_text('{"format": "avalips.model", "vers')
    with pytest.raises(AvalipsError, match=r"config\.json: cannot read config"):
        load_checkpoint(folder)
    _save(folder)
    (folder / WEIGHTS_FILE).write_bytes(b"\x08\x00\x00\x00\x00\x00\x00\x00{garbage")
    with pytest.raises(AvalipsError, match=r"model\.safetensors: not a readable safetensors"):
        load_checkpoint(folder)
    (folder / WEIGHTS_FILE).unlink()
    with pytest.raises(AvalipsError, match=rf"model {folder}: missing model\.safetensors"):
        load_checkpoint(folder)


def test_tiny_random_is_the_same_everywhere():
    ck = load_checkpoint("tiny-random")
    assert ck.config == ModelConfig(conv_layers=2, channels=16, lstm_hidden=16, n_classes=15)
    assert ck.name == "tiny-random"
    assert set(ck.tensors) == set(expected_tensors(ck.config))
    code = (
        "import sys; sys.modules['torch'] = None\n"
        "from avalips.network.checkpoint import load_checkpoint\n"
        "print(load_checkpoint('tiny-random').sha256)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == ck.sha256


def test_tiny_random_saves_and_loads(tmp_path):
    tr = tiny_random()
    saved = save_checkpoint(
        tmp_path / "t",
        tr.config,
        tr.tensors,
        viseme_map=tr.viseme_map,
        feature_mean=tr.feature_mean,
        feature_std=tr.feature_std,
    )
    assert saved.sha256 == tr.sha256  # the digest is of the weights alone


def test_default_falls_back_to_tiny_random_with_one_warning(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(checkpoint, "DEFAULT_MODEL_DIR", tmp_path / "absent")
    monkeypatch.setattr(checkpoint, "_warned_default", False)
    assert load_checkpoint("default") is tiny_random()
    assert load_checkpoint("default") is tiny_random()
    err = capsys.readouterr().err
    assert err.count("warning") == 1 and "tiny-random" in err


def test_default_loads_the_shipped_folder(tmp_path, monkeypatch):
    saved = _save(tmp_path / "default")
    monkeypatch.setattr(checkpoint, "DEFAULT_MODEL_DIR", tmp_path / "default")
    ck = load_checkpoint("default")
    assert ck.sha256 == saved.sha256 and ck.name == "default"


def test_lowlat50_is_the_fast_network_with_two_frames_of_delay():
    low, fast = load_checkpoint("lowlat50"), load_checkpoint("fast")
    assert low.config.delay_frames == 2 and low.config.lookahead_ms == 50
    assert fast.config.delay_frames == 0 and fast.config.lookahead_ms == 130
    assert dataclasses.replace(low.config, delay_frames=0) == fast.config
    saved = json.loads((checkpoint.LOWLAT50_MODEL_DIR / "config.json").read_text())
    assert saved["model"]["delay_frames"] == 2


@pytest.mark.parametrize("name", ["default", "fast", "lowlat50", "multivoice"])
def test_multi_voice_cards_name_every_data_source_its_licence_and_counts(name):
    """The card must list what the checkpoint says it was trained on (issue 19)."""
    from avalips.network.checkpoint import model_folder

    ck = load_checkpoint(name)
    corpora = ck.training["corpora"]
    card = (model_folder(name) / "MODEL_CARD.md").read_text()
    assert set(corpora) == {"grid", "speechocean762"}
    assert corpora["speechocean762"]["video"] is False and corpora["grid"]["video"] is True
    assert "GRID" in card and "speechocean762" in card and card.count("CC BY 4.0") >= 2
    n_utt, n_spk = corpora["speechocean762"]["train"]
    assert f"{n_utt:,}".replace(",", " ") in card and f"{n_spk} of the corpus" in card
    assert f"{corpora['grid']['train'][0]} utterances" in card
    # the corpus's own test speakers are held out: none of their utterances is in validation
    held = corpora["speechocean762"]["test"][1]
    assert held == 125 and f"the {held} *test* speakers never trained on" in card
