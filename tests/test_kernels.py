"""The compiled time loops of the reference (sim/kernels.py) against the torch step
functions that state each unit's rule (sim/rules/), on random inputs that drive them
through saturation, resets and both ends of the gate tables: equal integers, every step."""
import numpy as np
import pytest
import torch

from eevact.quantize.ir import ADLIF, EGRU, EGU, Dense
from eevact.sim.reference import NEURON_RULES, _DenseOp
from eevact.sim.rules.adlif import ADLIFConstants, ADLIFState, adlif_step
from eevact.sim.rules.egru import EGRUConstants, egru_step
from eevact.sim.rules.egu import EGUConstants, egu_step

STATE_MAX = 2 ** 23 - 1


def _run_rule(node, a, state, recurrent=None):
    rule = NEURON_RULES[type(node)]
    consts = rule.prepare(None, "unit", node)
    return rule.run(None, "unit", node, a, state, consts, True, recurrent)


@pytest.mark.parametrize("shape, same_step", [((40,), 0), ((3, 4, 5), 1), ((3, 4, 5), 0)])
def test_adlif_kernel_equals_the_step_function(shape, same_step):
    rng = np.random.default_rng(1)
    channels = shape[0]
    node = ADLIF(shape, dv=rng.integers(0, 4096, channels), dw=rng.integers(0, 200, channels),
                 ka=rng.integers(-2048, 2048, channels), kb=rng.integers(-5000, 2 ** 22, channels),
                 bias=rng.integers(-3000, 3000, channels), vth=int(rng.integers(100, 2000)),
                 same_step=same_step)
    # large inputs push v and w to both clips; small ones let them decay and fire
    a = torch.from_numpy(rng.integers(-300000, 300000, (60, 2, *shape)) * (rng.random((60, 2, *shape)) < 0.3))
    s, rec, final = _run_rule(node, a, ADLIFState.zeros(2, shape))
    consts, state = ADLIFConstants.of(node), ADLIFState.zeros(2, shape)
    for t in range(a.shape[0]):
        s_t, state = adlif_step(a[t], state, consts)
        assert torch.equal(rec["s"][t], s_t) and torch.equal(rec["v"][t], state.v) \
            and torch.equal(rec["w"][t], state.w), t
    assert torch.equal(final.v, state.v) and torch.equal(final.w, state.w)
    assert int(rec["s"].sum()) > 0 and (rec["v"].abs() == STATE_MAX).any() and (rec["w"].abs() == STATE_MAX).any()
    # the fast path evaluate and report run (no trace): the same spikes and final state
    rule = NEURON_RULES[ADLIF]
    s_fast, _, fast = rule.run(None, "unit", node, a, ADLIFState.zeros(2, shape),
                               rule.prepare(None, "unit", node), False, None)
    assert torch.equal(s_fast.to(torch.int64), rec["s"]) and torch.equal(fast.v, state.v) \
        and torch.equal(fast.w, state.w)
    # a synapse may hand over its float32 result (exact integers below 2²⁴): the same run
    small = (a // 64).float()
    s_f, rec_f, _ = _run_rule(node, small, ADLIFState.zeros(2, shape))
    s_i, rec_i, _ = _run_rule(node, small.to(torch.int64), ADLIFState.zeros(2, shape))
    assert torch.equal(rec_f["v"], rec_i["v"]) and torch.equal(rec_f["w"], rec_i["w"]) and rec_i["s"].any()


def _tables():
    return (-1024, 6, np.rint(4096 / (1 + np.exp(-np.linspace(-8, 8, 33)))).astype(np.int64),
            -1024, 6, np.rint(65536 * np.tanh(np.linspace(-4, 4, 33))).astype(np.int64))


def test_egu_kernel_equals_the_step_function():
    rng = np.random.default_rng(2)
    lo, shift, table, *_ = _tables()
    n = 7
    node = EGU(n, gate_lo=lo, gate_shift=shift, gate_table=table, bias_u=rng.integers(-500, 500, n),
               bias_z=rng.integers(-10000, 10000, n), vth=rng.integers(0, 200000, n), event_shift=3)
    a = torch.from_numpy(rng.integers(-3000, 3000, (80, 3, 2 * n)))
    a[10:20, :, n:] = 300000  # candidate far above the clip
    s, rec, (c, e) = _run_rule(node, a, (torch.zeros(3, n, dtype=torch.int64),) * 2)
    consts = EGUConstants.of(node)
    c_ref = e_ref = torch.zeros(3, n, dtype=torch.int64)
    for t in range(a.shape[0]):
        s_t, c_ref, e_ref = egu_step(a[t], c_ref, e_ref, consts)
        assert torch.equal(rec["c"][t], c_ref) and torch.equal(rec["e"][t], e_ref) \
            and torch.equal(s[t], s_t), t
    assert torch.equal(c, c_ref) and torch.equal(e, e_ref)
    assert int((rec["e"] > 0).sum()) > 0 and (rec["c"] == STATE_MAX).any()
    pre = a[..., :n] + torch.from_numpy(node.bias_u)
    assert (pre < lo).any() and (pre >= lo + 32 * 2 ** shift).any()  # below and above the table


def test_egru_kernel_equals_the_step_function_with_its_recurrence():
    rng = np.random.default_rng(3)
    gl, gs, gt, tl, ts, tt = _tables()
    n = 6
    node = EGRU(n, gate_lo=gl, gate_shift=gs, gate_table=gt, tanh_lo=tl, tanh_shift=ts, tanh_table=tt,
                bias_u=rng.integers(-300, 300, n), bias_r=rng.integers(-300, 300, n),
                bias_z=rng.integers(-300, 300, n), bias_hz=rng.integers(-300, 300, n),
                vth=rng.integers(0, 40000, n), event_shift=2)
    recurrent = _DenseOp(Dense(rng.integers(-128, 128, (3 * n, n)), weight_exp=-12, num_message_bits=16))
    a = torch.from_numpy(rng.integers(-3000, 3000, (80, 3, 3 * n)))
    zero = torch.zeros(3, n, dtype=torch.int64)
    s, rec, (c, e) = _run_rule(node, a, (zero, zero), recurrent)
    consts, c_ref, e_ref = EGRUConstants.of(node), zero, zero
    for t in range(a.shape[0]):
        h = recurrent.frames(e_ref >> node.event_shift)
        s_t, c_ref, e_ref = egru_step(a[t], h, c_ref, consts)
        assert torch.equal(rec["c"][t], c_ref) and torch.equal(rec["e"][t], e_ref) \
            and torch.equal(s[t], s_t), t
    assert torch.equal(c, c_ref) and torch.equal(e, e_ref)
    assert int((rec["e"] > 0).sum()) > 0
    assert int(recurrent.frames(rec["s"].reshape(-1, n)).abs().sum()) > 0  # the recurrence carried values


# --- event-driven synapses: the same integers as the dense operators ------------------------

def _inputs(rng, shape, density, kind):
    on = rng.random(shape) < density
    if kind == "spikes":
        return torch.from_numpy(on)
    if kind == "counts":  # the input frames: small non-negative counts
        return torch.from_numpy((rng.integers(1, 8, shape) * on).astype(np.uint8))
    return torch.from_numpy(rng.integers(-(2 ** 15), 2 ** 15, shape) * on)  # graded, int64


@pytest.mark.parametrize("kind", ["spikes", "counts", "graded"])
@pytest.mark.parametrize("kernel, stride, padding", [((3, 3), (1, 1), (1, 1)), ((3, 3), (2, 2), (1, 1)),
                                                     ((5, 3), (2, 1), (2, 0)), ((2, 2), (2, 2), (0, 0))])
# (3, 11, 9): 297 values per item, so items begin inside a word and end in a tail read value
# by value; (2, 8, 8): whole words
@pytest.mark.parametrize("in_shape", [(3, 11, 9), (2, 8, 8)])
def test_scatter_conv_equals_the_dense_convolution(kind, kernel, stride, padding, in_shape):
    """Every non-zero input's taps land where ``conv2d`` reads them: padding on each side,
    strides that skip input rows or columns, non-square kernels; float32 and int64 sums,
    written over whatever the output held."""
    from eevact.sim.kernels import scatter_conv
    rng = np.random.default_rng([len(kind), *kernel, *stride, *padding, *in_shape])
    x = _inputs(rng, (5, *in_shape), 0.2, kind)
    w = torch.from_numpy(rng.integers(-128, 128, (4, in_shape[0], *kernel)))
    expected = F_conv(x, w, stride, padding)
    taps = w.permute(1, 2, 3, 0).contiguous()
    for dtype in (np.float32, np.int64):
        if dtype == np.float32 and kind == "graded":
            continue  # graded sums exceed float32's exact range
        out = np.full(expected.shape, 7, dtype)
        nonzero = scatter_conv(x.numpy(), taps.numpy().astype(dtype), *stride, *padding, out)
        assert nonzero == int((x != 0).sum()) > 0
        assert np.array_equal(out.astype(np.int64), expected.numpy())


@pytest.mark.parametrize("dtype", [torch.bool, torch.uint8, torch.int16, torch.int32, torch.int64])
def test_scatter_conv_finds_every_value_of_the_word_scan(dtype):
    """The scan reads each item as 64-bit words of 8, 4, 2 or 1 values and the values after
    the last whole word one by one: non-zero values at an item's first and last position, on
    both sides of word boundaries, and an all-zero item, with 3·5·7 = 105 values per item (a
    multiple of no word for these dtypes but int64), each land where ``conv2d`` reads them."""
    from eevact.sim.kernels import scatter_conv
    x = torch.zeros((4, 3, 5, 7), dtype=torch.int64)
    flat = x.view(4, -1)
    flat[0, [0, 104]] = 1                      # first and last value: the tail for 1-4-byte values
    flat[1, [7, 8, 15, 16, 63, 64]] = 1        # either side of word boundaries (8 per word)
    flat[2, [1, 2, 3, 4, 101, 102, 103]] = 1   # 2 and 4 per word
    # item 3 stays all zero
    x = (x != 0) if dtype == torch.bool else x.to(dtype) * (-3 if dtype != torch.uint8 else 3)
    rng = np.random.default_rng(11)
    w = torch.from_numpy(rng.integers(-128, 128, (6, 3, 3, 3)))
    expected = F_conv(x, w, (2, 1), (1, 1))
    taps = w.permute(1, 2, 3, 0).contiguous().numpy()
    for out_dtype in (np.float32, np.int64):
        out = np.full(expected.shape, -5, out_dtype)
        assert scatter_conv(x.numpy(), taps.astype(out_dtype), 2, 1, 1, 1, out) == 15
        assert np.array_equal(out.astype(np.int64), expected.numpy())
        assert not out[3].any()


def F_conv(x, w, stride, padding):
    """The dense cross-correlation in float64 (exact for these magnitudes), as int64."""
    import torch.nn.functional as F
    return F.conv2d(x.to(torch.float64), w.to(torch.float64), stride=stride,
                    padding=padding).round().to(torch.int64)


@pytest.mark.parametrize("kind", ["spikes", "counts", "graded"])
@pytest.mark.parametrize("n_in", [40, 37])
def test_scatter_dense_equals_the_matrix_product(kind, n_in):
    from eevact.sim.kernels import scatter_dense
    rng = np.random.default_rng(n_in)
    x = _inputs(rng, (17, n_in), 0.1, kind)
    w = torch.from_numpy(rng.integers(-128, 128, (6, n_in)))
    out = np.full((17, 6), -3, np.int64)
    assert scatter_dense(x.numpy(), w.t().contiguous().numpy(), out) == int((x != 0).sum()) > 0
    assert np.array_equal(out, (x.to(torch.int64) @ w.t()).numpy())


@pytest.mark.parametrize("density", [0.02, 0.6])
def test_synapse_operators_give_the_same_integers_either_way(density):
    """The reference's Conv and Dense operators time their dense and event-driven halves and
    run the faster: a call gives the same integers whichever runs (forced here), and
    unforced calls try both, then keep choosing one by its measured time."""
    import eevact.sim.reference as R
    from eevact.quantize.ir import Conv
    rng = np.random.default_rng(3)
    conv = R._ConvOp(Conv(weight=rng.integers(-128, 128, (4, 3, 3, 3)), stride=(2, 2), padding=(1, 1),
                          in_shape=(3, 8, 8), out_shape=(4, 4, 4)))
    dense = R._DenseOp(Dense(weight=rng.integers(-128, 128, (6, 20)), weight_exp=-2, num_message_bits=8))
    for op, shape in ((conv, (9, 3, 8, 8)), (dense, (9, 20))):
        x = _inputs(rng, shape, density, "counts").to(torch.int64)
        results = {}
        for way in ("events", "dense"):
            op.force = way
            results[way] = op.frames(x)
        assert torch.equal(results["events"], results["dense"]), type(op).__name__
        op.force = None
        for _ in range(R.REPROBE_CALLS + 2):
            assert torch.equal(op.frames(x), results["dense"])
        assert all(v is not None and v > 0 for v in op._seconds_per_element.values())


@pytest.mark.parametrize("early_on, mean_on", [(1, 1), (0, 1), (1, 0)])
def test_readout_kernel_equals_the_step_function(early_on, mean_on):
    from eevact.quantize.ir import LIReadout
    from eevact.sim.reference import ReadoutState, li_readout_step
    rng = np.random.default_rng(5)
    n = 5
    node = LIReadout(n, dv=rng.integers(0, 4096, n), bias=rng.integers(-2000, 2000, n),
                     vth_early=int(rng.integers(100, 5000)), vth_mean=int(rng.integers(0, 300000)),
                     early_on=early_on, mean_on=mean_on, v_init=rng.integers(-9000, 9000, n),
                     S_init=rng.integers(-50000, 50000, n), M_init=-1234)
    # bursts far past both clips, then quiet stretches in which v decays back
    a = torch.from_numpy(rng.integers(-200000, 200000, (90, 3, n)) * (rng.random((90, 3, n)) < 0.2))
    v, rec, final = _run_rule(node, a, ReadoutState.initial(node, 3))
    state = ReadoutState.initial(node, 3)
    for t in range(a.shape[0]):
        early, mean, state = li_readout_step(a[t], state, node)
        assert torch.equal(rec["v"][t], state.v) and torch.equal(rec["S"][t], state.S) \
            and torch.equal(rec["early"][t], early) and torch.equal(rec["mean"][t], mean), t
    assert torch.equal(final.v, state.v) and torch.equal(final.S, state.S) and torch.equal(final.M, state.M)
    assert (rec["v"].abs() == STATE_MAX).any() and torch.equal(v, rec["v"])
    for on, trigger in ((early_on, rec["early"]), (mean_on, rec["mean"])):
        fired = int(trigger.sum())
        assert (0 < fired < trigger.numel()) if on else fired == 0  # both values when on
