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


def _random_start(rng, n: int) -> dict:
    """Non-zero initial states ``v_init``, ``w_init`` (per neuron or per channel)."""
    return dict(v_init=rng.integers(-20000, 20000, size=n), w_init=rng.integers(-3000, 3000, size=n))


def _check_lava_against_reference(net: IntNetwork, frames: np.ndarray, neuron: str):
    lava = run_lava(net, frames)
    ref = run_reference(net, torch.as_tensor(frames)[:, None], record=True)
    result = compare_traces(ref.trace, lava.trace, order=net.topological_order())
    assert result["bit_exact"], result["first_divergence"]
    # both started at (v_init, w_init): step 0 (a = 0, the synapse delays) is the numpy
    # twin's step from there, which differs from its step from 0
    node = net.nodes[neuron]
    shape = tuple(node.shape)

    def full(x):
        x = np.asarray(x, dtype=np.int64)
        return np.broadcast_to(x.reshape(-1, *([1] * (len(shape) - 1))) if x.ndim else x, shape)

    params = [full(getattr(node, k)) for k in ("dv", "dw", "ka", "kb", "bias")]
    args = (*params, np.array([node.vth]), np.array([node.same_step]))
    _, v0, w0 = np_adlif.adlif_step(np.zeros(shape), full(node.v_init), full(node.w_init), *args)
    _, v_zero, _ = np_adlif.adlif_step(np.zeros(shape), np.zeros(shape), np.zeros(shape), *args)
    assert lava.trace[neuron]["v"][0, 0].tolist() == v0.tolist()
    assert lava.trace[neuron]["w"][0, 0].tolist() == w0.tolist()
    assert (v0 != v_zero).any()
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
             "adlif": ADLIF(shape=(n,), vth=40, same_step=same_step, **_random_params(rng, n),
                            **_random_start(rng, n)),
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
             "adlif": ADLIF(shape=(C, 4, 5), vth=60, same_step=same_step, **_random_params(rng, C),
                            **_random_start(rng, C)),
             "flat": Flatten((C, 4, 5)), **_readout(C * 20, rng)}
    frames = rng.integers(0, 4, size=(30, 2, 4, 5))
    s, v, w = _check_lava_against_reference(_net(nodes), frames, "adlif")
    assert all(int(s[:, c].sum()) > 0 for c in range(C))   # every channel fires


# --- the quantizer ---------------------------------------------------------------------------

def _tiny_adlif_model(order: str, streams=("ventral", "dorsal")):
    from eevact.train.network import TwoStreamNet, preset_config
    torch.manual_seed(4)
    model = TwoStreamNet(preset_config("tiny").replace(neuron="adlif", adlif_order=order,
                                                       input_size=[16, 16], common_stride=1,
                                                       streams=list(streams))).eval()
    with torch.no_grad():
        fusion = model.fusion.adlif
        fusion.alpha[0] = 0.5      # below its range: the quantizer must use the clamped 0.819
        fusion.beta[1] = 0.9999    # above its range: clamped to e^(−1/120)
        fusion.a[2] = -3.0         # clamped to −1
        fusion.b[3] = 2.5          # clamped to 2
    return model


def _quantize(model):
    from eevact.quantize.convert import quantize_model
    h, w = model.config.input_size
    encoding = {"sensor_size": [w, h], "crop_size": [w, h], "downsample": 1, "bin_us": 2000,
                "max_count": 3}
    return quantize_model(model, class_names=[f"c{i}" for i in range(10)], encoding=encoding,
                          dt_us=2000, provenance={"source": "test"})


