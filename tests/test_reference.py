"""Tests of the batched integer reference (eevact.sim.reference).

Expected values are worked out by hand in the comments, by Lava's own arithmetic
(``PyLifModelBitAcc.subthr_dynamics``, ``lava.proc.conv.utils``), or by the slow
plain-Python interpreter below (Python ints, one step at a time), never by calling the
batched code a second time.
"""
from __future__ import annotations

import dataclasses
import itertools

import numpy as np
import pytest
import torch
import torch.nn.functional as F

import eevact.deploy  # noqa: F401  (installs the Python 3.11 shim lava needs)
from eevact.errors import InputError
from eevact.quantize.ir import (Concat, Conv, Dense, Flatten, Input, IntNetwork, LIF,
                                LIReadout)
from eevact.sim.reference import (
    LIFConstants, LIFState, ReadoutState, conv_all_steps, dense_all_steps, exact_linear,
    li_readout_step, lif_chunk_in_range, lif_step, run_reference, scores_mean,
)


def run_lif(p: LIF, inputs) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steps ``lif_step`` over ``inputs`` (T, *shape) for one recording; returns u, v, s."""
    a = torch.as_tensor(np.asarray(inputs), dtype=torch.int64)
    state = LIFState.zeros(1, tuple(p.shape))
    us, vs, ss = [], [], []
    for t in range(a.shape[0]):
        s, state = lif_step(a[t][None], state, p)
        us.append(state.u[0].tolist())
        vs.append(state.v[0].tolist())
        ss.append(s[0].tolist())
    return np.array(us), np.array(vs), np.array(ss)


# --- LIF ---------------------------------------------------------------------------------

def test_lif_partial_decay_rounds_toward_zero():
    # keep_u = 4096 - (2048 + 1) = 2047, keep_v = 4096 - 1024 = 3072,
    # bias = [0, 5, -3] << 2 = [0, 20, -12], vth << 6 = 6400.
    p = LIF(shape=(3,), du=2048, dv=1024, vth=100, bias_mant=np.array([0, 5, -3]), bias_exp=2)
    u, v, s = run_lif(p, [[-15, 7, -2], [0, 3, 0], [0, 100, 0]])
    # t0: u = a·64 = [-960, 448, -128]; v = u + bias = [-960, 468, -140].
    # t1: n0 u = -(960·2047 >> 12) = -(1965120 >> 12) = -479 (a floor shift gives -480),
    #        v = -(960·3072 >> 12) + u = -720 - 479 = -1199;
    #     n1 u = (448·2047 >> 12) + 3·64 = 223 + 192 = 415, v = (468·3072 >> 12) + 415 + 20 = 351 + 435 = 786;
    #     n2 u = -(128·2047 >> 12) = -(262016 >> 12) = -63, v = -(140·3072 >> 12) - 63 - 12 = -105 - 75 = -180.
    # t2: n0 u = -(479·2047 >> 12) = -239, v = -(1199·3072 >> 12) - 239 = -899 - 239 = -1138;
    #     n1 u = (415·2047 >> 12) + 6400 = 207 + 6400 = 6607,
    #        v = (786·3072 >> 12) + 6607 + 20 = 589 + 6627 = 7216 > 6400: spike, v = 0;
    #     n2 u = -(63·2047 >> 12) = -31, v = -(180·3072 >> 12) - 31 - 12 = -135 - 43 = -178.
    np.testing.assert_array_equal(u, [[-960, 448, -128], [-479, 415, -63], [-239, 6607, -31]])
    np.testing.assert_array_equal(v, [[-960, 468, -140], [-1199, 786, -180], [-1138, 0, -178]])
    np.testing.assert_array_equal(s, [[0, 0, 0], [0, 0, 0], [0, 1, 0]])


def test_lif_threshold_is_strict_and_spike_resets():
    # du = 4095: u is this step's a·64; dv = 0: v integrates without leak; vth << 6 = 640.
    p = LIF(shape=(3,), du=4095, dv=0, vth=10, bias_mant=np.array([0, 1, 0]), bias_exp=0)
    u, v, s = run_lif(p, [[10, 10, 5], [0, 0, 5], [1, 0, 0]])
    # t0: v = [640, 641, 320]: 640 is not > 640; 641 spikes and resets.
    # t1: u = [0, 0, 320], v = [640, 0 + 1, 640].
    # t2: u = [64, 0, 0], v = [704 -> spike -> 0, 2, 640 (no spike)].
    np.testing.assert_array_equal(u, [[640, 640, 320], [0, 0, 320], [64, 0, 0]])
    np.testing.assert_array_equal(v, [[640, 0, 320], [640, 1, 640], [0, 2, 640]])
    np.testing.assert_array_equal(s, [[0, 1, 0], [0, 0, 0], [1, 0, 0]])


def test_lif_current_wrap_and_voltage_clip():
    # vth << 6 = 131071·64 = 8388544 = 2**23 - 64; du = 4095, dv = 0, no bias.
    p = LIF(shape=(6,), du=4095, dv=0, vth=131071, bias_mant=np.zeros(6, np.int64))
    a = [2 ** 17, 2 ** 17 + 1, -2 ** 17, -(2 ** 17 + 1), -(2 ** 17 - 1), 2 ** 25]
    u, v, s = run_lif(p, [a, a])
    # n0: c = 2**23 is not > 2**23: u = 8388608 (outside 24 bits); v clips to 8388607 and spikes.
    # n1: c = 8388672 > 2**23: u = c - 2**24 = -8388544.
    # n2: c = -2**23 <= -2**23: u = c + 2**24 = +8388608; v clips, spikes.
    # n3: c = -8388672: u = 8388544 = vth << 6 exactly: no spike at t0; at t1 v = 2·8388544 -> 8388607: spike.
    # n4: c = -8388544 stays; at t1 v = -16777088 clips to -(2**23 - 1).
    # n5: a << 6 = 2**31 overflows Lava's int32 to -2**31; u = -2**31 + 2**24 = -2130706432.
    u_step = [8388608, -8388544, 8388608, 8388544, -8388544, -2130706432]
    np.testing.assert_array_equal(u, [u_step, u_step])
    np.testing.assert_array_equal(v, [[0, -8388544, 0, 8388544, -8388544, -8388607],
                                      [0, -8388607, 0, 0, -8388607, -8388607]])
    np.testing.assert_array_equal(s, [[1, 0, 1, 0, 0, 0], [1, 0, 1, 1, 0, 0]])


def test_lif_step_matches_lavas_own_arithmetic():
    """lif_step against PyLifModelBitAcc's methods, called directly (no Lava runtime)."""
    from lava.proc.lif.models import PyLifModelBitAcc
    rng = np.random.default_rng(1)
    n = 64
    for du, dv, vth, bias_exp, a_bits in [(2048, 1024, 300, 3, 12), (0, 4095, 5000, 0, 18),
                                         (4095, 17, 131071, 7, 26), (1, 0, 0, 1, 20)]:
        p = LIF(shape=(n,), du=du, dv=dv, vth=vth, bias_mant=rng.integers(-4096, 4096, n),
                bias_exp=bias_exp)
        lava = PyLifModelBitAcc({})
        lava.u, lava.v = np.zeros(n, np.int32), np.zeros(n, np.int32)
        lava.du, lava.dv, lava.vth = du, dv, vth
        lava.bias_mant = p.bias_mant.astype(np.int16)
        lava.bias_exp = np.full(n, bias_exp, np.int16)
        lava.scale_threshold()
        state = LIFState.zeros(1, (n,))
        for _ in range(40):
            a = rng.integers(-2 ** a_bits, 2 ** a_bits, n).astype(np.int32)
            lava.scale_bias()
            lava.subthr_dynamics(activation_in=a.copy())
            spikes = lava.spiking_activation()
            lava.reset_voltage(spikes)
            s, state = lif_step(torch.from_numpy(a.astype(np.int64))[None], state, p)
            np.testing.assert_array_equal(state.u[0].numpy(), lava.u)
            np.testing.assert_array_equal(state.v[0].numpy(), lava.v)
            np.testing.assert_array_equal(s[0].numpy(), spikes.astype(np.int64))


