"""The exported ONNX step runs in onnxruntime with PyTorch's numbers."""

from __future__ import annotations

import json

import numpy as np
import pytest

from avalips import cli
from avalips.network.checkpoint import ModelConfig, save_checkpoint, tiny_random

torch = pytest.importorskip("torch")
ort = pytest.importorskip("onnxruntime")
onnx = pytest.importorskip("onnx")
from avalips.network.model import AvalipsNet  # noqa: E402
from avalips.network.onnx_export import export_onnx, state_names  # noqa: E402


def _session(path):
    so = ort.SessionOptions()
    so.intra_op_num_threads = 1
    so.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """A DESIGN-size random model with non-trivial batch-norm statistics, exported."""
    torch.manual_seed(0)
    net = AvalipsNet(ModelConfig())
    with torch.no_grad():
        for bn in net.bn:
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.2, 2.0)
            bn.weight.uniform_(0.5, 1.5)
        net.lstm.weight_ih_l0.mul_(3.0)
        net.alpha_head.weight.mul_(8.0)
    net.eval()
    folder = tmp_path_factory.mktemp("onnx")
    rng = np.random.default_rng(0)
    ckpt = save_checkpoint(
        folder / "m",
        net.cfg,
        net.state_tensors(),
        viseme_map=tiny_random().viseme_map,
        feature_mean=rng.normal(0, 5, 65),
        feature_std=rng.uniform(0.5, 5, 65),
    )
    return net, ckpt, export_onnx(ckpt, folder / "m.onnx")


def test_onnxruntime_matches_torch_step(exported):
    net, ckpt, path = exported
    sess = _session(path)
    names = state_names(net.cfg)
    batch, frames = 2, 40
    rng = np.random.default_rng(1)
    raw = (ckpt.feature_mean + ckpt.feature_std * rng.normal(0, 1.5, (frames, batch, 65))).astype(
        np.float32
    )
    t_state = net.init_state(batch)
    o_state = [s.numpy() for s in t_state]
    alphas = []
    worst = 0.0
    for frame in raw:
        x = torch.from_numpy((frame - ckpt.feature_mean) / ckpt.feature_std).float()
        with torch.no_grad():
            t_alpha, t_state = net.step(x, t_state)
        out = sess.run(None, {"features": frame, **dict(zip(names, o_state, strict=True))})
        o_alpha, o_state = out[0], out[1:]
        worst = max(worst, np.abs(o_alpha - t_alpha.numpy()).max())
        for o, t in zip(o_state, t_state, strict=True):
            worst = max(worst, np.abs(o - t.numpy()).max())
        alphas.append(o_alpha)
    assert np.array(alphas).std(axis=0).max() > 0.01  # alpha moves: the match is not trivial
    assert worst <= 1e-5


def test_graph_names_and_metadata(exported):
    net, ckpt, path = exported
    sess = _session(path)
    names = ["conv_0", "conv_1", "conv_2", "conv_3", "h", "c"]  # DESIGN's 4 layers
    assert state_names(net.cfg) == names
    assert [i.name for i in sess.get_inputs()] == ["features", *names]
    assert [o.name for o in sess.get_outputs()] == ["alpha", *[n + "_out" for n in names]]
    assert sess.get_inputs()[0].shape[0] == "batch"  # dynamic batch
    model = onnx.load(str(path))
    assert model.opset_import[0].version >= 17
    meta = {p.key: p.value for p in model.metadata_props}
    assert meta["avalips.sha256"] == ckpt.sha256
    assert json.loads(meta["avalips.classes"])[0] == "sil"
    assert meta["avalips.lookahead_ms"] == "130"


def test_cli_export_onnx(tmp_path, capsys):
    out = tmp_path / "tiny.onnx"
    assert cli.main(["export-onnx", "tiny-random", "-o", str(out)]) == 0
    assert out.is_file() and [p.name for p in tmp_path.iterdir()] == ["tiny.onnx"]
    sess = _session(out)
    zeros = {i.name: np.zeros([1, *i.shape[1:]], np.float32) for i in sess.get_inputs()}
    alpha = sess.run(["alpha"], zeros)[0]
    assert alpha.shape == (1, 15) and abs(alpha.sum() - 1) < 1e-5
    assert cli.main(["export-onnx", "tiny-random", "-o", str(tmp_path / "no" / "m.onnx")]) == 1
    assert "does not exist" in capsys.readouterr().err


def test_cli_export_onnx_bad_outputs_are_one_line(tmp_path, capsys, monkeypatch):
    from avalips.core import errors

    (tmp_path / "dir.onnx").mkdir()
    assert cli.main(["export-onnx", "tiny-random", "-o", str(tmp_path / "dir.onnx")]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "dir.onnx: is a folder" in err[0], err

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(errors.tempfile, "mkstemp", refuse)
    out = tmp_path / "m.onnx"
    assert cli.main(["export-onnx", "tiny-random", "-o", str(out)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"avalips export-onnx: error: {out}: cannot write (Permission denied)"]
    assert [p.name for p in tmp_path.iterdir()] == ["dir.onnx"]


def test_delayed_model_runs_with_its_lead_in(tmp_path, speech_dir):
    """lowlat50 (delay 2 frames, 50 ms lookahead): the metadata says so, and d lead-in steps
    fed the feature mean (the per-stream stage's states kept through them, as the module
    says), then one step per feature frame, give the numpy engine's offline output frame for
    frame (1e-4: the graph runs the stage in float32, the engine in float64)."""
    from avalips.core.audio import features, load_audio
    from avalips.network.checkpoint import load_checkpoint
    from avalips.network.engine import Engine

    ckpt = load_checkpoint("lowlat50")
    d = ckpt.config.delay_frames
    assert d == 2
    path = export_onnx(ckpt, tmp_path / "low.onnx")
    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert (meta["avalips.delay_frames"], meta["avalips.lookahead_ms"]) == ("2", "50")
    raw = features(load_audio(speech_dir / "arctic_a0009.wav"))[:60]
    expected = Engine(ckpt).run(raw)
    sess = _session(path)
    names = json.loads(meta["avalips.state"])
    assert names[: len(state_names(ckpt.config))] == state_names(ckpt.config)
    assert (ckpt.config.stream_norm is not None) == (names[-2:] == ["sn_count", "sn_stats"])
    state = [np.zeros([1 if s == "batch" else s for s in i.shape], np.float32)
             for i in sess.get_inputs()[1:]]  # fmt: skip
    mean = ckpt.feature_mean.astype(np.float32)[None]
    got = []
    for i, x in enumerate([mean] * d + [f[None] for f in raw[: len(raw) - d]]):
        out = sess.run(None, {"features": x, **dict(zip(names, state, strict=True))})
        got.append(out[0][0])
        lead = i < d
        state = [s if lead and n.startswith("sn_") else o
                 for n, s, o in zip(names, state, out[1:], strict=True)]  # fmt: skip
    np.testing.assert_allclose(np.array(got), expected, atol=1e-4)
