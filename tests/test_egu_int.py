"""The EGU in integers: the piecewise-linear rule and the EGU step against numbers worked
out by hand (torch rule and numpy ProcessModel step, each checked on its own), Lava against
the reference on small random networks, the quantizer, and the float-vs-integer error.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
from eevact.deploy.egu.models import egu_step as np_egu_step
from eevact.deploy.pwl import pwl as np_pwl, pwl_branch_free
from eevact.quantize.ir import EGU, STATE_MAX, Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.reference import run_reference
from eevact.sim.rules.egu import EGUConstants, egu_step
from eevact.sim.rules.pwl import pwl

# --- the piecewise-linear rule ---------------------------------------------------------

# knots every 2^2 = 4 from lo = -8: -8, -4, 0, 4, 8 (K = 4)
TABLE = np.array([0, 10, 30, 31, 100])
PWL_CASES = [
    (-1000, 0), (-9, 0),    # below the table: r < 0, k < 0 -> table[0]
    (-8, 0),                # at the first knot
    (-7, 2),                # r = 1, k = 0: 0 + (10·1) >> 2 = 2 (2.5 floored)
    (-5, 7),                # r = 3: (10·3) >> 2 = 7 (7.5 floored)
    (-4, 10),               # at a knot
    (-2, 20),               # r = 6, k = 1, frac 2: 10 + (20·2) >> 2 = 20
    (1, 30),                # r = 9, k = 2, frac 1: 30 + (1·1) >> 2 = 30
    (7, 82),                # r = 15, k = 3, frac 3: 31 + (69·3) >> 2 = 31 + 51 (51.75 floored)
    (8, 100), (9, 100), (10**9, 100),   # at and above the last knot: table[K]
]


@pytest.mark.parametrize("x, want", PWL_CASES)
def test_pwl_by_hand(x, want):
    assert int(pwl(torch.tensor([x]), -8, 2, torch.tensor(TABLE))[0]) == want
    assert int(np_pwl(np.array([x]), -8, 2, TABLE)[0]) == want
    assert int(pwl_branch_free(np.array([x]), -8, 2, TABLE)[0]) == want


def test_pwl_floors_a_falling_segment_toward_minus_infinity():
    # table [5, 2] from lo = 0, shift 2: x = 1 -> 5 + (-3·1) >> 2 = 5 + floor(-0.75) = 4;
    # x = 3 -> 5 + floor(-9/4) = 5 - 3 = 2; x = 2 -> 5 + floor(-6/4) = 5 - 2 = 3.
    t = np.array([5, 2])
    got = pwl(torch.tensor([1, 2, 3]), 0, 2, torch.tensor(t)).tolist()
    assert got == [4, 3, 2] == np_pwl(np.array([1, 2, 3]), 0, 2, t).tolist()


def test_pwl_three_forms_agree_on_a_sweep():
    rng = np.random.default_rng(3)
    table = np.sort(rng.integers(-5000, 5000, 33))
    table[::3] = rng.integers(-5000, 5000, table[::3].size)  # not monotone either
    x = np.arange(-700, 700)
    ref = pwl(torch.from_numpy(x), -512, 5, torch.from_numpy(table)).numpy()
    np.testing.assert_array_equal(ref, np_pwl(x, -512, 5, table))
    np.testing.assert_array_equal(ref, pwl_branch_free(x, -512, 5, table))


# --- the EGU step by hand ------------------------------------------------------------------

#: σ with knots -8, 0, 8 (shift 3): 0, 2048, 4096.
HAND = dict(gate_lo=-8, gate_shift=3, gate_table=np.array([0, 2048, 4096]))


def _both_steps(node: EGU, a_seq, c0=None, e0=None):
    """Runs the torch and the numpy step over ``a_seq`` (T, 2n); returns both (s, c, e) lists."""
    k = EGUConstants.of(node)
    n = node.n
    c_t = torch.zeros(1, n, dtype=torch.int64) if c0 is None else torch.tensor([c0])
    e_t = torch.zeros(1, n, dtype=torch.int64) if e0 is None else torch.tensor([e0])
    c_n, e_n = c_t[0].numpy().copy(), e_t[0].numpy().copy()
    out_t, out_n = [], []
    for a in a_seq:
        s, c_t, e_t = egu_step(torch.tensor([a]), c_t, e_t, k)
        out_t.append((s[0].tolist(), c_t[0].tolist(), e_t[0].tolist()))
        s, c_n, e_n = np_egu_step(np.array(a, dtype=np.int32), c_n, e_n, node.gate_lo,
                                  node.gate_shift, node.gate_table, node.bias_u, node.bias_z,
                                  node.vth, node.event_shift)
        out_n.append((s.tolist(), c_n.tolist(), e_n.tolist()))
    return out_t, out_n


def test_egu_steps_by_hand():
    node = EGU(1, **HAND, bias_u=np.array([0]), bias_z=np.array([0]), vth=np.array([1000]),
               event_shift=2)
    a_seq = [[0, 10], [4, 50], [-20, 0], [20, -3]]
    # t0: g = σ(0) = 2048 (at the middle knot); z = 10 << 6 = 640;
    #     c = (2048·0 + 2048·640 + 2048) >> 12 = 1312768 >> 12 = 320; 320 < 1000: e = 0, s = 0
    # t1: g = σ(4): r = 12, k = 1, frac 4: 2048 + (2048·4) >> 3 = 3072; z = 50 << 6 = 3200;
    #     c = (3072·320 + 1024·3200 + 2048) >> 12 = 4261888 >> 12 = 1040 ≥ 1000: event e = 1040,
    #     payload s = 1040 >> 2 = 260
    # t2: g = σ(-20) = table[0] = 0 (below the table); z = 0;
    #     c = ((0 + 4096·0 + 2048) >> 12) - e = 0 - 1040 = -1040 (the reset by the last event)
    # t3: g = σ(20) = table[K] = 4096 (above); z = -192 (ignored: 4096 - g = 0);
    #     c = (4096·(-1040) + 2048) >> 12 = floor(-1039.5) = -1040; e = 0
    want = [([0], [320], [0]), ([260], [1040], [1040]), ([0], [-1040], [0]), ([0], [-1040], [0])]
    got_t, got_n = _both_steps(node, a_seq)
    assert got_t == want and got_n == want


def test_egu_blend_rounds_half_up_and_clips_at_24_bits():
    node = EGU(5, **HAND, bias_u=np.zeros(5, dtype=np.int64), bias_z=np.array([0, 0, 0, 0, 0]),
               vth=np.array([STATE_MAX] * 5), event_shift=3)
    # units 0-2: g = σ(0) = 2048, z = 0: c = (2048·c + 2048) >> 12:
    #   c = 1 -> 4096 >> 12 = 1 (0.5 up); c = -1 -> 0 >> 12 = 0 (-0.5 up); c = 3 -> 8192 >> 12 = 2 (1.5 up)
    # unit 3: g = σ(-20) = 0, z = 200000 << 6 = 12800000: c = clip(12800000) = 2²³ - 1 = 8388607
    #   ≥ vth = 8388607: event 8388607, payload 8388607 >> 3 = 1048575
    # unit 4: g = 0, z = -12800000: c = -8388607 (clipped below), no event
    a = [0, 0, 0, -20, -20, 0, 0, 0, 200000, -200000]
    want = ([0, 0, 0, 1048575, 0], [1, 0, 2, STATE_MAX, -STATE_MAX], [0, 0, 0, STATE_MAX, 0])
    got_t, got_n = _both_steps(node, [a], c0=[1, -1, 3, 0, 0], e0=[0, 0, 0, 0, 0])
    assert got_t == [want] and got_n == [want]


# --- Lava against the reference ---------------------------------------------------------

def max_payload_safe_shift(weight: np.ndarray, payload_max: int) -> int:
    """The smallest event_shift with Σ_j |2·W[i, j]|·(payload_max >> shift) < 2³¹ for every row."""
    row = int(np.abs(2 * np.asarray(weight, dtype=np.int64)).sum(axis=1).max())
    shift = 0
    while row * (payload_max >> shift) >= 1 << 31:
        shift += 1
    return shift


def random_egu_network(seed: int, n: int = 6, n_in: int = 8, hidden: int = 10):
    """Input -> Flatten -> Dense -> LIF -> Dense -> EGU -> Dense(graded) -> LIReadout."""
    rng = np.random.default_rng(seed)
    K, shift = 32, 4
    lo = -16 << shift
    knots = lo + (np.arange(K + 1) << shift)
    table = np.rint(4096 / (1 + np.exp(-knots / 32.0))).astype(np.int64)
    w_out = rng.integers(-128, 128, (3, n))
    es = max_payload_safe_shift(w_out, STATE_MAX)
    bias_z = rng.integers(-2000, 2000, n)
    bias_z[0], bias_z[1] = STATE_MAX, -STATE_MAX     # drive c into both clips
    nodes = {
        "input": Input((2, 1, n_in // 2), max_count=3), "flat": Flatten((2, 1, n_in // 2)),
        "d1": Dense(rng.integers(-40, 100, (hidden, n_in)), num_message_bits=2),
        "lif": LIF((hidden,), du=4095, dv=1000, vth=40, bias_mant=np.zeros(hidden, dtype=np.int64)),
        "d2": Dense(rng.integers(-128, 128, (2 * n, hidden))),
        "egu": EGU(n, gate_lo=lo, gate_shift=shift, gate_table=table,
                   bias_u=np.array([-300, 300, -100, 0, 100, 0][:n]),
                   bias_z=bias_z, vth=rng.integers(0, 30000, n), event_shift=es),
        "d3": Dense(w_out, weight_exp=-12, num_message_bits=23 - es),
        "readout": LIReadout(3, np.array([100, 200, 300]), np.zeros(3, dtype=np.int64), 5, 6),
    }
    # a non-zero start (its own generator: the draws above stay those the checks were made for)
    nodes["egu"].c_init = np.random.default_rng(1000 + seed).integers(-50000, 50000, n)
    names = list(nodes)
    net = IntNetwork(nodes=nodes, edges=list(zip(names, names[1:])), dt_us=1000,
                     class_names=["a", "b", "c"])
    net.validate()
    return net


@pytest.mark.parametrize("seed", [0, 1])
def test_egu_network_lava_matches_reference(seed):
    from eevact.sim.lava_runner import run_lava
    from eevact.sim.verify import compare_traces
    net = random_egu_network(seed)
    T = 40
    rng = np.random.default_rng(100 + seed)
    frames = rng.integers(0, 4, (T, 2, 1, 4)) * (rng.random((T, 1, 1, 1)) < 0.8)
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True)
    tr = {k: {v: x[:, 0].numpy() for v, x in d.items()} for k, d in ref.trace.items()}
    egu = net.nodes["egu"]
    # the unit fired, payloads are e >> event_shift
    assert (tr["egu"]["e"] > 0).sum() > 0
    np.testing.assert_array_equal(tr["egu"]["s"], tr["egu"]["e"] >> egu.event_shift)
    # the gate covered its whole range: pre-activations below the first knot and above the last
    pre = tr["d2"]["a"][:, :egu.n] + egu.bias_u
    last_knot = egu.gate_lo + (len(egu.gate_table) - 1 << egu.gate_shift)
    assert pre.min() < egu.gate_lo and pre.max() >= last_knot
    # c saturated where the rule clips
    assert (np.abs(tr["egu"]["c"]) == STATE_MAX).any()
    # the graded Dense after the EGU did not wrap: int64 sums, no int32 at all
    s_prev = np.concatenate([np.zeros((1, egu.n), np.int64), tr["egu"]["s"][:-1]])
    w3 = np.asarray(net.nodes["d3"].weight, np.int64)
    exact = (s_prev @ w3.T) >> 12
    np.testing.assert_array_equal(tr["d3"]["a"], exact)
    assert np.abs(2 * s_prev @ np.abs(w3).T).max() < 1 << 31

    lava = run_lava(net, frames)
    result = compare_traces(ref.trace, lava.trace, net.topological_order())
    assert result["bit_exact"], result["first_divergence"]
    assert result["per_node"]["egu"]["values_compared"] == 3 * T * egu.n
    # both started at c_init: step 0 (a = 0, the synapse delays) is the numpy twin's step
    # from (c_init, e = 0), which differs from its step from 0
    args = (egu.gate_lo, egu.gate_shift, egu.gate_table, egu.bias_u, egu.bias_z, egu.vth,
            egu.event_shift)
    zero = np.zeros(egu.n, np.int64)
    _, c0, _ = np_egu_step(np.zeros(2 * egu.n, np.int64), egu.c_init, zero, *args)
    assert lava.trace["egu"]["c"][0, 0].tolist() == c0.tolist()
    assert (c0 != np_egu_step(np.zeros(2 * egu.n, np.int64), zero, zero, *args)[1]).any()


# --- the quantizer --------------------------------------------------------------------------

ENC = {"sensor_size": [24, 16], "crop_size": [16, 16], "downsample": 2, "bin_us": 2000,
       "max_count": 9}


def tiny_gated_model(unit: str, seed: int = 0, active: bool = False):
    """The untrained tiny two-stream net on 8×8 input with ``unit`` fusion. ``active``: every
    conv layer's BN gain ×4 with BN bias 0.85·θ (a membrane resting just below threshold),
    so that on :func:`random_frames` every LIF layer of both streams fires (untrained, the
    spikes die out after the first stream layer)."""
    from eevact.train.network import TwoStreamNet, preset_config
    torch.manual_seed(seed)
    cfg = preset_config("tiny").replace(fusion_unit=unit, input_size=[8, 8], common_stride=1)
    model = TwoStreamNet(cfg).eval()
    with torch.no_grad():   # non-zero biases, so the bias rules are exercised
        model.fusion.linear.bias.uniform_(-0.5, 0.5)
        if hasattr(model.fusion, "recurrent"):
            model.fusion.recurrent.bias.uniform_(-0.5, 0.5)
        model.readout.linear.bias.uniform_(-0.2, 0.2)
        if active:
            for layer in [model.common, *model.ventral, *model.dorsal]:
                layer.bn.weight.mul_(4.0)
                layer.bn.bias.fill_(0.85 * float(layer.neuron.theta))
    return model


def random_frames(steps: int, seed: int = 5) -> np.ndarray:
    """``(steps, 2, 8, 8)`` counts 0-3, half of them zero."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 4, (steps, 2, 8, 8)) * (rng.random((steps, 2, 8, 8)) < 0.5)


