"""The EGRU in integers: its step against numbers worked out by hand (torch rule and numpy
ProcessModel step, each on its own), Lava against the reference on small random recurrent
networks, the quantizer, and the float-vs-integer error of the unit alone."""
from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest
import torch

import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
from eevact.deploy.egru.models import egru_step as np_egru_step
from eevact.quantize.ir import EGRU, STATE_MAX, Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.reference import run_reference
from eevact.sim.rules.egru import EGRUConstants, egru_step

sys.path.insert(0, str(Path(__file__).parent))
from test_egu_int import max_payload_safe_shift, quantize_tiny, summarize  # noqa: E402

#: σ: knots -8, 0, 8 -> 0, 2048, 4096; tanh: knots -8, 0, 8 -> -100, 0, 100 (shift 3).
HAND = dict(gate_lo=-8, gate_shift=3, gate_table=np.array([0, 2048, 4096]),
            tanh_lo=-8, tanh_shift=3, tanh_table=np.array([-100, 0, 100]))


def _both(node: EGRU, steps, c0=None):
    """Torch and numpy steps over ``steps`` = [(a, h)]; returns both [(s, c, e)] lists."""
    k = EGRUConstants.of(node)
    c_t = torch.zeros(1, node.n, dtype=torch.int64) if c0 is None else torch.tensor([c0])
    c_n = c_t[0].numpy().copy()
    out_t, out_n = [], []
    for a, h in steps:
        s, c_t, e = egru_step(torch.tensor([a]), torch.tensor([h]), c_t, k)
        out_t.append((s[0].tolist(), c_t[0].tolist(), e[0].tolist()))
        s, c_n, e = np_egru_step(np.array(a, np.int32), np.array(h, np.int32), c_n,
                                 node.gate_lo, node.gate_shift, node.gate_table, node.tanh_lo,
                                 node.tanh_shift, node.tanh_table, node.bias_u, node.bias_r,
                                 node.bias_z, node.bias_hz, node.vth, node.event_shift)
        out_n.append((s.tolist(), c_n.tolist(), e.tolist()))
    return out_t, out_n


def test_egru_steps_by_hand():
    node = EGRU(1, **HAND, bias_u=np.array([0]), bias_r=np.array([0]), bias_z=np.array([0]),
                bias_hz=np.array([8]), vth=np.array([30]), event_shift=1)
    steps = [([0, 0, 4], [0, 0, 0]), ([8, -8, -4], [0, 0, 40]), ([-4, 4, 0], [0, 0, -40])]
    # t0: g_u = g_r = σ(0) = 2048; reset product (2048·(0 + 8) + 2048) >> 12 = 18432 >> 12 = 4
    #     (4.5 floored); z = tanh(4 + 4 = 8) = table[K] = 100;
    #     ĉ = (2048·0 + 2048·100 + 2048) >> 12 = 206848 >> 12 = 50 ≥ 30: event e = 50,
    #     payload 50 >> 1 = 25, c = 50 - 30 = 20 (the reset by the threshold)
    # t1: g_u = σ(8) = 4096, g_r = σ(-8) = 0: the reset gate closes, (0·48 + 2048) >> 12 = 0;
    #     z = tanh(-4): r = 4, frac 4: -100 + (100·4) >> 3 = -50 (ignored: 4096 - g_u = 0);
    #     ĉ = (4096·20 + 2048) >> 12 = 20 (20.5 floored) < 30: c = 20
    # t2: g_u = σ(-4) = (2048·4) >> 3 = 1024, g_r = σ(4) = 3072;
    #     reset = (3072·(-40 + 8) + 2048) >> 12 = -96256 >> 12 = -24 (-23.5 floored);
    #     z = tanh(0 + 0 - 24) = table[0] = -100 (below the table);
    #     ĉ = (1024·20 + 3072·(-100) + 2048) >> 12 = -284672 >> 12 = -70 (-69.5 floored)
    want = [([25], [20], [50]), ([0], [20], [0]), ([0], [-70], [0])]
    got_t, got_n = _both(node, steps)
    assert got_t == want and got_n == want


