"""A whole two-stream integer network on Lava against the batched torch reference.

Input 2×8×8 → conv → LIF → two streams (ventral: 2 conv+LIF; dorsal: 2 conv+LIF with
asymmetric kernels, strides and paddings) → flatten → concat → dense (weight_exp 1,
split in Lava into one Dense per stream) → LIF → dense (mixed-sign odd weights) →
readout. Every recorded value of every node at every step must be equal, and the
network must actually be active (spikes in every layer, readout triggers firing).
"""
import dataclasses
import multiprocessing

import numpy as np
import pytest
import torch

from eevact.deploy.graph import build_lava_graph
from eevact.errors import InputError
from eevact.quantize.ir import Concat, Conv, Dense, Flatten, Input, IntNetwork, LIF, LIReadout
from eevact.sim.lava_runner import run_lava
from eevact.sim.reference import run_reference
from eevact.sim.verify import compare_traces, silent_nodes, trace_activity

STEPS = 24


def two_stream_net(seed: int = 0) -> IntNetwork:
    rng = np.random.default_rng(seed)

    def w(*shape, lo=-60, hi=64):
        return rng.integers(lo, hi, size=shape).astype(np.int64)

    nodes = {
        "input": Input((2, 8, 8), max_count=3),
        "conv0": Conv(w(4, 2, 3, 3), (1, 1), (1, 1), (2, 8, 8), (4, 8, 8)),
        "lif0": LIF((4, 8, 8), du=4095, dv=512, vth=120,
                    bias_mant=np.array([-30, 10, 0, 20]), bias_exp=2),
        "conv_v1": Conv(w(4, 4, 3, 3), (2, 2), (1, 1), (4, 8, 8), (4, 4, 4)),
        "lif_v1": LIF((4, 4, 4), du=2000, dv=512, vth=150, bias_mant=np.zeros(4, np.int64)),
        "conv_v2": Conv(w(3, 4, 3, 3), (1, 1), (1, 1), (4, 4, 4), (3, 4, 4)),
        "lif_v2": LIF((3, 4, 4), du=4095, dv=512, vth=120, bias_mant=np.zeros(3, np.int64)),
        "conv_d1": Conv(w(2, 4, 3, 5), (2, 2), (1, 2), (4, 8, 8), (2, 4, 4)),
        "lif_d1": LIF((2, 4, 4), du=4095, dv=512, vth=150, bias_mant=np.array([5, -5])),
        "conv_d2": Conv(w(2, 2, 3, 1, lo=10, hi=90), (2, 1), (1, 0), (2, 4, 4), (2, 2, 4)),
        "lif_d2": LIF((2, 2, 4), du=4095, dv=512, vth=60, bias_mant=np.zeros(2, np.int64)),
        "flat_v": Flatten((3, 4, 4)), "flat_d": Flatten((2, 2, 4)), "cat": Concat(),
        "fusion": Dense(w(16, 64), weight_exp=1),
        "lif_f": LIF((16,), du=4095, dv=300, vth=300, bias_mant=rng.integers(-50, 50, 16)),
        "dense_r": Dense(w(4, 16, lo=-128, hi=128)),
        "readout": LIReadout(4, np.array([100, 400, 1000, 4000]), np.array([50, -50, 0, 7]),
                             vth_early=100, vth_mean=3000),
    }
    edges = [("input", "conv0"), ("conv0", "lif0"),
             ("lif0", "conv_v1"), ("conv_v1", "lif_v1"), ("lif_v1", "conv_v2"),
             ("conv_v2", "lif_v2"), ("lif_v2", "flat_v"),
             ("lif0", "conv_d1"), ("conv_d1", "lif_d1"), ("lif_d1", "conv_d2"),
             ("conv_d2", "lif_d2"), ("lif_d2", "flat_d"),
             ("flat_v", "cat"), ("flat_d", "cat"), ("cat", "fusion"), ("fusion", "lif_f"),
             ("lif_f", "dense_r"), ("dense_r", "readout")]
    return IntNetwork(nodes=nodes, edges=edges, dt_us=2000, class_names=list("abcd"))


def event_frames(steps: int = STEPS, seed: int = 1) -> np.ndarray:
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, 5, size=(steps, 2, 8, 8))  # 4 > max_count: clipped to 3
    return counts * (rng.random((steps, 2, 8, 8)) < 0.3)


@pytest.fixture(scope="module")
def runs():
    net, frames = two_stream_net(), event_frames()
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True)
    lava = run_lava(net, frames)
    return net, ref, lava


def test_lava_matches_reference_bit_for_bit(runs):
    net, ref, lava = runs
    result = compare_traces(ref.trace, lava.trace, net.topological_order())
    assert result["mismatches"] == 0, result["first_divergence"]
    assert result["bit_exact"] and result["first_divergence"] is None
    # every node with state was compared, every value of it at every step
    recorded = {n for n, node in net.nodes.items() if not isinstance(node, (Flatten, Concat))}
    assert set(result["per_node"]) == recorded
    expected = sum(STEPS * int(np.prod(v.shape[2:])) for d in ref.trace.values() for v in d.values())
    assert result["values_compared"] == expected > 0
    assert lava.steps == STEPS and lava.steps_per_s > 0 and lava.wall_s >= lava.run_s > 0


