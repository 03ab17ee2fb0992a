"""The losses of DESIGN step 8 against values worked out by hand."""

from __future__ import annotations

import math

import pytest

torch = pytest.importorskip("torch")
from avalips.training.losses import (  # noqa: E402
    OpeningPrior,
    ProjectionLayer,
    class_balance_weights,
    g,
    label_margin_loss,
    label_xent_loss,
    land_loss,
    phone_loss,
    reg_loss,
    reg_mixed_loss,
    reg_prior_loss,
    reg_shape_loss,
    total_loss,
)

NAN = float("nan")


def _projection() -> torch.Tensor:
    """P [3, 68, 2]: all points at the origin except landmark 0, which sits at
    (1, 1) in P_0, (4, 1) in P_1 and (1, 5) in P_2; so P_1 − P_0 = (3, 0), P_2 − P_0 = (0, 4)."""
    P = torch.zeros(3, 68, 2, dtype=torch.float64)
    P[0, 0] = torch.tensor([1.0, 1.0])
    P[1, 0] = torch.tensor([4.0, 1.0])
    P[2, 0] = torch.tensor([1.0, 5.0])
    return P


def _target(points0: list[tuple[float, float]]) -> torch.Tensor:
    """[T, 68, 2]: the origin everywhere except landmark 0 at the given points."""
    t = torch.zeros(len(points0), 68, 2, dtype=torch.float64)
    for i, p in enumerate(points0):
        t[i, 0] = torch.tensor(p)
    return t


def _batch():
    """Two utterances of 3 frames, C = 3.

    Utterance 0: frame 0 alpha (.5, .25, .25) → g point 0 = (1,1) + .25(3,0) + .25(0,4) =
    (1.75, 2); target (1, 1): distance √(.75² + 1²) = 1.25. Frame 1 alpha (0, 1, 0) → (4, 1),
    target (1, 1): distance 3. Frame 2 has no face (NaN target, invalid).
    Utterance 1: frame 0 alpha (0, 0, 1) → (1, 5), target (1, 1): distance 4; frame 1 invalid;
    frame 2 is padding.
    """
    alpha = torch.tensor(
        [
            [[0.5, 0.25, 0.25], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0]],
            [[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [1.0, 0.0, 0.0]],
        ],
        dtype=torch.float64,
    )
    target = torch.stack([_target([(1, 1), (1, 1), (NAN, NAN)]), _target([(1, 1)] * 3)])
    target[0, 2] = NAN
    valid = torch.tensor([[True, True, False], [True, False, False]])
    return alpha, target, valid


def test_g_is_the_blend_of_projections():
    P = _projection()
    out = g(torch.tensor([0.5, 0.25, 0.25], dtype=torch.float64), P)
    assert out.shape == (68, 2)
    torch.testing.assert_close(out[0], torch.tensor([1.75, 2.0], dtype=torch.float64))
    assert torch.all(out[1:] == 0)
    layer = ProjectionLayer(P)
    assert list(layer.parameters()) == []  # fixed weights, not trained
    alpha = torch.softmax(torch.randn(2, 5, 3), -1)
    torch.testing.assert_close(layer(alpha), g(alpha, P.float()))


def test_land_loss_per_utterance_then_batch():
    alpha, target, valid = _batch()
    P = _projection()
    # Utterance 0: (1.25 + 3) / 2 = 2.125; utterance 1: 4 / 1 = 4; batch: (2.125 + 4) / 2.
    # (Pooling all valid frames instead would give (1.25 + 3 + 4) / 3 = 2.75.)
    got = land_loss(alpha, target, valid, P)
    assert got.item() == pytest.approx(3.0625, abs=1e-12)


def test_land_loss_skips_utterances_without_valid_frames():
    alpha, target, valid = _batch()
    valid = valid.clone()
    valid[1] = False
    assert land_loss(alpha, target, valid, _projection()).item() == pytest.approx(2.125)
    none = torch.zeros_like(valid)
    assert land_loss(alpha, target, none, _projection()).item() == 0.0


def test_land_loss_gradient_ignores_nan_targets():
    alpha, target, valid = _batch()
    logits = torch.log(alpha.clamp_min(1e-3)).requires_grad_(True)
    land_loss(torch.softmax(logits, -1), target, valid, _projection()).backward()
    assert torch.all(torch.isfinite(logits.grad))
    assert torch.all(logits.grad[0, 2] == 0)  # an invalid frame gets no gradient


