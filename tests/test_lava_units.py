"""Single units on real Lava, against values worked out by hand in this file.

Each case is a tiny IR network run through ``build_lava_graph`` + ``run_lava``; the
expected numbers below were computed by hand from the equations (decays rounded toward
zero, one step of delay per synapse, ``a << 6`` into the state, ``v > vth << 6``), so they
pin the orientation of Lava's tensors, the kernel flip, stride/padding order, the
column permutation of Dense, the delays and the readout arithmetic.
"""
import numpy as np
import pytest
import torch

from eevact.deploy.readout.models import li_readout_step
from eevact.quantize.ir import Conv, Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.lava_runner import fit_steps, run_lava


def _net(nodes: dict) -> IntNetwork:
    names = list(nodes)
    return IntNetwork(nodes=nodes, edges=list(zip(names, names[1:])), dt_us=1000,
                      class_names=[f"c{i}" for i in range(nodes[names[-1]].n_classes)])


def _tail(n_in: int) -> dict:
    """A readout behind the unit under test (an IR network must end in one)."""
    return {"dense_out": Dense(np.ones((1, n_in), dtype=np.int64)),
            "readout": LIReadout(1, np.array([0]), np.array([0]), 0, 0)}


def _values(run, node: str, var: str) -> list:
    t = run.trace[node][var]
    assert t.dtype == torch.int64 and t.shape[1] == 1
    return t[:, 0].tolist()


def test_dense_lif_by_hand():
    # 3 graded inputs -> Dense (mixed signs, odd weights, weight_exp 1) -> 2 LIF neurons.
    w = np.array([[3, -1, 2], [-5, 4, 1]])
    nodes = {"input": Input((1, 1, 3), max_count=3), "flat": Flatten((1, 1, 3)),
             "dense": Dense(w, weight_exp=1, num_message_bits=2),
             "lif": LIF((2,), du=2048, dv=1024, vth=10, bias_mant=np.array([3, -2]), bias_exp=2),
             **_tail(2)}
    x = np.array([[1, 0, 2], [0, 3, 1], [2, 2, 0], [0, 0, 0]]).reshape(4, 1, 1, 3)
    run = run_lava(_net(nodes), x)

    # a[t] = (W @ x[t-1]) << 1, a[0] = 0:  W@x0 = [7, -3], W@x1 = [-1, 13], W@x2 = [4, -2]
    assert _values(run, "dense", "a") == [[0, 0], [14, -6], [-2, 26], [8, -4]]
    # keep_u = 4096 - 2049 = 2047, keep_v = 4096 - 1024 = 3072, bias = [12, -8], vth << 6 = 640
    # neuron 0: t1 u = 14·64 = 896, v = (12·3072 >> 12) + 896 + 12 = 9 + 908 = 917 > 640 -> spike
    #           t2 u = (896·2047 >> 12) - 128 = 447 - 128 = 319, v = 0 + 319 + 12 = 331
    #           t3 u = (319·2047 >> 12) + 512 = 159 + 512 = 671, v = 248 + 671 + 12 = 931 -> spike
    # neuron 1: t0 v = -8; t1 u = -384, v = -(8·3072 >> 12) - 384 - 8 = -6 - 392 = -398
    #           t2 u = -(384·2047 >> 12) + 1664 = -191 + 1664 = 1473,
    #              v = -(398·3072 >> 12) + 1473 - 8 = -298 + 1465 = 1167 -> spike
    #           t3 u = (1473·2047 >> 12) - 256 = 736 - 256 = 480, v = 0 + 480 - 8 = 472
    assert _values(run, "lif", "u") == [[0, 0], [896, -384], [319, 1473], [671, 480]]
    assert _values(run, "lif", "v") == [[12, -8], [0, -398], [331, 0], [0, 472]]
    assert _values(run, "lif", "s") == [[0, 0], [1, 0], [0, 1], [1, 0]]
    # the input itself is recorded as it was sent, in the IR layout (C, H, W)
    assert _values(run, "input", "s") == x.tolist()