def quantize_tiny(unit: str, active: bool = False):
    from eevact.quantize.convert import quantize_model
    model = tiny_gated_model(unit, active=active)
    net, report = quantize_model(model, class_names=[f"c{i}" for i in range(model.config.n_classes)],
                                 encoding=ENC, dt_us=2000, provenance={}, early_threshold=0.5)
    return model, net, report


def test_quantize_tiny_egu_model():
    model, net, report = quantize_tiny("egu")
    net.validate()
    H = model.config.fusion
    egu, dense, ro = net.nodes["fusion.egu"], net.nodes["fusion.dense"], net.nodes["readout.dense"]
    assert isinstance(egu, EGU) and egu.n == H and net.edges[-3:] == [
        ("fusion.dense", "fusion.egu"), ("fusion.egu", "readout.dense"), ("readout.dense", "readout.li")]
    W = model.fusion.linear.weight.detach().double().numpy()
    b = model.fusion.linear.bias.detach().double().numpy()
    # one gate row and one candidate row, recomputed here from the definitions
    s_g = 127 / np.abs(W[:H]).max()
    s_c = 64 * 127 / np.abs(W[H:]).max()
    np.testing.assert_array_equal(dense.weight[3], np.rint(W[3] * s_g))
    np.testing.assert_array_equal(dense.weight[H + 5], np.rint(W[H + 5] * s_c / 64))
    assert egu.bias_u[3] == np.rint(b[3] * s_g) and egu.bias_z[5] == np.rint(b[H + 5] * s_c)
    assert egu.vth[5] == np.rint(float(model.fusion.threshold[5].detach()) * s_c)
    assert dense.weight_exp == 0 and dense.num_message_bits == 0
    # the sigmoid: 32 segments, 2^shift ≈ s_g/2, from -16·2^shift; values at the knots
    shift = max(0, round(np.log2(s_g * 0.5)))
    assert egu.gate_shift == shift and egu.gate_lo == -16 << shift and len(egu.gate_table) == 33
    assert egu.gate_table[16] == 2048 and egu.gate_table[7] == np.rint(
        4096 / (1 + np.exp(-(egu.gate_lo + (7 << shift)) / s_g)))
    # event_shift: the smallest with Σ|2W|·((2²³−1) >> es) < 2³¹ for the readout Dense
    row = np.abs(2 * ro.weight).sum(axis=1).max()
    es = egu.event_shift
    assert row * (STATE_MAX >> es) < 1 << 31 and row * (STATE_MAX >> (es - 1)) >= 1 << 31
    assert ro.num_message_bits == (STATE_MAX >> es).bit_length() == 23 - es
    # readout exponent: -floor(log2(s_c / 2^es)), largest mantissa on 127
    assert ro.weight_exp == -int(np.floor(np.log2(s_c / 2 ** es)))
    assert np.abs(ro.weight).max() == 127
    assert report.layers["fusion"].details["event_shift"] == es
    # the reference runs it
    frames = torch.randint(0, 3, (6, 2, 2, 8, 8))
    out = run_reference(net, frames)
    assert out.readout["v"].shape == (6, 2, model.config.n_classes)


