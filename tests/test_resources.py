"""``eevact resources`` (``eevact.deploy.resources``): counts worked out by hand on small
networks, the core count of a layer over a per-core limit, SynOps per step against an
independent count from recorded traces, and the command's errors."""
import dataclasses
import json

import numpy as np
import pytest

from eevact.cli import main
from eevact.deploy.artifact import write_artifact
from eevact.deploy.resources import LOIHI2, Limit, estimate
from eevact.sim.evaluate_cli import measured_synops
from eevact.quantize.ir import EGRU, Conv, Dense, Flatten, Input, IntNetwork, LIF, LIReadout

ENCODING = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 1, "bin_us": 2000,
            "max_count": 15}


def conv_network(class_names=tuple(f"c{i}" for i in range(12)), encoding=ENCODING,
                 dt_us=2000) -> IntNetwork:
    """Input (2, 8, 8) -> Conv 2->4 3x3 stride 1 pad 1 -> LIF -> Flatten -> Dense 256->10 ->
    LIF -> Dense 10->12 -> LIReadout. The conv's output channel 3 is all zeros; the hidden
    Dense joins input i to output o where o + i is even; layer "h" was exported at 4 bits."""
    n = len(class_names)
    w1 = np.ones((4, 2, 3, 3), np.int64)
    w1[3] = 0
    w2 = np.fromfunction(lambda o, i: (o + i) % 2 == 0, (10, 256)).astype(np.int64)
    nodes = {
        "input": Input(shape=(2, 8, 8), max_count=15),
        "c.conv": Conv(weight=w1, stride=(1, 1), padding=(1, 1), in_shape=(2, 8, 8),
                       out_shape=(4, 8, 8)),
        "c.lif": LIF(shape=(4, 8, 8), du=4095, dv=200, vth=10, bias_mant=np.zeros(4, np.int64)),
        "flat": Flatten(in_shape=(4, 8, 8)),
        "h.dense": Dense(weight=w2),
        "h.lif": LIF(shape=(10,), du=4095, dv=200, vth=1, bias_mant=np.zeros(10, np.int64)),
        "ro.dense": Dense(weight=np.ones((n, 10), np.int64)),
        "ro": LIReadout(n_classes=n, dv=np.zeros(n, np.int64), bias=np.zeros(n, np.int64),
                        vth_early=0, vth_mean=0, early_on=0, mean_on=0),
    }
    chain = list(nodes)
    net = IntNetwork(nodes=nodes, edges=list(zip(chain, chain[1:])), dt_us=dt_us,
                     class_names=list(class_names), encoding=dict(encoding),
                     metadata={"quantization": {"weight_bits": 8,
                                                "widths": {"layer_weight_bits": {"h": 4}}}})
    net.validate()
    return net


def egru_network() -> IntNetwork:
    """Input (2, 1, 2) -> Flatten -> Dense 4->6 -> EGRU (n = 2, recurrent Dense 2->6) ->
    Dense 2->3 -> LIReadout; every weight 1."""
    hand = dict(gate_lo=-8, gate_shift=3, gate_table=np.array([0, 2048, 4096]), tanh_lo=-8,
                tanh_shift=3, tanh_table=np.array([-100, 0, 100]))
    zero = np.zeros(2, np.int64)
    nodes = {
        "input": Input(shape=(2, 1, 2), max_count=15),
        "flat": Flatten(in_shape=(2, 1, 2)),
        "f.dense": Dense(weight=np.ones((6, 4), np.int64)),
        "f.egru": EGRU(2, **hand, bias_u=zero, bias_r=zero, bias_z=zero, bias_hz=zero,
                       vth=np.array([30, 30])),
        "f.recurrent": Dense(weight=np.ones((6, 2), np.int64), num_message_bits=8),
        "ro.dense": Dense(weight=np.ones((3, 2), np.int64), num_message_bits=8),
        "ro": LIReadout(n_classes=3, dv=np.zeros(3, np.int64), bias=np.zeros(3, np.int64),
                        vth_early=0, vth_mean=0, early_on=0, mean_on=0),
    }
    edges = [("input", "flat"), ("flat", "f.dense"), ("f.dense", "f.egru"),
             ("f.egru", "f.recurrent"), ("f.egru", "ro.dense"), ("ro.dense", "ro")]
    net = IntNetwork(nodes=nodes, edges=edges, dt_us=1000, class_names=["a", "b", "c"],
                     recurrent_edges=[("f.recurrent", "f.egru")])
    net.validate()
    return net


