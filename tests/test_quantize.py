"""Float model → integer network: hand-worked layers, BN folding, structure, errors."""
import hashlib
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from torch import nn

from eevact.errors import InputError
from eevact.quantize.convert import (fold_batchnorm, quantize_checkpoint, quantize_model, split_bias)
from eevact.quantize.ir import LIF, Concat, Conv, Dense, Flatten, Input, LIReadout
from eevact.train.network import PRESETS, NetworkConfig, TwoStreamNet, save_checkpoint

ENCODING_16 = {"sensor_size": [16, 16], "crop_size": [16, 16], "downsample": 1, "bin_us": 2000,
               "max_count": 15}
CLASSES = [f"c{i}" for i in range(10)]


def tiny_model(seed=0, two_stream=True, size=16, streams=None):
    """The tiny preset on small frames, with non-trivial BN statistics and decays."""
    torch.manual_seed(seed)
    # common_stride=1: the shapes the structure tests below spell out
    streams = streams or (["ventral", "dorsal"] if two_stream else ["ventral"])
    model = TwoStreamNet(PRESETS["tiny"].replace(input_size=[size, size], streams=streams,
                                                 common_stride=1))
    g = torch.Generator().manual_seed(seed + 1)
    for m in model.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.running_mean.copy_(torch.randn(m.num_features, generator=g) * 0.2)
            m.running_var.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.weight.data.copy_(torch.rand(m.num_features, generator=g) + 0.5)
            m.bias.data.copy_(torch.randn(m.num_features, generator=g) * 0.1)
    return model.eval()


def quantize(model, **kw):
    return quantize_model(model, class_names=CLASSES[:model.readout.linear.out_features],
                          encoding={**ENCODING_16, "crop_size": [model.config.input_size[1], model.config.input_size[0]],
                                    "sensor_size": [model.config.input_size[1], model.config.input_size[0]]},
                          dt_us=2000, provenance={"source": "test"}, **kw)


def hand_model():
    """kernel 1, 2 channels, 2 classes: every number below is worked out by hand."""
    config = NetworkConfig(n_classes=2, input_size=(4, 4), common=2, ventral=(2,), dorsal=(2,),
                           kernel=1, fusion=2)
    model = TwoStreamNet(config).eval()
    with torch.no_grad():
        common = model.common
        # folded weight W·γ/√σ² must be [[2, −0.6], [0.5, 0.1]]: k = γ/√σ² = [4, 0.5]
        common.conv.weight.copy_(torch.tensor([[0.5, -0.15], [1.0, 0.2]]).reshape(2, 2, 1, 1))
        common.bn.eps = 0.0
        common.bn.running_mean.copy_(torch.tensor([0.1, -0.2]))
        common.bn.running_var.copy_(torch.tensor([0.25, 1.0]))
        common.bn.weight.copy_(torch.tensor([2.0, 0.5]))
        # folded bias β − μ·k = [−2.6 − 0.4, 0.1 + 0.1] = [−3.0, 0.2]
        common.bn.bias.copy_(torch.tensor([-2.6, 0.1]))
        common.plif.raw_alpha.fill_(0.0)            # α = 0.5 exactly
        common.plif.theta.fill_(1.3)
        ro = model.readout
        ro.linear.weight.copy_(torch.tensor([[0.4, -0.22], [0.1, 0.3]]))
        ro.linear.bias.copy_(torch.tensor([0.05, -0.1]))
        ro.li.raw_alpha.copy_(torch.tensor([0.0, math.log(3.0)]))  # α = [0.5, 0.75]
    return model


HAND_ENCODING = {"sensor_size": [4, 4], "crop_size": [4, 4], "downsample": 1, "bin_us": 1000,
                 "max_count": 7}