def _phone_batch():
    """Utterance 0: two real frames, p = (.5, .25, .25) with class 0 and (.1, .8, .1) with
    class 1. Utterance 1: one real frame p = (.2, .2, .6) with class 2, then padding (its class
    is garbage and must not be looked up)."""
    p = torch.tensor(
        [[[0.5, 0.25, 0.25], [0.1, 0.8, 0.1]], [[0.2, 0.2, 0.6], [0.3, 0.3, 0.4]]],
        dtype=torch.float64,
    )
    classes = torch.tensor([[0, 1], [2, -100]])
    mask = torch.tensor([[True, True], [True, False]])
    alpha = torch.tensor(
        [[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], [[0.0, 0.0, 1.0], [0.5, 0.5, 0.0]]],
        dtype=torch.float64,
    )
    return alpha, p.log(), classes, mask


def test_phone_loss():
    _, logp, classes, mask = _phone_batch()
    # Utterance 0: −(ln .5 + ln .8) / 2; utterance 1: −ln .6; then their mean.
    want = (-(math.log(0.5) + math.log(0.8)) / 2 - math.log(0.6)) / 2
    assert phone_loss(logp, classes, mask).item() == pytest.approx(want, abs=1e-12)


def test_reg_loss():
    alpha, logp, _, mask = _phone_batch()
    # Σ_k α_k (1 − p_k): frame (1,0,0)·p(.5,..) → .5; (0,1,0)·p(.1,.8,.1) → .2; utterance 0
    # mean .35. Utterance 1: (0,0,1)·p(.2,.2,.6) → .4 (the padding frame is left out).
    assert reg_loss(alpha, logp, mask).item() == pytest.approx((0.35 + 0.4) / 2, abs=1e-12)


def test_reg_shape_loss_by_hand():
    # One frame, p = (.2, .6, .2), α = (.5, .4, .1): silence term .2 · (1 − .5) = .1; speech
    # term .8 · [ᾱ = (.8, .2)] · [1 − p̄ = (.25, .75)] = .8 · (.2 + .15) = .28.
    alpha = torch.tensor([[[0.5, 0.4, 0.1]]], dtype=torch.float64)
    logp = torch.tensor([[[0.2, 0.6, 0.2]]], dtype=torch.float64).log()
    mask = torch.tensor([[True]])
    assert reg_shape_loss(alpha, logp, mask).item() == pytest.approx(0.38, abs=1e-12)


def test_reg_shape_loss_leaves_the_opening_free():
    # In speech (p_0 = 0) the loss depends on the mix of visemes, not on how much of α is
    # silence; DESIGN's form instead rewards opening fully.
    logp = torch.tensor([[[1e-12, 0.9, 0.1]]], dtype=torch.float64).log()
    mask = torch.tensor([[True]])
    wide = torch.tensor([[[0.0, 0.9, 0.1]]], dtype=torch.float64)
    small = torch.tensor([[[0.8, 0.18, 0.02]]], dtype=torch.float64)
    assert reg_shape_loss(wide, logp, mask).item() == pytest.approx(
        reg_shape_loss(small, logp, mask).item(), abs=1e-9
    )
    assert reg_loss(small, logp, mask).item() > reg_loss(wide, logp, mask).item() + 0.5
    # In silence it closes the mouth: α_0 = 1 costs nothing, α_0 = .5 costs .5.
    sil = torch.tensor([[[1.0, 1e-12, 1e-12]]], dtype=torch.float64).log()
    half = torch.tensor([[[0.5, 0.25, 0.25]]], dtype=torch.float64)
    closed = torch.tensor([[[1.0, 0.0, 0.0]]], dtype=torch.float64)
    assert reg_shape_loss(half, sil, mask).item() == pytest.approx(0.5, abs=1e-9)
    assert reg_shape_loss(closed, sil, mask).item() == pytest.approx(0.0, abs=1e-9)


