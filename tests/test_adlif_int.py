"""The adLIF in integers: the IR rule by hand, Lava against the reference, the quantizer,
and the float-vs-integer error of one layer.

The rule (``eevact.quantize.ir.ADLIF``), ``mulshift(x, k, n) = sign(x·k)·(|x·k| >> n)``::

    v̂  = clip(mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + (a << 6) + bias, ±(2²³−1))
    s  = v̂ > (vth << 6)
    c  = v̂ if same_step else v
    w' = clip(mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15) + kb·s, ±(2²³−1))
    v' = 0 where s, else v̂

Both twins (torch ``eevact.sim.rules.adlif.adlif_step``, numpy
``eevact.deploy.adlif.models.adlif_step``) are held to the same hand-worked numbers.
"""
import math

import numpy as np
import pytest
import torch

from eevact.deploy.adlif import models as np_adlif
from eevact.quantize.ir import ADLIF, STATE_MAX, Conv, Dense, Flatten, Input, IntNetwork, LIReadout
from eevact.sim.lava_runner import run_lava
from eevact.sim.reference import run_reference
from eevact.sim.rules.adlif import ADLIFConstants, ADLIFState, adlif_step
from eevact.sim.verify import compare_traces


def _both_twins(node: ADLIF, inputs, v0=None, w0=None):
    """Runs the torch and the numpy step over ``inputs`` (one row per step, neurons along
    the row) and returns the (identical) list of (s, v, w) per step."""
    n = len(inputs[0])
    v0 = [0] * n if v0 is None else v0
    w0 = [0] * n if w0 is None else w0
    consts = ADLIFConstants.of(node)
    state = ADLIFState(torch.tensor([v0]), torch.tensor([w0]))
    v, w = np.array(v0, dtype=np.int64), np.array(w0, dtype=np.int64)
    full = {k: np.broadcast_to(np.asarray(getattr(node, k), dtype=np.int64), (n,)).copy()
            for k in ("dv", "dw", "ka", "kb", "bias")}
    out = []
    for a in inputs:
        s_t, state = adlif_step(torch.tensor([a]), state, consts)
        s_n, v, w = np_adlif.adlif_step(np.array(a), v, w, full["dv"], full["dw"], full["ka"],
                                        full["kb"], full["bias"], np.array([node.vth]),
                                        np.array([node.same_step]))
        torch_row = (s_t[0].tolist(), state.v[0].tolist(), state.w[0].tolist())
        numpy_row = (s_n.astype(int).tolist(), v.tolist(), w.tolist())
        assert torch_row == numpy_row
        out.append(torch_row)
    return out


# dv = 1024 (keep 3072), dw = 512 (keep 3584), ka = 1000 (1000/2¹⁵ ≈ 0.0305), kb = 5000,
# bias = 10, vth = 100 (compared as 6400); inputs a = 50, 60, 40, 0, 0 (a << 6 = 3200,
# 3840, 2560, 0, 0); start v = w = 0.
HAND = dict(shape=(1,), dv=np.array([1024]), dw=np.array([512]), ka=np.array([1000]),
            kb=np.array([5000]), bias=np.array([10]), vth=100)
HAND_INPUT = [[50], [60], [40], [0], [0]]


def test_rule_by_hand_paper_order():
    node = ADLIF(**HAND, same_step=0)
    got = _both_twins(node, HAND_INPUT)
    # t0: v̂ = 0 − 0 + 3200 + 10 = 3210 (no spike); c = v = 0 → w = 0
    # t1: mulshift(3210, 3072) = 9861120 >> 12 = 2407; v̂ = 2407 + 3840 + 10 = 6257 ≤ 6400
    #     c = v = 3210: 3210·1000 >> 15 = 3210000/32768 = 97.96 → 97; w = 0 + 97 = 97
    # t2: 6257·3072 >> 12 = 4692; 97·1024 >> 12 = 24; v̂ = 4692 − 24 + 2560 + 10 = 7238
    #     > 6400: spike. c = v = 6257 (the last step's): 6257000 >> 15 = 190;
    #     97·3584 >> 12 = 84; w = 84 + 190 + kb 5000 = 5274; v = 0 (reset)
    # t3: v̂ = 0 − (5274·1024 >> 12 = 1318) + 0 + 10 = −1308; c = v = 0;
    #     w = 5274·3584 >> 12 = 4614
    # t4: v: −(1308·3072 >> 12) = −981; w term 4614·1024 >> 12 = 1153;
    #     v̂ = −981 − 1153 + 10 = −2124. c = v = −1308: −1308000/32768 = −39.9 → −39
    #     (toward zero; a floor shift would give −40); w = (4614·3584 >> 12 = 4037) − 39 = 3998
    assert got == [([0], [3210], [0]), ([0], [6257], [97]), ([1], [0], [5274]),
                   ([0], [-1308], [4614]), ([0], [-2124], [3998])]


