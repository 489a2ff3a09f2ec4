"""The float twins of ``benchmarks/quantization_budget.py`` on tiny untrained, quantized gated
models: a twin given no integer group is the float model (the same scores, bit for bit),
and a twin given only the piecewise-linear σ differs from the float model, on a gate, by
exactly what the sigmoid table differs from σ there (computed here with ``np.interp``)."""
import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

from test_egu_int import quantize_tiny  # noqa: E402

BUDGET = Path(__file__).parents[1] / "benchmarks" / "quantization_budget.py"


@pytest.fixture(scope="module")
def budget():
    spec = importlib.util.spec_from_file_location("quantization_budget", BUDGET)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module   # dataclasses look their module up there
    spec.loader.exec_module(module)
    return module


def frames(steps: int = 40):
    return torch.randint(0, 3, (steps, 2, 2, 8, 8), generator=torch.Generator().manual_seed(1)).float()


@pytest.mark.parametrize("unit", ["egu", "egru"])
def test_twin_without_integer_groups_is_the_float_model(budget, unit, one_thread):
    model, net, report = quantize_tiny(unit)
    x = frames()
    with torch.no_grad():
        assert torch.equal(budget.twin(model, net, report, [])(x), model(x))
        groups = budget.variant_groups(model)
        assert budget.PWL in groups and budget.PAYLOAD in groups and budget.ADAPTATION not in groups
        assert not torch.equal(budget.twin(model, net, report, groups)(x), model(x))


def recorded_gates(module):
    """Replaces ``module.sigmoid`` by itself plus a record of ``(input, output)`` per call."""
    calls, inner = [], module.sigmoid

    def sigmoid(x):
        y = inner(x)
        calls.append((x.clone(), y.clone()))
        return y

    module.sigmoid = sigmoid
    return calls


def test_pwl_twin_differs_from_float_by_the_table_error_on_a_gate(budget, one_thread):
    model, net, report = quantize_tiny("egu")
    x = frames()
    twin = budget.twin(model, net, report, [budget.PWL])
    float_calls, twin_calls = recorded_gates(model.fusion), recorded_gates(twin.fusion)
    with torch.no_grad():
        v_float, v_twin = model(x), twin(x)
    assert not torch.equal(v_float, v_twin)
    (pre_f, u_f), (pre_t, u_t) = float_calls[0], twin_calls[0]
    assert torch.equal(pre_f, pre_t)      # upstream of the gate nothing changed
    node, s_g = net.nodes["fusion.egu"], report.layers["fusion"].details["gate_scale"]
    knots = node.gate_lo + (np.arange(len(node.gate_table)) << node.gate_shift)
    j = 5                                 # one gate
    pre = pre_f[..., j].double().numpy()
    expected = np.interp(pre * s_g, knots, node.gate_table / 4096) - 1 / (1 + np.exp(-pre))
    got = (u_t[..., j] - u_f[..., j]).double().numpy()
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-6)
    assert 0 < np.abs(expected).max() < 2e-3     # the table is close to σ, but not σ


def test_variant_names(budget):
    both = ["ventral", "dorsal"]
    assert budget.variant_name({"neuron": "plif", "fusion_unit": "dense", "streams": both}, "cem", "mean") == "plif"
    assert budget.variant_name({"neuron": "adlif", "fusion_unit": "egu", "streams": both}, "cem", "mean") \
        == "adlif-egu"
    assert budget.variant_name({"neuron": "plif", "fusion_unit": "egru", "streams": both}, "tet", "last") \
        == "plif-egru-tet-last"


def test_ideal_startup_starts_each_lif_at_its_latency_from_zero(budget, one_thread):
    """While open, every LIF node outputs nothing before its latency ``l`` and takes its
    step ``l`` from ``v = 0`` (``v_l = clip((a_l << 6) + bias)``, reset where above ``vth``,
    worked out here from the recorded input ``a``), whatever its quantizer's ``v_init``;
    the plain run's start-up is not that; and the reference is itself again afterwards."""
    import eevact.sim.reference as R
    from eevact.quantize.ir import LIF
    import dataclasses
    _, net, _ = quantize_tiny("egru")
    rng = np.random.default_rng(4)
    for name, node in net.nodes.items():  # the untrained model's folded biases are all 0
        if isinstance(node, LIF):
            net.nodes[name] = dataclasses.replace(
                node, bias_mant=rng.integers(-300, 300, np.shape(node.bias_mant) or (node.shape[0],)))
    x = frames(30).to(torch.int64)
    plain = R.run_reference(net, x, record=True).trace
    latency = net.latency()
    with budget.ideal_startup(net, (LIF,)) as nodes:
        ideal = R.run_reference(net, x, record=True).trace
    assert nodes and all(isinstance(net.nodes[n], LIF) for n in nodes)
    assert R._run_node.__name__ == "_run_node" and R._Program.chunk_steps.__name__ == "chunk_steps"
    start_up_seen = False
    for name in nodes:
        lif, l = net.nodes[name], latency[name]
        (synapse,) = net.predecessors(name)
        assert not ideal[name]["v"][:l].any() and not ideal[name]["s"][:l].any()
        bias = torch.from_numpy(np.broadcast_to(
            np.asarray(lif.bias_mant).reshape(-1, *([1] * (len(lif.shape) - 1))) << int(lif.bias_exp),
            lif.shape).copy())
        v = ((ideal[synapse]["a"][l] << 6) + bias).clamp(-(2 ** 23 - 1), 2 ** 23 - 1)
        expected = torch.where(v > int(lif.vth) << 6, torch.zeros_like(v), v)
        assert torch.equal(ideal[name]["v"][l], expected), name
        start_up_seen |= bool(plain[name]["v"][:l].any())
    assert start_up_seen   # the plain network has a start-up for the hook to remove
