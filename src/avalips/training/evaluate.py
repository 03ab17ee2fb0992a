"""Evaluation (DESIGN step 10): lip error, baselines, latency and the report.

The lip error of a prediction ``l̂ = g(α)`` against the aligned, speaker-normalised video
landmarks ``l`` of step 6 is the mean over valid frames of the mean Euclidean distance over
the 20 mouth landmarks (0-based 48…67), divided by the frame's inter-ocular distance
``‖l_36 − l_45‖``, in percent. The seed's literal form, the norm of the stacked mouth
differences over the same distance, is reported beside it.

Baselines, evaluated the same way: the still face (``Pr(B_0)``), the mean training shape,
loudness alone (frame RMS through an affine map to the mouth points fitted on the training
split), the procedural text-driven baseline (the forced alignment's phones → viseme classes,
smoothed over time for coarticulation) and the viseme floor (per frame the best convex mix of
the avatar's viseme shapes, fitted to the truth: the lower reference).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from avalips.avatar import as_avatar
from avalips.core.audio import features, load_audio
from avalips.core.errors import AvalipsError, atomic_output, require, write_atomic, write_error
from avalips.core.face68 import MOUTH, g, lip_error_frames, seed_lip_error_frames
from avalips.core.phonemes import VisemeMap
from avalips.core.streamnorm import network_inputs
from avalips.core.timebase import HOP, WINDOW
from avalips.network.checkpoint import load_checkpoint, model_folder
from avalips.network.engine import Engine
from avalips.runtime.render import AUDIO_RATE, Renderer, write_video
from avalips.training import augment
from avalips.training.dataset import open_store, record_source
from avalips.training.targets import make_targets
from avalips.training.train import projection_for, read_log, split_ids

# ---------------------------------------------------------------- the metric


def project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection of each row of ``v [F, C]`` onto the probability simplex."""
    v = np.asarray(v, np.float64)
    u = -np.sort(-v, axis=1)
    css = np.cumsum(u, axis=1) - 1.0
    k = np.arange(1, v.shape[1] + 1)
    rho = (u - css / k > 0).sum(axis=1)
    theta = css[np.arange(len(v)), rho - 1] / rho
    return np.maximum(v - theta[:, None], 0.0)


def simplex_lsq(A: np.ndarray, Y: np.ndarray, iters: int = 3000, tol: float = 1e-12) -> np.ndarray:
    """``argmin_α ‖A α − y‖²`` over the simplex, for every row ``y`` of ``Y [F, M]``.

    ``A [M, C]``. Accelerated projected gradient (FISTA) with the exact Lipschitz step,
    vectorised over frames; it stops when no row moves by more than ``tol``.
    """
    A = np.asarray(A, np.float64)
    Y = np.asarray(Y, np.float64)
    AtA, AtY = A.T @ A, Y @ A
    L = float(np.linalg.eigvalsh(AtA).max())
    x = np.full((len(Y), A.shape[1]), 1.0 / A.shape[1])
    z, t = x.copy(), 1.0
    for _ in range(iters):
        x_new = project_simplex(z - (z @ AtA - AtY) / L)
        t_new = (1 + np.sqrt(1 + 4 * t * t)) / 2
        z = x_new + ((t - 1) / t_new) * (x_new - x)
        moved = np.abs(x_new - x).max()
        x, t = x_new, t_new
        if moved < tol:
            break
    return x