def test_lif_in_range_shortcut_equals_full_rule():
    rng = np.random.default_rng(2)
    p = LIF(shape=(4, 5, 5), du=1000, dv=300, vth=2000, bias_mant=rng.integers(-4096, 4096, 4),
            bias_exp=5)
    consts = LIFConstants.of(p)
    state = LIFState(torch.from_numpy(rng.integers(-2 ** 22, 2 ** 22, (3, 4, 5, 5))),
                     torch.from_numpy(rng.integers(-2 ** 23 + 1, 2 ** 23, (3, 4, 5, 5))))
    a = torch.from_numpy(rng.integers(-2 ** 15, 2 ** 15, (3, 4, 5, 5)))  # |c| < 2**22 + 2**21
    s_full, full = lif_step(a, state, p, consts)
    s_fast, fast = lif_step(a, state, p, consts, in_range=True)
    assert torch.equal(s_full, s_fast) and torch.equal(full.u, fast.u) and torch.equal(full.v, fast.v)
    assert int(s_full.sum()) > 0 and int((full.v < 0).sum()) > 0


@pytest.mark.parametrize("du", [4095, 1000])
def test_lif_float64_chunk_equals_the_integer_steps(du):
    # The non-recording path of run_reference runs in-range chunks in float64; it must give
    # the integer rule's spikes and final state, negative voltages and resets included.
    rng = np.random.default_rng(3)
    p = LIF(shape=(3, 4, 4), du=du, dv=700, vth=300, bias_mant=rng.integers(-4096, 4096, 3),
            bias_exp=2)
    consts = LIFConstants.of(p)
    state = LIFState(torch.from_numpy(rng.integers(-2 ** 18, 2 ** 18, (2, 3, 4, 4))),
                     torch.from_numpy(rng.integers(-2 ** 20, 2 ** 20, (2, 3, 4, 4))))
    a = torch.from_numpy(rng.integers(-300, 700, (25, 2, 3, 4, 4)))
    spikes, final = lif_chunk_in_range(a, state, consts)
    step_state, expected = state, []
    for t in range(a.shape[0]):
        s, step_state = lif_step(a[t], step_state, p, consts)
        expected.append(s)
    assert torch.equal(spikes.to(torch.int64), torch.stack(expected))
    assert torch.equal(final.u, step_state.u) and torch.equal(final.v, step_state.v)
    assert 0 < int(spikes.sum()) < spikes.numel() and int((final.v < 0).sum()) > 0