def test_conv_network_counts_by_hand():
    report = estimate(conv_network())
    conv, hidden, readout = report.layers
    assert [layer.name for layer in report.layers] == ["c.lif", "h.lif", "ro"]
    # c.lif: 4·8·8 = 256 LIF neurons of 2 state words (u, v): 512 words
    assert (conv.neurons, conv.state_words_per_unit, conv.state_words) == (256, 2, 512)
    (syn,) = conv.synapses
    # the kernel is stored: 4·2·3·3 = 72 weights, 18 of them (channel 3) zero, at 8 bits: 576
    assert (syn.kind, syn.stored, syn.nonzero, syn.weight_bits, syn.memory_bits) == \
        ("conv", 72, 54, 8, 576)
    # expanded: with pad 1 the outputs 0 and 7 of each axis see 2 of the 3 taps, the other six
    # see 3: 2 + 2 + 6·3 = 22 per axis, 22² = 484 per (in, out) channel pair, ·2·4 = 3872
    assert syn.connections == 3872
    assert syn.fan_in_axons == 1                    # one population axon from the host
    # one consumer (h.dense): one output axon per neuron; each spike meets the 5 ones of its
    # column of the hidden weights (o + i even: 5 of the 10 rows)
    assert conv.output_axons == 256 and (conv.fanout_mean, conv.fanout_max) == (5.0, 5)
    assert conv.cores == 1 and conv.utilization["state_words"] == 512 / 8192
    # h.lif: 10 neurons, 20 words; Dense 10·256 = 2560 stored, 1280 non-zero, at 4 bits: 10240
    (syn,) = hidden.synapses
    assert (hidden.neurons, hidden.state_words) == (10, 20)
    assert (syn.kind, syn.stored, syn.nonzero, syn.connections, syn.weight_bits, syn.memory_bits) \
        == ("dense", 2560, 1280, 2560, 4, 10240)
    assert syn.fan_in_axons == 256                  # one axon per input
    assert hidden.output_axons == 10 and (hidden.fanout_mean, hidden.fanout_max) == (12.0, 12)
    # the readout: 12 classes of 4 words (v, and S as 3): 48; Dense 12·10 = 120 at 8 bits
    assert (readout.neurons, readout.state_words, readout.stored, readout.memory_bits) == \
        (12, 48, 120, 960)
    assert readout.output_axons == 0 and readout.fan_in_axons == 10
    # totals: 256 + 10 + 12 = 278 neurons, 512 + 20 + 48 = 580 words, 72 + 2560 + 120 = 2752
    # stored, 576 + 10240 + 960 = 11776 bits, 3872 + 2560 + 120 = 6552 connections
    assert (report.neurons, report.state_words, report.stored, report.memory_bits,
            report.connections) == (278, 580, 2752, 11776, 6552)
    # one core a layer, 3 cores: ceil(3 / 128) = 1 chip
    assert report.cores == 3 and report.chips == 1 and report.problems == ()
    assert report.synops is None and report.synops_per_step is None


def test_egru_network_counts_by_hand():
    report = estimate(egru_network())
    unit, readout = report.layers
    assert unit.name == "f.egru" and unit.unit == "EGRU"
    # 2 units of 2 words (c, e); forward Dense 6·4 = 24 and recurrent 6·2 = 12 weights
    assert (unit.neurons, unit.state_words) == (2, 4)
    assert [(s.name, s.kind, s.stored) for s in unit.synapses] == \
        [("f.dense", "dense", 24), ("f.recurrent", "recurrent", 12)]
    # (24 + 12)·8 = 288 bits; fan-in 4 inputs + 2 recurrent = 6 axons
    assert unit.memory_bits == 288 and unit.fan_in_axons == 6
    # two consumers (the recurrent Dense and the readout's): 2·2 = 4 axons; a unit's event
    # meets the 6 ones of its recurrent column and the 3 of its readout column: 9
    assert unit.output_axons == 4 and (unit.fanout_mean, unit.fanout_max) == (9.0, 9)
    assert (readout.neurons, readout.state_words, readout.stored) == (3, 12, 6)
    # totals: 5 neurons, 16 words, 42 stored, 2 cores
    assert (report.neurons, report.state_words, report.stored, report.cores) == (5, 16, 42, 2)


def _limits(**values):
    return dataclasses.replace(LOIHI2, **{k: dataclasses.replace(getattr(LOIHI2, k), value=v)
                                          for k, v in values.items()})


