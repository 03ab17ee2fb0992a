"""Evaluation: the lip error against hand-computed values, the viseme floor, the baselines."""

from __future__ import annotations

import numpy as np
import pytest

from _synthetic import FakeAvatar, FakeMap, make_store, train_config
from avalips.core.face68 import g, lip_error, seed_lip_error_frames
from avalips.training import evaluate as E


def _face():
    f = np.zeros((68, 2))
    f[36], f[45] = (-1.0, 0.0), (1.0, 0.0)  # IOD 2
    f[48:68] = np.random.default_rng(0).normal(0, 0.3, (20, 2))
    return f


def test_lip_error_hand_computed():
    truth = _face()[None]
    pred = truth.copy()
    pred[0, 48:68] += (0.3, 0.4)  # every mouth point 0.5 away; IOD 2 -> 25 %
    assert lip_error(pred, truth) == pytest.approx(25.0)
    # the seed's literal form: sqrt(20 * 0.5^2) / 2 = sqrt(5) / 2
    assert seed_lip_error_frames(pred, truth)[0] == pytest.approx(100 * np.sqrt(5) / 2)
    # only one of two frames moved: the mean over frames; an invalid frame does not count
    pred2 = np.concatenate([pred, truth])
    truth2 = np.concatenate([truth, truth])
    assert lip_error(pred2, truth2) == pytest.approx(12.5)
    assert lip_error(pred2, truth2, valid=np.array([True, False])) == pytest.approx(25.0)
    # eye and other points do not enter
    pred3 = truth.copy()
    pred3[0, :48] += 5
    assert lip_error(pred3, truth) == 0.0


def test_project_simplex_known_answers():
    np.testing.assert_allclose(E.project_simplex(np.array([[0.5, 0.5, 0.5]])), [[1 / 3] * 3])
    np.testing.assert_allclose(E.project_simplex(np.array([[2.0, 0.0, -1.0]])), [[1, 0, 0]])
    np.testing.assert_allclose(E.project_simplex(np.array([[0.6, 0.2, 0.2]])), [[0.6, 0.2, 0.2]])


def test_viseme_floor_is_no_worse_than_any_convex_mix():
    rng = np.random.default_rng(1)
    P = rng.normal(0, 1, (6, 68, 2))
    truth = rng.normal(0, 1, (20, 68, 2))
    alpha = E.viseme_floor(truth, P)
    assert np.all(alpha >= 0) and np.allclose(alpha.sum(1), 1)

    def sq(a):
        return ((g(a, P)[:, 48:68] - truth[:, 48:68]) ** 2).sum(axis=(1, 2))

    best = sq(alpha)
    mixes = rng.dirichlet(np.ones(6) * 0.3, size=(2000, 20))
    for m in mixes[:2000:10]:
        assert np.all(best <= sq(m) + 1e-9)
    for vertex in np.eye(6):
        assert np.all(best <= sq(np.broadcast_to(vertex, (20, 6))) + 1e-9)
    # agrees with scipy's general-purpose solver on a frame
    scipy_opt = pytest.importorskip("scipy.optimize")
    A = P[:, 48:68].reshape(6, -1).T
    y = truth[0, 48:68].ravel()
    r = scipy_opt.minimize(
        lambda a: ((A @ a - y) ** 2).sum(),
        np.full(6, 1 / 6),
        method="SLSQP",
        bounds=[(0, 1)] * 6,
        constraints={"type": "eq", "fun": lambda a: a.sum() - 1},
        options={"ftol": 1e-14, "maxiter": 500},
    )
    assert best[0] <= r.fun + 1e-8


def test_procedural_alpha_is_one_hot_then_smoothed():
    cls = np.array([0, 0, 1, 1, 1, 2, 0])
    a0 = E.procedural_alpha(cls, 3, 0)
    np.testing.assert_array_equal(a0.argmax(1), cls)
    a1 = E.procedural_alpha(cls, 3, 1.0)
    np.testing.assert_allclose(a1.sum(1), 1)
    assert 0 < a1[1, 1] < 1 and a1[3].argmax() == 1  # the neighbour's viseme leaks in


def test_evaluate_on_a_synthetic_store(tmp_path):
    torch = pytest.importorskip("torch")  # noqa: F841
    from avalips.training import train as T

    store = make_store(n_utt=20)
    cfg = train_config(epochs=25, early_stop=T.TrainConfig().early_stop)
    best = T.train(
        "synthetic",
        tmp_path / "run",
        config=cfg,
        avatar=FakeAvatar(),
        viseme_set=FakeMap(),
        progress=False,
        store=store,
    )
    res = E.evaluate(tmp_path / "run", "synthetic", avatar=FakeAvatar(), store=store, perturb=False)
    assert isinstance(res, E.EvalResult)
    names = [m.name for m in res.methods]
    assert names[0] == "still face" and names[-1].startswith("viseme floor")
    err = {m.name: m.overall() for m in res.methods}
    model = res.model
    assert model.kind == "model" and model is res.methods[4]  # after the four baselines
    # the synthetic targets are exact viseme shapes: the floor reaches 0, the model beats still
    assert res.floor.overall() < 1e-3
    assert model.overall() < err["still face"]
    assert len(res.ids) == 4 and best.exists()
    md = E.table(res)
    assert "| still face |" in md and "gap closed" in md


def test_cli_report_that_is_a_file_fails_before_evaluating(tmp_path, capsys):
    from avalips.cli import main

    (tmp_path / "report.md").write_text("a file")
    argv = [
        "eval",
        "tiny-random",
        str(tmp_path / "no-store"),
        "--report",
        str(tmp_path / "report.md"),
    ]
    assert main(argv) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "report.md: is a file" in err[0], err


def test_report_states_the_regularisation_result_plainly():
    from avalips.training.evaluate import MethodResult, _regularisation_lines

    nan = np.nan
    frames_with = {"u1": np.array([1.0, 3.0]), "u2": np.array([2.0, nan])}  # 2.0 overall
    frames_without = {"u1": np.array([2.0, 2.0]), "u2": np.array([1.0, nan])}  # 5/3 overall
    methods = [
        MethodResult("model m (with phoneme regularisation)", frames_with, {}, kind="model"),
        MethodResult("model n (without phoneme regularisation)", frames_without, {}, kind="model"),
    ]
    (line, _) = _regularisation_lines(methods, ["u1", "u2"])
    # per utterance: u1 2.0 vs 2.0 (not lower), u2 2.0 vs 1.0 -> lower on 0 of 2
    assert "does not beat" in line and "2.000 against 1.667" in line
    assert "-0.333 points" in line and "lower on 0 of 2" in line
    assert _regularisation_lines(methods[:1], []) == []