@pytest.mark.parametrize("state_bits", [24, 16])
def test_recorded_plif_chunk_equals_the_integer_steps(state_bits):
    # A recorded PLIF chunk (the fine-tuning forward pass and verify record every node) runs
    # the same compiled pass and keeps u = a << 6 and v after each step: the step rule's
    # trace, through the clip at a narrower state width too.
    rng = np.random.default_rng(4)
    p = LIF(shape=(3, 4, 4), du=4095, dv=300, vth=200, bias_mant=rng.integers(-4096, 4096, 3),
            bias_exp=3, state_bits=state_bits)
    consts = LIFConstants.of(p)
    state = LIFState(torch.zeros(2, 3, 4, 4, dtype=torch.int64),
                     torch.from_numpy(rng.integers(-2 ** 14, 2 ** 14, (2, 3, 4, 4))))
    a = torch.from_numpy(rng.integers(-500, 400, (30, 2, 3, 4, 4)))
    spikes, final, trace = lif_chunk_in_range(a, state, consts, record=True)
    step_state, u, v, s = state, [], [], []
    for t in range(a.shape[0]):
        st, step_state = lif_step(a[t], step_state, p, consts)
        u.append(step_state.u), v.append(step_state.v), s.append(st)
    assert torch.equal(trace["u"], torch.stack(u)) and torch.equal(trace["v"], torch.stack(v))
    assert torch.equal(trace["s"], torch.stack(s)) and torch.equal(spikes, trace["s"])
    assert torch.equal(final.v, step_state.v)
    assert int(trace["s"].sum()) > 0
    if state_bits == 16:  # the negative clip was reached
        assert int((trace["v"] == -((1 << 15) - 1)).sum()) > 0


def test_lif_float64_chunk_threshold_is_strict():
    # By hand: no decay (dv = 0), no bias, vth << 6 = 320. Step 0: v = [5·64, 6·64] =
    # [320, 384] -> spikes [0, 1] (320 is not above 320), neuron 1 resets. Step 1: v =
    # [320 + 64, 0] -> spikes [1, 0], both end at 0.
    p = LIF(shape=(2,), du=4095, dv=0, vth=5, bias_mant=np.zeros(2, np.int64), bias_exp=0)
    a = torch.tensor([[[5, 6]], [[1, 0]]])
    spikes, final = lif_chunk_in_range(a, LIFState.zeros(1, (2,)), LIFConstants.of(p))
    assert spikes.to(torch.int64).tolist() == [[[0, 1]], [[1, 0]]]
    assert final.v.tolist() == [[0, 0]] and final.u.tolist() == [[64, 0]]


def _input_lif_network(lif: LIF, max_count: int) -> IntNetwork:
    """Input ``lif.shape`` -> ``lif`` directly (an input layer of neurons, as a netx import
    has: the counts are its ``a``) -> identity Dense -> a readout that only integrates."""
    n = int(np.prod(lif.shape))
    nodes = {"input": Input(shape=(1, 1, n), max_count=max_count),
             "lif": dataclasses.replace(lif, shape=(1, 1, n), bias_mant=np.asarray(
                 lif.bias_mant).reshape(() if np.ndim(lif.bias_mant) == 0 else (1, 1, n))),
             "flat": Flatten(in_shape=(1, 1, n)),
             "dense": Dense(weight=np.eye(n, dtype=np.int64)),
             "readout": LIReadout(n_classes=n, dv=np.full(n, 4095), bias=np.zeros(n, np.int64),
                                  vth_early=0, vth_mean=0, early_on=0, mean_on=0)}
    return IntNetwork(nodes=nodes, edges=[("input", "lif"), ("lif", "flat"), ("flat", "dense"),
                                          ("dense", "readout")],
                      dt_us=1000, class_names=[str(i) for i in range(n)])


def test_lif_periodic_reset_by_hand():
    # No decay (dv = 0), no spikes (vth << 6 far above), a = 1 every step: v grows by 64 a
    # step. reset_interval 3, offset 1: u and v are zeroed after steps 1 and 4, which the
    # trace still shows; steps 2 and 5 start from 0. v = 64, 128 | 64, 128, 192 | 64, 128.
    lif = LIF(shape=(2,), du=4095, dv=0, vth=100_000, bias_mant=np.zeros((), np.int64),
              reset_interval=3, reset_offset=1)
    net = _input_lif_network(lif, max_count=1)
    frames = torch.ones((7, 1, 1, 1, 2), dtype=torch.int64)
    for engine, chunk in itertools.product(("compiled", "torch"), (None, 1, 2, 3)):
        trace = run_reference(net, frames, record=True, engine=engine, chunk_steps=chunk).trace
        assert trace["lif"]["v"][:, 0, 0, 0, 0].tolist() == [64, 128, 64, 128, 192, 64, 128], \
            (engine, chunk)
        assert trace["lif"]["u"][:, 0, 0, 0, 0].tolist() == [64] * 7
    none = dataclasses.replace(lif, reset_interval=0, reset_offset=0)  # the default: no reset
    trace = run_reference(_input_lif_network(none, 1), frames, record=True).trace
    assert trace["lif"]["v"][:, 0, 0, 0, 0].tolist() == [64 * t for t in range(1, 8)]