def test_hand_worked_conv_layer():
    net, report = quantize_model(hand_model(), class_names=["a", "b"], encoding=HAND_ENCODING,
                                 dt_us=1000, provenance={})
    # W' = W_folded·(1 − α) = [[1.0, −0.3], [0.25, 0.05]]; max 1.0 → s0 = 64·127 = 8128; the
    # threshold is made exact: s0·θ/64 = 165.1 → 165 steps of 64, s = 64·165/θ = 8123.077
    # W_int = rint(W'·s/64) = rint(W'·126.92) = [[126.92, −38.08], [31.73, 6.35]] → [[127, −38], [32, 6]]
    conv = net.nodes["common.conv"]
    assert isinstance(conv, Conv)
    assert conv.weight.dtype == np.int64
    np.testing.assert_array_equal(conv.weight.reshape(2, 2), [[127, -38], [32, 6]])
    assert conv.stride == (1, 1) and conv.padding == (0, 0)
    assert conv.in_shape == (2, 4, 4) and conv.out_shape == (2, 4, 4)
    theta = float(torch.tensor(1.3))  # the buffer is float32
    assert net.scales["common.lif"] == pytest.approx(64 * 165 / theta, rel=1e-12)
    lif = net.nodes["common.lif"]
    # bias (1 − α)·b·s = 0.5·[−3.0, 0.2]·8123.08 = [−12184.6, 812.3]: −12184.6 needs exponent 2
    # (−12184.6/2 = −6092 < −4096), so mant = [rint(−3046.15), rint(203.08)] = [−3046, 203], exp 2
    np.testing.assert_array_equal(lif.bias_mant, [-3046, 203])
    assert lif.bias_exp == 2
    assert lif.vth == 165          # s·θ/64 = 165 exactly
    assert lif.dv == 2048 and lif.du == 4095
    assert lif.shape == (2, 4, 4)
    r = report.layers["common"]
    assert (r.weights_clipped, r.biases_saturated, r.bias_exp, r.weight_mantissa_max) == (0, 0, 2, 127)
    assert r.thresholds == {"vth": 165}
    assert r.threshold_rel_error == pytest.approx(0.0, abs=1e-12)  # vth << 6 is s·θ exactly
    # worst-case input: max_count · max over rows of (positive sum, negative sum) = 7 · 127
    assert r.input_bound == 889 and not r.u_overflow_possible


def test_hand_worked_readout_and_triggers():
    net, report = quantize_model(hand_model(), class_names=["a", "b"], encoding=HAND_ENCODING,
                                 dt_us=1000, provenance={}, early_threshold=0.6, mean_threshold=0.25)
    # W' = W·(1 − α_c) per row = [[0.2, −0.11], [0.025, 0.075]]; max 0.2 → s = 8128/0.2 = 40640
    # W_int = rint(W'·635) = [[127, −69.85], [15.875, 47.625]] → [[127, −70], [16, 48]]
    np.testing.assert_array_equal(net.nodes["readout.dense"].weight, [[127, -70], [16, 48]])
    assert net.nodes["readout.dense"].weight_exp == 0
    li = net.nodes["readout.li"]
    assert isinstance(li, LIReadout) and li.n_classes == 2
    np.testing.assert_array_equal(li.dv, [2048, 1024])               # rint((1 − α_c)·4096)
    np.testing.assert_array_equal(li.bias, [1016, -1016])            # 0.5·0.05·40640, 0.25·(−0.1)·40640
    assert li.vth_early == 381                                       # rint(40640·0.6/64) = rint(381.0)
    assert li.vth_mean == 10160                                      # rint(40640·0.25)
    assert net.scales["readout.li"] == pytest.approx(40640.0, rel=1e-6)
    assert report.layers["readout"].thresholds == {"vth_early": 381, "vth_mean": 10160}