def test_rule_by_hand_same_step_order():
    node = ADLIF(**HAND, same_step=1)
    got = _both_twins(node, HAND_INPUT)
    # t0: v̂ = 3210; c = v̂ = 3210 → 97; w = 97
    # t1: 2407 − (97·1024 >> 12 = 24) + 3840 + 10 = 6233 ≤ 6400; c = 6233: 6233000 >> 15
    #     = 190; w = (97·3584 >> 12 = 84) + 190 = 274
    # t2: 6233·3072 >> 12 = 4674; 274·1024 >> 12 = 68; v̂ = 4674 − 68 + 2560 + 10 = 7176:
    #     spike. c = v̂ = 7176 (before the reset): 7176000 >> 15 = 218;
    #     w = (274·3584 >> 12 = 239) + 218 + 5000 = 5457; v = 0
    # t3: v̂ = −(5457·1024 >> 12 = 1364) + 10 = −1354; c = −1354: −1354000/32768 = −41.3 → −41
    #     (toward zero, not −42); w = (5457·3584 >> 12 = 4774) − 41 = 4733
    # t4: −1354·3072/4096 = −1015.5 → −1015 (not −1016); 4733·1024 >> 12 = 1183;
    #     v̂ = −1015 − 1183 + 10 = −2188; c = −2188 → −66.8 → −66;
    #     w = (4733·3584 >> 12 = 4141) − 66 = 4075
    assert got == [([0], [3210], [97]), ([0], [6233], [274]), ([1], [0], [5457]),
                   ([0], [-1354], [4733]), ([0], [-2188], [4075])]


def test_rule_saturates_both_states_by_hand():
    # three neurons, same_step = 1, dv = 0 (keep_v 4096, no w term in v̂), dw = 0 (keep_w 4096)
    node = ADLIF(shape=(3,), dv=np.array([0, 0, 0]), dw=np.array([0, 0, 0]),
                 ka=np.array([-2048, 0, 2047]), kb=np.array([0, STATE_MAX, 0]),
                 bias=np.array([0, 0, 0]), vth=1000, same_step=1)
    got = _both_twins(node, [[-100000, 200000, 0]], v0=[-8388000, 0, -8388000],
                      w0=[0, 8000000, -8000000])
    # n0: v̂ = −8388000 − 6400000 → clipped to −8388607; c = v̂:
    #     mulshift(−8388607, −2048, 15) = 8388607·2048/32768 = 524287.94 → 524287 = w
    # n1: v̂ = 200000 << 6 = 12800000 → clipped to 8388607 > 64000: spike, v = 0;
    #     w = 8000000 + 0 + kb 8388607 → clipped to 8388607
    # n2: v̂ = −8388000 (no spike); mulshift(−8388000, 2047, 15) = −17170236000/32768
    #     = −523994.3 → −523994; w = −8000000 − 523994 → clipped to −8388607
    assert got == [([0, 1, 0], [-STATE_MAX, 0, -8388000], [524287, STATE_MAX, -STATE_MAX])]


def test_per_channel_params_broadcast_over_a_conv_layer():
    # (C, H, W) = (2, 1, 2): channel 0 keeps v (dv 0), channel 1 halves it (dv 2048)
    node = ADLIF(shape=(2, 1, 2), dv=np.array([0, 2048]), dw=np.array([0, 0]),
                 ka=np.array([0, 0]), kb=np.array([0, 0]), bias=np.array([1, -1]), vth=1000)
    consts = ADLIFConstants.of(node)
    state = ADLIFState(torch.tensor([[[[100, -101]], [[100, -101]]]]), torch.zeros(1, 2, 1, 2, dtype=torch.int64))
    _, state = adlif_step(torch.zeros(1, 2, 1, 2, dtype=torch.int64), state, consts)
    # channel 0: v + 1 = [101, −100]; channel 1: 100·2048 >> 12 = 50, −101·2048/4096 = −50.5
    # → −50 (toward zero); minus 1: [49, −51]
    assert state.v.tolist() == [[[[101, -100]], [[49, -51]]]]


