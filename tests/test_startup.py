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


# --- adLIF, EGU, EGRU ------------------------------------------------------------------------

def _adlif(same_step: int):
    from eevact.quantize.ir import ADLIF
    # keep_v = 4096 − dv = 2048, keep_w = 4096 − dw = 3072, ka = 1024 (1/32 in Q15)
    return ADLIF((1,), dv=np.array([2048]), dw=np.array([1024]), ka=np.array([1024]),
                 kb=np.array([500]), bias=np.array([100]), vth=10, same_step=same_step)


def test_adlif_same_step_start_by_hand():
    from eevact.quantize.startup import adlif_start
    # Two steps back from (v̂, w) = (0, 0) at step 1, each exact (c = v̂ is known):
    #   step 1: w(0) = undecay(0 − ms(0, ka)) = 0; v(0) = undecay(0 + ms(0, 2048) − 100, 2048) = −200
    #   step 0: ms(−200, 1024, 15) = −(204800 >> 15) = −6, so w(−1) = undecay(0 + 6, 3072) =
    #           ceil(6·4096/3072) = 8; ms(8, 2048, 12) = 4, v(−1) = undecay(−200 + 4 − 100, 2048) = −592
    #   forward: v̂ = −296 − 4 + 100 = −200, w = (8·3072 >> 12) − 6 = 0; then v̂ = −100 + 100 = 0, w = 0
    v, w, ok = adlif_start(_adlif(1), 2)
    assert (v.tolist(), w.tolist(), ok.tolist()) == ([-592], [8], [True])


def test_adlif_paper_order_start_by_hand():
    from eevact.quantize.startup import adlif_start
    # c = v (the previous membrane) couples the two equations; each round solves w for the
    # last v, then v for that w:
    #   step 1 from (0, 0): round 0 w = 0, v = undecay(−100, 2048) = −200, but then
    #     w' = ms(−200, 1024, 15) = −6 ≠ 0; round 1 w = undecay(6, 3072) = 8,
    #     v = undecay(ms(8, 2048) − 100 = −96, 2048) = −192: v̂ = −96 − 4 + 100 = 0 and
    #     w' = 6 + ms(−192, 1024, 15) = 6 − 6 = 0, exact: (v, w)(0) = (−192, 8)
    #   step 0 to (−192, 8): round 0 w = undecay(8 + 6, 3072) = 19, v = undecay(−192 + 9 − 100)
    #     = −566, w' = 14 + ms(−566, 1024, 15) = 14 − 17 = −3 ≠ 8; round 1 w = undecay(8 + 17) = 34,
    #     v = undecay(−192 + 17 − 100, 2048) = −550: v̂ = −275 − 17 + 100 = −192,
    #     w' = 25 + ms(−550, 1024, 15) = 25 − 17 = 8, exact
    v, w, ok = adlif_start(_adlif(0), 2)
    assert (v.tolist(), w.tolist(), ok.tolist()) == ([-550], [34], [True])


def test_adlif_start_that_would_spike_stays_at_zero():
    from eevact.quantize.startup import adlif_start
    node = _adlif(1)
    node.bias = np.array([-700])  # the start must lie above 0: v(0) = 1400 > vth << 6 = 640
    v, w, ok = adlif_start(node, 2)
    assert (v.tolist(), w.tolist(), ok.tolist()) == ([0], [0], [False])


def _egu(gate: int, bias_z, vth):
    from eevact.quantize.ir import EGU
    n = len(bias_z)
    # a flat gate table: σ(x) = gate for every x, so the bias-only blend is known by hand
    return EGU(n, gate_lo=0, gate_shift=4, gate_table=np.array([gate, gate]),
               bias_u=np.zeros(n, np.int64), bias_z=np.array(bias_z), vth=np.array(vth))


def _egru(gate: int, candidate: int, vth):
    from eevact.quantize.ir import EGRU
    n = len(vth)
    zero = np.zeros(n, np.int64)
    # flat tables: g_u = g_r = gate, z = tanh(·) = candidate whatever the pre-activation
    return EGRU(n, gate_lo=0, gate_shift=4, gate_table=np.array([gate, gate]), tanh_lo=0,
                tanh_shift=4, tanh_table=np.array([candidate, candidate]), bias_u=zero,
                bias_r=zero, bias_z=zero, bias_hz=zero, vth=np.array(vth))