def test_reg_mixed_loss_takes_each_frame_s_form():
    # Frame 0 has landmarks (DESIGN's form), frame 1 has none (the amplitude-free form).
    alpha = torch.tensor([[[0.5, 0.4, 0.1], [0.5, 0.4, 0.1]]], dtype=torch.float64)
    logp = torch.tensor([[[0.2, 0.6, 0.2], [0.2, 0.6, 0.2]]], dtype=torch.float64).log()
    mask = torch.tensor([[True, True]])
    valid = torch.tensor([[True, False]])
    # full: .5·.8 + .4·.4 + .1·.8 = .64; shape: .38 (test_reg_shape_loss_by_hand)
    got = reg_mixed_loss(alpha, logp, mask, valid).item()
    assert got == pytest.approx((0.64 + 0.38) / 2, abs=1e-12)
    assert reg_loss(alpha[:, :1], logp[:, :1], mask[:, :1]).item() == pytest.approx(0.64)
    # A share of DESIGN's form on the frame without landmarks: .25·.64 + .75·.38 there.
    got = reg_mixed_loss(alpha, logp, mask, valid, full_share=0.25).item()
    assert got == pytest.approx((0.64 + 0.25 * 0.64 + 0.75 * 0.38) / 2, abs=1e-12)
    one = reg_mixed_loss(alpha, logp, mask, valid, full_share=1.0).item()
    assert one == pytest.approx(reg_loss(alpha, logp, mask).item(), abs=1e-12)


def test_reg_prior_loss_holds_the_opening_without_landmarks_to_the_prior():
    # The frames of test_reg_mixed_loss_takes_each_frame_s_form, class 1 aligned on both.
    alpha = torch.tensor([[[0.5, 0.4, 0.1], [0.5, 0.4, 0.1]]], dtype=torch.float64)
    logp = torch.tensor([[[0.2, 0.6, 0.2], [0.2, 0.6, 0.2]]], dtype=torch.float64).log()
    mask = torch.tensor([[True, True]])
    valid = torch.tensor([[True, False]])
    classes = torch.tensor([[1, 1]])
    # Frame 1's opening is .4 + .1 = .5 against the prior's .8 for class 1: |.5 − .8| = .3 on
    # top of the shape form's .38; frame 0 (landmarks) keeps DESIGN's .64.
    opening = torch.tensor([0.05, 0.8, 0.3])
    got = reg_prior_loss(alpha, logp, mask, valid, classes, opening).item()
    assert got == pytest.approx((0.64 + 0.38 + 0.3) / 2, abs=1e-6)
    # A class not seen yet (NaN) adds nothing: the mixed loss.
    unknown = torch.tensor([0.05, NAN, 0.3])
    got = reg_prior_loss(alpha, logp, mask, valid, classes, unknown).item()
    assert got == pytest.approx(reg_mixed_loss(alpha, logp, mask, valid).item(), abs=1e-12)
    # The prior's gradient moves the opening towards .8: α_0 down.
    a = alpha.clone().requires_grad_(True)
    reg_prior_loss(a, logp, mask, torch.tensor([[False, False]]), classes, opening).backward()
    assert a.grad[0, 1, 1] < a.grad[0, 1, 0]


def test_reg_prior_loss_with_labels_takes_the_aligned_class_not_the_head():
    # One frame without landmarks, aligned class 2, α = (.5, .4, .1), the head's p = (.2, .6, .2).
    # With the label (p = one-hot 2): silence term 0; speech term ᾱ = (.8, .2) against
    # 1 − p̄ = (1, 0): .8; the prior gap |.5 − .3| = .2. Total 1.0. With the head: .38 + .2.
    alpha = torch.tensor([[[0.5, 0.4, 0.1]]], dtype=torch.float64)
    logp = torch.tensor([[[0.2, 0.6, 0.2]]], dtype=torch.float64).log()
    mask, valid, classes = torch.tensor([[True]]), torch.tensor([[False]]), torch.tensor([[2]])
    opening = torch.tensor([0.05, 0.8, 0.3])
    got = reg_prior_loss(alpha, logp, mask, valid, classes, opening, labels=True).item()
    assert got == pytest.approx(1.0, abs=1e-6)
    head = reg_prior_loss(alpha, logp, mask, valid, classes, opening).item()
    assert head == pytest.approx(0.38 + 0.2, abs=1e-6)
    # Aligned silence: the mouth is closed by the label's p_0 = 1: (1 − .5) + |.5 − .05|.
    sil = reg_prior_loss(alpha, logp, mask, valid, torch.tensor([[0]]), opening, labels=True)
    assert sil.item() == pytest.approx(0.5 + 0.45, abs=1e-6)
    # Frames with landmarks keep DESIGN's form whatever the labels say.
    on = reg_prior_loss(alpha, logp, mask, torch.tensor([[True]]), classes, opening, labels=True)
    assert on.item() == pytest.approx(reg_loss(alpha, logp, mask).item(), abs=1e-12)