# --- float against integer, the unit alone ----------------------------------------------

def egu_float_vs_int(steps: int = 200, n_in: int = 48, hidden: int = 16, seed: int = 0,
                     density: float = 0.25):
    """The same random binary input into the float EGU and its integer twin (quantized
    ``fusion.dense`` + EGU node, no delay, the unit alone). Returns (event agreement,
    max |c_int/s_c − c|, mean |c_int/s_c − c|, events float, events int)."""
    from eevact.quantize.gated import quantize_egu
    from eevact.train.gated import EGU as FloatEGU, egu_step as float_step
    torch.manual_seed(seed)
    unit = FloatEGU(n_in, hidden).double()
    with torch.no_grad():
        unit.linear.bias.uniform_(-0.3, 0.3)
    q = quantize_egu(unit, 100.0, -128, 127)
    s_c = q.event_scale
    x = (torch.rand(steps, 1, n_in, generator=torch.Generator().manual_seed(seed + 1)) < density).double()
    with torch.no_grad():
        pre_u, z = unit.linear(x).chunk(2, dim=-1)
        state = (torch.zeros(1, hidden, dtype=torch.float64),) * 2
        c_f, e_f = [], []
        for t in range(steps):
            e, state = float_step(torch.sigmoid(pre_u[t]), z[t], state, unit.threshold)
            c_f.append(state[0][0].numpy()), e_f.append(e[0].numpy())
    w = torch.from_numpy(np.asarray(q.dense.weight))
    k = EGUConstants.of(q.unit)
    c = e = torch.zeros(1, hidden, dtype=torch.int64)
    c_i, e_i = [], []
    for t in range(steps):
        a = x[t].to(torch.int64) @ w.T
        _, c, e = egu_step(a, c, e, k)
        c_i.append(c[0].numpy() / s_c), e_i.append(e[0].numpy())
    c_f, c_i, e_f, e_i = map(np.array, (c_f, c_i, e_f, e_i))
    return summarize(c_f, c_i, e_f, e_i)