@pytest.mark.parametrize("du", [4095, 1000])
def test_lif_periodic_reset_equals_the_step_rule_with_zeroing(du):
    """Every path of the LIF rule (the compiled PLIF pass, the float64 chunk, the torch
    steps; recorded or not; chunks of any length) with a periodic reset equals
    :func:`lif_step` looped with ``u = v = 0`` after each step ``t`` with ``t mod 5 = 2``;
    the resets matter (the run without them differs) and land on non-zero states."""
    rng = np.random.default_rng(8)
    lif = LIF(shape=(6,), du=du, dv=900, vth=40, bias_mant=rng.integers(-300, 300, 6),
              bias_exp=3, reset_interval=5, reset_offset=2)
    counts = rng.integers(0, 9, size=(23, 3, 1, 1, 6))
    a = torch.from_numpy(counts.reshape(23, 3, 6))
    state, u, v, s = LIFState.zeros(3, (6,)), [], [], []
    for t in range(23):
        st, state = lif_step(a[t], state, lif)
        u.append(state.u), v.append(state.v), s.append(st)
        if t % 5 == 2:
            assert int(state.v.abs().sum()) > 0  # a reset of a non-zero state
            state = LIFState.zeros(3, (6,))
    u, v, s = (torch.stack(x).reshape(23, 3, 1, 1, 6) for x in (u, v, s))
    net = _input_lif_network(lif, max_count=8)
    for engine, chunk in itertools.product(("compiled", "torch"), (None, 1, 3, 7)):
        run = run_reference(net, torch.from_numpy(counts), record=True, engine=engine,
                            chunk_steps=chunk).trace["lif"]
        for key, want in (("u", u), ("v", v), ("s", s)):
            assert torch.equal(run[key], want), (engine, chunk, key)
        # not recorded: the spikes reach the readout (S is 64 × the spikes so far, delayed)
        S = run_reference(net, torch.from_numpy(counts), engine=engine, chunk_steps=chunk).readout["S"]
        before = torch.cat([torch.zeros_like(s[:1]), s[:-1]]).reshape(23, 3, 6).cumsum(0)
        assert torch.equal(S, 64 * before), (engine, chunk)
    free = run_reference(_input_lif_network(dataclasses.replace(lif, reset_interval=0, reset_offset=0), 8),
                         torch.from_numpy(counts), record=True).trace["lif"]
    assert not torch.equal(free["v"], v) and 0 < int(s.sum()) < s.numel() // 2


# --- readout -------------------------------------------------------------------------------

def test_readout_hand_sequence():
    # keep = 4096 - dv = [4096, 2048, 4096]; vth_early << 6 = 64; M = 50·t.
    p = LIReadout(n_classes=3, dv=np.array([0, 2048, 0]), bias=np.array([10, -7, 0]),
                  vth_early=1, vth_mean=50)
    a = torch.tensor([[1, 2, 2 ** 17], [-1, 0, 0], [0, -3, -2 ** 17], [0, 0, 0]])
    state = ReadoutState.zeros(1, 3)
    rows = {k: [] for k in ("v", "S", "M", "early", "mean")}
    for t in range(4):
        early, mean, state = li_readout_step(a[t][None], state, p)
        for k, val in (("v", state.v), ("S", state.S), ("M", state.M), ("early", early), ("mean", mean)):
            rows[k].append(val[0].tolist())
    # c0: v = 64 + 10 = 74; 74 - 64 + 10 = 20; 20 + 10 = 30; 40.
    # c1: v = 128 - 7 = 121; (121·2048 >> 12) - 7 = 60 - 7 = 53; 26 - 192 - 7 = -173;
    #     -(173·2048 >> 12) - 7 = -86 - 7 = -93 (toward zero; a floor shift gives -94).
    # c2: v = 2**23 clips to 8388607; stays; 8388607 - 2**23 = -1; -1.
    assert rows["v"] == [[74, 121, 8388607], [20, 53, 8388607], [30, -173, -1], [40, -93, -1]]
    assert rows["S"] == [[74, 121, 8388607], [94, 174, 16777214], [124, 1, 16777213],
                         [164, -92, 16777212]]
    assert rows["M"] == [[50] * 3, [100] * 3, [150] * 3, [200] * 3]
    assert rows["early"] == [[1, 1, 1], [0, 0, 1], [0, 0, 0], [0, 0, 0]]
    assert rows["mean"] == [[1, 1, 1], [0, 1, 1], [0, 0, 1], [0, 0, 1]]


# --- synapses --------------------------------------------------------------------------------

X4 = np.array([[1, 0, 2, 0], [0, 3, 0, 1], [2, 0, 0, 4], [0, 1, 5, 0]])
W3 = np.array([[1, 2, 0], [0, -1, 3], [4, 0, 0]])
# Cross-correlation with padding 1: out[y, x] = X[y-1, x-1] + 2·X[y-1, x] - X[y, x]
# + 3·X[y, x+1] + 4·X[y+1, x-1] (zero outside), e.g. out[2, 2] = 3 + 0 - 0 + 12 + 4 = 19.
CONV_S1 = [[-1, 6, 10, 0], [11, 6, 7, 1], [-2, 6, 19, 18], [7, 16, -5, 8]]


@pytest.mark.parametrize("stride, expected", [
    (1, CONV_S1),
    (2, [[-1, 10], [-2, 19]]),  # rows/columns 0 and 2 of the stride-1 result
])
def test_conv_cross_correlation_by_hand_with_delay(stride, expected):
    n = len(expected)
    p = Conv(weight=W3[None, None], stride=(stride, stride), padding=(1, 1),
             in_shape=(1, 4, 4), out_shape=(1, n, n))
    s = np.zeros((3, 1, 1, 4, 4), np.int64)
    s[0, 0, 0] = X4
    s[1, 0, 0] = 2 * X4
    a = conv_all_steps(s, p)
    assert a.dtype == torch.int64 and a.shape == (3, 1, 1, n, n)
    assert not a[0].any()  # nothing arrives at t = 0
    np.testing.assert_array_equal(a[1, 0, 0].numpy(), expected)  # from s[0]
    np.testing.assert_array_equal(a[2, 0, 0].numpy(), 2 * np.array(expected))  # from s[1]


