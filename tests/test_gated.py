"""EGU / EGRU fusion units against hand-computed sequences; events, thresholds, gradients."""
import math

import pytest
import torch

from eevact.train.gated import DAMPENING, EGRU, EGU, egru_step, egu_step, event_pseudo_grad, events


def sigmoid(x):
    return 1 / (1 + math.exp(-x))


def test_graded_events_and_pseudo_derivative():
    c = torch.tensor([0.5, 0.3, 0.1, -0.6, 2.0], requires_grad=True)
    theta = torch.full((5,), 0.3, requires_grad=True)
    e = events(c, theta)
    assert e.tolist() == pytest.approx([0.5, 0.3, 0.0, 0.0, 2.0])        # c where c >= ϑ, else 0
    e.sum().backward()
    # de/dc = H(c − ϑ) + c·γ·max(0, 1 − |c − ϑ|);  de/dϑ = −c·γ·max(0, 1 − |c − ϑ|)
    d = [0.2, 0.0, -0.2, -0.9, 1.7]
    pd = [DAMPENING * max(0.0, 1 - abs(x)) for x in d]
    h = [1, 1, 0, 0, 1]
    cs = [0.5, 0.3, 0.1, -0.6, 2.0]
    assert c.grad.tolist() == pytest.approx([h[i] + cs[i] * pd[i] for i in range(5)])
    assert theta.grad.tolist() == pytest.approx([-cs[i] * pd[i] for i in range(5)])
    assert event_pseudo_grad(torch.tensor([0.0, 1.0, -0.5])).tolist() == pytest.approx([0.7, 0.0, 0.35])


def test_egu_hand_sequence():
    # two units fed one input s: unit 0 u = σ(0) = 0.5, z = s; unit 1 u = σ(ln 3) = 0.75, z = 2s − 0.5
    unit = EGU(1, 2, theta_init=0.3)
    with torch.no_grad():
        unit.linear.weight.copy_(torch.tensor([[0.0], [0.0], [1.0], [2.0]]))
        unit.linear.bias.copy_(torch.tensor([0.0, math.log(3), 0.0, -0.5]))
    s = [1.0, 1.0, 0.0, 1.0]
    expected = []
    for gate, wz, bz in ((0.5, 1.0, 0.0), (0.75, 2.0, -0.5)):
        c, e, seq = 0.0, 0.0, []
        for x in s:
            c = gate * c + (1 - gate) * (wz * x + bz) - e       # c[t] = u c[t−1] + (1 − u) z − e[t−1]
            e = c if c >= 0.3 else 0.0
            seq.append(e)
        expected.append(seq)
    # unit 0: c = 0.5 (event), 0.25, 0.125, 0.5625 (event); unit 1: 0.375 (event), 0.28125, ...
    assert expected[0] == pytest.approx([0.5, 0.0, 0.0, 0.5625])
    assert expected[1][0] == pytest.approx(0.375)
    out = unit.eval()(torch.tensor(s).view(4, 1, 1))
    assert out.shape == (4, 1, 2)
    assert out[:, 0, 0].tolist() == pytest.approx(expected[0])
    assert out[:, 0, 1].tolist() == pytest.approx(expected[1])
    # the step function alone: (e, (c, e))
    e, (c, e2) = egu_step(torch.tensor([0.5]), torch.tensor([1.0]),
                          (torch.tensor([0.5]), torch.tensor([0.5])), torch.tensor([0.3]))
    assert c.tolist() == pytest.approx([0.25]) and e.tolist() == [0.0] and e2 is e


def test_egru_hand_sequence_and_recurrent_input():
    # one unit: a_u = ln 3 (u from the input bias), a_r = 0, a_z = 2s; recurrent h_u = 0,
    # h_r = e[t−1], h_z = e[t−1]:  u = σ(ln 3) = 0.75, r = σ(e[t−1]), z = tanh(2s + r·e[t−1])
    unit = EGRU(1, 1, theta_init=0.3)
    with torch.no_grad():
        unit.linear.weight.copy_(torch.tensor([[0.0], [0.0], [2.0]]))
        unit.linear.bias.copy_(torch.tensor([math.log(3), 0.0, 0.0]))
        unit.recurrent.weight.copy_(torch.tensor([[0.0], [1.0], [1.0]]))
        unit.recurrent.bias.zero_()
    s = [1.0, 0.0, 1.0, 1.0]
    c, e, seq, prev, states = 0.0, 0.0, [], [], []
    for x in s:
        prev.append(e)
        u = sigmoid(math.log(3) + 0.0)
        r = sigmoid(0.0 + e)
        z = math.tanh(2 * x + r * e)
        c = u * c + (1 - u) * z                 # ĉ[t] = u c[t−1] + (1 − u) z
        fired = c >= 0.3
        e = c if fired else 0.0
        c = c - 0.3 * fired                     # EvNN reset: subtract ϑ where it fired
        seq.append(e)
        states.append(c)
    # worked by hand: ĉ = 0.2410, 0.1808 (silent), 0.3766 (event, c → 0.0766),
    # then r = σ(0.3766) = 0.5930, z = tanh(2.2233) = 0.9768, ĉ = 0.0574 + 0.2442 = 0.3016 (event)
    t2 = 0.75 * (0.75 * 0.25 * math.tanh(2)) + 0.25 * math.tanh(2)
    assert seq[:3] == pytest.approx([0.0, 0.0, t2]) and t2 == pytest.approx(0.37657, abs=1e-5)
    assert states[2] == pytest.approx(t2 - 0.3)
    assert seq[3] == pytest.approx(0.30164, abs=1e-4)
    out, recurrent_in = unit.eval()(torch.tensor(s).view(4, 1, 1), return_recurrent_input=True)
    assert out[:, 0, 0].tolist() == pytest.approx(seq)
    assert recurrent_in[:, 0, 0].tolist() == pytest.approx(prev)      # e[t−1], zeros at t = 0
    assert torch.equal(recurrent_in[1:], out[:-1])
    # the step function alone: silent from rest, then firing from c = 1 (ĉ = 0.75 + 0.2410)
    proj = torch.tensor([[math.log(3), 0.0, 2.0]])
    e, (c_new, _) = egru_step(proj, unit.recurrent, (torch.zeros(1, 1), torch.zeros(1, 1)), unit.threshold)
    assert float(e.detach()) == 0.0 and float(c_new.detach()) == pytest.approx(0.25 * math.tanh(2))
    e, (c_new, e2) = egru_step(proj, unit.recurrent, (torch.ones(1, 1), torch.zeros(1, 1)), unit.threshold)
    fired = 0.75 + 0.25 * math.tanh(2)
    assert float(e.detach()) == pytest.approx(fired) and float(c_new.detach()) == pytest.approx(fired - 0.3)
    assert e2 is e


