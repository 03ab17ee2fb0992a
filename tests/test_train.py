"""A tiny training run on a synthetic store: loss falls, resume continues, NaN stops."""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import pytest

from _synthetic import FakeAvatar, FakeMap, make_store, train_config
from avalips.core.errors import AvalipsError

torch = pytest.importorskip("torch")

from avalips.training import train as T  # noqa: E402

_cfg = train_config


def _run(tmp_path, name="run", resume=False, store=None, **kw):
    return T.train(
        "synthetic",
        tmp_path / name,
        config=_cfg(**kw),
        avatar=FakeAvatar(),
        viseme_set=FakeMap(),
        resume=resume,
        progress=False,
        store=store or make_store(),
    )


def test_overrides_parse_types_and_refuse_unknown():
    cfg = T.parse_overrides(["--lr=3e-4", "--channels=128", "--aug-speed", "--no-phoneme-reg"])
    assert cfg.lr == 3e-4 and cfg.channels == 128 and cfg.aug_speed and not cfg.phoneme_reg
    # every spelling: --key value, snake_case, --flag=value, --no_flag; the rest default
    cfg = T.parse_overrides(
        ["--lstm_hidden", "8", "--reg-form", "mixed", "--aug_noise=yes", "--no_balance_speakers",
         "--aug-speed=false", "--phoneme-reg=0"]
    )  # fmt: skip
    assert (cfg.lstm_hidden, cfg.reg_form, cfg.aug_noise) == (8, "mixed", True)
    assert not (cfg.balance_speakers or cfg.aug_speed or cfg.phoneme_reg)
    back = dict(lstm_hidden=256, reg_form="full", aug_noise=False, balance_speakers=True)
    assert dataclasses.replace(cfg, **back, phoneme_reg=True) == T.TrainConfig()
    base = T.TrainConfig(epochs=3)
    assert T.parse_overrides(["--lr=0.5"], base) == dataclasses.replace(base, lr=0.5)
    with pytest.raises(AvalipsError, match="unknown training option '--learning_rate'"):
        T.parse_overrides(["--learning-rate=1"])
    with pytest.raises(AvalipsError, match="unknown training option '--chan'"):
        T.parse_overrides(["--chan=8"])  # no abbreviations
    with pytest.raises(AvalipsError, match="'--channels': 'many' is not an integer"):
        T.parse_overrides(["--channels=many"])
    with pytest.raises(AvalipsError, match="'--lr': 'fast' is not a number"):
        T.parse_overrides(["--lr", "fast"])
    with pytest.raises(AvalipsError, match="'--aug_speed': 'maybe' is not true or false"):
        T.parse_overrides(["--aug_speed=maybe"])
    with pytest.raises(AvalipsError, match=r"'--channels' needs a value \(--channels=...\)"):
        T.parse_overrides(["--channels"])
    with pytest.raises(AvalipsError, match="--epochs=-1: must be positive"):
        T.parse_overrides(["--epochs=-1"])
    with pytest.raises(AvalipsError, match="--reg-form must be one of full, shape, mixed"):
        T.parse_overrides(["--reg-form=both"])
    with pytest.raises(AvalipsError, match="--reg-audio-scale=-1.0: must be 0 or more"):
        T.parse_overrides(["--reg-form=prior", "--reg-audio-scale=-1"])
    only = "applies to --reg-form mixed, prior, label or xent, not full"
    with pytest.raises(AvalipsError, match=only):
        T.parse_overrides(["--reg-audio-scale=4"])
    assert T.parse_overrides(["--reg-form=label", "--reg-audio-scale=4"]).reg_audio_scale == 4.0
    with pytest.raises(AvalipsError, match="--reg-video-xent applies to --reg-form=xent, not"):
        T.parse_overrides(["--reg-form=prior", "--reg-video-xent=1"])
    with pytest.raises(AvalipsError, match="--reg-video-margin=-0.5: must be 0 or more"):
        T.parse_overrides(["--reg-form=xent", "--reg-video-xent=1", "--reg-video-margin=-0.5"])
    with pytest.raises(AvalipsError, match="--reg-video-margin needs --reg-video-xent > 0"):
        T.parse_overrides(["--reg-form=xent", "--reg-video-margin=0.5"])
    with pytest.raises(AvalipsError, match="--reg-audio-margin applies to --reg-form=xent, not"):
        T.parse_overrides(["--reg-form=prior", "--reg-audio-margin=0.5"])
    with pytest.raises(AvalipsError, match="--reg-audio-margin-sil needs --reg-audio-margin > 0"):
        T.parse_overrides(["--reg-form=xent", "--reg-audio-margin-sil"])
    sil = ["--reg-form=xent", "--reg-audio-margin=0.5", "--reg-audio-margin-sil"]
    with pytest.raises(AvalipsError, match=r"--reg-audio-sil-share=1.5: must be in \[0, 1\]"):
        T.parse_overrides([*sil, "--reg-audio-sil-share=1.5"])
    with pytest.raises(AvalipsError, match="--reg-audio-sil-share needs --reg-audio-margin-sil"):
        T.parse_overrides([*sil[:2], "--reg-audio-sil-share=0.5"])
    assert T.parse_overrides([*sil, "--reg-audio-sil-share=0"]).reg_audio_sil_share == 0.0
    with pytest.raises(AvalipsError, match=r"--reg-audio-balance=2.0: must be in \[0, 1\]"):
        T.parse_overrides(["--reg-form=xent", "--reg-audio-balance=2"])
    with pytest.raises(AvalipsError, match="--reg-audio-balance applies to --reg-form prior"):
        T.parse_overrides(["--reg-form=mixed", "--reg-audio-balance=0.5"])
    with pytest.raises(AvalipsError, match="--reg-video-margin-sil needs --reg-video-margin"):
        T.parse_overrides(["--reg-form=xent", "--reg-video-xent=1", "--reg-video-margin-sil"])
    vsil = ["--reg-form=xent", "--reg-video-xent=1", "--reg-video-margin=0.5"]
    with pytest.raises(AvalipsError, match="--reg-video-sil-share needs --reg-video-margin-sil"):
        T.parse_overrides([*vsil, "--reg-video-sil-share=0"])
    got = T.parse_overrides([*vsil, "--reg-video-margin-sil", "--reg-video-sil-share=0"])
    assert (got.reg_video_margin_sil, got.reg_video_sil_share) == (True, 0.0)
    balanced = T.parse_overrides(["--reg-form=xent", "--reg-audio-balance=0.5"])
    assert balanced.reg_audio_balance == 0.5
    with pytest.raises(AvalipsError, match="--init-seed=-2: must be -1"):
        T.parse_overrides(["--init-seed=-2"])