def test_conv_equals_lava_true_convolution_of_flipped_kernel():
    """The IR's cross-correlation equals what Lava's Conv computes on the builder's kernel:
    transposed to Lava's (out, kx, ky, in) with the spatial axes flipped."""
    from lava.proc.conv import utils
    rng = np.random.default_rng(3)
    w = rng.integers(-128, 128, (3, 2, 3, 2))  # (out, in, kh, kw), non-square kernel
    x = rng.integers(0, 16, (2, 5, 6))          # (C, H, W)
    for stride, padding in [((1, 1), (1, 0)), ((2, 1), (1, 1))]:
        Ho = (5 + 2 * padding[0] - 3) // stride[0] + 1
        Wo = (6 + 2 * padding[1] - 2) // stride[1] + 1
        p = Conv(weight=w, stride=stride, padding=padding, in_shape=(2, 5, 6), out_shape=(3, Ho, Wo))
        ours = conv_all_steps(np.stack([x, x])[:, None], p)[1, 0].numpy()
        w_lava = np.ascontiguousarray(w.transpose(0, 3, 2, 1)[:, ::-1, ::-1, :]).astype(np.int32)
        lava = utils.conv(x.transpose(2, 1, 0).astype(np.int32), w_lava, kernel_size=(2, 3),
                          stride=stride[::-1], padding=padding[::-1], dilation=(1, 1), groups=1)
        np.testing.assert_array_equal(ours, utils.signed_clamp(lava, bits=24).transpose(2, 1, 0))


def test_conv_output_wraps_at_24_bits():
    # 1x1 kernel, weights 127 and -128: 127·66052 = 8388604 fits; 127·66053 = 8388731
    # wraps to 8388731 - 2**24 = -8388485; -128·66052 = -8454656 -> +2**24 = 8322560;
    # -128·66053 = -8454784 -> 8322432 (Lava's signed_clamp wraps, it does not saturate).
    p = Conv(weight=np.array([127, -128]).reshape(2, 1, 1, 1), stride=(1, 1), padding=(0, 0),
             in_shape=(1, 1, 2), out_shape=(2, 1, 2))
    s = np.array([[[[[66052, 66053]]]], [[[[0, 0]]]]])
    a = conv_all_steps(s, p)
    np.testing.assert_array_equal(a[1, 0].numpy().reshape(2, 2), [[8388604, -8388485],
                                                                  [8322560, 8322432]])


W_DENSE = np.array([[1, -2, 3], [-4, 5, -6]])


@pytest.mark.parametrize("weight_exp, expected", [
    (0, [[-1, 1], [1, -1], [4, -10]]),
    (2, [[-4, 4], [4, -4], [16, -40]]),
    # np.right_shift floors: -1 >> 1 = -1 (a shift toward zero would give 0)
    (-1, [[-1, 0], [0, -1], [2, -5]]),
])
def test_dense_binary_shift_and_delay(weight_exp, expected):
    # Binary input (num_message_bits = 0): a graded 2 or 5 counts as 1 (Lava's astype(bool)).
    # W @ [1,1,0] = [-1, 1]; W @ [0,1,1] = [1, -1]; W @ [1,0,1] = [4, -10].
    # weight_exp = -1: [-1, 1] >> 1 = [-1, 0]; [1, -1] >> 1 = [0, -1]; [4, -10] >> 1 = [2, -5].
    p = Dense(weight=W_DENSE, weight_exp=weight_exp, num_message_bits=0)
    s = np.array([[1, 1, 0], [0, 1, 1], [2, 0, 5], [0, 0, 0]])[:, None]
    a = dense_all_steps(s, p)
    assert a.shape == (4, 1, 2) and not a[0].any()
    np.testing.assert_array_equal(a[1:, 0].numpy(), expected)


def test_dense_graded_negative_exponent_floors():
    # W @ [1,2,0] = [1-4, -4+10] = [-3, 6]   >> 1 = [-2, 3]  (truncation would give -1)
    # W @ [2,0,5] = [2+15, -8-30] = [17, -38] >> 1 = [8, -19]
    # W @ [0,0,1] = [3, -6]                  >> 1 = [1, -3]
    p = Dense(weight=W_DENSE, weight_exp=-1, num_message_bits=4)
    a = dense_all_steps(np.array([[1, 2, 0], [2, 0, 5], [0, 0, 1]])[:, None], p)
    np.testing.assert_array_equal(a[:, 0].numpy(), [[0, 0], [-2, 3], [8, -19]])


def test_lava_keeps_doubled_mixed_sign_mantissas_at_8_bits():
    """The fact the Dense mapping relies on: with Loihi's 8-bit weights, Lava's clip/truncate
    keep a mixed-sign matrix stored as 2m (even values in [-256, 254]) unchanged, while m
    itself loses its lowest bit; single-sign matrices keep m as it is."""
    from lava.utils.weightutils import SignMode, clip_weights, determine_sign_mode, truncate_weights

    from eevact.deploy.graph import lava_dense_weights
    w = np.array([[-128, 127, 3], [-1, 0, 64]])
    mode = determine_sign_mode(w)
    assert mode == SignMode.MIXED
    np.testing.assert_array_equal(truncate_weights(clip_weights(w, mode, 8), mode, 8),
                                  [[-128, 126, 2], [-2, 0, 64]])  # m itself: odd ones lose a bit
    stored, exp = lava_dense_weights(w, -2)
    assert exp == -3
    np.testing.assert_array_equal(truncate_weights(clip_weights(stored, mode, 8), mode, 8), 2 * w)
    for w1 in (np.array([[0, 127, 3]]), np.array([[-128, -3, 0]])):
        m1 = determine_sign_mode(w1)
        stored, exp = lava_dense_weights(w1, 0)
        assert exp == 0
        np.testing.assert_array_equal(truncate_weights(clip_weights(stored, m1, 8), m1, 8), w1)


# --- exactness of the float path ---------------------------------------------------------------