# --- Lava against the reference ------------------------------------------------------------

def _readout(n_in: int, rng) -> dict:
    return {"dense_out": Dense(rng.integers(-20, 21, size=(3, n_in))),
            "readout": LIReadout(3, np.array([100, 200, 300]), np.array([0, 5, -5]), 0, 0)}


def _net(nodes: dict) -> IntNetwork:
    names = list(nodes)
    return IntNetwork(nodes=nodes, edges=list(zip(names, names[1:])), dt_us=1000,
                      class_names=["a", "b", "c"])


def _random_params(rng, n: int) -> dict:
    """Per-neuron or per-channel parameters spanning their ranges; the first entry has a
    huge ``kb``, so its ``w`` saturates after a few spikes, the second a negative ``kb``."""
    kb = rng.integers(-20000, 300000, size=n)
    kb[0], kb[1] = 4000000, -1500000
    return dict(dv=rng.integers(100, 4096, size=n), dw=rng.integers(0, 300, size=n),
                ka=rng.integers(-2048, 2048, size=n), kb=kb,
                bias=rng.integers(-3000, 8000, size=n))


def _check_lava_against_reference(net: IntNetwork, frames: np.ndarray, neuron: str):
    lava = run_lava(net, frames)
    ref = run_reference(net, torch.as_tensor(frames)[:, None], record=True)
    result = compare_traces(ref.trace, lava.trace, order=net.topological_order())
    assert result["bit_exact"], result["first_divergence"]
    assert result["per_node"][neuron]["values_compared"] == 3 * frames.shape[0] * \
        math.prod(net.nodes[neuron].shape)
    s, v, w = (ref.trace[neuron][k][:, 0] for k in ("s", "v", "w"))
    assert int(s.sum()) > 0
    saturated = int(((v.abs() == STATE_MAX) | (w.abs() == STATE_MAX)).sum())
    assert saturated > 0
    return s, v, w


@pytest.mark.parametrize("same_step", [0, 1])
def test_dense_adlif_on_lava_matches_the_reference(same_step):
    rng = np.random.default_rng(10 + same_step)
    n = 8
    nodes = {"input": Input((1, 1, 6), max_count=3), "flat": Flatten((1, 1, 6)),
             "dense": Dense(rng.integers(-128, 128, size=(n, 6)), weight_exp=0, num_message_bits=2),
             "adlif": ADLIF(shape=(n,), vth=40, same_step=same_step, **_random_params(rng, n)),
             **_readout(n, rng)}
    frames = rng.integers(0, 4, size=(40, 1, 1, 6))
    s, v, w = _check_lava_against_reference(_net(nodes), frames, "adlif")
    assert int(s.sum(dim=0).gt(0).sum()) >= n // 2   # most neurons fire


@pytest.mark.parametrize("same_step", [0, 1])
def test_conv_adlif_per_channel_on_lava_matches_the_reference(same_step):
    rng = np.random.default_rng(20 + same_step)
    C = 3
    nodes = {"input": Input((2, 4, 5), max_count=3),
             "conv": Conv(rng.integers(-128, 128, size=(C, 2, 3, 3)), stride=(1, 1),
                          padding=(1, 1), in_shape=(2, 4, 5), out_shape=(C, 4, 5)),
             "adlif": ADLIF(shape=(C, 4, 5), vth=60, same_step=same_step, **_random_params(rng, C)),
             "flat": Flatten((C, 4, 5)), **_readout(C * 20, rng)}
    frames = rng.integers(0, 4, size=(30, 2, 4, 5))
    s, v, w = _check_lava_against_reference(_net(nodes), frames, "adlif")
    assert all(int(s[:, c].sum()) > 0 for c in range(C))   # every channel fires