def test_trigger_levels_default_off_and_bad_levels_rejected():
    net, _ = quantize_model(hand_model(), class_names=["a", "b"], encoding=HAND_ENCODING,
                            dt_us=1000, provenance={})
    li = net.nodes["readout.li"]
    assert li.vth_early == 2 ** 17 - 1 and li.vth_mean == 2 ** 23 - 1
    for kw in ({"early_threshold": -0.1}, {"mean_threshold": float("nan")},
               {"early_threshold": 1e6}, {"mean_threshold": 1e6}):
        with pytest.raises(InputError, match="threshold"):
            quantize_model(hand_model(), class_names=["a", "b"], encoding=HAND_ENCODING,
                           dt_us=1000, provenance={}, **kw)


def test_split_bias_minimal_exponent_and_saturation():
    mant, exp, sat = split_bias(np.array([4095.0, -4096.0, 3.4]))
    assert (exp, sat) == (0, 0) and mant.tolist() == [4095, -4096, 3]
    mant, exp, sat = split_bias(np.array([4096.0, 10.0]))        # 4096 needs one shift: 2048 << 1
    assert (exp, sat) == (1, 0) and mant.tolist() == [2048, 5]
    mant, exp, sat = split_bias(np.array([1e7, -1e7, 256.0]))    # beyond 4095·128: saturates
    assert (exp, sat) == (7, 2) and mant.tolist() == [4095, -4096, 2]


def test_batchnorm_folding_matches_conv_then_bn():
    torch.manual_seed(3)
    conv = nn.Conv2d(3, 5, 3, padding=1, bias=False).double()
    bn = nn.BatchNorm2d(5).double()
    with torch.no_grad():
        bn.running_mean.copy_(torch.randn(5))
        bn.running_var.copy_(torch.rand(5) + 0.1)
        bn.weight.copy_(torch.randn(5))
        bn.bias.copy_(torch.randn(5))
    bn.eval()
    x = torch.randn(4, 3, 9, 7, dtype=torch.float64)
    expected = bn(conv(x))
    weight, bias = fold_batchnorm(conv, bn)
    folded = F.conv2d(x, torch.from_numpy(weight), torch.from_numpy(bias), padding=1)
    torch.testing.assert_close(folded, expected, rtol=1e-10, atol=1e-10)