def viseme_floor(truth: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Per frame the convex mix ``α [F, C]`` whose mouth points best match ``truth [F, 68, 2]``."""
    A = P[:, MOUTH].reshape(len(P), -1).T  # [40, C]: g(α) on the mouth = A α when Σα = 1
    return simplex_lsq(A, np.nan_to_num(truth[:, MOUTH].reshape(len(truth), -1)))


def procedural_alpha(classes: np.ndarray, n_classes: int, sigma_frames: float) -> np.ndarray:
    """Text-driven baseline: one-hot viseme classes ``[T]`` smoothed by a Gaussian of
    ``sigma_frames`` (coarticulation: neighbouring visemes blend), rows on the simplex."""
    onehot = np.eye(n_classes)[np.asarray(classes)]
    if sigma_frames <= 0:
        return onehot
    r = int(np.ceil(3 * sigma_frames))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / sigma_frames) ** 2)
    padded = np.pad(onehot, ((r, r), (0, 0)), mode="edge")
    out = np.stack([np.convolve(padded[:, c], k, mode="valid") for c in range(n_classes)], axis=1)
    return out / out.sum(axis=1, keepdims=True)


# ---------------------------------------------------------------- data for evaluation


@dataclass
class EvalItem:
    id: str
    speaker: str
    features: np.ndarray  # [T, 65] raw
    truth: np.ndarray  # [T, 68, 2] targets of step 6
    valid: np.ndarray  # [T]
    classes: np.ndarray  # [T]
    rms: np.ndarray  # [T]
    source: str | None
    video: str | None = None
    landmarks_px: np.ndarray | None = None
    extra: dict = field(default_factory=dict)


def loudness(features: np.ndarray) -> np.ndarray:
    """Frame RMS from a feature vector's log energy (feature 0: log Σ power of the window)."""
    return np.sqrt(np.exp(np.asarray(features[:, 0], np.float64)) / WINDOW)


def _items(store, ckpt_or_training: dict, vmap, P, normalisation, align, limit=0):

    records = list(store.records)
    if limit:
        records = records[:limit]

    targets, norms = make_targets(records, P[0], normalisation=normalisation, subset=align)
    items = {}
    for r in records:
        t = targets[r.id]
        valid = np.asarray(r.valid, bool) & np.isfinite(t).all(axis=(1, 2))
        feats = np.asarray(r.features, np.float32)
        items[r.id] = EvalItem(
            id=r.id,
            speaker=r.speaker,
            features=feats,
            truth=t.astype(np.float64),
            valid=valid,
            classes=vmap.phone_ids_to_classes(np.asarray(r.phones)).astype(np.int64),
            rms=loudness(feats),
            source=record_source(r),
            video=record_source(r, "video"),
            landmarks_px=np.asarray(r.landmarks),
        )
    return items, norms


class LoudnessBaseline:
    """Mouth points as an affine function of frame RMS, fitted by least squares."""

    def fit(self, items: list[EvalItem], P0: np.ndarray) -> LoudnessBaseline:
        x = np.concatenate([it.rms[it.valid] for it in items])
        y = np.concatenate([it.truth[it.valid].reshape(-1, 136) for it in items])
        X = np.stack([x, np.ones_like(x)], axis=1)
        self.coef, *_ = np.linalg.lstsq(X, y, rcond=None)
        self.P0 = P0
        return self

    def predict(self, rms: np.ndarray) -> np.ndarray:
        X = np.stack([rms, np.ones_like(rms)], axis=1)
        return (X @ self.coef).reshape(-1, 68, 2)


def model_alpha(net, ckpt, features: np.ndarray):
    """``(alpha [T, C], phone class argmax [T] or None)`` of a torch model on raw features."""
    import torch

    x = network_inputs(ckpt, features)  # the training stats, then the stream norm if any
    with torch.no_grad():
        alpha, logp = net(torch.from_numpy(x[None].astype(np.float32)))
    cls = None if logp is None else logp[0].argmax(-1).numpy()
    return alpha[0].numpy().astype(np.float64), cls


def load_net(ckpt):
    from avalips.network.model import AvalipsNet

    net = AvalipsNet.from_checkpoint(ckpt)
    net.eval()
    return net


def resolve_model(path) -> tuple[object, Path | None]:
    """A checkpoint name/folder or a run folder → (Checkpoint, folder holding its log or None)."""
    folder = model_folder(str(path))
    if folder is not None:  # a packaged model's name
        return load_checkpoint(str(path)), folder
    p = Path(path)
    if (p / "best" / "config.json").exists():
        return load_checkpoint(p / "best"), p
    ckpt = load_checkpoint(path)
    return ckpt, (p if p.is_dir() else None)


def _log_of(folder: Path | None):
    if folder is None:
        return None
    for name in ("log.csv", "training_log.csv"):
        if (folder / name).exists():
            return read_log(folder / name)
    return None


# ---------------------------------------------------------------- evaluation


@dataclass
class MethodResult:
    name: str
    frames: dict  # id -> per-frame lip error [T] (NaN where invalid)
    seed_frames: dict
    class_acc: float | None = None
    kind: str = "baseline"

    def overall(self, ids=None) -> float:
        ids = ids if ids is not None else list(self.frames)
        e = np.concatenate([self.frames[i] for i in ids])
        return float(np.nanmean(e))

    def seed_overall(self, ids=None) -> float:
        ids = ids if ids is not None else list(self.seed_frames)
        return float(np.nanmean(np.concatenate([self.seed_frames[i] for i in ids])))

    def per_utterance(self) -> dict:
        return {i: float(np.nanmean(e)) for i, e in self.frames.items()}


def _score(name, preds: dict, items: dict, ids, kind="baseline", class_acc=None) -> MethodResult:
    frames, seed = {}, {}
    for i in ids:
        it = items[i]
        e = lip_error_frames(preds[i], it.truth)
        s = seed_lip_error_frames(preds[i], it.truth)
        e[~it.valid], s[~it.valid] = np.nan, np.nan
        frames[i], seed[i] = e, s
    return MethodResult(name, frames, seed, class_acc, kind)


@dataclass
class EvalResult:
    """What :func:`evaluate` measured on one split, and what it measured it with."""

    methods: list[MethodResult]  # baselines, models and the floor, in the table's order
    items: dict[str, EvalItem]  # every record of the store, by id
    ids: list[str]  # the evaluated split's utterances
    split: str  # "test", "val" or "train"
    P: np.ndarray  # [C, 68, 2] the avatar's viseme projection
    still: MethodResult  # the still face (the table's upper reference)
    floor: MethodResult  # the viseme floor (the lower reference)
    latency: dict  # latency(): lookahead_ms, compute_ms, total_ms
    ckpt: object  # the evaluated Checkpoint
    logs: dict  # model label -> its training log rows (None without a log)
    perturbed: dict  # perturbation label -> the model's lip error (% IOD); empty if skipped
    norms: dict  # speaker -> the step-6 normalisation of its targets
    avatar: object
    vmap: VisemeMap
    prepared: str
    train_ids: list[str]  # the model's training utterances (the baselines' fit)
    store: object

    @property
    def model(self) -> MethodResult:
        """The evaluated model's result (the first model row; ``compare`` models follow)."""
        return next(m for m in self.methods if m.kind == "model")


def evaluate(
    model="default",
    prepared=None,
    *,
    avatar="default",
    split="test",
    compare: list | None = None,
    store=None,
    perturb: bool = True,
    limit: int = 0,
) -> EvalResult:
    """Evaluate ``model`` (and ``compare`` models) with every baseline on a split."""
    ckpt, folder = resolve_model(model)
    vmap = _vmap(ckpt)
    av = as_avatar(avatar)
    tr = ckpt.training or {}
    P = np.asarray(projection_for(av, vmap, tr.get("viseme_shapes")), np.float64)
    if prepared is None:
        prepared = tr.get("prepared")
        if not prepared:
            raise AvalipsError("no prepared store given and the model does not name one")
    store = store or open_store(prepared)
    items, norms = _items(
        store, tr, vmap, P, tr.get("normalisation", "rest"), tr.get("align", "rigid"), limit
    )
    if "test_ids" in tr:
        test_ids = [i for i in tr["test_ids"] if i in items]
        val_ids = [i for i in tr.get("val_ids", []) if i in items]
        train_ids = [i for i in items if i not in set(test_ids) | set(val_ids)]
    else:
        seed = int(tr.get("split_seed", 0))
        s = split_ids([(it.id, it.speaker) for it in items.values()], seed)
        train_ids, val_ids, test_ids = s["train"], s["val"], s["test"]
    ids = {"test": test_ids, "val": val_ids, "train": train_ids}.get(split)
    if ids is None:
        raise AvalipsError(f"--split must be test, val or train, not '{split}'")
    if not ids:
        raise AvalipsError(f"{prepared}: the {split} split of this model is empty in this store")
    train_items = [items[i] for i in train_ids]
    if not train_items:
        raise AvalipsError(f"{prepared}: no training utterances to fit the baselines on")

    C = vmap.n_classes
    methods = []
    still = _score(
        "still face", {i: np.broadcast_to(P[0], items[i].truth.shape) for i in ids}, items, ids
    )
    methods.append(still)
    mean_shape = np.nanmean(np.concatenate([it.truth[it.valid] for it in train_items]), axis=0)
    methods.append(
        _score(
            "mean training shape",
            {i: np.broadcast_to(mean_shape, items[i].truth.shape) for i in ids},
            items,
            ids,
        )
    )
    lb = LoudnessBaseline().fit(train_items, P[0])
    methods.append(
        _score(
            "loudness alone (RMS → affine)", {i: lb.predict(items[i].rms) for i in ids}, items, ids
        )
    )
    sigma = _best_sigma(train_items[:200], P, C)
    methods.append(
        _score(
            f"procedural text-driven (aligned phones, σ = {sigma * 40:.0f} ms)",
            {i: g(procedural_alpha(items[i].classes, C, sigma), P) for i in ids},
            items,
            ids,
        )
    )
    models = [(ckpt, folder, "model")]
    for c in compare or []:
        cc, cf = resolve_model(c)
        models.append((cc, cf, "compare"))
    logs = {}
    nets = []
    for mk, mf, _kind in models:
        net = load_net(mk)
        nets.append(net)
        preds, correct, total = {}, 0, 0
        for i in ids:
            a, cls = model_alpha(net, mk, items[i].features)
            preds[i] = g(a, P)
            if cls is not None:
                correct += int((cls == items[i].classes).sum())
                total += len(cls)
        label = _model_label(mk)
        res = _score(
            label, preds, items, ids, kind="model", class_acc=(correct / total if total else None)
        )
        methods.append(res)
        logs[label] = _log_of(mf)
    floor = _score(
        "viseme floor (best convex mix per frame)",
        {i: g(viseme_floor(items[i].truth, P), P) for i in ids},
        items,
        ids,
        kind="reference",
    )
    methods.append(floor)
    perturbed = perturbed_errors(nets[0], ckpt, items, ids, P) if perturb else {}
    lat = latency(nets[0], ckpt)
    return EvalResult(methods, items, ids, split, P, still, floor, lat, ckpt, logs,
                      perturbed, norms, av, vmap, str(prepared), train_ids, store)  # fmt: skip


def _regularisation_lines(methods: list[MethodResult], ids: list[str]) -> list[str]:
    """A plain sentence on the phoneme head's effect, when both models were evaluated."""
    models = [m for m in methods if m.kind == "model"]
    with_ = [m for m in models if "(with phoneme" in m.name]
    without = [m for m in models if "without phoneme" in m.name]
    if not (with_ and without):
        return []
    a, b = with_[0], without[0]
    ea, eb = a.overall(ids), b.overall(ids)
    ua, ub = a.per_utterance(), b.per_utterance()
    better = sum(ua[i] < ub[i] for i in ids if i in ua and i in ub)
    verdict = "beats" if ea < eb else "does not beat"
    return [
        f"Phoneme regularisation: the model with it {verdict} the one without on lip error, "
        f"{ea:.3f} against {eb:.3f} % IOD ({eb - ea:+.3f} points; lower on {better} of "
        f"{len(ids)} utterances).",
        "",
    ]


def _vmap(ckpt):
    vm = ckpt.viseme_map
    return vm if isinstance(vm, VisemeMap) else VisemeMap.from_dict(vm)


def _model_label(ckpt) -> str:
    head = ckpt.config.phoneme_head
    name = getattr(ckpt, "name", "") or "model"
    kind = "with phoneme regularisation" if head else "without phoneme regularisation"
    return f"model {name} ({kind})"


def _best_sigma(items, P, C) -> float:
    """The coarticulation width (frames) that suits the training split best."""
    best, best_s = np.inf, 0.0
    for s in (0.0, 0.5, 1.0, 1.5, 2.0, 3.0):
        e = [
            lip_error_frames(g(procedural_alpha(it.classes, C, s), P), it.truth)[it.valid]
            for it in items
        ]
        m = float(np.mean(np.concatenate(e)))
        if m < best:
            best, best_s = m, s
    return best_s


def latency(net, ckpt, frames: int = 200) -> dict:
    """The model's lookahead + measured compute per frame: the median over ``frames`` steps of
    the engine that inference runs (the numpy engine, batch 1), so a busy machine's stalls do
    not masquerade as compute. ``net`` is unused (kept for callers)."""
    engine = Engine(ckpt)
    x = np.zeros((1, ckpt.config.n_features), np.float32)
    state = engine.init_state(1)
    for _ in range(10):
        _, state = engine.step(x, state)
    times = []
    for _ in range(frames):
        t0 = time.perf_counter()
        _, state = engine.step(x, state)
        times.append(time.perf_counter() - t0)
    per = float(np.median(times))
    lookahead = ckpt.config.lookahead_ms  # 130 ms, less 40 ms per frame of delay_frames
    return {
        "lookahead_ms": lookahead,
        "compute_ms": 1000 * per,
        "total_ms": lookahead + 1000 * per,
    }


# the playbacks of eval's report (augment.PLAYBACKS has the settings), in its order
PERTURBATIONS = {
    k: augment.PLAYBACKS[k]
    for k in ("pitch +4 semitones", "pitch −4 semitones", "formants ×1.15", "formants ×0.87",
              "noise 10 dB SNR")
}  # fmt: skip


def perturbed_errors(net, ckpt, items, ids, P, perturbations=None) -> dict:
    """Lip error of the model on the split played back perturbed (audio read from the source);
    ``perturbations`` ``{label: (augment.perturb kind, amount)}``, default PERTURBATIONS."""
    out = {}
    audio = {}
    for i in ids:
        src = items[i].source
        if not src:
            return {}
        try:
            audio[i] = load_audio(src)
        except AvalipsError:
            return {}
    rng = np.random.default_rng(0)
    for label, (kind, amount) in (perturbations or PERTURBATIONS).items():
        errs = []
        for i in ids:
            it = items[i]
            x = augment.perturb(audio[i], kind, amount, rng)
            f = features(x)[: len(it.features)]
            if len(f) < len(it.features):
                f = np.pad(f, ((0, len(it.features) - len(f)), (0, 0)), mode="edge")
            a, _ = model_alpha(net, ckpt, f)
            e = lip_error_frames(g(a, P), it.truth)
            errs.append(e[it.valid])
        out[label] = float(np.mean(np.concatenate(errs)))
    return out


# ---------------------------------------------------------------- table


def table(result: EvalResult) -> str:
    """The markdown table of every method on the split."""
    still, floor = result.still.overall(), result.floor.overall()
    ids = result.ids
    speakers = sorted({result.items[i].speaker for i in ids})
    head = "| method | lip error (% IOD) | seed's form (% IOD) | gap closed | class accuracy |"
    if len(speakers) > 1:
        head += "".join(f" {s} |" for s in speakers)
    lines = [head, "|" + "---|" * (head.count("|") - 1)]
    for m in result.methods:
        e = m.overall()
        gap = (still - e) / (still - floor) if still != floor else float("nan")
        acc = "" if m.class_acc is None else f"{100 * m.class_acc:.1f} %"
        row = f"| {m.name} | {e:.3f} | {m.seed_overall():.3f} | {100 * gap:.1f} % | {acc} |"
        if len(speakers) > 1:
            for s in speakers:
                sid = [i for i in ids if result.items[i].speaker == s]
                row += f" {m.overall(sid):.3f} |"
        lines.append(row)
    return "\n".join(lines)


def cli_eval(args) -> int:
    compare = list(getattr(args, "compare", None) or [])
    if args.report and Path(args.report).exists() and not Path(args.report).is_dir():
        raise AvalipsError(f"--report {args.report}: is a file, expected a folder")
    result = evaluate(
        args.model,
        args.prepared,
        avatar=args.avatar,
        split=args.split,
        compare=compare or _bundled_compare(args.model),
        perturb=not getattr(args, "no_perturb", False),
    )
    print(f"{result.split} split: {len(result.ids)} utterances")
    print(table(result))
    lat = result.latency
    print(
        f"latency: {lat['lookahead_ms']} ms lookahead + {lat['compute_ms']:.2f} ms compute"
        " per frame"
        f" = {lat['total_ms']:.1f} ms"
    )
    for k, v in result.perturbed.items():
        print(f"model on {k}: {v:.3f} % IOD")
    if args.report:
        try:
            path = write_report(result, args.report, video=not getattr(args, "no_video", False))
        except OSError as exc:
            raise write_error(args.report, exc) from None
        print(f"report: {path}")
    return 0


# ---------------------------------------------------------------- the report


def write_report(result: EvalResult, folder, *, video: bool = True, n_video: int = 3) -> Path:
    """``folder/report.md`` (the table, latency, perturbed playback), ``fig5_1_training.png``
    (landmark loss per epoch, train and validation, per model), ``per_utterance.png`` and
    ``side_by_side.mp4`` (real frame with its landmarks | the avatar from the prediction)."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figs = []
    if _plot_curves(result, folder / "fig5_1_training.png"):
        figs.append(("Training curves (the seed's figure 5.1)", "fig5_1_training.png"))
    _plot_per_utterance(result, folder / "per_utterance.png")
    figs.append(("Lip error per test utterance", "per_utterance.png"))
    vid = None
    if video:
        try:
            vid = side_by_side_video(result, folder / "side_by_side.mp4", n=n_video)
        except AvalipsError as exc:
            print(f"side-by-side video skipped: {exc}")
    ck = result.ckpt
    tr = ck.training or {}
    lat = result.latency
    lines = [
        f"# Evaluation: {ck.name} on the {result.split} split",
        "",
        f"Prepared store: `{result.prepared}`; {len(result.ids)} {result.split} "
        "utterances "
        f"({sum(int(result.items[i].valid.sum()) for i in result.ids)} valid frames); avatar "
        f"`{result.avatar.name}`; viseme set `{result.vmap.name}`; targets: alignment on "
        f"{tr.get('align', 'rigid')} landmarks, `{tr.get('normalisation', 'rest')}` normalisation.",
        "",
        "Lip error: mean over valid frames of the mean distance of the 20 mouth landmarks, in % of "
        "the inter-ocular distance (DESIGN step 10). Seed's form: the norm of the stacked mouth "
        "differences over the same distance. Gap closed: (still − method) / (still − floor).",
        "",
        table(result),
        "",
        f"Latency: {lat['lookahead_ms']} ms lookahead + {lat['compute_ms']:.2f} ms measured "
        "compute "
        f"per frame (streaming step, batch 1) = {lat['total_ms']:.1f} ms.",
        "",
        *_regularisation_lines(result.methods, result.ids),
    ]
    if result.perturbed:
        model = result.model
        lines += [
            "The model on the same utterances played back perturbed (features recomputed):",
            "",
            "| playback | lip error (% IOD) |",
            "|---|---|",
            f"| as recorded | {model.overall():.3f} |",
        ]
        lines += [f"| {k} | {v:.3f} |" for k, v in result.perturbed.items()]
        lines.append("")
    for title, f in figs:
        lines += [f"## {title}", "", f"![{title}]({f})", ""]
    if vid:
        lines += ["## Side by side", "", f"[{vid.name}]({vid.name}): " + _video_note(n_video), ""]
    if (folder / "experiments.md").exists():
        lines += [
            "Further measurements (normalisation, augmentation, another avatar): "
            "[experiments.md](experiments.md)",
            "",
        ]
    path = folder / "report.md"
    write_atomic(path, "\n".join(lines).encode())
    return path


def _video_note(n: int) -> str:
    return (
        f"{n} test utterances; left, the GRID frame with its dlib landmarks; right, the avatar "
        "rendered from the model's viseme weights."
    )


def save_figure(fig, path: Path, dpi: int) -> None:
    """A matplotlib figure as a PNG at ``path``, whole or not at all; then closed."""
    with atomic_output(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    pyplot().close(fig)


def pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _plot_curves(result: EvalResult, path: Path) -> bool:
    logs = {k: v for k, v in result.logs.items() if v}
    if not logs:
        return False
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    for (label, rows), color in zip(logs.items(), ("C0", "C1", "C2", "C3"), strict=False):
        ep = [r["epoch"] for r in rows]
        short = label.replace("model ", "")
        ax.plot(ep, [r["train_land"] for r in rows], color=color, ls="--", label=f"{short}: train")
        ax.plot(ep, [r["val_land"] for r in rows], color=color, label=f"{short}: validation")
    ax.set_xlabel("epoch")
    ax.set_ylabel("landmark loss L_land (avatar units)")
    ax.set_title("Landmark loss per epoch")
    ax.legend(fontsize=7)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)
    return True


def _plot_per_utterance(result: EvalResult, path: Path) -> None:
    plt = pyplot()
    methods = result.methods
    model = result.model
    per = model.per_utterance()
    order = sorted(per, key=per.get)
    fig, ax = plt.subplots(figsize=(8, 4))
    for m in methods:
        pu = m.per_utterance()
        style = "-" if m.kind != "baseline" else ":"
        ax.plot([pu[i] for i in order], style, label=m.name, lw=1.2)
    ax.set_xlabel(f"test utterance (sorted by the error of {model.name})")
    ax.set_ylabel("lip error (% IOD)")
    ax.legend(fontsize=6)
    fig.tight_layout()
    save_figure(fig, path, dpi=110)


def _draw_points(img: np.ndarray, pts: np.ndarray, color=(0, 255, 0)) -> None:
    h, w = img.shape[:2]
    for x, y in np.nan_to_num(pts, nan=-10):
        xi, yi = int(round(x)), int(round(y))
        if 1 <= xi < w - 1 and 1 <= yi < h - 1:
            img[yi - 1 : yi + 2, xi - 1 : xi + 2] = color


def side_by_side_video(result: EvalResult, path: Path, n: int = 3) -> Path:
    """A few test utterances: the video frame with its landmarks | the avatar from the model."""
    av = require_av()
    items, ids = result.items, result.ids
    ckpt = result.ckpt
    net = load_net(ckpt)
    vmap = result.vmap
    avatar = result.avatar
    names = avatar.viseme_shape_names(vmap)
    sil = avatar.silence_target
    chosen = ids[:: max(1, len(ids) // n)][:n]
    frames, audio = [], []

    with Renderer(avatar, size=288) as r:
        for uid in chosen:
            it = items[uid]
            video_path = it.video or it.source
            if not video_path:
                raise AvalipsError(f"utterance {uid}: the record names no source video")
            alpha, _ = model_alpha(net, ckpt, it.features)
            with av.open(str(video_path)) as c:
                imgs = [f.to_ndarray(format="rgb24").copy() for f in c.decode(video=0)]
            audio.append(
                load_audio(video_path, sample_rate=AUDIO_RATE)[: len(alpha) * AUDIO_RATE // 25]
            )
            for t in range(len(alpha)):
                left = imgs[min(t, len(imgs) - 1)]
                if it.landmarks_px is not None and it.valid[t]:
                    _draw_points(left, it.landmarks_px[t])
                weights = {nm: float(a) for nm, a in zip(names, alpha[t, 1:], strict=True)}
                if sil:
                    weights[sil] = float(alpha[t, 0])
                right = r.render(weights)
                h = min(left.shape[0], right.shape[0])
                frame = np.concatenate([left[:h], right[:h]], axis=1)
                if frame.shape[1] % 2:
                    frame = frame[:, :-1]
                frames.append(frame)
            pad = len(alpha) * AUDIO_RATE // 25 - len(audio[-1])
            if pad > 0:
                audio[-1] = np.pad(audio[-1], (0, pad))
    write_video(path, frames, audio=np.concatenate(audio), crf=30)
    return path


def require_av():
    return require("av", "render")


def _bundled_compare(model) -> list:
    """Ablation checkpoints shipped inside a model folder (``<model>/ablations/*``)."""
    folder = model_folder(str(model)) or Path(model)
    abl = folder / "ablations"
    if not abl.is_dir():
        return []
    return sorted(str(p) for p in abl.iterdir() if (p / "config.json").exists())


__all__ = [
    "project_simplex",
    "simplex_lsq",
    "viseme_floor",
    "procedural_alpha",
    "LoudnessBaseline",
    "evaluate",
    "EvalResult",
    "table",
    "cli_eval",
    "HOP",
    "json",
]