def py_conv(x, w, stride, padding, wrap=True):
    """Plain-Python cross-correlation of one frame: x[C][H][W], w[O][C][kh][kw]."""
    C, H, W = len(x), len(x[0]), len(x[0][0])
    O, kh, kw = len(w), len(w[0][0]), len(w[0][0][0])
    Ho, Wo = (H + 2 * padding[0] - kh) // stride[0] + 1, (W + 2 * padding[1] - kw) // stride[1] + 1
    out = [[[0] * Wo for _ in range(Ho)] for _ in range(O)]
    for o, y, xx in itertools.product(range(O), range(Ho), range(Wo)):
        acc = 0
        for c, ky, kx in itertools.product(range(C), range(kh), range(kw)):
            iy, ix = y * stride[0] + ky - padding[0], xx * stride[1] + kx - padding[1]
            if 0 <= iy < H and 0 <= ix < W:
                acc += int(w[o][c][ky][kx]) * int(x[c][iy][ix])
        out[o][y][xx] = wrap24(acc) if wrap else acc
    return out


def wrap24(x: int) -> int:
    return (x + 2 ** 23) % 2 ** 24 - 2 ** 23


def wrap32(x: int) -> int:
    return (x + 2 ** 31) % 2 ** 32 - 2 ** 31


def test_conv_exact_beyond_float32_range():
    rng = np.random.default_rng(4)
    w = np.full((1, 16, 3, 3), 127)
    x = rng.integers(4000, 8192, (16, 4, 4))
    x[0, 1, 1] += 1 - x[:, 0:3, 0:3].sum() % 2  # the window of output (1, 1) sums to an odd number
    exact = py_conv(x.tolist(), w.tolist(), (1, 1), (1, 1), wrap=False)
    centre = exact[0][1][1]  # 127 · odd: an odd integer above 2**24, which float32 cannot hold
    assert centre > 2 ** 24 and centre % 2 == 1
    # So a float32 conv is wrong somewhere, while the reference stays exact.
    f32 = F.conv2d(torch.from_numpy(x)[None].float(), torch.from_numpy(w).float(), padding=1)
    assert not torch.equal(f32.to(torch.int64)[0], torch.tensor(exact))
    p = Conv(weight=w, stride=(1, 1), padding=(1, 1), in_shape=(16, 4, 4), out_shape=(1, 4, 4))
    ours = conv_all_steps(np.stack([x, x])[:, None], p)
    np.testing.assert_array_equal(ours[1, 0].numpy(), [[[wrap24(v) for v in row] for row in exact[0]]])


def test_exact_linear_splits_inputs_beyond_float64_range():
    rng = np.random.default_rng(5)
    w = torch.from_numpy(rng.integers(-128, 128, (2, 3, 3, 3)))
    x = torch.from_numpy(rng.integers(-2 ** 45, 2 ** 45, (1, 3, 5, 5)))
    row_l1 = int(w.abs().sum(dim=(1, 2, 3)).max())
    assert row_l1 * int(x.abs().max()) > 2 ** 53

    def apply(xf):
        return F.conv2d(xf, w.to(xf.dtype), stride=2, padding=1)

    got = exact_linear(x, apply, row_l1)
    exact = py_conv(x[0].tolist(), w.tolist(), (2, 2), (1, 1), wrap=False)
    assert got.tolist() == [exact]


# --- whole networks against a slow per-step interpreter -------------------------------------------

def py_decay(x: int, keep: int) -> int:
    return (1 if x > 0 else -1 if x < 0 else 0) * ((abs(x) * keep) >> 12)


def py_run(net: IntNetwork, frames: np.ndarray) -> dict:
    """One recording, one step at a time, plain Python ints: {node: {var: [per-step lists]}}."""
    order = net.topological_order()
    pred = {n: net.predecessors(n) for n in order}
    last_in = {n: None for n in order}
    state: dict = {}
    trace = {n: {} for n in order}

    def put(n, var, value):
        trace[n].setdefault(var, []).append(value)

    for t in range(frames.shape[0]):
        val = {}
        for n in order:
            node = net.nodes[n]
            ins = [val[p] for p in pred[n]]
            if isinstance(node, Input):
                val[n] = np.minimum(frames[t], node.max_count).tolist()
                put(n, "s", val[n])
            elif isinstance(node, Conv):
                prev = last_in[n] if last_in[n] is not None else np.zeros(node.in_shape, int).tolist()
                val[n] = py_conv(prev, node.weight.tolist(), node.stride, node.padding)
                last_in[n] = ins[0]
                put(n, "a", val[n])
            elif isinstance(node, Dense):
                prev = last_in[n] if last_in[n] is not None else [0] * node.weight.shape[1]
                if node.num_message_bits == 0:
                    prev = [1 if x != 0 else 0 for x in prev]
                acc = [sum(int(w) * x for w, x in zip(row, prev)) for row in node.weight]
                if node.num_message_bits > 0:
                    acc = [wrap32(x) for x in acc]
                e = node.weight_exp
                val[n] = [wrap32(x << e if e > 0 else x >> -e) for x in acc]
                last_in[n] = ins[0]
                put(n, "a", val[n])
            elif isinstance(node, Flatten):
                val[n] = np.asarray(ins[0]).reshape(-1).tolist()
            elif isinstance(node, Concat):
                val[n] = [x for part in ins for x in part]
            elif isinstance(node, LIF):
                shape = tuple(node.shape)
                a = np.asarray(ins[0]).reshape(-1).tolist()
                mant = node.bias_mant if node.bias_mant.shape == shape else node.bias_mant.reshape(-1, 1, 1)
                bias = np.broadcast_to(mant << node.bias_exp, shape).reshape(-1).tolist()
                u, v = state.get(n, ([0] * len(a), [0] * len(a)))
                s = []
                for i in range(len(a)):
                    c = wrap32(py_decay(u[i], 4096 - node.du - 1) + wrap32(a[i] << 6))
                    u[i] = c - 2 ** 24 if c > 2 ** 23 else c + 2 ** 24 if c <= -2 ** 23 else c
                    v[i] = max(-(2 ** 23 - 1), min(2 ** 23 - 1, wrap32(
                        py_decay(v[i], 4096 - node.dv) + u[i] + int(bias[i]))))
                    s.append(1 if v[i] > node.vth << 6 else 0)
                    if s[i]:
                        v[i] = 0
                state[n] = (u, v)
                val[n] = np.reshape(s, shape).tolist()
                for var, x in (("u", u), ("v", v), ("s", s)):
                    put(n, var, np.reshape(x, shape).tolist())
            elif isinstance(node, LIReadout):
                v, S, M = state.get(n, ([0] * node.n_classes, [0] * node.n_classes, 0))
                M += node.vth_mean
                early, mean = [], []
                for c in range(node.n_classes):
                    v[c] = max(-(2 ** 23 - 1), min(2 ** 23 - 1, py_decay(v[c], 4096 - int(node.dv[c]))
                                                   + (ins[0][c] << 6) + int(node.bias[c])))
                    S[c] += v[c]
                    early.append(1 if v[c] > node.vth_early << 6 else 0)
                    mean.append(1 if S[c] > M else 0)
                state[n] = (v, S, M)
                for var, x in (("v", v), ("S", S), ("early", early), ("mean", mean)):
                    put(n, var, list(x))
    return trace


