"""The network of DESIGN step 7: shapes, the simplex, causality, step == forward."""

from __future__ import annotations

import dataclasses

import pytest

from avalips.core.errors import AvalipsError
from avalips.network.checkpoint import ModelConfig

torch = pytest.importorskip("torch")
from avalips.network.model import AvalipsNet  # noqa: E402


def _random_net(cfg: ModelConfig, seed: int = 0) -> AvalipsNet:
    """A random net with batch-norm statistics far from the identity, in eval mode."""
    torch.manual_seed(seed)
    net = AvalipsNet(cfg)
    with torch.no_grad():
        for bn in net.bn:
            bn.running_mean.uniform_(-0.5, 0.5)
            bn.running_var.uniform_(0.2, 2.0)
            bn.weight.uniform_(0.5, 1.5)
            bn.bias.uniform_(-0.3, 0.3)
        # Larger than the default init so that alpha visibly moves with the input.
        net.lstm.weight_ih_l0.mul_(3.0)
        net.alpha_head.weight.mul_(8.0)
    return net.eval()


SMALL = ModelConfig(conv_layers=3, kernel_size=3, channels=24, lstm_hidden=20, n_classes=15)


def test_config_round_trip_and_refusals():
    cfg = ModelConfig(conv_layers=2, channels=16, phoneme_head=False)
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(AvalipsError, match="unknown key.*dropout"):
        ModelConfig.from_dict({**cfg.to_dict(), "dropout": 0.1})
    with pytest.raises(AvalipsError, match="channels"):
        ModelConfig(channels=0)
    with pytest.raises(AvalipsError, match="phoneme_head"):
        ModelConfig(phoneme_head=1)


def test_context_and_lookahead():
    # 4 layers of kernel 3: the frame itself plus 4 * 2 frames before it.
    assert ModelConfig().context_frames == 9
    assert ModelConfig(conv_layers=2, kernel_size=5).context_frames == 9
    assert ModelConfig().lookahead_ms == 130


def test_context_frames_is_the_conv_receptive_field():
    """The LSTM's input at t changes with x[t - context_frames + 1], not with x[t - context]."""
    net = _random_net(SMALL)
    seen = []
    net.lstm.register_forward_hook(lambda m, inp, out: seen.append(inp[0].detach()))
    x = torch.randn(1, 30, 65)
    t, ctx = 20, SMALL.context_frames  # 3 * 2 + 1 = 7
    with torch.no_grad():
        net(x)
        far, near = x.clone(), x.clone()
        far[0, t - ctx] += 5.0
        near[0, t - ctx + 1] += 5.0
        net(far)
        net(near)
    base, y_far, y_near = seen
    assert torch.equal(y_far[0, t], base[0, t])
    assert (y_near[0, t] - base[0, t]).abs().max() > 1e-3


@pytest.mark.parametrize("head", [True, False])
def test_shapes_and_simplex(head):
    cfg = ModelConfig(conv_layers=2, channels=16, lstm_hidden=12, n_classes=7, phoneme_head=head)
    net = _random_net(cfg)
    with torch.no_grad():
        alpha, logp = net(torch.randn(3, 11, 65) * 3)
    assert alpha.shape == (3, 11, 7)
    assert torch.all(alpha >= 0)
    torch.testing.assert_close(alpha.sum(-1), torch.ones(3, 11), atol=1e-6, rtol=0)
    if head:
        assert logp.shape == (3, 11, 7)
        torch.testing.assert_close(logp.exp().sum(-1), torch.ones(3, 11), atol=1e-6, rtol=0)
    else:
        assert logp is None
        assert not any("phone_head" in k for k in net.state_tensors())


def test_causal_in_eval_mode():
    """Changing any feature after frame t leaves every output up to t unchanged."""
    net = _random_net(SMALL)
    x = torch.randn(2, 40, 65)
    with torch.no_grad():
        alpha, logp = net(x)
        for t in (0, 7, 21, 38):
            x2 = x.clone()
            x2[:, t + 1 :] = torch.randn_like(x2[:, t + 1 :]) * 10
            a2, l2 = net(x2)
            torch.testing.assert_close(a2[:, : t + 1], alpha[:, : t + 1], atol=1e-6, rtol=0)
            torch.testing.assert_close(l2[:, : t + 1], logp[:, : t + 1], atol=1e-6, rtol=0)
            # and the change is seen from t + 1 on (the test is not vacuous)
            assert (a2[:, t + 1] - alpha[:, t + 1]).abs().max() > 1e-4


def test_gradient_of_frame_t_reaches_no_later_input():
    net = _random_net(SMALL)
    x = torch.randn(1, 25, 65, requires_grad=True)
    alpha, _ = net(x)
    t = 12
    (alpha[0, t] * torch.randn(15)).sum().backward()
    assert torch.all(x.grad[0, t + 1 :] == 0)
    assert x.grad[0, t].abs().max() > 0
    assert x.grad[0, 0].abs().max() > 0  # the LSTM carries the past beyond the convs


