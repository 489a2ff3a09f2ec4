"""CEM, TET and Comb losses against values computed by hand on tiny two-class membranes."""
import math

import pytest
import torch

from eevact.errors import InputError
from eevact.train.losses import (DEFAULT_TET_EVERY, LOSSES, cem_loss, comb_loss, make_loss, mean_membrane,
                                 tet_loss, tet_steps)


def ce(logits, label):
    """−log softmax(logits)[label], by hand."""
    return -math.log(math.exp(logits[label]) / sum(math.exp(x) for x in logits))


# (T=5, B=2, n=2); sample 0 has 5 valid steps, sample 1 only 3 (steps 3, 4 are padding)
V = torch.tensor([[[1.0, 0.0], [0.0, 2.0]],
                  [[2.0, 1.0], [1.0, 0.0]],
                  [[0.0, 3.0], [4.0, 1.0]],
                  [[1.0, 1.0], [50.0, -50.0]],
                  [[5.0, 0.0], [-50.0, 50.0]]])
LABELS = torch.tensor([1, 0])
LENGTHS = torch.tensor([5, 3])


def test_cem_by_hand():
    assert torch.allclose(mean_membrane(V, LENGTHS), torch.tensor([[9 / 5, 1.0], [5 / 3, 1.0]]))
    expected = (ce([9 / 5, 1.0], 1) + ce([5 / 3, 1.0], 0)) / 2
    assert cem_loss(V, LABELS, LENGTHS).item() == pytest.approx(expected, rel=1e-6)


def test_tet_samples_every_nth_valid_step():
    # every = 2: steps 1, 3 for sample 0 (step 5 would be the next, beyond T); step 1 for sample 1
    assert tet_steps(LENGTHS, 5, 2).T.tolist() == [[False, True, False, True, False],
                                                   [False, True, False, False, False]]
    expected = ((ce([2.0, 1.0], 1) + ce([1.0, 1.0], 1)) / 2 + ce([1.0, 0.0], 0)) / 2
    assert tet_loss(V, LABELS, LENGTHS, every=2).item() == pytest.approx(expected, rel=1e-6)
    # every = 1: every valid step, padding excluded
    s0 = sum(ce(V[t, 0].tolist(), 1) for t in range(5)) / 5
    s1 = sum(ce(V[t, 1].tolist(), 0) for t in range(3)) / 3
    assert tet_loss(V, LABELS, LENGTHS, every=1).item() == pytest.approx((s0 + s1) / 2, rel=1e-6)


def test_tet_sample_shorter_than_every_uses_its_last_step():
    # every = 4: sample 0 gets step 3; sample 1 (3 steps < 4) falls back to its last step, 2
    assert tet_steps(LENGTHS, 5, 4).T.tolist() == [[False, False, False, True, False],
                                                   [False, False, True, False, False]]
    expected = (ce([1.0, 1.0], 1) + ce([4.0, 1.0], 0)) / 2
    assert tet_loss(V, LABELS, LENGTHS, every=4).item() == pytest.approx(expected, rel=1e-6)


def test_comb_is_the_sum_and_make_loss_reports_parts():
    every = 2
    cem, tet = cem_loss(V, LABELS, LENGTHS), tet_loss(V, LABELS, LENGTHS, every)
    assert comb_loss(V, LABELS, LENGTHS, every).item() == pytest.approx((cem + tet).item(), rel=1e-7)
    parts = make_loss("comb", every)(V, LABELS, LENGTHS)
    assert set(parts) == {"loss", "cem", "tet"}
    assert parts["loss"].item() == pytest.approx(cem.item() + tet.item(), rel=1e-7)
    assert set(make_loss("tet", every)(V, LABELS, LENGTHS)) == {"loss"}
    assert make_loss("cem")(V, LABELS, LENGTHS)["loss"].item() == cem.item()
    assert make_loss("tet")(V, LABELS, LENGTHS)["loss"].item() == tet_loss(V, LABELS, LENGTHS,
                                                                            DEFAULT_TET_EVERY).item()
    assert set(LOSSES) == {"cem", "tet", "comb"}


def test_padding_gets_no_gradient():
    v = V.clone().requires_grad_(True)
    (cem_loss(v, LABELS, LENGTHS) + tet_loss(v, LABELS, LENGTHS, 1)).backward()
    assert torch.all(v.grad[3:, 1] == 0) and torch.all(v.grad[:, 0] != 0)


def test_bad_names_and_intervals():
    with pytest.raises(InputError, match="mse"):
        make_loss("mse")
    with pytest.raises(InputError, match="tet_every"):
        make_loss("tet", 0)
    with pytest.raises(InputError, match="tet_every"):
        tet_loss(V, LABELS, LENGTHS, every=1.5)


def test_mean_membrane_still_importable_from_training():
    from eevact.train.training import cem_loss as cem_again, mean_membrane as again
    assert again is mean_membrane and cem_again is cem_loss


# Stream windows: the losses see only steps starts[b] <= t < lengths[b] (the action part).
STARTS = torch.tensor([2, 1])


def test_cem_and_tet_from_each_start_by_hand():
    # sample 0: steps 2, 3, 4 -> mean [(0+1+5)/3, (3+1+0)/3]; sample 1: steps 1, 2 -> [2.5, 0.5]
    assert torch.allclose(mean_membrane(V, LENGTHS, STARTS), torch.tensor([[2.0, 4 / 3], [2.5, 0.5]]))
    expected = (ce([2.0, 4 / 3], 1) + ce([2.5, 0.5], 0)) / 2
    assert cem_loss(V, LABELS, LENGTHS, STARTS).item() == pytest.approx(expected, rel=1e-6)
    # every = 2 counted from the start: sample 0 -> step 2 + 1 = 3 (5 is past T); sample 1 ->
    # step 1 + 1 = 2
    assert tet_steps(LENGTHS, 5, 2, starts=STARTS).T.tolist() == [[False, False, False, True, False],
                                                                  [False, False, True, False, False]]
    expected = (ce([1.0, 1.0], 1) + ce([4.0, 1.0], 0)) / 2
    assert tet_loss(V, LABELS, LENGTHS, every=2, starts=STARTS).item() == pytest.approx(expected, rel=1e-6)
    # every = 4: both have fewer than 4 steps from their start -> their last valid step
    assert tet_steps(LENGTHS, 5, 4, starts=STARTS).T.tolist() == [[False, False, False, False, True],
                                                                  [False, False, True, False, False]]
    parts = make_loss("comb", 2)(V, LABELS, LENGTHS, STARTS)
    assert parts["cem"].item() == pytest.approx(cem_loss(V, LABELS, LENGTHS, STARTS).item())


def test_steps_before_the_start_get_no_gradient():
    v = V.clone().requires_grad_(True)
    (cem_loss(v, LABELS, LENGTHS, STARTS) + tet_loss(v, LABELS, LENGTHS, 1, STARTS)).backward()
    assert torch.all(v.grad[:2, 0] == 0) and torch.all(v.grad[2:, 0] != 0)
    assert torch.all(v.grad[0, 1] == 0) and torch.all(v.grad[1:3, 1] != 0) and torch.all(v.grad[3:, 1] == 0)
