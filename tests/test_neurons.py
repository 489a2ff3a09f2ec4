"""PLIF / LI step functions and modules against hand-computed sequences."""
import math

import pytest
import torch

from eevact.errors import InputError
from eevact.train.neurons import LI, PLIF, li_step, plif_step, spike


def run_plif_steps(xs, alpha, theta):
    v = torch.tensor(0.0)
    out_s, out_v = [], []
    for x in xs:
        s, v = plif_step(torch.tensor(x), v, torch.tensor(alpha), theta)
        out_s.append(float(s))
        out_v.append(float(v))
    return out_s, out_v


def test_plif_step_hand_sequence():
    # v' = 0.5 v + 0.5 x:  0.75, 0.875, 1.0375 (>= 1: spike, reset), then 0 + 0.1
    s, v = run_plif_steps([1.5, 1.0, 1.2, 0.2], alpha=0.5, theta=1.0)
    assert s == [0.0, 0.0, 1.0, 0.0]
    assert v == pytest.approx([0.75, 0.875, 0.0, 0.1])


def test_plif_spikes_at_threshold_exactly():
    # v' = 0.5·2 = 1.0 = θ: the paper's condition is v >= θ
    s, v = run_plif_steps([2.0, 1.98], alpha=0.5, theta=1.0)
    assert s == [1.0, 0.0]
    assert v == pytest.approx([0.0, 0.99])


def test_plif_inputs_that_never_reach_threshold():
    # constant input x = 1 with θ = 1: v' = 1 − 0.5^(t+1) approaches 1 from below
    s, v = run_plif_steps([1.0, 1.0, 1.0, 0.2], alpha=0.5, theta=1.0)
    assert s == [0.0, 0.0, 0.0, 0.0]
    assert v == pytest.approx([0.5, 0.75, 0.875, 0.5375])


def test_li_step_hand_sequence():
    v = torch.zeros(2)
    alpha = torch.tensor([0.5, 0.25])
    seq = []
    for x in ([1.0, 4.0], [1.0, 0.0], [1.0, 0.0], [0.2, 0.0]):
        v = li_step(torch.tensor(x), v, alpha)
        seq.append(v.tolist())
    # class 0: 0.5, 0.75, 0.875, 0.5375; class 1: 0.75·4 = 3, then ×0.25 each step
    assert seq == [pytest.approx(r) for r in ([0.5, 3.0], [0.75, 0.75], [0.875, 0.1875], [0.5375, 0.046875])]


def test_plif_module_matches_hand_sequence_per_element():
    plif = PLIF(alpha_init=0.5, theta=1.0)
    assert plif.alpha.item() == pytest.approx(0.5)
    x = torch.tensor([[1.5, 2.0], [1.0, 1.98], [1.2, 0.0], [0.2, 0.0]]).view(4, 1, 2)
    s = plif(x)
    assert s.shape == (4, 1, 2)
    assert s[:, 0, 0].tolist() == [0.0, 0.0, 1.0, 0.0]
    assert s[:, 0, 1].tolist() == [1.0, 0.0, 0.0, 0.0]


def test_li_module_constant_input_closed_form():
    alphas = [0.2, 0.5, 0.9]
    li = LI(3, alpha_init=0.5)
    with torch.no_grad():
        li.raw_alpha.copy_(torch.logit(torch.tensor(alphas)))
    t = 6
    v = li(torch.full((t, 2, 3), 3.0))
    # v[t] = x·(1 − α^(t+1)) for a constant input x from v = 0
    expected = torch.tensor([[3.0 * (1 - a ** (k + 1)) for a in alphas] for k in range(t)])
    assert v.shape == (t, 2, 3)
    assert torch.allclose(v[:, 0], expected, atol=1e-6)
    assert torch.allclose(v[:, 1], expected, atol=1e-6)


def test_surrogate_gradient_values():
    x = torch.tensor([0.0, 0.5, -2.0], requires_grad=True)
    s = spike(x)
    assert s.tolist() == [1.0, 1.0, 0.0]
    s.sum().backward()
    # (a/2) / (1 + (π/2·a·x)²) with a = 2
    expected = [1.0 / (1 + (math.pi * v) ** 2) for v in (0.0, 0.5, -2.0)]
    assert x.grad.tolist() == pytest.approx(expected)


def test_gradients_reach_decay_and_input():
    torch.manual_seed(0)
    plif = PLIF(alpha_init=0.6, theta=0.5)
    x = torch.rand(10, 3, 4, requires_grad=True)
    s = plif(x)
    assert 0 < s.detach().mean().item() < 1
    (s * torch.arange(10.0).view(10, 1, 1)).sum().backward()
    assert plif.raw_alpha.grad is not None and plif.raw_alpha.grad.abs().item() > 0
    assert float(x.grad.abs().sum()) > 0

    li = LI(4, alpha_init=0.8)
    y = torch.rand(5, 2, 4, requires_grad=True)
    li(y)[-1].sum().backward()
    assert (li.raw_alpha.grad.abs() > 0).all()
    assert (y.grad.abs() > 0).all()


def test_bad_alpha_init_is_input_error():
    with pytest.raises(InputError, match="alpha_init"):
        PLIF(alpha_init=1.0)
    with pytest.raises(InputError, match="alpha_init"):
        LI(3, alpha_init=0.0)


def test_plif_module_equals_autograd_through_the_step_loop():
    g = torch.Generator().manual_seed(1)
    x = (2 * torch.rand(30, 3, 5, generator=g)).requires_grad_()
    weights = torch.randn(30, 3, 5, generator=g)
    plif = PLIF(alpha_init=0.7, theta=0.8)
    s_module = plif(x)
    (s_module * weights).sum().backward()
    grad_x_module, grad_alpha_module = x.grad.clone(), plif.raw_alpha.grad.clone()

    x.grad = None
    raw_alpha = plif.raw_alpha.detach().clone().requires_grad_()
    alpha = torch.sigmoid(raw_alpha)
    v = torch.zeros(3, 5)
    out = []
    for x_t in x:                       # plain autograd through the pure step function
        s, v = plif_step(x_t, v, alpha, 0.8)
        out.append(s)
    s_loop = torch.stack(out)
    (s_loop * weights).sum().backward()
    assert 0.05 < s_loop.detach().mean().item() < 0.95
    assert torch.equal(s_module, s_loop)
    assert torch.allclose(grad_x_module, x.grad, rtol=1e-5, atol=1e-6)
    assert torch.allclose(grad_alpha_module, raw_alpha.grad, rtol=1e-5, atol=1e-6)