@pytest.mark.parametrize("order", ["paper", "sparch"])
def test_quantizer_maps_a_tiny_adlif_model(order):
    from eevact.train.neurons import (ADLIF_A_RANGE, ADLIF_ALPHA_RANGE, ADLIF_B_RANGE,
                                      ADLIF_BETA_RANGE)
    model = _tiny_adlif_model(order)
    net, report = _quantize(model)
    net.validate()
    neurons = {n: node for n, node in net.nodes.items()
               if type(node).__name__ in ("LIF", "ADLIF")}
    assert neurons and all(isinstance(node, ADLIF) for node in neurons.values())
    assert set(neurons) == {"common.adlif", "fusion.adlif"} | \
        {f"{s}.{i}.adlif" for s in ("ventral", "dorsal") for i in range(4)}
    assert all(node.same_step == int(order == "sparch") for node in neurons.values())
    assert all(np.shape(node.dv) == (node.shape[0],) for node in neurons.values())  # per channel

    # fusion (Dense + adLIF), worked out here independently of the quantizer
    unit, linear = model.fusion.adlif, model.fusion.linear
    # clamped in float32, as the float unit's forward pass does
    clamp = lambda p, r: p.detach().clamp(*r).double().numpy()  # noqa: E731
    alpha, beta = clamp(unit.alpha, ADLIF_ALPHA_RANGE), clamp(unit.beta, ADLIF_BETA_RANGE)
    a, b = clamp(unit.a, ADLIF_A_RANGE), clamp(unit.b, ADLIF_B_RANGE)
    assert alpha[0] == pytest.approx(math.exp(-1 / 5)) and beta[1] == pytest.approx(math.exp(-1 / 120))
    assert (a[2], b[3]) == (-1.0, 2.0)
    w_eff = linear.weight.detach().double().numpy() * (1 - alpha)[:, None]
    s = 64 * 127 / np.abs(w_eff).max()
    assert s * 1.0 / 64 <= 2 ** 17 - 1        # the 17-bit threshold cap does not bind here
    s = 64 * math.floor(s * 1.0 / 64) / 1.0   # lowered to an exact threshold (θ = 1): s·θ = vth·64
    assert net.scales["fusion.adlif"] == pytest.approx(s, rel=1e-12)
    node = net.nodes["fusion.adlif"]
    np.testing.assert_array_equal(net.nodes["fusion.dense"].weight, np.rint(w_eff * s / 64))
    np.testing.assert_array_equal(node.dv, np.rint((1 - alpha) * 4096))
    np.testing.assert_array_equal(node.dw, np.rint((1 - beta) * 4096))
    np.testing.assert_array_equal(node.ka, np.rint((1 - beta) * a * 2 ** 15))
    np.testing.assert_array_equal(node.kb, np.rint((1 - beta) * b * s))
    np.testing.assert_array_equal(node.bias, np.rint((1 - alpha) * linear.bias.detach().double().numpy() * s))
    assert node.vth == s / 64
    r = report.layers["fusion"]
    assert r.neuron == "fusion.adlif" and r.adlif["ka"] == node.ka.tolist()
    assert r.adlif["ka_clipped"] == r.adlif["kb_saturated"] == r.biases_saturated == 0
    assert r.adlif["beta_max_error"] <= 2 ** -13 and r.alpha_max_error <= 2 ** -13

    # the common layer folds BN: weights still carry (1 − α_c) per output channel
    conv, common = net.nodes["common.conv"], model.common
    k = (common.bn.weight / torch.sqrt(common.bn.running_var + common.bn.eps)).detach().double().numpy()
    c_alpha = clamp(common.adlif.alpha, ADLIF_ALPHA_RANGE)
    w_c = common.conv.weight.detach().double().numpy() * (k * (1 - c_alpha))[:, None, None, None]
    s_c = 64 * 127 / np.abs(w_c).max()
    s_c = 64 * math.floor(s_c * float(common.adlif.theta) / 64) / float(common.adlif.theta)
    np.testing.assert_array_equal(conv.weight, np.rint(w_c * s_c / 64))

    # a valid IR runs in the reference
    frames = torch.randint(0, 4, (6, 2, 2, 16, 16))
    ref = run_reference(net, frames, record=True)
    assert ref.trace["fusion.adlif"]["w"].shape == (6, 2, 64)