def summarize(c_f, c_i, e_f, e_i) -> dict:
    """Event agreement; |c_int/scale − c| over all steps and, per unit, over the steps before
    its first event disagreement (the arithmetic's own error, before a missed or extra event
    makes the two trajectories differ by a reset)."""
    fired_f, fired_i = e_f > 0, e_i > 0
    err = np.abs(c_i - c_f)
    bad = np.cumsum(fired_f != fired_i, axis=0) > 0
    clean = err[~bad]
    return {"agreement": float((fired_f == fired_i).mean()), "err_max": float(err.max()),
            "err_mean": float(err.mean()), "err_max_in_step": float(clean.max(initial=0.0)),
            "err_mean_in_step": float(clean.mean()) if clean.size else 0.0,
            "events_float": int(fired_f.sum()), "events_int": int(fired_i.sum())}


#: |c_int/s_c − c| before the first event disagreement, float units: measured 0.0134 (seed 0;
#: 0.0122-0.0140 over seeds 0-3), asserted with margin.
BOUND_IN_STEP = 0.02


def test_egu_float_vs_int_error_is_small():
    r = egu_float_vs_int()
    # measured (docs/units.md, "EGU and EGRU in integers"), seed 0: agreement 0.9947, err_mean 0.0053
    assert r["events_float"] > 50 and r["events_int"] > 50
    assert r["agreement"] >= 0.99
    assert r["err_mean"] < 0.01 and r["err_max"] < 1.0
    assert r["err_max_in_step"] < BOUND_IN_STEP