def two_stream_net(rng, *, w_lo=-60, w_hi=80, max_count=3, bias_lo=-200, bias_hi=200,
                   vth=40) -> IntNetwork:
    """input → conv/LIF → {ventral conv s2/LIF, dorsal conv/LIF} → flatten → concat →
    dense/LIF → dense → readout, with tiny shapes."""
    def conv(cin, cout, hw, stride, k=3):
        pad = k // 2
        ho = (hw + 2 * pad - k) // stride + 1
        return Conv(rng.integers(w_lo, w_hi, (cout, cin, k, k)), (stride, stride), (pad, pad),
                    (cin, hw, hw), (cout, ho, ho))

    def lif(shape, du, dv, per_channel=True):
        n_bias = shape[0] if per_channel else int(np.prod(shape))
        bias = rng.integers(bias_lo, bias_hi + 1, n_bias)
        return LIF(shape, du, dv, vth, bias if per_channel else bias.reshape(shape), 1)

    nodes = {
        "in": Input((2, 6, 6), max_count),
        "c0": conv(2, 3, 6, 1), "l0": lif((3, 6, 6), 4095, 700),
        "v1": conv(3, 2, 6, 2), "lv": lif((2, 3, 3), 2000, 300, per_channel=False),
        "d1": conv(3, 2, 6, 1, k=1), "ld": lif((2, 6, 6), 4095, 0),
        "fv": Flatten((2, 3, 3)), "fd": Flatten((2, 6, 6)), "cat": Concat(),
        "fc": Dense(rng.integers(w_lo, w_hi, (5, 18 + 72)), weight_exp=-1),
        "lf": LIF((5,), 100, 1500, vth, rng.integers(bias_lo, bias_hi + 1, 5), 0),
        "ro": Dense(rng.integers(w_lo, w_hi, (3, 5)), weight_exp=2),
        "out": LIReadout(3, np.array([0, 500, 3000]), rng.integers(-300, 300, 3), 20, 400),
    }
    edges = [("in", "c0"), ("c0", "l0"), ("l0", "v1"), ("v1", "lv"), ("l0", "d1"), ("d1", "ld"),
             ("lv", "fv"), ("ld", "fd"), ("fv", "cat"), ("fd", "cat"), ("cat", "fc"),
             ("fc", "lf"), ("lf", "ro"), ("ro", "out")]
    return IntNetwork(nodes, edges, dt_us=2000, class_names=["a", "b", "c"])


def assert_trace_equal(result, net, frames):
    for b in range(frames.shape[1]):
        expected = py_run(net, frames[:, b])
        for node, variables in expected.items():
            for var, steps in variables.items():
                got = result.trace[node][var][:, b]
                assert got.dtype == torch.int64
                assert got.tolist() == steps, f"{node}.{var} of recording {b}"


@pytest.mark.parametrize("config", ["moderate", "saturating"])
def test_two_stream_net_matches_slow_interpreter(config):
    rng = np.random.default_rng(6)
    if config == "moderate":
        net = two_stream_net(rng)
        frames = rng.integers(0, 6, (10, 2, 2, 6, 6))  # counts above max_count = 3 get clipped
    else:  # c0's |a << 6| exceeds 2**23: Lava's u wrap and v clip occur in l0
        net = two_stream_net(rng, w_lo=-40, w_hi=128, max_count=255, vth=131071)
        frames = rng.integers(128, 256, (10, 2, 2, 6, 6))
    result = run_reference(net, frames, record=True)
    assert_trace_equal(result, net, frames)
    assert set(result.trace) == {"in", "c0", "l0", "v1", "lv", "d1", "ld", "fc", "lf", "ro", "out"}
    assert result.trace["l0"]["s"].shape == (10, 2, 3, 6, 6)
    for var in ("v", "S", "early", "mean"):
        assert torch.equal(result.readout[var], result.trace["out"][var])
    assert torch.equal(scores_mean(result), result.readout["S"])
    if config == "moderate":
        assert result.trace["in"]["s"].max() == 3 and int(result.trace["l0"]["s"].sum()) > 0
        assert int(result.trace["lf"]["s"].sum()) > 0  # spikes reach the fusion layer
    else:
        # du = 4095, so l0's u would be a << 6 without Lava's wrap rule
        assert bool((result.trace["l0"]["u"] != result.trace["c0"]["a"] << 6).any())
        assert int((result.trace["l0"]["v"] == -(2 ** 23 - 1)).sum()) > 0