def test_a_layer_over_a_per_core_limit_takes_more_cores():
    net = conv_network()
    # 100 state words a core: floor(100 / 2) = 50 LIF neurons; c.lif's 256 need ceil(256/50) = 6
    # cores, h.lif (20 words) and the readout (48) one each: 8
    report = estimate(net, _limits(state_words_per_core=100))
    assert [layer.cores for layer in report.layers] == [6, 1, 1] and report.cores == 8
    assert report.layers[0].binding == ("state_words",)
    # on the fullest core ceil(256 / 6) = 43 neurons: 86 of 100 words
    assert report.layers[0].utilization["state_words"] == 86 / 100
    # 4096 bits a core: a hidden neuron's row is 256 weights · 4 bits = 1024 bits, 4 neurons a
    # core, ceil(10 / 4) = 3 cores; a conv output channel's kernel, 2·3·3·8 = 144 bits, fits
    report = estimate(net, _limits(synaptic_memory_bits_per_core=4096))
    assert [layer.cores for layer in report.layers] == [1, 3, 1]
    assert report.layers[1].binding == ("synaptic_memory",)
    # 100 output axons a core: c.lif's 256 neurons, one axon each, ceil(256 / 100) = 3 cores
    assert estimate(net, _limits(fan_out_axons_per_core=100)).layers[0].cores == 3
    # 2 cores a chip: 3 cores are ceil(3 / 2) = 2 chips
    assert estimate(net, _limits(cores_per_chip=2)).chips == 2


def test_what_no_core_can_hold_is_a_problem():
    net = conv_network()
    # a hidden neuron's 1024 bits exceed 1000: not even one fits
    report = estimate(net, _limits(synaptic_memory_bits_per_core=1000))
    hidden = report.layers[1]
    assert hidden.cores_by["synaptic_memory"] is None and hidden.cores == 1
    assert len(hidden.problems) == 1 and "h.lif" in hidden.problems[0]
    # 256 inputs over a 200-axon fan-in: splitting the neurons does not help
    report = estimate(net, _limits(fan_in_axons_per_core=200))
    assert [len(layer.problems) for layer in report.layers] == [0, 1, 0]
    assert "fan-in of 256" in report.problems[0]
    assert report.layers[1].utilization["fan_in_axons"] == 256 / 200


def test_every_limit_names_its_source():
    for key, limit in LOIHI2.table().items():
        assert isinstance(limit, Limit) and limit.value > 0, key
        assert limit.status in ("published", "derived", "assumption"), key
        assert limit.source and limit.quote, key
        assert limit.status == "published" or limit.note, key


# --- a measured run -----------------------------------------------------------------------

@pytest.fixture(scope="module")
def synth(tmp_path_factory):
    """Twelve short test recordings (8×8 frames) and the conv network built for them."""
    from eevact.eventdata.dataset import read_meta
    from eevact.eventdata.synth import generate

    data = generate(tmp_path_factory.mktemp("synth") / "data", seed=0, n_subjects=2,
                    test_subjects=1, repeats=1, duration_us=(200_000, 240_000), frame_size=8)
    meta = read_meta(data)
    net = conv_network(meta["class_names"], meta["encoding"], meta["encoding"]["bin_us"])
    return data, net


def _conv_fanout_by_loops(w: np.ndarray) -> np.ndarray:
    """Non-zero taps each input pixel of a 3x3, stride 1, pad 1 conv on 8x8 meets."""
    fan = np.zeros((w.shape[1], 8, 8), np.int64)
    for o, i, ky, kx in zip(*np.nonzero(w)):
        for y in range(8):
            for x in range(8):
                iy, ix = y + ky - 1, x + kx - 1
                if 0 <= iy < 8 and 0 <= ix < 8:
                    fan[i, iy, ix] += 1
    return fan