def test_causal_in_train_mode_with_frozen_batch_norm():
    """In train mode batch norm normalises with the batch's statistics, which do depend on
    every frame (that is batch norm, not a leak of the architecture); with its statistics
    frozen the train-mode graph is causal too."""
    net = _random_net(SMALL)
    net.train()
    for bn in net.bn:
        bn.eval()
    x = torch.randn(2, 30, 65)
    with torch.no_grad():
        alpha, _ = net(x)
        x2 = x.clone()
        x2[:, 16:] += 3.0
        a2, _ = net(x2)
    torch.testing.assert_close(a2[:, :16], alpha[:, :16], atol=1e-6, rtol=0)
    assert (a2[:, 16] - alpha[:, 16]).abs().max() > 1e-4


@pytest.mark.parametrize("cfg", [SMALL, ModelConfig()], ids=["small", "design"])
def test_step_equals_forward_in_eval_mode(cfg):
    net = _random_net(cfg, seed=1)
    x = torch.randn(3, 30, 65) * 2
    with torch.no_grad():
        alpha, _ = net(x)
        state = net.init_state(3)
        outs = []
        for t in range(x.shape[1]):
            before = [s.clone() for s in state]
            a, new_state = net.step(x[:, t], state)
            assert all(torch.equal(b, s) for b, s in zip(before, state, strict=True))
            state = new_state
            outs.append(a)
    assert alpha.std(dim=1).mean() > 0.005  # alpha moves, so equality is not trivial
    torch.testing.assert_close(torch.stack(outs, dim=1), alpha, atol=1e-5, rtol=0)


def test_state_layout():
    net = _random_net(SMALL)
    state = net.init_state(4)
    k = SMALL.kernel_size
    assert [tuple(s.shape) for s in state] == [
        (4, k - 1, 65),
        (4, k - 1, 24),
        (4, k - 1, 24),
        (4, 20),
        (4, 20),
    ]
    assert all(torch.all(s == 0) for s in state)


def test_state_tensors_round_trip():
    net = _random_net(SMALL)
    again = AvalipsNet(SMALL)
    again.load_state_dict(
        {k: torch.from_numpy(v) for k, v in net.state_tensors().items()}, strict=False
    )
    again.eval()
    x = torch.randn(1, 9, 65)
    with torch.no_grad():
        torch.testing.assert_close(again(x)[0], net(x)[0], atol=0, rtol=0)


DELAYED = ModelConfig(conv_layers=3, channels=24, lstm_hidden=20, delay_frames=2)


def test_delay_config():
    assert [ModelConfig(delay_frames=d).lookahead_ms for d in range(4)] == [130, 90, 50, 10]
    cfg_dict = ModelConfig().to_dict()
    del cfg_dict["delay_frames"]  # a checkpoint from before the option
    assert ModelConfig.from_dict(cfg_dict).delay_frames == 0
    with pytest.raises(AvalipsError, match="delay_frames must be a non-negative"):
        ModelConfig(delay_frames=-1)
    with pytest.raises(AvalipsError, match="delay_frames 4 exceeds the 130 ms lookahead"):
        ModelConfig(delay_frames=4)


def test_delayed_frame_t_sees_features_up_to_t_minus_d_only():
    """With d = 2, alpha[t] is the d = 0 network's alpha[t - 2] on the same weights, after
    two zero frames: it changes when x[t - 2] changes and not when x[t - 1] does."""
    net = _random_net(DELAYED)
    plain = AvalipsNet(dataclasses.replace(DELAYED, delay_frames=0))
    plain.load_state_dict(net.state_dict())
    plain.eval()
    x = torch.randn(2, 30, 65)
    with torch.no_grad():
        alpha, logp = net(x)
        assert alpha.shape == (2, 30, 15) and logp.shape == (2, 30, 15)
        zeros = torch.zeros(2, 2, 65)
        want, want_p = plain(torch.cat([zeros, x[:, :-2]], dim=1))
        torch.testing.assert_close(alpha, want, atol=1e-6, rtol=0)
        torch.testing.assert_close(logp, want_p, atol=1e-6, rtol=0)
        for t in (3, 17):
            x2 = x.clone()
            x2[:, t - 1 :] = torch.randn_like(x2[:, t - 1 :]) * 10  # x[t-1] and later
            torch.testing.assert_close(net(x2)[0][:, : t + 1], alpha[:, : t + 1], atol=1e-6, rtol=0)
            x3 = x.clone()
            x3[:, t - 2] += 5.0
            assert (net(x3)[0][:, t] - alpha[:, t]).abs().max() > 1e-4
        short = net(x[:, :1])[0]  # shorter than the delay: still T frames out
        assert short.shape == (2, 1, 15)


def test_delayed_step_after_lead_in_equals_forward():
    """Streaming: lead_in gives frames 0..d-1; then consuming feature frame j gives j + d."""
    net = _random_net(DELAYED, seed=2)
    x = torch.randn(3, 25, 65) * 2
    with torch.no_grad():
        alpha, _ = net(x)
        lead, state = net.lead_in(3)
        assert lead.shape == (3, 2, 15)
        outs = [lead[:, 0], lead[:, 1]]
        for j in range(x.shape[1] - 2):
            a, state = net.step(x[:, j], state)
            outs.append(a)
        plain_lead, plain_state = _random_net(SMALL).lead_in(3)
        assert plain_lead.shape == (3, 0, 15)
        assert all(torch.equal(s, torch.zeros_like(s)) for s in plain_state)
    assert alpha.std(dim=1).mean() > 0.005
    torch.testing.assert_close(torch.stack(outs, dim=1), alpha, atol=1e-5, rtol=0)