def test_egru_extremes_stay_in_24_bits():
    # tanh table at ±(2²³−1); g_u = σ(-20) = 0, z = tanh(20) = 2²³−1:
    # ĉ = (4096·(2²³−1) + 2048) >> 12 = 2²³−1 (the rounding cannot leave the hull, so the clip
    # never has to act); event 2²³−1, payload >> 3 = 1048575, c = 2²³−1 − 5.
    # unit 1: z = tanh(-20) = -(2²³−1), c = -(2²³−1), no event.
    node = EGRU(2, **{**HAND, "tanh_table": np.array([-STATE_MAX, 0, STATE_MAX])},
                bias_u=np.zeros(2, np.int64), bias_r=np.zeros(2, np.int64),
                bias_z=np.zeros(2, np.int64), bias_hz=np.zeros(2, np.int64),
                vth=np.array([5, 5]), event_shift=3)
    got_t, got_n = _both(node, [([-20, -20, 0, 0, 20, -20], [0] * 6)])
    want = [([1048575, 0], [STATE_MAX - 5, -STATE_MAX], [STATE_MAX, 0])]
    assert got_t == want and got_n == want


def random_egru_network(seed: int, n: int = 5, n_in: int = 8, hidden: int = 10):
    """Input -> Flatten -> Dense -> LIF -> Dense -> EGRU (+ recurrent Dense) -> Dense(graded)
    -> LIReadout."""
    rng = np.random.default_rng(seed)
    K, shift = 32, 4
    lo = -16 << shift
    knots = lo + (np.arange(K + 1) << shift)
    S = 1 << 16
    gate = np.rint(4096 / (1 + np.exp(-knots / 32.0))).astype(np.int64)
    tanh = np.rint(np.tanh(knots / 64.0) * S).astype(np.int64)
    w_rec = rng.integers(-128, 128, (3 * n, n))
    w_out = rng.integers(-128, 128, (3, n))
    es = max(max_payload_safe_shift(w, int(np.abs(tanh).max())) for w in (w_rec, w_out))
    nodes = {
        "input": Input((2, 1, n_in // 2), max_count=3), "flat": Flatten((2, 1, n_in // 2)),
        "d1": Dense(rng.integers(-40, 100, (hidden, n_in)), num_message_bits=2),
        "lif": LIF((hidden,), du=4095, dv=1000, vth=40, bias_mant=np.zeros(hidden, dtype=np.int64)),
        "d2": Dense(rng.integers(-128, 128, (3 * n, hidden))),
        "egru": EGRU(n, gate_lo=lo, gate_shift=shift, gate_table=gate, tanh_lo=lo,
                     tanh_shift=shift, tanh_table=tanh,
                     bias_u=np.array([-300, 300, -100, 0, 100][:n]),
                     bias_r=np.array([300, -300, 0, 100, -100][:n]),
                     bias_z=rng.integers(-100, 100, n), bias_hz=rng.integers(-100, 100, n),
                     vth=rng.integers(0, S // 2, n), event_shift=es),
        "rec": Dense(w_rec, weight_exp=-11, num_message_bits=17 - es),
        "d3": Dense(w_out, weight_exp=-10, num_message_bits=17 - es),
        "readout": LIReadout(3, np.array([100, 200, 300]), np.zeros(3, dtype=np.int64), 5, 6),
    }
    # a non-zero start (its own generator: the draws above stay those the checks were made for)
    nodes["egru"].c_init = np.random.default_rng(1000 + seed).integers(-S // 2, S // 2, n)
    chain = ["input", "flat", "d1", "lif", "d2", "egru", "d3", "readout"]
    net = IntNetwork(nodes=nodes, edges=list(zip(chain, chain[1:])) + [("egru", "rec")],
                     dt_us=1000, class_names=["a", "b", "c"], recurrent_edges=[("rec", "egru")])
    net.validate()
    return net


@pytest.mark.parametrize("seed", [0, 1])
def test_egru_network_lava_matches_reference(seed):
    from eevact.sim.lava_runner import run_lava
    from eevact.sim.verify import compare_traces
    net = random_egru_network(seed)
    T = 40
    rng = np.random.default_rng(200 + seed)
    frames = rng.integers(0, 4, (T, 2, 1, 4)) * (rng.random((T, 1, 1, 1)) < 0.8)
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True, chunk_steps=7)
    tr = {k: {v: x[:, 0].numpy() for v, x in d.items()} for k, d in ref.trace.items()}
    egru = net.nodes["egru"]
    n = egru.n
    assert (tr["egru"]["e"] > 0).sum() > 0
    np.testing.assert_array_equal(tr["egru"]["s"], tr["egru"]["e"] >> egru.event_shift)
    # the recurrent Dense, run after the EGRU on its payloads, is R·s[t−1] in int64 (no wrap)
    s_prev = np.concatenate([np.zeros((1, n), np.int64), tr["egru"]["s"][:-1]])
    for name in ("rec", "d3"):
        w = np.asarray(net.nodes[name].weight, np.int64)
        np.testing.assert_array_equal(tr[name]["a"], (s_prev @ w.T) >> -net.nodes[name].weight_exp)
        assert np.abs(2 * s_prev @ np.abs(w).T).max() < 1 << 31
    # both gates covered their range: pre-activations below the first and above the last knot
    last_knot = egru.gate_lo + (len(egru.gate_table) - 1 << egru.gate_shift)
    for part, bias in ((0, egru.bias_u), (1, egru.bias_r)):
        pre = tr["d2"]["a"][:, part * n:(part + 1) * n] + tr["rec"]["a"][:, part * n:(part + 1) * n] + bias
        assert pre.min() < egru.gate_lo and pre.max() >= last_knot
    assert (tr["rec"]["a"] != 0).any()      # the recurrence carried something

    lava = run_lava(net, frames)
    result = compare_traces(ref.trace, lava.trace, net.topological_order())
    assert result["bit_exact"], result["first_divergence"]
    assert result["per_node"]["egru"]["values_compared"] == 3 * T * n
    assert result["per_node"]["rec"]["values_compared"] == T * 3 * n
    # both started at c_init: step 0 (a = h = 0: the synapses delay) is the numpy twin's step
    # from there, which differs from its step from 0
    args = (egru.gate_lo, egru.gate_shift, egru.gate_table, egru.tanh_lo, egru.tanh_shift,
            egru.tanh_table, egru.bias_u, egru.bias_r, egru.bias_z, egru.bias_hz, egru.vth,
            egru.event_shift)
    zero = np.zeros(3 * n, np.int64)
    _, c0, _ = np_egru_step(zero, zero, egru.c_init, *args)
    assert lava.trace["egru"]["c"][0, 0].tolist() == c0.tolist()
    assert (c0 != np_egru_step(zero, zero, np.zeros(n, np.int64), *args)[1]).any()


def test_quantize_tiny_egru_model():
    model, net, report = quantize_tiny("egru")
    net.validate()
    H = model.config.fusion
    egru, dense, rec, ro = (net.nodes[k] for k in ("fusion.egru", "fusion.dense", "fusion.recurrent",
                                                   "readout.dense"))
    assert isinstance(egru, EGRU) and net.recurrent_edges == [("fusion.recurrent", "fusion.egru")]
    W = model.fusion.linear.weight.detach().double().numpy()
    b = model.fusion.linear.bias.detach().double().numpy()
    R = model.fusion.recurrent.weight.detach().double().numpy()
    bR = model.fusion.recurrent.bias.detach().double().numpy()
    S = 1 << 16
    s_g = 127 / np.abs(W[:2 * H]).max()
    s_z = 127 / np.abs(W[2 * H:]).max()
    np.testing.assert_array_equal(dense.weight[H + 2], np.rint(W[H + 2] * s_g))     # a reset row
    np.testing.assert_array_equal(dense.weight[2 * H + 1], np.rint(W[2 * H + 1] * s_z))
    assert egru.bias_r[2] == np.rint((b[H + 2] + bR[H + 2]) * s_g)
    assert egru.bias_z[1] == np.rint(b[2 * H + 1] * s_z) and egru.bias_hz[1] == np.rint(bR[2 * H + 1] * s_z)
    assert egru.vth[4] == np.rint(float(model.fusion.threshold[4].detach()) * S)
    # recurrent rows in the input rows' units: h ≈ R·s_row·e with payload e·S/2^es
    es, k_r = egru.event_shift, -rec.weight_exp
    np.testing.assert_array_equal(rec.weight[2 * H + 1], np.rint(R[2 * H + 1] * s_z * 2.0 ** (es + k_r) / S))
    peak = max(np.abs(R[:2 * H]).max() * s_g, np.abs(R[2 * H:]).max() * s_z)
    assert np.abs(rec.weight).max() <= 127 < np.rint(peak * 2.0 ** (es + k_r + 1) / S)
    # tanh in state units, 32 segments, 2^shift ≈ s_z/4
    assert egru.tanh_shift == max(0, round(np.log2(s_z / 4))) and egru.tanh_lo == -16 << egru.tanh_shift
    assert egru.tanh_table[16] == 0 and np.abs(egru.tanh_table).max() <= S
    # event_shift: the smallest with both graded Dense layers free of int32 overflow
    e_max = int(np.abs(egru.tanh_table).max())
    row = max(np.abs(2 * w).sum(axis=1).max() for w in (rec.weight, ro.weight))
    assert row * (e_max >> es) < 1 << 31
    assert es == 0 or row * (e_max >> (es - 1)) >= 1 << 31
    assert rec.num_message_bits == ro.num_message_bits == (e_max >> es).bit_length()
    assert report.layers["fusion"].details["event_shift"] == es
    out = run_reference(net, torch.randint(0, 3, (6, 2, 2, 8, 8)))
    assert out.readout["v"].shape == (6, 2, model.config.n_classes)


def egru_float_vs_int(steps: int = 200, n_in: int = 48, hidden: int = 16, seed: int = 0,
                      density: float = 0.25):
    """The same random binary input into the float EGRU and its integer twin (quantized
    ``fusion.dense`` + EGRU + recurrent Dense, the unit alone, no forward delay; the
    recurrent Dense's own delay is the unit's ``e[t−1]``)."""
    from eevact.quantize import gated
    from eevact.sim.reference import _DenseOp
    from eevact.train.gated import EGRU as FloatEGRU, egru_step as float_step
    torch.manual_seed(seed)
    unit = FloatEGRU(n_in, hidden).double()
    with torch.no_grad():
        unit.linear.bias.uniform_(-0.3, 0.3)
        unit.recurrent.bias.uniform_(-0.3, 0.3)
    q = gated.quantize_egru(unit, 100.0, -128, 127)
    es, rec = gated.finish(q, np.zeros((1, hidden), np.int64))
    x = (torch.rand(steps, 1, n_in, generator=torch.Generator().manual_seed(seed + 1)) < density).double()
    with torch.no_grad():
        proj = unit.linear(x)
        state = (torch.zeros(1, hidden, dtype=torch.float64),) * 2
        c_f, e_f = [], []
        for t in range(steps):
            e, state = float_step(proj[t], unit.recurrent, state, unit.threshold)
            c_f.append(state[0][0].numpy()), e_f.append(e[0].numpy())
    w = torch.from_numpy(np.asarray(q.dense.weight))
    op, k = _DenseOp(rec), EGRUConstants.of(q.unit)
    c = e = torch.zeros(1, hidden, dtype=torch.int64)
    c_i, e_i = [], []
    for t in range(steps):
        h = op.frames(e >> es)
        _, c, e = egru_step(x[t].to(torch.int64) @ w.T, h, c, k)
        c_i.append(c[0].numpy() / q.event_scale), e_i.append(e[0].numpy())
    return summarize(*map(np.array, (c_f, c_i, e_f, e_i)))


#: |c_int/S − c| before the first event disagreement, float units: see docs/units.md.
BOUND_IN_STEP = 0.05


def test_egru_float_vs_int_error_is_small():
    r = egru_float_vs_int()
    assert r["events_float"] > 50 and r["events_int"] > 50
    assert r["agreement"] >= 0.97
    assert r["err_mean"] < 0.05
    assert r["err_max_in_step"] < BOUND_IN_STEP


def test_quantized_tiny_egru_network_is_bit_exact_on_lava():
    from test_egu_int import lava_matches_reference_on_quantized_tiny
    result = lava_matches_reference_on_quantized_tiny("egru")
    assert result["bit_exact"], result["first_divergence"]
    assert result["per_node"]["fusion.recurrent"]["mismatches"] == 0