def test_egru_step_jacobian_is_contracting():
    # ∂c[t]/∂c[t−1] = u·(1 − ϑ·γ·max(0, 1 − |ĉ − ϑ|)) with no recurrent weights: a firing unit
    # with ĉ = ϑ (largest pseudo-derivative) still shrinks the gradient; the EGU's reset
    # (u − o − ĉ·o') would give 0.75 − 1 − 0.3·0.7 = −0.46 here and below −1 for u → 0.
    unit = EGRU(1, 1, theta_init=0.3)
    with torch.no_grad():
        unit.recurrent.weight.zero_()
        unit.recurrent.bias.zero_()
    c0 = torch.tensor([[0.3 / 0.75]], dtype=torch.float64, requires_grad=True)   # ĉ = 0.75·c0 = ϑ
    proj = torch.tensor([[math.log(3), 0.0, 0.0]], dtype=torch.float64)          # u = 0.75, z = 0
    rec = unit.recurrent.double()
    _, (c1, _) = egru_step(proj, rec, (c0, torch.zeros(1, 1, dtype=torch.float64)),
                           unit.threshold.double())
    ĉ = 0.75 * c0.item()
    c1.backward()
    assert c0.grad.item() == pytest.approx(0.75 * (1 - 0.3 * DAMPENING * max(0.0, 1 - abs(ĉ - 0.3))))


def test_thresholds_are_per_unit_trainable_and_clamped():
    unit = EGRU(5, 3, theta_init=0.4)
    assert unit.theta.requires_grad and unit.theta.shape == (3,)
    with torch.no_grad():
        unit.theta.copy_(torch.tensor([1.5, -0.2, 0.6]))
    assert unit.threshold.tolist() == pytest.approx([1.0, 0.0, 0.6])
    egu = EGU(5, 3)
    assert egu.threshold.tolist() == pytest.approx([0.3] * 3)


def test_gradients_reach_every_parameter():
    torch.manual_seed(0)
    for cls in (EGU, EGRU):
        unit = cls(12, 6, theta_init=0.1)
        x = (torch.rand(20, 4, 12) < 0.5).float()
        out = unit(x)
        assert out.shape == (20, 4, 6)
        assert (out != 0).any() and (out == 0).any()                # sparse, but not silent
        (out * torch.randn_like(out)).sum().backward()
        for name, p in unit.named_parameters():
            assert p.grad is not None and p.grad.abs().sum() > 0, (cls.__name__, name)


def test_egru_parameter_layout():
    unit = EGRU(10, 4)
    assert unit.linear.in_features == 10 and unit.linear.out_features == 12
    assert unit.recurrent.in_features == 4 and unit.recurrent.out_features == 12
    assert sum(p.numel() for p in unit.parameters()) == 10 * 12 + 12 + 4 * 12 + 12 + 4
    egu = EGU(10, 4)
    assert egu.linear.out_features == 8
    assert sum(p.numel() for p in egu.parameters()) == 10 * 8 + 8 + 4     # a third of EGRU's, plus ϑ


def test_dropout_acts_on_the_output_not_the_recurrence():
    torch.manual_seed(1)
    unit = EGRU(8, 16, theta_init=0.05, dropout=0.5)
    x = (torch.rand(10, 3, 8) < 0.5).float()
    unit.eval()
    clean, rec_eval = unit(x, return_recurrent_input=True)
    unit.train()
    dropped, rec_train = unit(x, return_recurrent_input=True)
    assert torch.equal(rec_eval, rec_train)                     # the loop saw the same events
    kept = dropped != 0
    assert torch.allclose(dropped[kept], 2 * clean[kept])
    assert (clean[~kept] != 0).any()                            # some events were dropped
