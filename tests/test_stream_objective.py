"""The objective of training for the trigger (train/stream_objective.py), worked out by hand
on tiny membranes, and the background class dropped from a saved readout."""
import math

import pytest
import torch

from eevact.errors import InputError
from eevact.train.losses import make_loss
from eevact.train.stream_objective import StreamTraining, drop_background, rest_hinge, stream_loss


def ce(logits, label):
    return -math.log(math.exp(logits[label]) / sum(math.exp(x) for x in logits))


# (T=4, B=2, n=2): window 0 an action of class 1 from step 2 (steps 0, 1 idle before it);
# window 1 a rest window (label -1, onset = T)
V = torch.tensor([[[0.5, -1.0], [2.0, 1.0]],
                  [[-0.5, 1.5], [0.0, -3.0]],
                  [[1.0, 3.0], [-1.0, 0.5]],
                  [[0.0, 2.0], [3.0, 0.0]]])
LABELS = torch.tensor([1, -1])
LENGTHS = torch.tensor([4, 4])
ONSETS = torch.tensor([2, 4])


def test_rest_hinge_by_hand():
    rest = torch.tensor([[True, True], [True, True], [False, True], [False, True]])
    # rest steps: (0,0) [0.5,-1] -> 0.25; (1,0) [-0.5,1.5] -> 2.25; window 1: [2,1] -> 5,
    # [0,-3] -> 0, [-1,0.5] -> 0.25, [3,0] -> 9; mean over the 6 steps
    assert rest_hinge(V, rest).item() == pytest.approx((0.25 + 2.25 + 5 + 0 + 0.25 + 9) / 6)
    assert rest_hinge(V, torch.zeros_like(rest)).item() == 0.0


def test_hinge_objective_by_hand():
    fn = stream_loss(make_loss("cem"), StreamTraining(rest="hinge", rest_weight=2.0), n_classes=2)
    parts = fn(V, LABELS, LENGTHS, ONSETS)
    action = ce([0.5, 2.5], 1)          # window 0, steps 2 and 3: mean [0.5, 2.5]
    rest = (0.25 + 2.25 + 5 + 0 + 0.25 + 9) / 6     # the pre-onset steps and the rest window
    assert parts["action"].item() == pytest.approx(action, rel=1e-6)
    assert parts["rest"].item() == pytest.approx(rest, rel=1e-6)
    assert parts["loss"].item() == pytest.approx(action + 2.0 * rest, rel=1e-6)


def test_background_objective_by_hand():
    # three classes in training: the third (index 2) is the background
    v = torch.cat([V, torch.zeros(4, 2, 1)], dim=2)
    v[:, 1, 2] = 4.0
    parts = stream_loss(make_loss("cem"), StreamTraining(rest="background"), n_classes=2)(
        v, LABELS, LENGTHS, ONSETS)
    # window 0 from its onset: mean [0.5, 2.5, 0] -> class 1; window 1 over all steps:
    # mean [1.0, -0.375, 4] -> class 2
    expected = (ce([0.5, 2.5, 0.0], 1) + ce([1.0, -0.375, 4.0], 2)) / 2
    assert parts["loss"].item() == pytest.approx(expected, rel=1e-6)


def test_none_objective_is_the_paper_loss_from_the_onset():
    parts = stream_loss(make_loss("cem"), StreamTraining(rest="none"), 2)(V[:, :1], LABELS[:1],
                                                                          LENGTHS[:1], ONSETS[:1])
    assert parts["loss"].item() == pytest.approx(ce([0.5, 2.5], 1), rel=1e-6)
    assert StreamTraining(rest="none").rest_windows == 0.0


def test_drop_background_keeps_the_first_classes():
    state = {"readout.linear.weight": torch.arange(12.0).view(3, 4), "readout.linear.bias": torch.tensor([1., 2, 3]),
             "readout.li.raw_alpha": torch.tensor([4., 5, 6]), "other": torch.ones(2)}
    out = drop_background(state, 2)
    assert out["readout.linear.weight"].tolist() == [[0, 1, 2, 3], [4, 5, 6, 7]]
    assert out["readout.linear.bias"].tolist() == [1, 2] and out["readout.li.raw_alpha"].tolist() == [4, 5]
    assert out["other"] is state["other"]


def test_settings_checked():
    with pytest.raises(InputError, match="rest objective"):
        StreamTraining(rest="zero").check(1000, 2)
    with pytest.raises(InputError, match="rest_weight"):
        StreamTraining(rest_weight=-1).check(1000, 2)
    with pytest.raises(InputError, match="max_lead_ms"):
        StreamTraining(max_lead_ms=999).check(1000, 2)
    assert StreamTraining().lead_us(1_000_000, 2000) == 500_000
    assert StreamTraining(max_lead_ms=120).lead_us(1_000_000, 2000) == 120_000


def test_train_cli_offers_every_rest_objective():
    import argparse

    from eevact.train.cli import add_train_arguments
    from eevact.train.stream_objective import REST_OBJECTIVES

    p = argparse.ArgumentParser()
    add_train_arguments(p)
    rest = next(a for a in p._actions if a.dest == "rest")
    assert tuple(rest.choices) == REST_OBJECTIVES