def test_synops_per_step_match_a_count_from_recorded_traces(synth, tmp_path, capsys):
    from eevact.sim.evaluate_cli import open_test_split
    from eevact.sim.reference import run_reference

    data, net = synth
    samples = 3
    measured = measured_synops(net, data, samples=samples, batch_size=2)
    # independently: each recording alone, its trace, non-zero inputs × fan-out per step
    fan = {"c.conv": _conv_fanout_by_loops(net.nodes["c.conv"].weight),
           "h.dense": (net.nodes["h.dense"].weight != 0).sum(0),
           "ro.dense": (net.nodes["ro.dense"].weight != 0).sum(0)}
    dataset = open_test_split(net, data)
    want, steps = dict.fromkeys(fan, 0), 0
    for i in range(samples):
        frames = dataset[i][0]
        trace = run_reference(net, frames[:, None], record=True).trace
        inputs = {"c.conv": frames.numpy(), "h.dense": trace["c.lif"]["s"][:, 0].numpy(),
                  "ro.dense": trace["h.lif"]["s"][:, 0].numpy()}
        for name, x in inputs.items():
            want[name] += int(((x != 0) * fan[name].reshape(x.shape[1:])).sum())
        steps += frames.shape[0]
    assert measured.recordings == samples and measured.steps == steps
    assert measured.synops == want and want["h.dense"] > 0 and want["ro.dense"] > 0
    report = estimate(net, synops=measured)
    assert report.synops_per_step == pytest.approx(sum(want.values()) / steps)
    assert report.layer_synops_per_step(report.layers[1]) == pytest.approx(want["h.dense"] / steps)

    # the command: the same numbers in its JSON, the table on stdout
    artifact, out = tmp_path / "net.h5", tmp_path / "res.json"
    write_artifact(artifact, net, report=None)
    code = main(["resources", str(artifact), "--data", str(data), "--samples", str(samples),
                 "--json", str(out)])
    printed = capsys.readouterr().out
    assert code == 0 and "c.lif" in printed and "chips: 1" in printed
    result = json.loads(out.read_text())
    assert result["artifact"] == str(artifact)
    assert result["totals"]["synops_per_step"] == pytest.approx(sum(want.values()) / steps)
    assert result["totals"]["cores"] == 3 and result["synops"]["steps"] == steps
    assert result["limits"]["cores_per_chip"]["value"] == 128


def _fails(argv, capsys, match):
    code = main(["resources", *argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err and match in err, err


def test_bad_input_exits_2_with_one_line(tmp_path, capsys):
    _fails([str(tmp_path / "missing.h5")], capsys, "does not exist")
    text = tmp_path / "not-an-artifact.h5"
    text.write_text("not hdf5\n")
    _fails([str(text)], capsys, "not a readable HDF5 file")
    artifact = tmp_path / "net.h5"
    write_artifact(artifact, conv_network(), report=None)
    _fails([str(artifact), "--samples", "2"], capsys, "--samples needs --data")
    _fails([str(artifact), "--json", str(tmp_path)], capsys, "is a directory")
    _fails([str(artifact), "--data", str(tmp_path / "nowhere")], capsys, "is not a directory")


def test_the_report_is_plain_json():
    d = estimate(egru_network()).to_dict()
    assert json.loads(json.dumps(d)) == d
    assert d["totals"]["neurons"] == 5 and d["layers"][0]["synapses"][1]["kind"] == "recurrent"


def test_paper_size_fusion_fan_in_exceeds_a_core_from_a_real_export(tmp_path, capsys):
    """The README's paper-size result, from the paper preset's own export and the command
    line: the two-stream fusion layer's fan-in is 256·7·7 + 16·25·25 = 22,544 axons, above
    a core's 16,000 input axons, and the estimate lists it as a problem. By hand (3×3 convs,
    padding 1, n → ⌊(n − 1)/s⌋ + 1): 100×100 input, common stride 1; ventral strides 2, 2,
    2, 2: 100 → 50 → 25 → 13 → 7 at 256 channels; dorsal strides 2, 1, 2, 1: 100 → 50 → 50 →
    25 → 25 at 16 channels. Untrained weights: fan-in counts axons, not their values."""
    import torch

    from eevact.quantize.convert import quantize_model
    from eevact.train.network import TwoStreamNet, network_config

    fan_in = 256 * 7 * 7 + 16 * 25 * 25
    assert fan_in == 22_544
    torch.manual_seed(0)
    model = TwoStreamNet(network_config("paper", {"n_classes": 50, "input_size": [100, 100]})).eval()
    encoding = {"sensor_size": [100, 100], "crop_size": [100, 100], "downsample": 1,
                "bin_us": 2000, "max_count": 15}
    net, _ = quantize_model(model, class_names=[f"c{i}" for i in range(50)], encoding=encoding,
                            dt_us=2000, provenance={})
    artifact = write_artifact(tmp_path / "paper.h5", net, report=None)
    assert main(["resources", str(artifact), "--json", str(tmp_path / "r.json")]) == 0
    capsys.readouterr()
    report = json.loads((tmp_path / "r.json").read_text())
    fusion = next(layer for layer in report["layers"] if layer["name"] == "fusion.lif")
    assert fusion["fan_in_axons"] == fan_in > report["limits"]["fan_in_axons_per_core"]["value"] == 16_000
    assert report["problems"] == [
        "fusion.lif: fan-in of 22,544 axons exceeds the 16,000 input axons of a core; every core "
        "holding one of its neurons receives all of them (needs a fan-in split the estimate does "
        "not model)"]