def test_reg_audio_scale_weighs_only_the_frames_without_landmarks():
    # The two frames of test_reg_prior_loss_holds_the_opening_without_landmarks_to_the_prior:
    # frame 0 (landmarks) .64 whatever the scale; frame 1 (none) 3 × (.38 + .3).
    alpha = torch.tensor([[[0.5, 0.4, 0.1], [0.5, 0.4, 0.1]]], dtype=torch.float64)
    logp = torch.tensor([[[0.2, 0.6, 0.2], [0.2, 0.6, 0.2]]], dtype=torch.float64).log()
    mask, valid = torch.tensor([[True, True]]), torch.tensor([[True, False]])
    classes, opening = torch.tensor([[1, 1]]), torch.tensor([0.05, 0.8, 0.3])
    got = reg_prior_loss(alpha, logp, mask, valid, classes, opening, audio_scale=3.0).item()
    assert got == pytest.approx((0.64 + 3 * (0.38 + 0.3)) / 2, abs=1e-6)
    lab = reg_prior_loss(alpha, logp, mask, valid, classes, opening, True, audio_scale=0.0)
    assert lab.item() == pytest.approx(0.64 / 2, abs=1e-6)
    mixed = reg_mixed_loss(alpha, logp, mask, valid, audio_scale=2.0).item()
    assert mixed == pytest.approx((0.64 + 2 * 0.38) / 2, abs=1e-12)
    # Through total_loss, with λ2 = .5: the landmark term is the same for every scale, so the
    # difference of two scales is λ2 · (scale difference) · frame 1's term / 2.
    P = torch.zeros(3, 68, 2, dtype=torch.float64)
    target = torch.zeros(1, 2, 68, 2, dtype=torch.float64)
    parts = [
        total_loss(alpha, logp, target, valid, classes, mask, P, lambda1=0.0, lambda2=0.5,
                   reg_form="prior", opening=opening, audio_scale=k)[0].item()
        for k in (1.0, 5.0)
    ]  # fmt: skip
    assert parts[1] - parts[0] == pytest.approx(0.5 * 4 * (0.38 + 0.3) / 2, abs=1e-6)


def test_label_xent_is_the_aligned_share_s_cross_entropy_by_hand():
    # α = (.5, .4, .1): shares of the non-silent weights ᾱ = (.8, .2). Aligned class 2:
    # −log .2; class 1: −log .8; silence: 1 − α_0 = .5.
    alpha = torch.tensor([[[0.5, 0.4, 0.1]] * 3], dtype=torch.float64)
    classes, mask = torch.tensor([[2, 1, 0]]), torch.tensor([[True, True, True]])
    want = (-math.log(0.2) - math.log(0.8) + 0.5) / 3
    assert label_xent_loss(alpha, classes, mask).item() == pytest.approx(want, abs=1e-9)
    # Through the prior form on frames without landmarks, plus the opening gap |.5 − o_y|.
    opening = torch.tensor([0.05, 0.8, 0.3])
    valid = torch.tensor([[False, False, False]])
    got = reg_prior_loss(alpha, alpha.log(), mask, valid, classes, opening, labels="xent")
    assert got.item() == pytest.approx(want + (0.2 + 0.3 + 0.45) / 3, abs=1e-6)
    assert total_loss(
        alpha, alpha.log(), torch.zeros(1, 3, 68, 2, dtype=torch.float64), valid, classes, mask,
        torch.zeros(3, 68, 2, dtype=torch.float64), lambda1=0.0, lambda2=1.0, reg_form="xent",
        opening=opening,
    )[0].item() == pytest.approx(got.item(), abs=1e-12)  # fmt: skip
    # On frames with landmarks: DESIGN's form (test_reg_mixed_loss_takes_each_frame_s_form's
    # α and p give .64), plus video_xent × the cross-entropy; the opening gap is not there.
    logp = torch.tensor([[[0.2, 0.6, 0.2]] * 3], dtype=torch.float64).log()
    on = torch.tensor([[True, True, True]])
    design = reg_prior_loss(alpha, logp, mask, on, classes, opening, labels="xent")
    assert design.item() == pytest.approx(0.64, abs=1e-9)
    both = reg_prior_loss(alpha, logp, mask, on, classes, opening, "xent", video_xent=0.5)
    assert both.item() == pytest.approx(0.64 + 0.5 * want, abs=1e-9)