@pytest.mark.parametrize("streams", [("ventral",), ("dorsal",)])
def test_quantizer_maps_single_stream_adlif_models(streams):
    net, _ = _quantize(_tiny_adlif_model("paper", streams))
    other = ({"ventral", "dorsal"} - set(streams)).pop()
    assert f"{streams[0]}.3.adlif" in net.nodes and not any(n.startswith(other) for n in net.nodes)
    assert net.predecessors("fusion.dense") == [f"{streams[0]}.flatten"]


@pytest.mark.parametrize("fusion_unit", ["egu", "egru"])
def test_adlif_layers_with_a_gated_fusion_quantize(fusion_unit):
    from eevact.quantize.ir import ADLIF as ADLIFNode
    from eevact.train.network import TwoStreamNet, preset_config
    model = TwoStreamNet(preset_config("tiny").replace(neuron="adlif", fusion_unit=fusion_unit,
                                                       input_size=[16, 16])).eval()
    net, _ = _quantize(model)
    assert isinstance(net.nodes["common.adlif"], ADLIFNode) and f"fusion.{fusion_unit}" in net.nodes


# --- float against integer, the unit alone ------------------------------------------------------

def _float_vs_int(order: str, seed: int, n: int = 64, n_in: int = 32, T: int = 200):
    """One dense adLIF layer (θ = 1, α, β, a, b drawn in their ranges by the float module)
    and its quantized twin, driven by the same random input spikes (rate 0.3): the float
    layer gets exactly the integer's current (the dequantized weights ``W_int·64/s``), so
    what differs is only the unit's arithmetic (12-bit decays, Q15 ``ka``, rounded ``kb``,
    bias, ``vth``, truncating multiplies). Returns the membrane error ``|v_int/s − v|`` (float
    units) over the steps of each neuron before its first spike disagreement (after one,
    the two trajectories reset at different steps and are no longer comparable), the
    fraction of (step, neuron) spike values that agree, and both spike counts."""
    from eevact.quantize.convert import quantize_adlif_layer
    from eevact.train.neurons import ADLIF as FloatADLIF, adlif_step as float_step
    torch.manual_seed(seed)
    unit = FloatADLIF(n, theta=1.0, order=order)
    alpha, beta, a, b = (p.detach().double().reshape(-1) for p in unit.clamped(3))
    g = torch.Generator().manual_seed(seed + 1)
    weight = torch.randn(n, n_in, generator=g, dtype=torch.float64) * 0.6
    bias = torch.randn(n, generator=g, dtype=torch.float64) * 0.1
    spikes = (torch.rand(T, n_in, generator=g) < 0.3).to(torch.int64)
    q = quantize_adlif_layer(weight.numpy(), bias.numpy(), alpha.numpy(), beta.numpy(),
                             a.numpy(), b.numpy(), 1.0, order, synapse="dense", neuron="adlif",
                             shape=(n,), max_input=1)
    s = q.report.scale
    a_int = spikes @ torch.as_tensor(q.weight).T                      # (T, n), no delay here
    x = (a_int.double() * 64 / s) / (1 - alpha) + bias                # the same current, float
    consts, state = ADLIFConstants.of(q.lif), ADLIFState.zeros(1, (n,))
    v, w = torch.zeros(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)
    v_int, v_float, s_int, s_float = [], [], [], []
    for t in range(T):
        s_f, (v, w) = float_step(x[t], (v, w), alpha, beta, a, b, 1.0, order)
        s_i, state = adlif_step(a_int[t][None], state, consts)
        v_int.append(state.v[0].double() / s)
        v_float.append(v.clone())
        s_int.append(s_i[0])
        s_float.append(s_f.to(torch.int64))
    v_int, v_float, s_int, s_float = map(torch.stack, (v_int, v_float, s_int, s_float))
    differ = s_int != s_float
    first = torch.where(differ.any(0), differ.to(torch.int64).argmax(0), torch.full((n,), T))
    before = torch.arange(T)[:, None] < first[None]
    err = (v_int - v_float).abs()[before]
    return float(err.max()), float(err.mean()), float((~differ).double().mean()), \
        int(s_float.sum()), int(s_int.sum())