def test_gated_start_by_hand():
    from eevact.quantize.startup import gated_start
    # g = 3000, z = 1000: c' = (3000·c + 1096·1000 + 2048) >> 12. Back from c(1) = 0:
    #   c(0) = rint(−1096000/3000) = rint(−365.33) = −365: (−1095000 + 1098048) >> 12 = 0
    #   c(−1) = rint((−365·4096 − 1096000)/3000) = rint(−863.68) = −864:
    #           (−2592000 + 1098048) >> 12 = floor(−364.7) = −365
    for node in (_egu(3000, [1000], [10 ** 6]), _egru(3000, 1000, [10 ** 6])):
        c, ok = gated_start(node, 2)
        assert (c.tolist(), ok.tolist()) == ([-864], [True]), type(node).__name__
    # z = −1000 needs a positive start: c(0) = +365 ≥ vth = 300 would send an event; a shut
    # gate (g = 0) forgets any start (c' = z): both stay at 0
    assert gated_start(_egu(3000, [-1000], [300]), 2)[1].tolist() == [False]
    c, ok = gated_start(_egu(0, [5, 0], [10 ** 6, 10 ** 6]), 3)
    assert (c.tolist(), ok.tolist()) == ([0, 0], [False, True])  # z = 0: nothing to cancel


def _tiny_variant(neuron: str, fusion_unit: str, order: str = "paper"):
    """An untrained tiny model of a variant with non-zero biases everywhere (so that every
    layer has a start-up to cancel), quantized."""
    from eevact.quantize.convert import quantize_model
    from eevact.train.network import TwoStreamNet, preset_config

    torch.manual_seed(7)
    model = TwoStreamNet(preset_config("tiny").replace(
        neuron=neuron, fusion_unit=fusion_unit, adlif_order=order, input_size=[8, 8],
        common_stride=1)).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, (torch.nn.BatchNorm2d, torch.nn.Linear)) and m.bias is not None:
                m.bias.uniform_(-0.4, 0.4)
    encoding = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 1, "bin_us": 2000,
                "max_count": 3}
    net, _ = quantize_model(model, class_names=[f"c{i}" for i in range(model.config.n_classes)],
                            encoding=encoding, dt_us=2000, provenance={})
    return net


@pytest.mark.parametrize("neuron, fusion_unit, order", [
    ("adlif", "dense", "paper"), ("adlif", "dense", "sparch"), ("plif", "egu", "paper"),
    ("plif", "egru", "paper")])
def test_own_units_are_at_zero_when_their_first_input_arrives(neuron, fusion_unit, order):
    """On a quantized tiny network of each variant, run by the reference on random input:
    every adLIF channel and EGU/EGRU unit the quantizer moved is at 0 at step L − 1 (adLIF in
    the paper's order within ADLIF_TOLERANCE) and sent nothing before step L."""
    from eevact.quantize.ir import ADLIF, EGRU, EGU
    from eevact.quantize.startup import ADLIF_TOLERANCE

    net = _tiny_variant(neuron, fusion_unit, order)
    stats = net.metadata["quantization"]["startup"]
    latency = net.latency()
    frames = torch.randint(0, 4, (10, 2, *net.nodes["input"].shape))
    trace = run_reference(net, frames, record=True).trace
    moved = 0
    for name, node in net.nodes.items():
        L = latency[name]
        if isinstance(node, ADLIF):
            tol = 0 if node.same_step else ADLIF_TOLERANCE
            start = np.broadcast_to(np.asarray(node.v_init).reshape(-1, *([1] * (len(node.shape) - 1))),
                                    node.shape)
            mask = torch.from_numpy(np.ascontiguousarray(start != 0))
            for var in ("v", "w"):
                assert trace[name][var][L - 1][:, mask].abs().max() <= tol, (name, var)
            assert (trace[name]["s"][:L][:, :, mask] == 0).all(), name
            moved += int(np.count_nonzero(node.v_init))   # channels, as the stats count
        elif isinstance(node, (EGU, EGRU)):
            mask = torch.from_numpy(node.c_init != 0)
            assert (trace[name]["c"][L - 1][:, mask] == 0).all(), name
            assert (trace[name]["e"][:L][:, :, mask] == 0).all(), name
            moved += int(mask.sum())
    assert moved > 0
    kind = "adlif" if neuron == "adlif" else fusion_unit
    total = stats[f"{kind}_channels" if kind == "adlif" else f"{kind}_units"]
    assert total > stats[f"{kind}_kept_zero"] and moved <= total
