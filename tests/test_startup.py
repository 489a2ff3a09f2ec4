"""The pipeline's start-up cancelled by initial states (quantize/startup.py): worked by
hand, and on a quantized network run by the reference (Lava runs the same integers: every
Lava test of a quantized network compares them)."""
import numpy as np
import pytest
import torch

from eevact.quantize.ir import LIF, LIReadout
from eevact.quantize.startup import start_state
from eevact.sim.reference import run_reference


def test_start_state_by_hand():
    # bias 100, keep 2048 (α = 0.5), 3 steps to 0: v(1) = −200 (its decay −100 plus 100 is 0),
    # v(0) = −600 (decay −300 + 100 = −200), v_init = −1400 (decay −700 + 100 = −600)
    assert start_state(100, 2048, 3) == (-1400, [-600, -200, 0])
    # a negative bias needs a positive start: 523·3000 >> 12 = 383, 383 − 37 = 346, …
    assert start_state(-37, 3000, 5) == (523, [346, 216, 121, 51, 0])
    # no memory (keep 0): the start does not matter, the bias is the state
    assert start_state(5, 0, 2) == (0, [5, 5])
    assert start_state(7, 1000, 0) == (0, [])


def test_every_layer_is_at_zero_when_its_first_input_arrives(active_tiny_model):
    """After the quantizer's start states, each PLIF layer's membrane is exactly 0 at step
    L − 1 (L: its latency, the step before its first input), and so are the readout's v, S
    and M: from step L on the integer network counts what the float network counts from 0."""
    from eevact.quantize.convert import quantize_checkpoint

    root, data, model_path, model, encoding = active_tiny_model
    net, _ = quantize_checkpoint(model_path)
    assert net.metadata["quantization"]["startup"]["lif_channels"] > 0
    latency = net.latency()
    frames = torch.randint(0, 4, (12, 2, *net.nodes["input"].shape))
    trace = run_reference(net, frames, record=True).trace
    shifted = 0
    for name, node in net.nodes.items():
        if isinstance(node, LIF):
            L = latency[name]
            v_init = np.broadcast_to(np.asarray(node.v_init).reshape(-1, *([1] * (len(node.shape) - 1))),
                                     node.shape)
            moved = torch.from_numpy(np.ascontiguousarray(v_init != 0))
            assert (trace[name]["v"][L - 1][:, moved] == 0).all(), name
            assert (trace[name]["s"][:L] == 0).all(), name  # nothing fires before the input
            shifted += int(moved.sum())
    assert shifted > 0
    # the fixture's readout has no bias: give it one (and a mean level) and cancel again
    from eevact.quantize.startup import cancel_startup

    ro = net.nodes["readout.li"]
    ro.bias = np.arange(ro.n_classes, dtype=np.int64) * 3001 - 15000
    ro.vth_mean, ro.mean_on = 5000, 1
    cancel_startup(net)
    assert isinstance(ro, LIReadout) and np.count_nonzero(ro.v_init) >= ro.n_classes - 1
    trace = run_reference(net, frames, record=True).trace
    L = latency["readout.li"]
    for var, before in (("v", L - 2), ("S", L - 3)):  # S(L−2) = S(L−1) − v(L−1) = 0 as well
        assert (trace["readout.li"][var][L - 1] == 0).all(), var
        assert (trace["readout.li"][var][before] != 0).any(), var  # it did move before
    assert int(ro.M_init) == -5000 * L