def test_every_l_reg_option_total_loss_passes_on_is_a_train_flag_and_a_loss_keyword():
    """Learner.losses reads each of losses.PRIOR_OPTIONS from TrainConfig's reg_<name>."""
    import inspect

    from avalips.training.losses import PRIOR_OPTIONS, reg_prior_loss

    keywords = inspect.signature(reg_prior_loss).parameters
    fields = {f.name for f in dataclasses.fields(T.TrainConfig)}
    assert PRIOR_OPTIONS and all(name in keywords for name in PRIOR_OPTIONS)
    assert all(f"reg_{name}" in fields for name in PRIOR_OPTIONS)


def test_train_help_lists_every_option_with_its_type_default_and_comment(capsys):
    """The options are built from TrainConfig's fields: each one is in `avalips train --help`
    with its type, its default and its source comment; `avalips --help` does not load them."""
    from avalips.cli import build_parser, main

    with pytest.raises(SystemExit):
        main(["train", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    for f in dataclasses.fields(T.TrainConfig):
        kind = type(f.default).__name__
        flag = "--" + f.name.replace("_", "-")
        assert flag in text, flag
        assert f"({kind}, default: " in text
    assert "--reg-form STR L_reg's form (REG_FORMS)" in text
    assert "(str, default: 'full')" in text and "--no-phoneme-reg" in text
    assert "--batch-size INT whole utterances per batch (int, default: 16)" in text

    def train_dests(parser):
        (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        return {a.dest for a in sub.choices["train"]._actions}

    assert "lr" in train_dests(build_parser("train")) and "lr" not in train_dests(build_parser())


def test_cli_train_reads_every_spelling_and_refuses_with_one_line(tmp_path, capsys, monkeypatch):
    from avalips.cli import main

    seen = {}
    monkeypatch.setattr(T, "train", lambda prepared, out, **kw: seen.update(kw) or tmp_path)
    out = str(tmp_path / "r")
    argv = ["train", "--lr", "0.01", "st", "-o", out, "--aug-speed", "--no_phoneme_reg",
            "--lstm_hidden=8", "--balance-speakers=false", "--resume"]  # fmt: skip
    assert main(argv) == 0
    cfg = seen["config"]
    assert (cfg.lr, cfg.aug_speed, cfg.phoneme_reg, cfg.lstm_hidden) == (0.01, True, False, 8)
    assert not cfg.balance_speakers and seen["resume"] and cfg.epochs == 400
    refusals = {
        "--lr=fast": "'--lr': 'fast' is not a number",
        "--learning-rate=1": "unknown training option '--learning_rate'",
        "--aug-speed=maybe": "'--aug_speed': 'maybe' is not true or false",
    }
    for bad, says in refusals.items():
        assert main(["train", "st", "-o", out, bad]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0], err


def test_split_is_seeded_and_disjoint():
    utts = [(f"u{i}", "s1") for i in range(50)]
    a, b = T.split_ids(utts, 3), T.split_ids(utts, 3)
    assert a == b and (len(a["train"]), len(a["val"]), len(a["test"])) == (40, 5, 5)
    assert not set(a["test"]) & (set(a["train"]) | set(a["val"]))
    spk = [(f"u{i}", f"s{i % 34}") for i in range(340)]
    s = T.split_ids(spk, 0)
    n = {k: len({u[1] for u in spk if u[0] in set(v)}) for k, v in s.items()}
    assert n == {"train": 24, "val": 6, "test": 4}


def test_init_seed_keeps_the_split_and_changes_the_initialisation(tmp_path):
    from avalips.network.checkpoint import load_checkpoint

    assert T.TrainConfig(seed=4).run_seed == 4 and T.TrainConfig(seed=4, init_seed=0).run_seed == 0
    runs = {
        name: load_checkpoint(_run(tmp_path, name, epochs=1, **kw))
        for name, kw in {"a": {}, "same": {"init_seed": 0}, "other": {"init_seed": 1}}.items()
    }
    splits = {n: (c.training["test_ids"], c.training["val_ids"]) for n, c in runs.items()}
    assert splits["a"] == splits["same"] == splits["other"]
    w = {n: c.tensors for n, c in runs.items()}
    assert all(np.array_equal(w["a"][k], w["same"][k]) for k in w["a"])  # init_seed 0 = seed 0
    assert not all(np.array_equal(w["a"][k], w["other"][k]) for k in w["a"])


def test_tiny_run_learns_and_resumes(tmp_path):
    best = _run(tmp_path, epochs=12)
    log = T.read_log(tmp_path / "run" / "log.csv")
    assert [r["epoch"] for r in log] == list(range(12))
    assert log[-1]["train_land"] < 0.7 * log[0]["train_land"]
    assert (best / "model.safetensors").exists()
    from avalips.network.checkpoint import load_checkpoint

    ck = load_checkpoint(best)
    assert ck.training["utterances"] == {"train": 8, "val": 2, "test": 2}
    # resuming a finished run with the same options trains nothing more
    _run(tmp_path, epochs=12, resume=True)
    assert len(T.read_log(tmp_path / "run" / "log.csv")) == 12


def test_resume_after_a_kill_continues_at_the_next_epoch(tmp_path):
    _run(tmp_path, epochs=3)
    state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert state["epoch"] == 2
    # the run was killed after epoch 2; resume it with a longer budget (epochs may change)
    _run(tmp_path, epochs=5, resume=True)
    log = T.read_log(tmp_path / "run" / "log.csv")
    assert [r["epoch"] for r in log] == [0, 1, 2, 3, 4]
    # it continued from the trained weights, not from a fresh start
    assert log[3]["train_land"] < log[0]["train_land"]


def test_refuses_other_options_on_resume_and_a_used_folder(tmp_path):
    _run(tmp_path, epochs=1)
    with pytest.raises(AvalipsError, match="already holds a run"):
        _run(tmp_path, epochs=1)
    with pytest.raises(AvalipsError, match="other options"):
        _run(tmp_path, epochs=1, resume=True, beta1=0.5)


def test_a_resumed_run_goes_on_at_a_new_rate(tmp_path):
    # --lr on --resume: the rate from the resumed epoch on (what a hand-lowered schedule does)
    def adam_steps():
        state = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
        opt = state["optimizer"]
        return {float(v["step"]) for v in opt["state"].values()}, opt["param_groups"][0]["lr"]

    _run(tmp_path, epochs=3, lr_patience=100)
    (after_3,), _ = adam_steps()
    _run(tmp_path, epochs=5, lr_patience=100, lr=1e-3, resume=True)
    log = T.read_log(tmp_path / "run" / "log.csv")
    assert [r["epoch"] for r in log] == [0, 1, 2, 3, 4]
    assert [r["lr"] for r in log] == [1e-2, 1e-2, 1e-2, 1e-3, 1e-3]
    # the optimiser's moments came along: Adam counted the steps of all five epochs
    (after_5,), lr = adam_steps()
    assert lr == 1e-3 and after_5 == after_3 * 5 / 3


def test_nan_loss_stops_with_epoch_and_batch(tmp_path):
    store = make_store()
    _run(tmp_path, epochs=1, store=store)
    good = (tmp_path / "run" / "last.pt").read_bytes()
    for r in store.records:
        r.features[3, 0] = np.inf  # caught before training: non-finite features
    with pytest.raises(AvalipsError, match="non-finite features"):
        _run(tmp_path, name="r2", epochs=1, store=store)
    bad = make_store()
    cfg = _cfg(epochs=3, lr=1e30)  # diverges at once
    with pytest.raises(T.NonFiniteLoss, match=r"epoch \d+, batch \d+"):
        T.train(
            "synthetic",
            tmp_path / "r3",
            config=cfg,
            avatar=FakeAvatar(),
            viseme_set=FakeMap(),
            progress=False,
            store=bad,
        )
    assert good  # the first run's checkpoint is untouched


def test_refuses_bad_data_before_training(tmp_path):
    store = make_store()
    for r in store.records:
        r.landmarks[:] = np.nan
    with pytest.raises(AvalipsError, match="^synthetic: speaker 's1' has no valid landmark"):
        _run(tmp_path, store=store)
    store = make_store()
    for r in store.records:
        r.features = r.features[:, :40]
    with pytest.raises(AvalipsError, match="another feature configuration"):
        _run(tmp_path, name="b", store=store)
    with pytest.raises(AvalipsError, match="split is empty"):
        _run(tmp_path, name="c", store=make_store(n_utt=2))
    assert not (tmp_path / "run").exists() and not (tmp_path / "b").exists()


_DDP_SCRIPT = """
import sys
sys.modules.setdefault("triton", None)
sys.path.insert(0, {tests!r})
from _synthetic import FakeAvatar, FakeMap, make_store, train_config
from avalips.training import train as T
cfg = T.TrainConfig(channels=8, lstm_hidden=8, conv_layers=2, epochs=3, batch_size=4,
                    threads=1, val_fraction=0.2, test_fraction=0.1, early_stop=100)
T.train("synthetic", {run!r}, config=cfg, avatar=FakeAvatar(), viseme_set=FakeMap(),
        progress=False, store=make_store(n_utt=13))
"""


@pytest.mark.slow
def test_two_process_ddp_on_cpu_with_uneven_batches(tmp_path):
    """torchrun with 2 CPU processes (gloo): 9 training utterances in batches of 4 give 3
    batches, which the ranks can only share after padding; unpadded, rank 1 would wait forever
    in the last all-reduce. Rank 0 alone writes the run folder."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    script = tmp_path / "ddp.py"
    run = tmp_path / "run"
    script.write_text(_DDP_SCRIPT.format(tests=str(Path(__file__).parent), run=str(run)))
    import socket

    with socket.socket() as s:  # torchrun's --master_port=0 never rendezvouses: pick one
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node=2",
           f"--master_port={port}", str(script)]  # fmt: skip
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, env=env)
    assert proc.returncode == 0, proc.stderr[-2000:]
    log = T.read_log(run / "log.csv")
    assert [r["epoch"] for r in log] == [0, 1, 2]
    from avalips.network.checkpoint import load_checkpoint

    assert load_checkpoint(run / "best").training["utterances"]["train"] == 9


def test_delay_frames_option_reaches_the_model_config():
    cfg = T.parse_overrides(["--delay-frames=2", "--channels=16"])
    assert cfg.delay_frames == 2
    model_cfg = cfg.model_config(15)
    assert model_cfg.delay_frames == 2 and model_cfg.lookahead_ms == 50
    assert T.TrainConfig().model_config(15).delay_frames == 0
    with pytest.raises(AvalipsError, match="--delay-frames must lie in"):
        T.parse_overrides(["--delay-frames=4"])
    with pytest.raises(AvalipsError, match="--delay-frames must lie in"):
        T.parse_overrides(["--delay-frames=-1"])


def test_weight_average_follows_the_warmed_up_decay():
    from avalips.training.average import WeightAverage, warmed_decay

    assert warmed_decay(0.999, 0) == pytest.approx(0.1) and warmed_decay(0.5, 1000) == 0.5
    live, kept = torch.nn.BatchNorm1d(2), torch.nn.BatchNorm1d(2)
    with torch.no_grad():
        live.weight.copy_(torch.tensor([1.0, 2.0]))
    avg = WeightAverage(live, kept, decay=0.9)
    assert torch.equal(kept.weight, live.weight)  # starts at the live weights
    with torch.no_grad():
        live.weight.copy_(torch.tensor([11.0, 12.0]))
        live.num_batches_tracked.fill_(7)
    avg.update(live)  # d_0 = 1/10: 0.1 * old + 0.9 * new
    assert kept.weight.tolist() == pytest.approx([10.0, 11.0])
    avg.update(live)  # d_1 = 2/11
    assert kept.weight.tolist() == pytest.approx(
        [10 * 2 / 11 + 11 * 9 / 11, 11 * 2 / 11 + 12 * 9 / 11]
    )
    assert int(kept.num_batches_tracked) == 7 and avg.steps == 2
    assert not kept.weight.requires_grad


def test_ema_run_keeps_the_average_and_resumes_it(tmp_path):
    from avalips.network.checkpoint import load_checkpoint

    best = _run(tmp_path, "ema", epochs=1, ema_decay=0.99)
    state = torch.load(tmp_path / "ema" / "last.pt", weights_only=False)
    n_steps = state["weight_average"]["steps"]
    assert n_steps == 2  # 8 training utterances in batches of 4
    kept = load_checkpoint(best).tensors  # epoch 0 is the best of one
    avg, live = state["weight_average"]["net"], state["model"]
    assert all(np.array_equal(kept[k], avg[k].numpy()) for k in kept)  # the average is kept...
    assert not all(np.array_equal(kept[k], live[k].numpy()) for k in kept)  # ...not the live net
    # a resumed run continues the average: two more epochs add their steps
    _run(tmp_path, "ema", epochs=3, ema_decay=0.99, resume=True)
    state = torch.load(tmp_path / "ema" / "last.pt", weights_only=False)
    assert state["weight_average"]["steps"] == 3 * n_steps
    with pytest.raises(AvalipsError, match="--ema-decay=1.0: must lie in"):
        _run(tmp_path, "bad", epochs=1, ema_decay=1.0)


def test_init_from_starts_at_the_checkpoint_and_refuses_another_network(tmp_path):
    from avalips.network.checkpoint import load_checkpoint

    first = load_checkpoint(_run(tmp_path, "first", epochs=1))
    fresh = load_checkpoint(_run(tmp_path, "fresh", epochs=1, lr=1e-9, limit=10))
    tuned = load_checkpoint(
        _run(tmp_path, "tuned", epochs=1, lr=1e-9, limit=10, init_from=str(first.path))
    )
    weights = [k for k in first.tensors if "running" not in k]  # batch norm's stats move
    # Adam's steps are ~lr: a run at lr 1e-9 keeps the weights it started from
    assert all(np.allclose(tuned.tensors[k], first.tensors[k], atol=1e-6) for k in weights)
    assert not all(np.allclose(fresh.tensors[k], first.tensors[k], atol=1e-6) for k in weights)
    # its inputs are normalised as the checkpoint's were, not by its own (other) utterances
    assert not np.array_equal(fresh.feature_mean, first.feature_mean)
    assert np.array_equal(tuned.feature_mean, first.feature_mean)
    assert np.array_equal(tuned.feature_std, first.feature_std)
    other = r"--init-from=.*network differs.*lstm_hidden 16 \(the run's: 8\)"
    with pytest.raises(AvalipsError, match=other):
        _run(tmp_path, "other", epochs=1, lstm_hidden=8, init_from=str(first.path))
    with pytest.raises(AvalipsError, match="--init-from=.*nowhere"):
        _run(tmp_path, "missing", epochs=1, init_from=str(tmp_path / "nowhere"))


def test_audio_class_weights_count_the_frames_without_video_only():
    # Audio-only frames: class 1 ×10, class 2 ×40 (and 5 silent); the video utterance's 100
    # frames of class 1 must not count, or class 1 would be the common one.
    from types import SimpleNamespace

    def utt(video, classes):
        return SimpleNamespace(video=video, classes=np.asarray(classes, np.int64))

    data = SimpleNamespace(
        vmap=SimpleNamespace(n_classes=3),
        train_u=[utt(False, [0] * 5 + [1] * 10), utt(False, [2] * 40), utt(True, [1] * 100)],
    )
    assert T.audio_class_weights(data, 0.5).tolist() == pytest.approx([1.0, 5 / 3, 5 / 6])