def test_graded_mixed_sign_dense_with_negative_exponent_on_lava_by_hand():
    """Odd mixed-sign mantissas and weight_exp -1 travel to Lava as 2m with weight_exp -2
    (8-bit weights): the sums must be Σ m·x floored by 2, not Σ m·x with odd weights lost."""
    w = np.array([[3, -1, 127], [-5, -128, 1]])
    nodes = {"input": Input((1, 1, 3), max_count=3), "flat": Flatten((1, 1, 3)),
             "dense": Dense(w, weight_exp=-1, num_message_bits=2),
             "lif": LIF((2,), du=4095, dv=0, vth=100000, bias_mant=np.array([0, 0])),
             **_tail(2)}
    x = np.array([[1, 0, 2], [0, 3, 1], [3, 3, 3]]).reshape(3, 1, 1, 3)
    run = run_lava(_net(nodes), x)
    # W@x0 = [3 + 254, -5 + 2] = [257, -3] >> 1 = [128, -2]   (floor: -1.5 -> -2)
    # W@x1 = [-3 + 127, -384 + 1] = [124, -383] >> 1 = [62, -192]
    assert _values(run, "dense", "a") == [[0, 0], [128, -2], [62, -192]]
    assert graph_dense(nodes)["dense"][0].weights.get().tolist() == (2 * w).tolist()


def graph_dense(nodes):
    from eevact.deploy.graph import build_lava_graph
    return build_lava_graph(_net(nodes), np.zeros((1, 1, 1, 3), dtype=np.int64)).processes


def test_conv_lif_by_hand():
    # Input (C=2, H=3, W=4) -> Conv 2x(2, kh=2, kw=3), stride 2, padding 1 -> (2, 2, 2).
    # Output (oy, ox) reads input (y, x) = (2·oy + ky - 1, 2·ox + kx - 1).
    w = np.zeros((2, 2, 2, 3), dtype=np.int64)
    w[0, 0] = [[1, 2, 3], [4, 5, 6]]
    w[1, 0] = [[-7, 8, -9], [10, -11, 12]]
    w[0, 1] = [[0, 0, 0], [7, 0, -2]]
    w[1, 1] = [[1, 1, 1], [3, 1, -4]]
    nodes = {"input": Input((2, 3, 4), max_count=3),
             "conv": Conv(w, stride=(2, 2), padding=(1, 1), in_shape=(2, 3, 4),
                          out_shape=(2, 2, 2)),
             "lif": LIF((2, 2, 2), du=4095, dv=0, vth=15, bias_mant=np.array([1, -1])),
             "flat": Flatten((2, 2, 2)), **_tail(8)}
    f0 = np.zeros((2, 3, 4), dtype=np.int64)
    f0[0, 0, 3] = 3   # -> (oy, ox) = (0, 1) through (ky, kx) = (1, 2): 3·w[o,0,1,2]
    f0[1, 2, 1] = 1   # -> (1, 0) via (1, 2): w[o,1,1,2]; (1, 1) via (1, 0): w[o,1,1,0]
    f1 = np.zeros((2, 3, 4), dtype=np.int64)
    f1[0, 2, 0] = 2   # -> (1, 0) via (1, 1): 2·w[o,0,1,1]
    f1[0, 1, 1] = 1   # -> (1, 0) via (0, 2): w[o,0,0,2]; (1, 1) via (0, 0): w[o,0,0,0]
    frames = np.stack([f0, f1, f0, np.zeros_like(f0)])
    run = run_lava(_net(nodes), frames)

    conv_f0 = [[[0, 18], [-2, 7]], [[0, 36], [-4, 3]]]
    conv_f1 = [[[0, 0], [10 + 3, 1]], [[0, 0], [-22 - 9, -7]]]
    zero = [[[0, 0], [0, 0]], [[0, 0], [0, 0]]]
    assert _values(run, "conv", "a") == [zero, conv_f0, conv_f1, conv_f0]
    # du = 4095: u = a << 6. dv = 0: v integrates without leak. bias [1, -1], vth << 6 = 960.
    assert _values(run, "lif", "u") == [zero, [[[0, 1152], [-128, 448]], [[0, 2304], [-256, 192]]],
                                        [[[0, 0], [832, 64]], [[0, 0], [-1984, -448]]],
                                        [[[0, 1152], [-128, 448]], [[0, 2304], [-256, 192]]]]
    assert _values(run, "lif", "v") == [[[[1, 1], [1, 1]], [[-1, -1], [-1, -1]]],
                                        [[[2, 0], [-126, 450]], [[-2, 0], [-258, 190]]],
                                        [[[3, 1], [707, 515]], [[-3, -1], [-2243, -259]]],
                                        [[[4, 0], [580, 0]], [[-4, 0], [-2500, -68]]]]
    assert _values(run, "lif", "s") == [zero, [[[0, 1], [0, 0]], [[0, 1], [0, 0]]], zero,
                                        [[[0, 1], [0, 1]], [[0, 1], [0, 0]]]]