def test_network_is_active(runs):
    net, ref, lava = runs
    for name in ("lif0", "lif_v1", "lif_v2", "lif_d1", "lif_d2", "lif_f"):
        rate = lava.trace[name]["s"].double().mean().item()
        assert 0.01 < rate < 0.9, (name, rate)
    for var in ("early", "mean"):
        fired = lava.readout[var][:, 0]
        assert 0 < int(fired.sum()) < fired.numel()
    # the input counts above max_count were clipped (3), as the reference does
    assert int(lava.trace["input"]["s"].max()) == 3
    # the activity report (what verify writes) sees the same: no silent layer, every synapse sends
    activity = trace_activity(lava.trace, net.topological_order(), inputs=[net.input_name])
    assert silent_nodes(activity) == []
    assert sorted(n for n, a in activity.items() if a["spiking"]) == sorted(
        n for n, node in net.nodes.items() if isinstance(node, LIF))
    for name, node in net.nodes.items():
        if isinstance(node, (LIF, Conv, Dense)):
            assert activity[name]["events"] > 0 and activity[name]["active_step_fraction"] > 0, name
    assert min(activity["readout"]["triggers"].values()) > 0


def test_periodic_resets_are_bit_exact_on_lava_with_lavas_reset_process():
    """LIFs with a periodic reset (``reset_interval``, ``reset_offset``) of different
    phases, a partial current decay (``du`` 2000: ``u`` carries), a start-up ``v_init`` and
    a 16-bit NarrowLIF: eevact's Lava graph (two ``lava.proc.io.reset.Reset`` processes per
    such LIF) equals the reference in every value at every step; every reset once the
    layer's input has arrived lands on a non-zero state, and the resets change the run (the
    network without them differs)."""
    from eevact.quantize.ir import resets_after

    net = two_stream_net()
    schedules = {"lif0": (5, 1), "lif_v1": (4, 3), "lif_d2": (6, 0), "lif_f": (7, 2)}
    for name, (interval, offset) in schedules.items():
        net.nodes[name].reset_interval, net.nodes[name].reset_offset = interval, offset
    net.nodes["lif0"].v_init = np.array([300, -200, 0, 500])
    net.nodes["lif_f"].state_bits = 16
    frames = event_frames()
    graph = build_lava_graph(net, frames)
    assert sorted(graph.resets) == sorted(schedules)
    assert all(len(r) == 2 for r in graph.resets.values())
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True)
    lava = run_lava(net, frames)
    result = compare_traces(ref.trace, lava.trace, net.topological_order())
    assert result["mismatches"] == 0, result["first_divergence"]
    for name in schedules:
        node = net.nodes[name]
        trace = lava.trace[name]
        assert int(trace["s"].sum()) > 0, name
        reset_steps = np.flatnonzero(resets_after(node, 0, STEPS))
        live = reset_steps[reset_steps >= net.latency()[name]]   # its input has arrived
        assert len(live) >= 3, (name, reset_steps)
        for t in live:
            assert int(trace["v"][t].abs().sum() + trace["u"][t].abs().sum()) > 0, (name, t)
    free = two_stream_net()
    free.nodes["lif0"].v_init = np.array([300, -200, 0, 500])
    free.nodes["lif_f"].state_bits = 16
    free_trace = run_reference(free, torch.from_numpy(frames)[:, None], record=True).trace
    for name in schedules:
        assert not torch.equal(free_trace[name]["v"], ref.trace[name]["v"]), name


def test_the_concat_dense_is_split_per_stream_and_layouts_round_trip():
    net = two_stream_net()
    graph = build_lava_graph(net, event_frames(steps=2))
    assert [p.name for p in graph.processes["fusion"]] == ["fusion[0]", "fusion[1]"]
    assert "flat_v" not in graph.processes and "cat" not in graph.processes
    lay = graph.layout["conv_d2"]
    assert lay.ir_shape == (2, 2, 4) and lay.lava_shape == (4, 2, 2)
    x = np.arange(2 * 16).reshape(2, 2, 2, 4)
    lava_x = lay.to_lava(x)
    assert lava_x[1, 3, 0, 1] == x[1, 1, 0, 3]  # (t, c, y, x) -> (t, x, y, c)
    assert np.array_equal(lay.to_ir(lava_x), x)
    assert not multiprocessing.active_children()  # building starts no simulator process


def test_unmappable_networks_and_bad_frames_raise_input_errors():
    net = two_stream_net()
    with pytest.raises(InputError, match=r"frames have shape \(3, 2, 8, 7\), expected \(T, 2, 8, 8\)"):
        build_lava_graph(net, np.zeros((3, 2, 8, 7), dtype=np.int64))
    with pytest.raises(InputError, match="integer event counts"):
        build_lava_graph(net, np.zeros((3, 2, 8, 8)))
    # a negative exponent cannot be split over the concatenated streams exactly
    net.nodes["fusion"] = dataclasses.replace(net.nodes["fusion"], weight_exp=-1)
    with pytest.raises(InputError, match="'fusion' after a concat has weight_exp -1"):
        build_lava_graph(net, event_frames(steps=2))
