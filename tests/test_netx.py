"""lava-dl netx interop: ``import-netx`` bit-exact with netx itself, ``export-netx`` loaded by netx.

The oracle is lava-dl's own ``netx.hdf5.Network`` on ``Loihi2SimCfg(select_tag="fixed_pt")``
(:mod:`eevact.sim.netx_lava`): every layer's ``u``, ``v`` and spikes at every step must equal
the integer reference's (import) or eevact's Lava graph's (export), and every layer must
fire, so that the comparison cannot pass on silence. Published networks come from lava-dl's
wheel (its netx tests); one more is written here by hand with h5py in netx's layout.
"""
import importlib.util
import json
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import read_artifact, write_artifact
from eevact.deploy.netx_export import netx_parts
from eevact.deploy.netx_import import read_netx
from eevact.quantize.convert import quantize_checkpoint
from eevact.sim.lava_runner import run_lava
from eevact.sim.netx_lava import run_netx
from eevact.sim.reference import run_reference

ROOT = Path(__file__).resolve().parents[1]
#: the netx networks lava-dl's wheel ships with its own tests (site-packages/tests/...)
NETX_TESTS = (Path(importlib.util.find_spec("lava.lib.dl.netx").origin).parents[4]
              / "tests" / "lava" / "lib" / "dl" / "netx")
PLIF_MODEL = next((ROOT / "docs/results/integer-tiny/models").glob("e8d0f976*/model.pt"))
ADLIF_MODEL = next((ROOT / "docs/results/integer-tiny/models").glob("71dc10a5*/model.pt"))