def test_label_margin_loss_is_the_hinge_on_the_largest_rival_share():
    # Frame 0, aligned to class 2: shares .8 / .2, own log .1 against the rival's log .4, so
    # 1 − (log .1 − log .4) = 1 + log 4. Frame 1, class 2: own .5 against .3 leads by log 5/3
    # < 1: 1 − log 5/3. Frame 2, silence: 1 − α_0 = .4.
    alpha = torch.tensor([[[0.5, 0.4, 0.1], [0.2, 0.3, 0.5], [0.6, 0.2, 0.2]]], dtype=torch.float64)
    classes, mask = torch.tensor([[2, 2, 0]]), torch.tensor([[True, True, True]])
    want = (1 + math.log(4) + 1 - math.log(5 / 3) + 0.4) / 3
    assert label_margin_loss(alpha, classes, mask, 1.0).item() == pytest.approx(want, abs=1e-9)
    # With margin .5, frame 1 already leads by log 5/3 = .51: no term there.
    want_half = (0.5 + math.log(4) + 0.0 + 0.4) / 3
    assert label_margin_loss(alpha, classes, mask, 0.5).item() == pytest.approx(want_half, abs=1e-9)
    # with_sil: α_0 is a rival on speech frames too: frame 0's rival is then sil's .5.
    want_sil = (1 + math.log(5) + 1 - math.log(5 / 3) + 0.4) / 3
    got_sil = label_margin_loss(alpha, classes, mask, 1.0, with_sil=True).item()
    assert got_sil == pytest.approx(want_sil, abs=1e-9)
    # sil_share scales the margin against α_0 alone. α = (.6, .1, .3), class 2: the viseme
    # rival .1 is log 3 > 1 behind (no term); against sil's .6 the own .3 is log 2 behind, so
    # the hinge is share × 1 + log 2 at shares 1, .5 and 0.
    one = torch.tensor([[[0.6, 0.1, 0.3]]], dtype=torch.float64)
    two, yes = torch.tensor([[2]]), torch.tensor([[True]])
    for share in (1.0, 0.5, 0.0):
        got = label_margin_loss(one, two, yes, 1.0, with_sil=True, sil_share=share).item()
        assert got == pytest.approx(share + math.log(2), abs=1e-9)
    assert label_margin_loss(one, two, yes, 1.0, sil_share=0.0).item() == 0.0  # sil no rival
    # reg_prior_loss passes it on, on frames without landmarks (no opening known: no gap).
    apart = reg_prior_loss(
        one, one.log(), yes, ~yes, two, torch.full((3,), NAN), "xent", audio_margin=1.0,
        audio_margin_sil=True, audio_sil_share=0.0,
    )  # fmt: skip
    assert apart.item() == pytest.approx(math.log(2), abs=1e-9)
    # On frames with landmarks video_margin_sil does the same for the video hinge: without it
    # the term is 0 there (the viseme rival is log 3 > 1 behind), with it share + log 2.
    lp = torch.full((1, 1, 3), 1 / 3, dtype=torch.float64).log()
    nan3 = torch.full((3,), NAN)
    base = reg_prior_loss(one, lp, yes, yes, two, nan3, "xent", video_xent=2.0, video_margin=1.0)
    for share in (1.0, 0.0):
        sil = reg_prior_loss(
            one, lp, yes, yes, two, nan3, "xent", video_xent=2.0, video_margin=1.0,
            video_margin_sil=True, video_sil_share=share,
        )  # fmt: skip
        assert sil.item() - base.item() == pytest.approx(2.0 * (share + math.log(2)), abs=1e-9)
    # Its gradient reaches only the aligned class and its rival: with a third class far below,
    # that class's logit gets none; the hinge's slope is ±1 on the two log shares.
    z = torch.tensor([[[0.0, 1.0, 0.5, -3.0]]], dtype=torch.float64, requires_grad=True)
    loss = label_margin_loss(torch.softmax(z, -1), torch.tensor([[2]]), torch.tensor([[True]]), 1.0)
    loss.backward()
    assert loss.item() == pytest.approx(1.5, abs=1e-9)
    assert z.grad[0, 0].tolist() == pytest.approx([0.0, 1.0, -1.0, 0.0], abs=1e-9)
    # In reg_prior_loss on frames with landmarks, video_margin swaps it for the cross-entropy.
    logp = torch.tensor([[[0.2, 0.6, 0.2]] * 3], dtype=torch.float64).log()
    on, opening = torch.tensor([[True, True, True]]), torch.tensor([0.05, 0.8, 0.3])
    design = reg_prior_loss(alpha, logp, mask, on, classes, opening, labels="xent").item()
    both = reg_prior_loss(
        alpha, logp, mask, on, classes, opening, "xent", video_xent=2.0, video_margin=1.0
    )
    assert both.item() == pytest.approx(design + 2.0 * want, abs=1e-9)
    # audio_margin swaps it in on the frames without landmarks, beside the opening gap
    # |Σ_{k≥1} α_k − o_y|: |.5 − .3|, |.8 − .3| and |.4 − .05| for the classes 2, 2, 0.
    off = torch.tensor([[False, False, False]])
    audio = reg_prior_loss(alpha, logp, mask, off, classes, opening, "xent", audio_margin=1.0)
    assert audio.item() == pytest.approx(want + (0.2 + 0.5 + 0.35) / 3, abs=1e-6)