def test_readout_by_hand():
    # 2 binary inputs -> Dense [[3, -2], [1, 1]] -> per-class-decay readout.
    nodes = {"input": Input((1, 1, 2), max_count=1), "flat": Flatten((1, 1, 2)),
             "dense": Dense(np.array([[3, -2], [1, 1]])),
             "readout": LIReadout(2, dv=np.array([100, 200]), bias=np.array([5, -7]),
                                  vth_early=3, vth_mean=100)}
    x = np.array([[1, 0], [0, 1], [1, 1], [1, 0], [0, 0], [0, 1]]).reshape(6, 1, 1, 2)
    run = run_lava(_net(nodes), x)

    assert _values(run, "dense", "a") == [[0, 0], [3, 1], [-2, 1], [1, 2], [3, 1], [0, 0]]
    # class 0 (keep 3996, bias 5):  5; 4+192+5 = 201; 196-128+5 = 73; 71+64+5 = 140;
    #                               136+192+5 = 333; 324+0+5 = 329
    # class 1 (keep 3896, bias -7): -7; -6+64-7 = 51 (the decay of -7 rounds toward 0);
    #                               48+64-7 = 105; 99+128-7 = 220; 209+64-7 = 266; 253-7 = 246
    assert _values(run, "readout", "v") == [[5, -7], [201, 51], [73, 105], [140, 220],
                                            [333, 266], [329, 246]]
    assert _values(run, "readout", "S") == [[5, -7], [206, 44], [279, 149], [419, 369],
                                            [752, 635], [1081, 881]]
    # early: v > 3 << 6 = 192; mean: S > 100·(t+1)
    assert _values(run, "readout", "early") == [[0, 0], [1, 0], [0, 0], [0, 1], [1, 1], [1, 1]]
    assert _values(run, "readout", "mean") == [[0, 0], [1, 0], [0, 0], [1, 0], [1, 1], [1, 1]]
    # the readout summary equals the trace
    assert torch.equal(run.readout["S"], run.trace["readout"]["S"])

    # Two more steps of zero input, recording only the readout: a[6] = W @ x5 = [-2, 1], a[7] = 0.
    # class 0: (329·3996 >> 12) - 128 + 5 = 197, (197·3996 >> 12) + 5 = 197
    # class 1: (246·3896 >> 12) + 64 - 7 = 290, (290·3896 >> 12) - 7 = 268
    longer = run_lava(_net(nodes), x, steps=8, record=False)
    assert longer.trace is None and longer.steps == 8
    assert longer.readout["v"][:, 0].tolist() == _values(run, "readout", "v") + [[197, 290],
                                                                                 [197, 268]]


def test_fit_steps_truncates_or_pads_with_zeros():
    x = np.arange(1, 7).reshape(3, 2)
    assert fit_steps(x, 2).tolist() == [[1, 2], [3, 4]]
    assert fit_steps(x, 5).tolist() == [[1, 2], [3, 4], [5, 6], [0, 0], [0, 0]]
    assert fit_steps(x, 5).dtype == x.dtype