def test_chunking_and_batching_do_not_change_the_result():
    rng = np.random.default_rng(7)
    net = two_stream_net(rng)
    frames = torch.from_numpy(rng.integers(0, 4, (13, 3, 2, 6, 6)).astype(np.uint8))
    whole = run_reference(net, frames, record=True)
    parts = run_reference(net, frames, record=True, batch_size=2, chunk_steps=4)
    for node, variables in whole.trace.items():
        for var, value in variables.items():
            assert torch.equal(parts.trace[node][var], value), f"{node}.{var}"
    plain = run_reference(net, frames, chunk_steps=5)
    assert plain.trace is None
    # Without recording, some synapses hand floats to float64 LIF chunks and others do not:
    # the readout below checks both paths against the recorded (integer) run.
    from eevact.sim.reference import _Program
    program = _Program(net)
    synapses = {n for n in program.order if isinstance(net.nodes[n], (Conv, Dense))}
    assert program.float_out and synapses - program.float_out
    for var, value in whole.readout.items():
        assert torch.equal(plain.readout[var], value)
    for node in whole.synops:
        for kind in ("macs", "acs"):
            assert torch.equal(parts.synops[node][kind], whole.synops[node][kind])


def test_readout_latency_is_the_number_of_synapse_layers():
    rng = np.random.default_rng(8)
    net = two_stream_net(rng, w_lo=1, w_hi=6, bias_lo=0, bias_hi=0, vth=0)
    net.nodes["out"].bias = np.zeros(3, np.int64)
    assert net.latency()["out"] == 4  # c0, v1|d1, fc, ro
    frames = np.zeros((8, 1, 2, 6, 6), np.int64)
    frames[0, 0, :, 2, 3] = 1  # an impulse at t = 0 only
    result = run_reference(net, frames, record=True)
    v = result.readout["v"][:, 0]
    assert not v[:4].any() and bool((v[4] > 0).all())
    for name, first in (("c0", 1), ("l0", 1), ("v1", 2), ("lv", 2), ("d1", 2), ("fc", 3), ("ro", 4)):
        var = "s" if name.startswith("l") else "a"
        x = result.trace[name][var][:, 0].reshape(8, -1)
        assert not x[:first].any() and bool(x[first].any()), name


def test_synops_by_hand():
    # conv: out[y, x] = X[y, x] + 2·X[y, x+1]; a pixel is read by out[y, x] and, if x > 0,
    # by out[y, x-1]: fan-out 1 in column 0, else 2. t0 pixels (0,0), (1,2): 1 + 2; t1 (1,1): 2.
    # -> 5 MACs (graded counts). LIF (vth 0, no leak): spikes where conv output > 0:
    # t1 from t0: (0,0)=2, (1,1)=2, (1,2)=1 -> flat 0, 4, 5; t2 from t1: (1,0)=8, (1,1)=4 -> 3, 4.
    # Dense column non-zeros: col0 1, col3 2, col4 1, col5 1: t1 1+1+1, t2 2+1 -> 6 ACs.
    w = np.zeros((1, 1, 3, 3), np.int64)
    w[0, 0, 1, 1], w[0, 0, 1, 2] = 1, 2
    dense = np.array([[1, 0, 0, 2, 0, 3, 0, 0, 0], [0, 0, 0, 1, 1, 0, 0, 0, 0]])
    net = IntNetwork(
        nodes={"in": Input((1, 3, 3), 5),
               "c": Conv(w, (1, 1), (1, 1), (1, 3, 3), (1, 3, 3)),
               "l": LIF((1, 3, 3), 4095, 0, 0, np.zeros(1, np.int64)),
               "f": Flatten((1, 3, 3)), "d": Dense(dense),
               "out": LIReadout(2, np.zeros(2, np.int64), np.zeros(2, np.int64), 1, 1)},
        edges=[("in", "c"), ("c", "l"), ("l", "f"), ("f", "d"), ("d", "out")],
        dt_us=1000, class_names=["x", "y"])
    frames = np.zeros((3, 2, 1, 3, 3), np.int64)
    frames[0, 0, 0, 0, 0], frames[0, 0, 0, 1, 2], frames[1, 0, 0, 1, 1] = 2, 1, 4
    result = run_reference(net, frames, record=True)
    spikes = result.trace["l"]["s"][:, 0].reshape(3, 9)
    assert [torch.nonzero(spikes[t]).flatten().tolist() for t in range(3)] == [[], [0, 4, 5], [3, 4]]
    assert result.synops["c"]["macs"].tolist() == [5, 0] and result.synops["c"]["acs"].tolist() == [0, 0]
    assert result.synops["d"]["acs"].tolist() == [6, 0] and result.synops["d"]["macs"].tolist() == [0, 0]


# --- bad input -------------------------------------------------------------------------------

def test_bad_input_raises_input_error():
    rng = np.random.default_rng(9)
    net = two_stream_net(rng)
    good = np.zeros((2, 1, 2, 6, 6), np.int64)
    with pytest.raises(InputError, match="integer"):
        run_reference(net, good.astype(np.float32))
    with pytest.raises(InputError, match="shape"):
        run_reference(net, good[:, :, :1])
    bad = good.copy()
    bad[0, 0, 0, 0, 0] = -1
    with pytest.raises(InputError, match="negative"):
        run_reference(net, bad)
    with pytest.raises(InputError, match="batch_size"):
        run_reference(net, good, batch_size=0)
    net.edges.remove(("d1", "ld"))  # the dorsal stream loses its LIF input
    with pytest.raises(InputError, match="invalid integer network"):
        run_reference(net, good)
    with pytest.raises(InputError, match="conv"):
        conv_all_steps(good[:, :, :, :4, :4], net.nodes["c0"])