def test_class_balance_weights_by_hand():
    # counts: sil 50 (ignored), 10, 40, 0 frames. power 0.5: raw 10^-.5, 40^-.5 = .3162, .1581;
    # scaled so that (10 w1 + 40 w2) / 50 = 1: k = 50 / (10 · .3162 + 40 · .1581) = 5.2705,
    # w = 1.6667, .8333 (exactly 5/3 and 5/6: w2 = w1 / 2, 10 w1 + 20 w1 = 50).
    w = class_balance_weights([50, 10, 40, 0], 0.5)
    assert w.tolist() == pytest.approx([1.0, 5 / 3, 5 / 6, 1.0], abs=1e-6)
    # power 1: each class the same total (10 w1 = 40 w2 = 25); power 0: no weighting.
    assert class_balance_weights([50, 10, 40, 0], 1.0).tolist() == pytest.approx([1, 2.5, 0.625, 1])
    assert class_balance_weights([50, 10, 40, 0], 0.0).tolist() == [1.0, 1.0, 1.0, 1.0]
    assert class_balance_weights([7, 0, 0], 0.5).tolist() == [1.0, 1.0, 1.0]  # nothing seen


def test_class_weight_scales_the_label_term_on_frames_without_landmarks_only():
    # The earlier margin test's frames: hinges 1 + log 4, 1 − log 5/3 (class 2) and .4
    # (silence); gaps .2, .5, .35 to the opening. Weight 3 on class 2, 2 on silence (sil's
    # weight is used as given; class_balance_weights sets it to 1).
    alpha = torch.tensor([[[0.5, 0.4, 0.1], [0.2, 0.3, 0.5], [0.6, 0.2, 0.2]]], dtype=torch.float64)
    classes, mask = torch.tensor([[2, 2, 0]]), torch.tensor([[True, True, True]])
    logp = torch.tensor([[[0.2, 0.6, 0.2]] * 3], dtype=torch.float64).log()
    opening = torch.tensor([0.05, 0.8, 0.3])
    weight = torch.tensor([2.0, 1.0, 3.0])
    off, on = torch.tensor([[False] * 3]), torch.tensor([[True] * 3])
    got = reg_prior_loss(
        alpha, logp, mask, off, classes, opening, "xent", audio_margin=1.0, class_weight=weight
    )
    hinge = 3 * (1 + math.log(4)) + 3 * (1 - math.log(5 / 3)) + 2 * 0.4
    assert got.item() == pytest.approx((hinge + 0.2 + 0.5 + 0.35) / 3, abs=1e-6)
    # on frames with landmarks nothing changes
    plain = reg_prior_loss(alpha, logp, mask, on, classes, opening, "xent", video_xent=2.0)
    weighted = reg_prior_loss(
        alpha, logp, mask, on, classes, opening, "xent", video_xent=2.0, class_weight=weight
    )
    assert weighted.item() == pytest.approx(plain.item(), abs=1e-12)
    # total_loss hands it on
    P = torch.zeros(3, 68, 2, dtype=torch.float64)
    tgt = torch.zeros(1, 3, 68, 2, dtype=torch.float64)
    kw = dict(lambda1=0.0, lambda2=1.0, reg_form="xent", opening=opening, audio_margin=1.0)
    total, _ = total_loss(alpha, logp, tgt, off, classes, mask, P, class_weight=weight, **kw)
    assert total.item() == pytest.approx(got.item(), abs=1e-9)