def _counts(shape, steps: int, max_count: int, seed: int, density: float = 1.0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    counts = rng.integers(0, max_count + 1, size=(steps,) + tuple(shape))
    return counts * (rng.random(counts.shape) < density)


def _assert_same_and_active(ours: dict, theirs: dict, layers: list[str]) -> None:
    assert sorted(theirs) == sorted(layers)
    for name in layers:
        for var in ("u", "v", "s"):
            a, b = ours[name][var].numpy(), theirs[name][var].numpy()
            assert a.shape == b.shape, (name, var, a.shape, b.shape)
            mismatch = int((a != b).sum())
            assert mismatch == 0, f"{name}.{var}: {mismatch} values differ"
        assert int(theirs[name]["s"].sum()) > 0, f"{name} never fired"


@pytest.mark.parametrize("file,max_count,steps", [("tiny.net", 40, 20), ("mnist.net", 200, 30)])
def test_published_netx_network_is_bit_exact_with_netx(file, max_count, steps):
    path = NETX_TESTS / file
    net = read_netx(path, max_count=max_count)
    frames = _counts(net.nodes[net.input_name].shape, steps, max_count, seed=3)
    netx_run = run_netx(path, net, frames)
    ref = run_reference(net, torch.from_numpy(frames[:, None]), record=True)
    _assert_same_and_active(ref.trace, netx_run.trace, net.metadata["netx"]["layers"])


def test_imported_network_runs_on_eevacts_lava_graph_and_decodes_spike_counts():
    """The input layer of neurons reads the counts directly (no synapse, no delay), in
    eevact's Lava graph as in the reference; the decoder's running sum is 64 × the last
    layer's spikes so far (its synapse delays by one step)."""
    net = read_netx(NETX_TESTS / "tiny.net", max_count=40)
    frames = _counts(net.nodes[net.input_name].shape, 20, 40, seed=4)
    ref = run_reference(net, torch.from_numpy(frames[:, None]), record=True)
    lava = run_lava(net, frames, record=True)
    for name, values in ref.trace.items():
        for var, ref_values in values.items():
            assert torch.equal(ref_values, lava.trace[name][var]), (name, var)
    for layer in net.metadata["netx"]["layers"]:  # every layer fired: the comparison is not on silence
        assert int(ref.trace[layer]["s"].sum()) > 0, layer
    spikes = ref.trace["layer2"]["s"].reshape(20, -1)
    before = torch.cat([torch.zeros_like(spikes[:1]), spikes[:-1]]).cumsum(0)
    assert torch.equal(ref.trace["decoder"]["S"].reshape(20, -1), 64 * before)


def _write_test_netx(path: Path, weight_scale: int = 1, layer_type: str = "conv", groups: int = 1,
                     neuron_type: str = "CUBA"):
    """A netx file as slayer's ``export_hdf5`` writes one: an input layer without neurons
    ``(2, 12, 16)``, a conv (stride (2, 1), padding (1, 0): unequal, to catch an axis swap),
    flatten, a dense CUBA layer, and a final dense layer without a neuron."""
    rng = np.random.default_rng(7)

    def neuron(g, i_decay, v_decay, vth):
        n = g.create_group("neuron")
        n["type"] = np.array(neuron_type.encode(), dtype=object)
        n["iDecay"], n["vDecay"], n["vThMant"] = np.int64(i_decay), np.int64(v_decay), np.int64(vth)
        n["refDelay"], n["gradedSpike"] = np.int64(1), np.bool_(False)

    with h5py.File(path, "w") as f:
        layers = f.create_group("layer")
        g = layers.create_group("0")
        g["type"], g["shape"] = np.array([b"input"], dtype="S10"), np.array([2, 12, 16])
        g = layers.create_group("1")
        g["type"], g["shape"] = np.array([layer_type.encode()], dtype="S10"), np.array([6, 6, 14])
        g["weight"] = (rng.integers(-6, 14, size=(6, 2 // groups, 3, 3, 1)) * weight_scale).astype(np.float32)
        g["bias"] = rng.integers(-20, 40, size=6).astype(np.float32)
        g["stride"], g["padding"] = np.array([2, 1]), np.array([1, 0])
        g["dilation"], g["groups"] = np.array([1, 1]), np.int64(groups)
        neuron(g, 4096, 800, 40)
        g = layers.create_group("2")
        g["type"], g["shape"] = np.array([b"flatten"], dtype="S10"), np.array([504, 1, 1])
        g = layers.create_group("3")
        g["type"], g["shape"] = np.array([b"dense"], dtype="S10"), np.array([20])
        g["weight"] = rng.integers(-10, 16, size=(20, 504)).astype(np.float32)
        neuron(g, 2048, 512, 60)
        g = layers.create_group("4")
        g["type"], g["shape"] = np.array([b"dense"], dtype="S10"), np.array([5])
        g["weight"] = rng.integers(-30, 31, size=(5, 20)).astype(np.float32)
        f.create_group("simulation")["Ts"] = np.float64(2.0)
    return path


def test_netx_file_written_by_hand_is_bit_exact_with_netx(tmp_path):
    path = _write_test_netx(tmp_path / "hand.net")
    net = read_netx(path, max_count=3)
    assert net.dt_us == 2000 and net.nodes["input"].max_count == 3  # graded: netx input_message_bits 2
    assert net.metadata["netx"]["layers"] == ["layer1", "layer3"]
    assert net.nodes["layer1"].du == 4095 and net.nodes["layer3"].du == 2047  # iDecay − 1
    frames = _counts((2, 12, 16), 25, 3, seed=5, density=0.4)
    netx_run = run_netx(path, net, frames)
    ref = run_reference(net, torch.from_numpy(frames[:, None]), record=True)
    _assert_same_and_active(ref.trace, netx_run.trace, ["layer1", "layer3"])
    # the neuron-less final layer is the decoder's synapse
    assert net.predecessors("decoder") == ["layer4.synapse"]


def test_export_netx_streams_load_in_netx_and_match_eevacts_lava_graph(tmp_path, capsys):
    """The tiny two-stream PLIF model: one netx file per stream; netx on the ventral and on
    the dorsal file gives, layer for layer, what eevact's Lava graph gives for the network as
    netx computes it (``--as-artifact``: biases at exponent 6, no initial membrane)."""
    net, _ = quantize_checkpoint(PLIF_MODEL)
    artifact = write_artifact(tmp_path / "plif.h5", net, report=None)
    out = tmp_path / "plif.net"
    code = main(["export-netx", str(artifact), "--out", str(out),
                 "--as-artifact", str(tmp_path / "plif-netx.h5")])
    printed = capsys.readouterr().out
    assert code == 0
    assert (tmp_path / "plif.ventral.net").is_file() and (tmp_path / "plif.dorsal.net").is_file()
    assert "not exported: fusion.concat: netx has no concatenation" in printed
    assert "not exported: readout.li" in printed and "input_message_bits=4" in printed
    assert "initial membrane (start-up cancellation) dropped" in printed
    as_netx = read_artifact(tmp_path / "plif-netx.h5")
    streams = [n for n in as_netx.nodes if n.endswith(".lif") and not n.startswith("fusion")]
    assert len(streams) == 9 and all(as_netx.nodes[n].bias_exp == 6 for n in streams)
    assert as_netx.nodes["fusion.lif"].bias_exp == net.nodes["fusion.lif"].bias_exp  # not in netx
    parts = netx_parts(as_netx)[0]
    assert [p.name for p in parts] == ["ventral", "dorsal"]
    frames = _counts(as_netx.nodes["input"].shape, 25, 4, seed=6, density=0.15)
    ours = run_lava(as_netx, frames, record=True).trace
    for part in parts:   # each stream's file, with the common layer before it
        theirs = run_netx(tmp_path / f"plif.{part.name}.net", as_netx, frames, part.neurons).trace
        _assert_same_and_active(ours, theirs, part.neurons)


def test_export_stops_before_a_dense_layer_netx_would_rescale():
    """netx derives a dense layer's exponent from its weights, so a Dense with weight_exp ≠ 0
    ends the part, and it is listed with the reason."""
    net = read_netx(NETX_TESTS / "mnist.net", max_count=200)
    net.nodes["layer2.synapse"].weight_exp = 1
    (part,), skipped = netx_parts(net)
    assert part.neurons == ["layer0", "layer1"]
    assert "weight_exp 1" in skipped["layer2.synapse"]
    assert skipped["layer2"].startswith("follows layer2.synapse (Dense)")
    assert skipped["decoder"].startswith("eevact's readout neuron")


def test_import_then_export_gives_back_the_published_file(tmp_path):
    source = NETX_TESTS / "tiny.net"
    artifact = tmp_path / "tiny.h5"
    assert main(["import-netx", str(source), "--out", str(artifact), "--max-count", "40"]) == 0
    assert main(["export-netx", str(artifact), "--out", str(tmp_path / "again.net")]) == 0
    with h5py.File(source) as a, h5py.File(tmp_path / "again.net") as b:
        for i in ("1", "2"):
            for key in ("weight", "bias", "stride", "padding", "shape"):
                want = np.asarray(a[f"layer/{i}/{key}"][()])
                got = np.asarray(b[f"layer/{i}/{key}"][()])
                assert np.array_equal(want.reshape(got.shape), got), (i, key)
            for key in ("iDecay", "vDecay", "vThMant"):
                assert a[f"layer/{i}/neuron/{key}"][()] == b[f"layer/{i}/neuron/{key}"][()]


def _write_stream_netx(path: Path) -> Path:
    """A netx file for synthetic data: (2, 32, 32) -> conv 2->8 k5 s2 p2 -> flatten -> dense 12."""
    with h5py.File(path, "w") as f:
        rng = np.random.default_rng(9)
        layers = f.create_group("layer")
        g = layers.create_group("0")
        g["type"], g["shape"] = np.array([b"input"], dtype="S10"), np.array([2, 32, 32])
        g = layers.create_group("1")
        g["type"], g["shape"] = np.array([b"conv"], dtype="S10"), np.array([8, 16, 16])
        g["weight"] = rng.integers(-4, 12, size=(8, 2, 5, 5)).astype(np.float32)
        g["stride"], g["padding"], g["dilation"], g["groups"] = 2, 2, 1, np.int64(1)
        n = g.create_group("neuron")
        n["type"], n["iDecay"], n["vDecay"], n["vThMant"] = np.array(b"CUBA", dtype=object), 4096, 300, 30
        g = layers.create_group("2")
        g["type"] = np.array([b"flatten"], dtype="S10")
        g = layers.create_group("3")
        g["type"], g["shape"] = np.array([b"dense"], dtype="S10"), np.array([12])  # 12 classes
        g["weight"] = rng.integers(-3, 8, size=(12, 8 * 16 * 16)).astype(np.float32)
        n = g.create_group("neuron")
        n["type"], n["iDecay"], n["vDecay"], n["vThMant"] = np.array(b"CUBA", dtype=object), 4096, 200, 200
    return path


def import_stream(tmp: Path, edit=None) -> tuple[Path, Path]:
    """Synthetic data in ``tmp`` and :func:`_write_stream_netx`'s network for it (``edit(path)``
    may change the file first), imported with ``--data``: ``(data, .h5)``."""
    from eevact.eventdata.synth import generate

    data = generate(tmp / "data", seed=2, n_subjects=2, test_subjects=1, repeats=1, frame_size=32)
    source = _write_stream_netx(tmp / "stream.net")
    if edit is not None:
        edit(source)
    artifact = tmp / "net.h5"
    assert main(["import-netx", str(source), "--out", str(artifact), "--data", str(data)]) == 0
    return data, artifact


@pytest.fixture(scope="module")
def netx_stream(tmp_path_factory):
    """Synthetic data and a netx network for it, imported with ``--data``: ``(tmp, data, .h5)``."""
    tmp = tmp_path_factory.mktemp("netx_stream")
    return (tmp, *import_stream(tmp))


def test_import_netx_with_a_dataset_runs_evaluate_simulate_and_verify(netx_stream, capsys):
    tmp_path, data, artifact = netx_stream
    net = read_artifact(artifact)
    assert net.nodes["input"].max_count == 15 and net.dt_us == 2000
    assert net.nodes["layer1.synapse"].stride == (2, 2)
    assert main(["evaluate", str(artifact), "--data", str(data), "--backend", "fixed",
                 "--out", str(tmp_path / "eval")]) == 0
    assert (tmp_path / "eval" / "eval.json").is_file()
    assert main(["simulate", str(artifact), "--data", str(data), "--backend", "reference",
                 "--samples", "2", "--steps", "50", "--out", str(tmp_path / "sim.json")]) == 0
    code = main(["verify", str(artifact), "--data", str(data), "--samples", "1", "--steps", "30",
                 "--json", str(tmp_path / "verify.json")])
    assert code == 0, capsys.readouterr().out  # bit-exact, and every spiking node fired


def test_report_on_an_imported_network_narrows_its_own_integers(netx_stream, capsys):
    """``eevact report FILE.h5``: each row is the artifact's integers narrowed; the rows equal
    ``evaluate`` of the narrowed networks written to disk, the narrowed integers are the ones
    worked out by hand, agreement is recounted here, and a narrowed network stays bit-exact on
    Lava (``verify``)."""
    from eevact.early.evaluate import predicted_classes
    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import open_dataset
    from eevact.quantize.narrow import narrow_network
    from eevact.quantize.widths import Widths
    from eevact.sim.reference import scores_mean

    tmp, data, artifact = netx_stream
    out = tmp / "rep"
    assert main(["report", str(artifact), "--data", str(data), "--out", str(out),
                 "--weight-bits", "8,4", "--percentiles", "100", "--decay-bits", "6",
                 "--threshold-bits", "4", "--state-bits", "16", "--layer-bits", "2",
                 "--batch-size", "4"]) == 0
    report = json.loads((out / "report.json").read_text())
    layers = ["layer1.synapse", "layer3.synapse", "decoder.dense"]
    assert report["mode"] == "artifact" and report["layers"] == layers
    rows = {r["label"]: r for r in report["rows"]}
    assert list(rows) == ["artifact", "4 bits, P100", "8 bits, P100, decays 6",
                          "8 bits, P100, thresholds 4", "8 bits, P100, states 16",
                          *[f"8 bits, P100, {layer} 2" for layer in layers]]

    # the narrowed integers, by hand: the conv weights lie in -4..11 (q = 11, 4 bits: k = 1)
    base = read_artifact(artifact)
    w = base.nodes["layer1.synapse"].weight
    four, _, _ = narrow_network(base, Widths.of(weight_bits=4))
    assert np.array_equal(four.nodes["layer1.synapse"].weight, 2 * np.rint(w / 2))
    assert {11, -3, 5, 1} <= set(w.ravel().tolist())  # 11 -> 12, -3 -> -4, 5 -> 4, 1 -> 0
    decays, _, _ = narrow_network(base, Widths.of(decay_bits=6))  # dv = rint(dv·64/4096) << 6
    assert (decays.nodes["layer1"].dv, decays.nodes["layer3"].dv) == (320, 192)
    assert decays.nodes["layer1"].du == 4095 and decays.nodes["decoder"].dv.tolist() == [4095] * 12
    thresholds, _, _ = narrow_network(base, Widths.of(threshold_bits=4))  # 200 = 12.5·16 -> 12·16
    assert (thresholds.nodes["layer1"].vth, thresholds.nodes["layer3"].vth) == (30, 192)
    states, _, warnings = narrow_network(base, Widths.of(state_bits=12))
    assert all(states.nodes[n].state_bits == 12 for n in ("layer1", "layer3", "decoder"))
    # layer3 fires where v > 200 << 6 = 12800: v must reach 12801, beyond 2^11 − 1 = 2047
    assert any("layer3: firing needs a state of 12801, beyond the 12-bit state limit 2047: it "
               "cannot fire" in m for m in warnings)
    assert not any(m.startswith("layer1:") for m in warnings)   # 30 << 6 = 1920 < 2047

    # every row is what evaluate reports on the narrowed network, written as an artifact
    narrowed = {"artifact": base, "4 bits, P100": four, "8 bits, P100, decays 6": decays,
                "8 bits, P100, thresholds 4": thresholds,
                "8 bits, P100, states 16": narrow_network(base, Widths.of(state_bits=16))[0]}
    for label, net in narrowed.items():
        path = tmp / f"narrowed-{len(label)}.h5"
        write_artifact(path, net, report=None)
        assert main(["evaluate", str(path), "--data", str(data), "--backend", "fixed",
                     "--out", str(tmp / "narrowed-eval"), "--batch-size", "4"]) == 0
        evaluation = json.loads((tmp / "narrowed-eval" / "eval.json").read_text())
        for key in ("table", "final"):
            assert rows[label][key] == evaluation[key], (label, key)
        assert rows[label]["topk"] == {k: [round(a, 6) for a in c]
                                       for k, c in evaluation["topk"].items()}, label
    # the narrowings change what the network does: they are not the artifact again
    assert len({json.dumps(rows[label]["topk"]) for label in narrowed}) == len(narrowed)
    assert len(set(rows["artifact"]["topk"]["5"])) > 1 and max(rows["artifact"]["topk"]["5"]) > 0

    # agreement, recounted: same step, every step from the pipeline latency on
    encoding = Encoding.from_dict(base.encoding)
    frames, _, lengths = collate_padded(list(EventDataset(open_dataset(data), "test", encoding)))
    latency = base.latency()[base.output_name]
    pred = {label: predicted_classes(scores_mean(run_reference(narrowed[label], frames)))
            for label in ("artifact", "4 bits, P100")}
    agree = pairs = 0
    for b, n in enumerate(lengths.tolist()):
        agree += int((pred["artifact"][latency:n, b] == pred["4 bits, P100"][latency:n, b]).sum())
        pairs += n - latency
    assert rows["4 bits, P100"]["agreement"] == agree / pairs
    assert 0 < agree < pairs and rows["artifact"]["agreement"] == 1.0

    # what happened inside: every layer fired, the 16-bit states saturated (and said so)
    observed = rows["artifact"]["observed"]
    assert observed["layer1"]["rate"] > 0 and observed["layer3"]["rate"] > 0
    sixteen = rows["8 bits, P100, states 16"]
    assert sum(v for c in sixteen["observed"].values() for k, v in c.items()
               if k.endswith("_saturations")) > 0
    assert "states at 16 bits" in sixteen["warnings"][0]
    md = (out / "report.md").read_text()
    assert "Artifact `" in md and "| artifact |" in md and "SynOps float" not in md
    assert "within 1 point of the artifact" in md

    # a narrowed network is still one Lava runs bit-exactly
    path = tmp / "narrowed-all.h5"
    write_artifact(path, narrow_network(base, Widths.of(weight_bits=4, decay_bits=6,
                                                        threshold_bits=4))[0], report=None)
    code = main(["verify", str(path), "--data", str(data), "--samples", "1", "--steps", "30",
                 "--json", str(tmp / "verify-narrowed.json")])
    assert code == 0, capsys.readouterr().out

    # a before/after fine-tuning comparison needs the float model
    capsys.readouterr()
    assert main(["report", str(artifact), "--data", str(data), "--out", str(tmp / "rep2"),
                 "--finetuned", str(PLIF_MODEL)]) == 2
    assert "needs the float model.pt" in _error_line(capsys)


def test_interrupted_artifact_report_resumes_with_its_reference(netx_stream, tmp_path, monkeypatch):
    """An artifact report interrupted after its reference row (the artifact) and one more
    resumes with the kept rows and reference scores: only the points not yet done run, and
    the rows (agreement included) equal an uninterrupted report's and a two-process one's."""
    from eevact.analysis import report as report_module

    _, data, artifact = netx_stream
    grid = report_module.Grid(weight_bits=(8, 4), percentiles=(100.0,), decay_bits=(6,),
                              threshold_bits=(), state_bits=(), layer_bits=None)
    full = report_module.run_report(artifact, data, tmp_path / "full", grid=grid, batch_size=4,
                                    progress=False)
    assert [r["label"] for r in full["rows"]] == ["artifact", "4 bits, P100",
                                                  "8 bits, P100, decays 6"]
    assert all(0 < r["agreement"] < 1 for r in full["rows"][1:])
    real = report_module._evaluate_point
    calls = []

    def interrupted(*args, **kwargs):
        if len(calls) == 2:
            raise KeyboardInterrupt
        calls.append(args)
        return real(*args, **kwargs)

    monkeypatch.setattr(report_module, "_evaluate_point", interrupted)
    out = tmp_path / "rep"
    with pytest.raises(KeyboardInterrupt):
        report_module.run_report(artifact, data, out, grid=grid, batch_size=4, progress=False)
    assert not (out / "report.json").exists()
    assert (out / ".report-partial" / "reference_scores.pt").is_file()
    counted = []
    monkeypatch.setattr(report_module, "_evaluate_point",
                        lambda *a, **k: counted.append(a) or real(*a, **k))
    resumed = report_module.run_report(artifact, data, out, grid=grid, batch_size=4,
                                       progress=False)
    assert len(counted) == 1                                    # the one point not yet done
    assert resumed["rows"] == full["rows"]
    monkeypatch.setattr(report_module, "_evaluate_point", real)
    both = report_module.run_report(artifact, data, tmp_path / "jobs", grid=grid, batch_size=4,
                                    jobs=2, progress=False)
    assert both["rows"] == full["rows"]


def _error_line(capsys) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1, err
    return err[0]


@pytest.mark.parametrize("case,needle", [
    ("rf", "neuron type RF_IZ"),
    ("pool", "netx itself does not implement 'pool'"),
    ("groups", "groups 2"),
    ("weight", "8-bit weight mantissa"),
    ("missing", "no such file"),
    ("not-hdf5", "not an HDF5 file"),
])
def test_import_netx_refuses_with_one_line(case, needle, tmp_path, capsys):
    path = {"missing": tmp_path / "missing.net"}.get(case)
    if case == "pool":
        path = _write_test_netx(tmp_path / "pool.net", layer_type="pool")
    elif case == "rf":  # netx's resonate-and-fire neurons
        path = _write_test_netx(tmp_path / "rf.net", neuron_type="RF_IZ")
    elif case == "groups":
        path = _write_test_netx(tmp_path / "groups.net", groups=2)
    elif case == "weight":
        path = _write_test_netx(tmp_path / "w.net", weight_scale=20)
    elif case == "not-hdf5":
        path = tmp_path / "text.net"
        path.write_text("not a network")
    out = tmp_path / "out.h5"
    assert main(["import-netx", str(path), "--out", str(out)]) == 2
    assert needle in _error_line(capsys)
    assert not out.exists()


def test_export_netx_refuses_a_network_without_stock_neurons(tmp_path, capsys):
    net, _ = quantize_checkpoint(ADLIF_MODEL)
    artifact = write_artifact(tmp_path / "adlif.h5", net, report=None)
    assert main(["export-netx", str(artifact), "--out", str(tmp_path / "a.net")]) == 2
    assert "no part is expressible in netx" in _error_line(capsys)
    assert not list(tmp_path.glob("*.net"))


def test_import_netx_dt_us_sets_the_bin_time_the_file_does_not_hold(tmp_path, capsys):
    """Without ``--dt-us`` the step is the file's own ``simulation/Ts`` (in ms, read here with
    h5py); ``--dt-us`` replaces it, in the artifact and in what import-netx prints; it must be
    a positive number of µs, and ``--data`` (whose encoding has its own bin time) excludes it."""
    source = NETX_TESTS / "tiny.net"
    with h5py.File(source, "r") as f:
        file_us = int(round(float(f["simulation/Ts"][()]) * 1000))
    assert file_us == 1000
    assert main(["import-netx", str(source), "--out", str(tmp_path / "a.h5")]) == 0
    assert read_artifact(tmp_path / "a.h5").dt_us == file_us and f"dt {file_us} us" in capsys.readouterr().out
    assert main(["import-netx", str(source), "--out", str(tmp_path / "b.h5"), "--dt-us", "250"]) == 0
    assert read_artifact(tmp_path / "b.h5").dt_us == 250 and "dt 250 us" in capsys.readouterr().out
    for extra, needle in ((["--dt-us", "0"], "--dt-us must be at least 1, got 0"),
                          (["--dt-us", "250", "--data", str(tmp_path)], "drop --max-count/--dt-us")):
        assert main(["import-netx", str(source), "--out", str(tmp_path / "c.h5"), *extra]) == 2
        assert needle in _error_line(capsys)
    assert not (tmp_path / "c.h5").exists()