def _int_lif_run(weight, lif, counts):
    """IR LIF (du = 4095) on conv input, written here from ir.py's equations, T steps, no delay."""
    v = np.zeros(lif.shape, dtype=np.int64)
    spikes = []
    bias = (lif.bias_mant << lif.bias_exp)[:, None, None]
    for x in counts:
        a = F.conv2d(torch.from_numpy(x[None]).double(), torch.from_numpy(weight).double(),
                     padding=weight.shape[-1] // 2)[0].numpy().astype(np.int64)
        decayed = np.sign(v) * ((np.abs(v) * (4096 - lif.dv)) >> 12)
        v = np.clip(decayed + (a << 6) + bias, -(2 ** 23 - 1), 2 ** 23 - 1)
        s = v > (lif.vth << 6)
        v = np.where(s, 0, v)
        spikes.append(s)
    return np.array(spikes)


def test_integer_common_layer_tracks_the_float_layer():
    model = tiny_model(seed=5)
    with torch.no_grad():  # a lower threshold makes the layer spike often enough to compare
        model.common.plif.theta.fill_(0.4)
    net, _ = quantize(model)
    g = torch.Generator().manual_seed(9)
    counts = torch.randint(0, 4, (30, 1, 2, 16, 16), generator=g) * (torch.rand(30, 1, 2, 16, 16, generator=g) < 0.4)
    with torch.no_grad():
        float_spikes = model.common(counts.float())[:, 0].numpy().astype(bool)
    int_spikes = _int_lif_run(net.nodes["common.conv"].weight, net.nodes["common.lif"], counts[:, 0].numpy())
    assert float_spikes.sum() > 500
    agreement = (float_spikes == int_spikes).mean()
    assert agreement > 0.99, agreement


def test_tiny_two_stream_structure():
    model = tiny_model()
    net, report = quantize(model)
    net.validate()
    convs = ["common"] + [f"ventral.{i}" for i in range(4)] + [f"dorsal.{i}" for i in range(4)]
    expected_nodes = (["input", "common.conv", "common.lif"]
                      + [f"ventral.{i}.{k}" for i in range(4) for k in ("conv", "lif")] + ["ventral.flatten"]
                      + [f"dorsal.{i}.{k}" for i in range(4) for k in ("conv", "lif")] + ["dorsal.flatten"]
                      + ["fusion.concat", "fusion.dense", "fusion.lif", "readout.dense", "readout.li"])
    assert list(net.nodes) == expected_nodes
    concat_inputs = [s for s, t in net.edges if t == "fusion.concat"]
    assert concat_inputs == ["ventral.flatten", "dorsal.flatten"]
    assert net.predecessors("ventral.0.conv") == ["common.lif"] == net.predecessors("dorsal.0.conv")
    assert net.successors("fusion.concat") == ["fusion.dense"]
    assert len(net.edges) == len(net.nodes) - 1 + 1   # a tree plus the second concat input
    cfg = model.config
    # shapes: 16 → ventral strides 2,2,2,2 → 1; dorsal strides 2,1,2,1 → 4
    assert net.nodes["ventral.flatten"].in_shape == cfg.stream_output_shape(cfg.ventral, cfg.ventral_strides) == (48, 1, 1)
    assert net.nodes["dorsal.flatten"].in_shape == cfg.stream_output_shape(cfg.dorsal, cfg.dorsal_strides) == (8, 4, 4)
    assert net.nodes["fusion.dense"].weight.shape == (64, 48 + 8 * 16)
    assert net.nodes["ventral.1.conv"].stride == (2, 2) and net.nodes["dorsal.1.conv"].stride == (1, 1)
    assert isinstance(net.nodes["input"], Input) and net.nodes["input"].shape == (2, 16, 16)
    assert net.nodes["input"].max_count == 15
    assert isinstance(net.nodes["fusion.concat"], Concat) and isinstance(net.nodes["ventral.flatten"], Flatten)
    assert net.nodes["fusion.dense"].num_message_bits == 0
    lat = net.latency()
    assert lat["ventral.flatten"] == lat["dorsal.flatten"] == 5 and lat["readout.li"] == 7
    assert set(report.layers) == set(convs) | {"fusion", "readout"}
    assert set(net.scales) == {f"{c}.lif" for c in convs} | {"fusion.lif", "readout.li"}
    for name in convs + ["fusion"]:
        lif = net.nodes[f"{name}.lif"]
        assert isinstance(lif, LIF) and lif.du == 4095
        alpha = float(model.get_submodule(name).plif.alpha.detach())
        assert lif.dv == round((1 - alpha) * 4096)
        # the largest weight lands on ±127 (max-abs scale, no clipping)
        assert np.abs(net.nodes[f"{name}.{'dense' if name == 'fusion' else 'conv'}"].weight).max() == 127
        assert report.layers[name].weights_clipped == 0


def test_single_stream_has_no_dorsal_and_no_concat():
    net, _ = quantize(tiny_model(two_stream=False))
    assert not any(n.startswith("dorsal") for n in net.nodes)
    assert not any(isinstance(n, Concat) for n in net.nodes.values())
    assert net.successors("ventral.flatten") == ["fusion.dense"]
    assert isinstance(net.nodes["fusion.dense"], Dense) and net.nodes["fusion.dense"].weight.shape == (64, 48)


def test_single_dorsal_stream_exports_and_runs_bit_exact_on_lava():
    """The dorsal-only baseline: no ventral nodes, the dorsal flatten feeds the fusion, and
    Lava computes what the reference computes (with spikes in every layer)."""
    from eevact.sim.lava_runner import run_lava
    from eevact.sim.reference import run_reference
    from eevact.sim.verify import compare_traces

    model = tiny_model(streams=["dorsal"], size=8)
    with torch.no_grad():  # low thresholds so this untrained net fires in every layer
        for m in model.modules():
            if hasattr(m, "theta") and m.theta.dim() == 0:
                m.theta.fill_(0.05)
    net, _ = quantize(model)
    assert not any(n.startswith("ventral") for n in net.nodes)
    assert not any(isinstance(n, Concat) for n in net.nodes.values())
    assert net.successors("dorsal.flatten") == ["fusion.dense"]
    assert net.nodes["fusion.dense"].weight.shape[1] == math.prod(
        model.config.stream_output_shape(model.config.dorsal, model.config.dorsal_strides))
    frames = np.random.default_rng(0).integers(0, 3, (20, 2, 8, 8))
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True)
    lava = run_lava(net, frames)
    result = compare_traces(ref.trace, lava.trace, order=net.topological_order())
    assert result["bit_exact"] and result["values_compared"] > 0
    for name, node in net.nodes.items():
        if isinstance(node, LIF):
            assert ref.trace[name]["s"].sum() > 0, f"{name} never fired"