@pytest.mark.parametrize("order", ["paper", "sparch"])
def test_float_and_integer_adlif_agree(order):
    # Measured (seeds 0-2, both orders, docs/units.md "adLIF in integers"): membrane error
    # at most 0.0167 θ (mean 0.0013 θ) before the first spike disagreement, spike agreement
    # ≥ 99.8 %, spike counts within 3 of ~250-370. The error is mostly the 12-bit decays:
    # dw = rint((1 − β)·4096) is only 33…135, so w's input rate (1 − β) is off by up to
    # 0.5/33 = 1.5 %; with the float unit given the integer's own rounded parameters the
    # error drops to ≤ 0.005 θ (the truncating multiplies, 1/s ≈ 4·10⁻⁵ θ per step,
    # accumulated over w's 30-120-step time constant). Bounds: about twice the measurement.
    for seed in range(3):
        err_max, err_mean, agree, n_float, n_int = _float_vs_int(order, seed)
        assert err_max < 0.03 and err_mean < 0.003
        assert agree > 0.995
        assert n_float > 200 and abs(n_float - n_int) <= 0.02 * n_float


def test_quantized_adlif_network_on_lava_matches_the_reference():
    """End to end: a small two-stream adLIF model (sparch order), quantized, then run on Lava
    and in the reference for 30 steps: every trace bit-exact, with every adLIF layer firing.
    BN gain 4 and bias 2θ, fusion weights ×3 and bias 2θ: adaptation and the (1 − α) input
    factor hold a membrane well below its bias, and with less (gain 3, bias 0.2 θ) the
    stream and fusion layers stay silent. Measured with the reference: the sparsest layer,
    fusion.adlif, fires 15 times; dorsal.0 19, ventral.0 87, common 799."""
    from eevact.sim.verify import silent_nodes, trace_activity
    from eevact.train.network import NetworkConfig, TwoStreamNet
    torch.manual_seed(7)
    config = NetworkConfig(n_classes=3, input_size=(6, 6), common=2, ventral=(2,), dorsal=(2,),
                           kernel=3, fusion=4, neuron="adlif", adlif_order="sparch")
    model = TwoStreamNet(config).eval()
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.weight.fill_(4.0)
                m.bias.fill_(2.0)
        model.fusion.linear.weight.mul_(3.0)
        model.fusion.linear.bias.fill_(2.0)
    net, _ = _quantize_small(model)
    frames = np.random.default_rng(3).integers(0, 4, size=(30, 2, 6, 6))
    ref = run_reference(net, torch.as_tensor(frames)[:, None], record=True)
    activity = trace_activity(ref.trace, net.topological_order(), inputs=[net.input_name])
    spiking = {n: a["events"] for n, a in activity.items() if a["spiking"]}
    assert sorted(spiking) == ["common.adlif", "dorsal.0.adlif", "fusion.adlif", "ventral.0.adlif"]
    assert not silent_nodes(activity) and min(spiking.values()) >= 10, spiking
    lava = run_lava(net, frames)
    result = compare_traces(ref.trace, lava.trace, order=net.topological_order())
    assert result["bit_exact"], result["first_divergence"]


def _quantize_small(model):
    from eevact.quantize.convert import quantize_model
    h, w = model.config.input_size
    encoding = {"sensor_size": [w, h], "crop_size": [w, h], "downsample": 1, "bin_us": 2000,
                "max_count": 3}
    return quantize_model(model, class_names=["a", "b", "c"], encoding=encoding, dt_us=2000,
                          provenance={})