#: fewest events of the sparsest spiking node of the active tiny nets over
#: :data:`LAVA_STEPS` steps of :func:`random_frames` (measured with the reference: 20 in
#: ``ventral.3.lif`` for both units; ``fusion.egu`` 151, ``fusion.egru`` 179)
LAVA_STEPS, MIN_EVENTS = 40, 10


def lava_matches_reference_on_quantized_tiny(unit: str, steps: int = LAVA_STEPS) -> dict:
    """The quantized active tiny model (:func:`tiny_gated_model`), whole network, one
    recording, Lava against the reference; every spiking node fires at least
    :data:`MIN_EVENTS` times in the reference's trace, the gated unit included."""
    from eevact.sim.lava_runner import run_lava
    from eevact.sim.verify import compare_traces, silent_nodes, trace_activity
    _, net, _ = quantize_tiny(unit, active=True)
    frames = random_frames(steps)
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True)
    activity = trace_activity(ref.trace, net.topological_order(), inputs=[net.input_name])
    spiking = {n: a["events"] for n, a in activity.items() if a["spiking"]}
    assert f"fusion.{unit}" in spiking and len(spiking) == 10, spiking  # 9 LIF + the unit
    assert not silent_nodes(activity) and min(spiking.values()) >= MIN_EVENTS, spiking
    return compare_traces(ref.trace, run_lava(net, frames).trace, net.topological_order())


def test_quantized_tiny_egu_network_is_bit_exact_on_lava():
    result = lava_matches_reference_on_quantized_tiny("egu")
    assert result["bit_exact"], result["first_divergence"]