def test_quantization_is_deterministic():
    a, ra = quantize(tiny_model(seed=2))
    b, rb = quantize(tiny_model(seed=2))
    assert list(a.nodes) == list(b.nodes) and a.edges == b.edges and a.scales == b.scales
    for name, node in a.nodes.items():
        other = b.nodes[name]
        for key, value in vars(node).items():
            np.testing.assert_array_equal(value, vars(other)[key], err_msg=f"{name}.{key}")
    assert ra.to_dict() == rb.to_dict()
    c, _ = quantize(tiny_model(seed=3))
    assert not np.array_equal(a.nodes["common.conv"].weight, c.nodes["common.conv"].weight)


@pytest.mark.parametrize("mutate, where", [
    (lambda m: setattr(m.ventral[0], "conv", nn.Conv2d(8, 16, 3, stride=2, padding=1, groups=2, bias=False)),
     "ventral.0.conv"),
    (lambda m: setattr(m.dorsal[1], "conv", nn.Conv2d(8, 8, 3, padding=2, dilation=2, bias=False)),
     "dorsal.1.conv"),
    (lambda m: setattr(m.common, "conv", nn.Conv2d(2, 8, 2, padding=1, bias=False)), "common.conv"),
    (lambda m: setattr(m.dorsal[2], "pool", nn.MaxPool2d(2)), "dorsal.2.pool"),
    (lambda m: setattr(m.fusion, "plif", nn.ReLU()), "fusion.plif"),
    (lambda m: m.ventral.append(nn.AvgPool2d(2)), "ventral.4"),
])
def test_unmappable_layer_is_named(mutate, where):
    model = tiny_model()
    mutate(model)
    with pytest.raises(InputError, match=where.replace(".", r"\.")):
        quantize(model)


def test_checkpoint_quantizes_with_provenance(tmp_path):
    model = tiny_model(seed=4)
    path = save_checkpoint(tmp_path / "model.pt", model, model.config, CLASSES,
                           {**ENCODING_16, "bin_us": 1500}, {"epochs": 1})
    net, report = quantize_checkpoint(path, provenance={"command": "test"})
    direct, _ = quantize_model(model, class_names=CLASSES, encoding={**ENCODING_16, "bin_us": 1500},
                               dt_us=1500, provenance={})
    np.testing.assert_array_equal(net.nodes["fusion.dense"].weight, direct.nodes["fusion.dense"].weight)
    assert net.dt_us == 1500 and net.class_names == CLASSES
    assert net.metadata["source_sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
    assert net.metadata["command"] == "test" and net.metadata["checkpoint_metadata"] == {"epochs": 1}
    assert net.encoding["bin_us"] == 1500


def test_unknown_checkpoint_format_is_input_error(tmp_path):
    path = tmp_path / "other.pt"
    torch.save({"format": "someone-else/3", "state_dict": {}}, path)
    with pytest.raises(InputError, match="format"):
        quantize_checkpoint(path)
    with pytest.raises(InputError, match="does not exist"):
        quantize_checkpoint(tmp_path / "missing.pt")
