"""The losses of DESIGN step 8 (torch), each a per-utterance mean averaged over the batch.

Shapes: ``alpha [B, T, C]`` (softmax), ``logp [B, T, C]`` (phoneme head log-softmax),
``target [B, T, 68, 2]`` aligned landmarks in avatar units (NaN where invalid is fine),
``valid [B, T]`` bool (a real frame with landmarks), ``classes [B, T]`` int viseme classes,
``mask [B, T]`` bool (a real, non-padding frame), ``P [C, 68, 2]`` the fixed projections
``Pr(B_j)`` of the avatar's viseme shapes (``avatar.projection``).
"""

from __future__ import annotations

from avalips.core.errors import require

torch = require("torch", "train")
nn = torch.nn


def g(alpha: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
    """``g(α) = P_0 + Σ_{j≥1} α_j (P_j − P_0)``: alpha [..., C], P [C, 68, 2] → [..., 68, 2]."""
    P = torch.as_tensor(P, dtype=alpha.dtype, device=alpha.device)
    return P[0] + torch.einsum("...j,jpd->...pd", alpha[..., 1:], P[1:] - P[0])


class ProjectionLayer(nn.Module):
    """The fixed linear layer ``g`` (DESIGN step 5) with P [C, 68, 2] as a buffer, not trained."""

    def __init__(self, P) -> None:
        super().__init__()
        self.register_buffer("P", torch.as_tensor(P, dtype=torch.float32).clone())

    def forward(self, alpha: torch.Tensor) -> torch.Tensor:
        return g(alpha, self.P)


def _utterance_mean(per_frame: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """Mean over kept frames per utterance, then over utterances that keep any frame.

    per_frame [B, T], keep [B, T] bool → scalar (0, still in the graph, when none is kept).
    """
    keep_f = keep.to(per_frame.dtype)
    counts = keep_f.sum(dim=1)
    sums = torch.where(keep, per_frame, torch.zeros_like(per_frame)).sum(dim=1)
    has = counts > 0
    if not bool(has.any()):
        return per_frame.sum() * 0.0
    return (sums[has] / counts[has]).mean()


def land_loss(
    alpha: torch.Tensor, target: torch.Tensor, valid: torch.Tensor, P, iod: float = 1.0
) -> torch.Tensor:
    """``L_land = (1/|V|) Σ_{t∈V} ‖g(α^t) − l^t‖₂ / IOD`` over the 136 flattened values.

    ``iod`` is the avatar's inter-ocular distance ``‖Pr(B_0)_36 − Pr(B_0)_45‖`` (DESIGN step 8:
    the loss in IOD units means the same on every avatar); 1 leaves avatar units. ``valid`` must
    be False on padding; an utterance with no valid frame contributes nothing.
    """
    pred = g(alpha, P)
    # Invalid targets may be NaN: replace them before the difference so that no NaN reaches
    # the gradient (those frames are masked out of the mean anyway).
    tgt = torch.where(valid[..., None, None], target.to(pred.dtype), pred.detach())
    # vector_norm's gradient at 0 is 0 (a plain sqrt's would be infinite).
    dist = torch.linalg.vector_norm((pred - tgt).flatten(start_dim=-2), dim=-1)
    return _utterance_mean(dist, valid) / iod


def phone_loss(logp: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``L_ph = −(1/T) Σ_t log p^t_{y_t}`` over each utterance's real frames."""
    y = torch.where(mask, classes, torch.zeros_like(classes)).long()
    nll = -logp.gather(-1, y[..., None])[..., 0]
    return _utterance_mean(nll, mask)


def reg_loss(alpha: torch.Tensor, logp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``L_reg = (1/T) Σ_t Σ_k α^t_k (1 − p^t_k)`` over each utterance's real frames."""
    return _utterance_mean(_reg_frames(alpha, logp), mask)


def _reg_frames(alpha, logp):
    return (alpha * (1.0 - logp.exp())).sum(dim=-1)


def reg_shape_loss(alpha: torch.Tensor, logp: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """``L_reg`` that says which visemes, not how far the mouth opens.

    ``Σ_t [p_0 (1 − α_0) + (1 − p_0) Σ_{k≥1} ᾱ_k (1 − p̄_k)] / T`` with ``ᾱ_k = α_k / Σ_{j≥1} α_j``
    and ``p̄_k = p_k / (1 − p_0)``: in silence it closes the mouth, in speech it places the
    mouth's non-silent mass on the visemes the phoneme head expects while leaving the amount
    ``1 − α_0`` (the opening) to ``L_land``. DESIGN's ``Σ_k α_k (1 − p_k)`` instead drives
    ``α`` towards a one-hot viseme at full weight wherever a phone is spoken; on frames without
    landmarks (the audio-only corpora) nothing holds it back, and the avatar's full-weight
    visemes are caricatures, far wider than real speech opens.
    """
    return _utterance_mean(_shape_frames(alpha, logp), mask)


def _shape_frames(alpha, logp):
    return _shape_frames_p(alpha, logp.exp())


def _shape_frames_p(alpha, p):
    eps = torch.finfo(alpha.dtype).eps
    a_rest = alpha[..., 1:] / (alpha[..., 1:].sum(dim=-1, keepdim=True) + eps)
    p_rest = p[..., 1:] / (p[..., 1:].sum(dim=-1, keepdim=True) + eps)
    speech = (a_rest * (1.0 - p_rest)).sum(dim=-1)
    return p[..., 0] * (1.0 - alpha[..., 0]) + (1.0 - p[..., 0]) * speech


def reg_mixed_loss(alpha, logp, mask, valid, full_share: float = 0.0, audio_scale: float = 1.0):
    """DESIGN's ``L_reg`` on frames with landmarks (``valid``), where ``L_land`` holds the
    opening to the truth; elsewhere (audio-only corpora) ``full_share`` of DESIGN's form plus
    ``1 − full_share`` of the amplitude-free one (0: amplitude-free alone), times
    ``audio_scale``."""
    full = _reg_frames(alpha, logp)
    elsewhere = full_share * full + (1.0 - full_share) * _shape_frames(alpha, logp)
    return _utterance_mean(torch.where(valid, full, audio_scale * elsewhere), mask)


def reg_prior_loss(
    alpha, logp, mask, valid, classes, opening, labels: bool | str = False,
    audio_scale: float = 1.0, video_xent: float = 0.0, video_margin: float = 0.0,
    audio_margin: float = 0.0, audio_margin_sil: bool = False, audio_sil_share: float = 1.0,
    video_margin_sil: bool = False, video_sil_share: float = 1.0,
    class_weight: torch.Tensor | None = None,
):  # fmt: skip
    """DESIGN's ``L_reg`` on frames with landmarks; on the others the amplitude-free form plus
    ``|Σ_{k≥1} α_k − o_y|``: the opening (the non-silent mass) that the frame's aligned viseme
    ``y`` gets where the landmarks set it, ``opening [C]`` (:class:`OpeningPrior`; NaN for a
    class not seen yet: no term). So a voice without video opens the mouth for each phone as far
    as the network itself opens it on the speaker with video: neither DESIGN's full-weight
    caricature nor the rest shape, which the amplitude-free form alone drifts to.

    ``labels``: the amplitude-free form on those frames takes the aligned class (one-hot)
    instead of the phoneme head's ``p``, so the weights themselves learn the visemes of every
    voice with a transcript (the head's uncertain ``p̄`` on an unheard voice left ``PP``, ``FF``,
    ``kk`` and ``O`` never the largest weight).

    ``labels="xent"``: the aligned class's cross-entropy in place of the amplitude-free
    form's speech term (:func:`label_xent_loss`).

    ``audio_scale`` multiplies the term on the frames without landmarks, where no ``L_land``
    competes with it; ``video_xent`` adds that weight of :func:`label_xent_loss` to DESIGN's
    form on the frames with landmarks, or of :func:`label_margin_loss` with ``video_margin``
    > 0; ``audio_margin`` > 0 puts that hinge in place of the cross-entropy on the others
    (with ``α_0`` among its rivals if ``audio_margin_sil``, at ``audio_sil_share`` of the
    margin); ``video_margin_sil`` and ``video_sil_share`` do the same for ``video_margin``'s.

    ``class_weight [C]``: each frame's label term (the cross-entropy or hinge) on the frames
    without landmarks times its aligned class's weight (:func:`class_balance_weights`); the
    opening's term is left as it is."""
    rest = alpha[..., 1:].sum(dim=-1)
    want = opening.to(alpha.dtype)[classes.long().clamp(0, len(opening) - 1)]
    known = torch.isfinite(want)
    gap = torch.where(known, (rest - torch.nan_to_num(want)).abs(), torch.zeros_like(rest))
    if labels == "xent" and audio_margin > 0:
        shape = _label_margin_frames(
            alpha, classes, audio_margin, audio_margin_sil, audio_sil_share
        )
    elif labels == "xent":
        shape = _label_xent_frames(alpha, classes)
    elif labels:
        y = classes.long().clamp(0, alpha.shape[-1] - 1)
        shape = _shape_frames_p(alpha, nn.functional.one_hot(y, alpha.shape[-1]).to(alpha.dtype))
    else:
        shape = _shape_frames(alpha, logp)
    if class_weight is not None:
        y = classes.long().clamp(0, len(class_weight) - 1)
        shape = shape * class_weight.to(alpha.dtype)[y]
    elsewhere = audio_scale * (shape + gap)
    on_video = _reg_frames(alpha, logp)
    if video_xent and video_margin > 0:
        hinge = _label_margin_frames(
            alpha, classes, video_margin, video_margin_sil, video_sil_share
        )
        on_video = on_video + video_xent * hinge
    elif video_xent:
        on_video = on_video + video_xent * _label_xent_frames(alpha, classes)
    return _utterance_mean(torch.where(valid, on_video, elsewhere), mask)


def label_xent_loss(alpha: torch.Tensor, classes: torch.Tensor, mask: torch.Tensor):
    """The aligned viseme as a cross-entropy on the shares of the non-silent weights:
    ``Σ_t [1 − α_0]`` on frames aligned to silence and ``− log ᾱ_y`` on the others, with
    ``ᾱ_k = α_k / Σ_{j≥1} α_j`` (the mouth's opening is left to ``L_land`` and the prior).

    The amplitude-free form's speech term ``Σ_k ᾱ_k (1 − p̄_k)`` is ``1 − ᾱ_y`` for a one-hot
    label, and ``ᾱ`` is the softmax of the α head's non-silent logits, so its gradient there is
    ``ᾱ_y (1 − ᾱ_y)``: nothing for a viseme the landmarks of one speaker taught the head to
    give a small share. The cross-entropy's is ``1 − ᾱ_y``. (With the linear term, ``PP``,
    ``FF``, ``TH``, ``kk`` and ``O`` were never the largest weight on unheard voices, at any
    weight of the term.)"""
    return _utterance_mean(_label_xent_frames(alpha, classes), mask)


def _label_xent_frames(alpha, classes):
    tiny = torch.finfo(alpha.dtype).tiny
    y = classes.long().clamp(0, alpha.shape[-1] - 1)
    log_rest = torch.log(alpha[..., 1:].clamp_min(tiny))
    log_share = log_rest - torch.logsumexp(log_rest, dim=-1, keepdim=True)
    xent = -log_share.gather(-1, (y - 1).clamp_min(0)[..., None])[..., 0]
    return torch.where(y == 0, 1.0 - alpha[..., 0], xent)


def label_margin_loss(
    alpha, classes, mask, margin: float, with_sil: bool = False, sil_share: float = 1.0
):
    """The aligned viseme as a hinge on the shares of the non-silent weights: on speech frames
    ``max(0, margin − (log ᾱ_y − max_{k≠y} log ᾱ_k))`` (Crammer and Singer's multi-class
    hinge, ``ᾱ`` as :func:`label_xent_loss`'s), ``1 − α_0`` on frames aligned to silence.

    It is zero once the aligned viseme's share leads every other's by the factor
    ``exp(margin)``: it asks for the largest non-silent weight, which is what viseme agreement
    and recall count, and leaves the blend under it to ``L_land``. The cross-entropy keeps
    pulling towards a one-hot share, against the landmarks' mix, on every frame.

    ``with_sil``: ``α_0`` is a rival too on speech frames, so the aligned viseme must lead all
    the weights (the 'largest' of ``avalips eval --voices``), not only the non-silent ones;
    ``sil_share`` of the margin against it (0: only larger than ``α_0``), so the mouth need not
    open as far as the visemes' margin would make it."""
    frames = _label_margin_frames(alpha, classes, margin, with_sil, sil_share)
    return _utterance_mean(frames, mask)


def _label_margin_frames(alpha, classes, margin, with_sil: bool = False, sil_share=1.0):
    tiny = torch.finfo(alpha.dtype).tiny
    y = classes.long().clamp(0, alpha.shape[-1] - 1)
    skip = 0 if with_sil else 1  # log-share differences are log-weight differences
    log_w = torch.log(alpha[..., skip:].clamp_min(tiny))
    if with_sil and sil_share != 1.0:
        # α_0 a rival at sil_share × margin: its log lowered by the rest of the margin
        log_w = torch.cat([log_w[..., :1] - margin * (1.0 - sil_share), log_w[..., 1:]], dim=-1)
    at = (y - skip).clamp_min(0)[..., None]
    own = log_w.gather(-1, at)[..., 0]
    rival = log_w.scatter(-1, at, float("-inf")).amax(dim=-1)
    hinge = torch.relu(margin - (own - rival))
    return torch.where(y == 0, 1.0 - alpha[..., 0], hinge)


def class_balance_weights(counts, power: float):
    """Per-class weights ``w_c ∝ n_c^(−power)`` from the frame counts ``n_c`` of the viseme
    classes ``[C]``, the classes 1.. scaled so that their frame-weighted mean is 1 (the loss's
    size over speech frames is kept; a rare class's frames count more, a common one's less);
    silence (class 0) and a class with no frame get 1. ``power`` 0: all 1; 0.5: the inverse
    square root of the frequency; 1: every class the same total weight."""
    counts = torch.as_tensor(counts, dtype=torch.float64)
    w = torch.ones_like(counts)
    seen = counts > 0
    seen[0] = False
    if bool(seen.any()):
        raw = counts[seen] ** (-float(power))
        w[seen] = raw * counts[seen].sum() / (raw * counts[seen]).sum()
    return w.float()


class OpeningPrior:
    """The running mean, per viseme class, of the network's opening ``Σ_{k≥1} α_k`` on frames
    with landmarks (where ``L_land`` sets it to the truth's): :func:`reg_prior_loss`'s targets.
    An exponential mean over batches (``momentum`` the old value's weight; a class's first
    batch sets it); detached: the targets follow the network, they send it no gradient."""

    def __init__(self, n_classes: int, momentum: float = 0.99) -> None:
        self.momentum = momentum
        self.opening = torch.full((n_classes,), float("nan"))

    def update(self, alpha: torch.Tensor, classes: torch.Tensor, valid: torch.Tensor) -> None:
        with torch.no_grad():
            rest = alpha[..., 1:].sum(dim=-1)[valid].double().cpu()
            y = classes[valid].long().cpu()
            n = len(self.opening)
            counts = torch.bincount(y, minlength=n)[:n]
            sums = torch.bincount(y, weights=rest, minlength=n)[:n]
            seen = counts > 0
            mean = (sums[seen] / counts[seen]).float()
            old = self.opening[seen]
            m = self.momentum
            self.opening[seen] = torch.where(torch.isfinite(old), m * old + (1 - m) * mean, mean)

    def state_dict(self) -> dict:
        return {"momentum": self.momentum, "opening": self.opening.clone()}

    def load_state_dict(self, state: dict) -> None:
        self.momentum = float(state["momentum"])
        self.opening = state["opening"].clone().float()


# reg_prior_loss's options: total_loss passes them on, and TrainConfig's reg_<name> set them
PRIOR_OPTIONS = (
    "audio_scale", "video_xent", "video_margin", "audio_margin", "audio_margin_sil",
    "audio_sil_share", "video_margin_sil", "video_sil_share",
)  # fmt: skip


def total_loss(
    alpha: torch.Tensor,
    logp: torch.Tensor | None,
    target: torch.Tensor,
    valid: torch.Tensor,
    classes: torch.Tensor,
    mask: torch.Tensor,
    P,
    *,
    lambda1: float = 1.0,
    lambda2: float = 1.0,
    iod: float = 1.0,
    reg_form: str = "full",
    reg_full_share: float = 0.0,
    opening: torch.Tensor | None = None,
    class_weight: torch.Tensor | None = None,
    **options,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """``L = L_land + λ1 L_ph + λ2 L_reg`` (just ``L_land`` when ``logp`` is None).

    ``reg_form`` picks ``L_reg``: ``"full"`` (DESIGN's, :func:`reg_loss`), ``"shape"``
    (:func:`reg_shape_loss`), ``"mixed"`` (:func:`reg_mixed_loss`, with ``reg_full_share``) or
    ``"prior"`` (:func:`reg_prior_loss`, with ``opening``, an :class:`OpeningPrior`'s) or
    ``"label"`` (the same with the aligned classes on frames without landmarks) or ``"xent"``
    (the same with :func:`label_xent_loss`).
    ``options`` are :func:`reg_prior_loss`'s (:data:`PRIOR_OPTIONS`, each ``avalips train``'s
    ``--reg-<name>``), and so is ``class_weight`` (``--reg-audio-balance``'s weights);
    ``audio_scale`` weighs ``"mixed"``'s term on frames without landmarks too.

    Returns (L, parts): parts holds detached ``land``, ``phone``, ``reg`` (the latter two only
    with a phoneme head) and ``total``.
    """
    unknown = sorted(set(options) - set(PRIOR_OPTIONS))
    if unknown:
        raise TypeError(f"total_loss: unknown L_reg options {unknown}")
    valid = valid & mask
    land = land_loss(alpha, target, valid, P, iod)
    parts = {"land": land.detach()}
    total = land
    if logp is not None:
        ph = phone_loss(logp, classes, mask)
        if reg_form == "mixed":
            scale = options.get("audio_scale", 1.0)
            reg = reg_mixed_loss(alpha, logp, mask, valid, reg_full_share, scale)
        elif reg_form in ("prior", "label", "xent"):
            labels = {"prior": False, "label": True, "xent": "xent"}[reg_form]
            reg = reg_prior_loss(
                alpha, logp, mask, valid, classes, opening, labels, class_weight=class_weight,
                **options,
            )  # fmt: skip
        else:
            reg = (reg_shape_loss if reg_form == "shape" else reg_loss)(alpha, logp, mask)
        total = land + lambda1 * ph + lambda2 * reg
        parts["phone"], parts["reg"] = ph.detach(), reg.detach()
    parts["total"] = total.detach()
    return total, parts