def test_label_xent_still_pulls_a_viseme_with_a_tiny_share_where_the_linear_term_does_not():
    # Logits that give the aligned class 2 a share of ~1e-4: the linear label term's gradient
    # on its logit is ᾱ_y (1 − ᾱ_y) ≈ 1e-4, the cross-entropy's 1 − ᾱ_y ≈ 1.
    z = torch.tensor([[[0.0, 4.0, 4.0 - math.log(1e4)]]], dtype=torch.float64, requires_grad=True)
    classes, mask, valid = torch.tensor([[2]]), torch.tensor([[True]]), torch.tensor([[False]])
    nan3 = torch.full((3,), NAN)
    logp = torch.full((1, 1, 3), 1 / 3, dtype=torch.float64).log()
    grads = []
    for labels in (True, "xent"):
        z.grad = None
        alpha = torch.softmax(z, dim=-1)
        reg_prior_loss(alpha, logp, mask, valid, classes, nan3, labels=labels).backward()
        grads.append(-z.grad[0, 0, 2].item())
    share = 1 / (1 + 1e4)
    assert grads[0] == pytest.approx(share * (1 - share), rel=1e-6)
    assert grads[1] == pytest.approx(1 - share, rel=1e-6)


def test_opening_prior_is_a_per_class_running_mean_of_the_landmark_frames():
    prior = OpeningPrior(3, momentum=0.75)
    # Frames with landmarks: class 1 opens .5 and .7 (mean .6), class 2 opens .2; the frame
    # without landmarks (opening 1.0, class 1) is not counted.
    alpha = torch.tensor([[[0.5, 0.5, 0.0], [0.3, 0.3, 0.4], [0.8, 0.1, 0.1], [0.0, 1.0, 0.0]]])
    classes = torch.tensor([[1, 1, 2, 1]])
    valid = torch.tensor([[True, True, True, False]])
    prior.update(alpha, classes, valid)
    assert torch.isnan(prior.opening[0])  # class 0 never seen
    assert prior.opening[1:].tolist() == pytest.approx([0.6, 0.2])
    # Next batch: class 1 opens .2 → .75·.6 + .25·.2 = .5; class 2 absent, unchanged.
    prior.update(torch.tensor([[[0.8, 0.2, 0.0]]]), torch.tensor([[1]]), torch.tensor([[True]]))
    assert prior.opening[1:].tolist() == pytest.approx([0.5, 0.2])
    again = OpeningPrior(3)
    again.load_state_dict(prior.state_dict())  # what a resumed run restores
    assert again.momentum == 0.75 and torch.equal(
        again.opening.nan_to_num(-1), prior.opening.nan_to_num(-1)
    )


def test_total_loss_weights_the_parts():
    alpha, target, valid = _batch()
    P = _projection()
    _, logp, _, _ = _phone_batch()
    logp = torch.cat([logp, logp[:, :1]], dim=1)  # 3 frames, like alpha
    classes = torch.tensor([[0, 1, 1], [2, 0, 0]])
    mask = torch.tensor([[True, True, True], [True, True, False]])
    land = land_loss(alpha, target, valid, P)
    ph = phone_loss(logp, classes, mask)
    reg = reg_loss(alpha, logp, mask)
    total, parts = total_loss(alpha, logp, target, valid, classes, mask, P, lambda1=0.5, lambda2=2)
    assert total.item() == pytest.approx(land.item() + 0.5 * ph.item() + 2 * reg.item())
    assert set(parts) == {"land", "phone", "reg", "total"}
    assert parts["land"].item() == pytest.approx(3.0625)
    shaped, _ = total_loss(
        alpha, logp, target, valid, classes, mask, P, lambda1=0.5, lambda2=2, reg_form="shape"
    )
    want = land.item() + 0.5 * ph.item() + 2 * reg_shape_loss(alpha, logp, mask).item()
    assert shaped.item() == pytest.approx(want)
    with pytest.raises(TypeError, match=r"unknown L_reg options \['video_xnet'\]"):
        total_loss(alpha, logp, target, valid, classes, mask, P, reg_form="xent", video_xnet=1)
    # Without the phoneme head the loss is L_land alone.
    total, parts = total_loss(alpha, None, target, valid, classes, mask, P)
    assert total.item() == pytest.approx(3.0625)
    assert set(parts) == {"land", "total"}