def test_readout_step_saturates_and_rounds_toward_zero():
    # v = -(2²³-1) decays by 1/2 toward zero, then the input pushes it past the clip.
    v = np.array([-(2 ** 23 - 1), 3, -3])
    early, mean, v1, S, M = li_readout_step(
        a=np.array([-(2 ** 20), 0, 0]), v=v, S=np.array([0, 0, 0]), M=np.array([0]),
        dv=np.array([2048, 2048, 2048]), bias=np.array([0, 0, 0]),
        vth_early=np.array([0]), vth_mean=np.array([1]), early_on=np.array([1]),
        mean_on=np.array([1]))
    # -(2²³-1)·2048 >> 12 toward zero = -4194303; -4194303 - 2²⁶ clips at -(2²³-1)
    # 3·2048 >> 12 = 1; -3 -> -1 (toward zero, not -2)
    assert v1.tolist() == [-(2 ** 23 - 1), 1, -1]
    assert S.tolist() == v1.tolist() and M.tolist() == [1]
    assert early.tolist() == [False, True, False] and mean.tolist() == [False, False, False]


def test_readout_triggers_switched_off_never_fire_even_saturated():
    """A saturated membrane (2²³ − 1) is above every 17-bit ``vth_early << 6``: only the
    switch can turn the early trigger off; with both off no event is sent."""
    full = 2 ** 23 - 1
    args = dict(a=np.array([2 ** 20, 2 ** 20]), v=np.array([full, full]), S=np.array([0, 0]),
                M=np.array([0]), dv=np.array([0, 0]), bias=np.array([0, 0]),
                vth_early=np.array([2 ** 17 - 1]), vth_mean=np.array([0]))
    early, mean, v1, *_ = li_readout_step(**args, early_on=np.array([1]), mean_on=np.array([1]))
    assert v1.tolist() == [full, full] and early.all() and mean.all()  # on: the level is passed
    early, mean, v1, *_ = li_readout_step(**args, early_on=np.array([0]), mean_on=np.array([0]))
    assert v1.tolist() == [full, full] and not early.any() and not mean.any()


def test_our_process_models_check_their_vars_against_the_ir_ranges():
    """The one check every ProcessModel of ours runs (Vars can be .set() after building):
    the ranges are the IR node type's, so a value the artifact reader would refuse is
    refused by the model too."""
    from types import SimpleNamespace

    from eevact.deploy.param_check import check_parameters
    from eevact.quantize.ir import ADLIF, EGU

    ok = SimpleNamespace(dv=np.array([4095]), dw=np.array([0]), ka=np.array([-2048, 2047]),
                         kb=np.array([0]), bias=np.array([2 ** 23 - 1]), vth=np.array([131071]),
                         same_step=np.array([1]), state_bits=np.array([24]))
    check_parameters(ok, ADLIF)
    for key, bad in (("ka", 2048), ("dv", 4096), ("vth", 131072), ("same_step", 2), ("bias", 2 ** 23),
                     ("state_bits", 25), ("state_bits", 11)):
        model = SimpleNamespace(**{**vars(ok), key: np.array([bad])})
        with pytest.raises(ValueError, match=f"ADLIF {key} outside"):
            check_parameters(model, ADLIF)
    egu = SimpleNamespace(gate_lo=np.array([0]), gate_shift=np.array([3]),
                          gate_table=np.array([0, 4097]), bias_u=np.array([0]), bias_z=np.array([0]),
                          vth=np.array([0]), event_shift=np.array([0]), state_bits=np.array([24]))
    with pytest.raises(ValueError, match=r"EGU gate_table outside \[0, 4096\]"):
        check_parameters(egu, EGU)


def test_our_process_models_are_tagged_fixed_pt_only():
    """Every ProcessModel of ours is selected by ``Loihi2SimCfg(select_tag="fixed_pt")`` and
    none claims ``bit_accurate_loihi`` (the pre-management VarWire of ``prewire`` included):
    no chip has checked them, and the NarrowLIF's widths
    below 24 bits are no Loihi 2 setting (Lava's @tag adds to the tags a model inherits, so
    the NarrowLIF, a PyLifModelBitAcc, is the one at risk)."""
    import importlib
    import inspect

    from lava.magma.core.model.py.model import AbstractPyProcessModel

    found = {}
    for unit in ("adlif", "egru", "egu", "narrow_lif", "prewire", "readout"):
        module = importlib.import_module(f"eevact.deploy.{unit}.models")
        for name, cls in inspect.getmembers(module, inspect.isclass):
            if issubclass(cls, AbstractPyProcessModel) and cls.__module__ == module.__name__:
                found[name] = cls.tags
    assert len(found) == 6 and all(tags == ["fixed_pt"] for tags in found.values()), found
