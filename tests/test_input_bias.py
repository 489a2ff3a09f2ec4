"""Bias-driven input, as lava-dl's netx tests feed a sample (issue 20): each recording's own
``bias_mant`` for the input layer of neurons, in the reference (one batched run) and as an
input mode of ``simulate``, ``verify`` and ``evaluate`` (``--input-bias``).

lava-dl's ``test_tinynet`` sets ``net.in_layer.neuron.bias_mant.init`` to one sample and runs
the network on no input spikes; :func:`eevact.deploy.netx_import.with_input_bias` is that for
one recording. Here the reference's ``input_bias`` gives every recording of a batch its own
bias and must equal ``with_input_bias`` run one recording at a time, in both engines and
any batch split; the commands feed each recording's first frame as its bias, on zero counts,
and verify holds that bit-exact against Lava (each recording's own Lava network).
"""
import json
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import read_artifact
from eevact.deploy.netx_import import read_netx, recordings_as_input_bias, with_input_bias
from eevact.sim.reference import run_reference

sys.path.insert(0, str(Path(__file__).parent))
from test_netx import NETX_TESTS, import_stream  # noqa: E402
from test_netx_gts import SAMPLE, _input_bias  # noqa: E402


def test_one_bias_per_recording_equals_each_recording_on_its_own():
    """tinynet with lava-dl's reset, four recordings with four different biases (lava-dl's
    sample, half of it, none, a negative third) in one run: every value of every node
    equals ``with_input_bias`` of that recording alone, in the compiled and the torch
    engine, whole and split into batches of 1 and 3; the biases change the input layer (the
    larger, the more it fires; a negative one holds its ``v`` below zero)."""
    net = read_netx(NETX_TESTS / "tiny.net", reset_interval=SAMPLE)
    b = _input_bias().astype(np.int64)
    biases = np.stack([b, b // 2, np.zeros_like(b), -b // 3])
    zeros = torch.zeros((2 * SAMPLE, 4) + tuple(net.nodes["input"].shape), dtype=torch.int64)
    alone = [run_reference(with_input_bias(net, biases[i]), zeros[:, i:i + 1], record=True).trace
             for i in range(4)]
    spikes = [int(alone[i]["layer0"]["s"].sum()) for i in range(4)]
    assert spikes[0] > spikes[1] > 0 == spikes[2] == spikes[3]  # no bias, no input: silent
    assert int(alone[3]["layer0"]["v"].min()) < 0 == int(alone[2]["layer0"]["v"].abs().max())
    for engine in ("compiled", "torch"):
        for batch in (None, 1, 3):
            trace = run_reference(net, zeros, record=True, input_bias=biases, batch_size=batch,
                                  engine=engine).trace
            for i in range(4):
                for name, values in alone[i].items():
                    for var, want in values.items():
                        assert torch.equal(trace[name][var][:, i:i + 1], want), \
                            (engine, batch, i, name, var)


def test_input_bias_shapes_and_refusals():
    """One per channel or one per recording broadcast like the node's own bias; a bias for
    the wrong number of recordings, of the wrong shape, fractional or beyond 13 bits is
    refused with a one-line InputError."""
    from eevact.errors import InputError

    net = read_netx(NETX_TESTS / "tiny.net")
    zeros = torch.zeros((5, 2, 3, 16, 16), dtype=torch.int64)
    per_channel = run_reference(net, zeros, record=True, input_bias=np.array([[9, 0, 3], [0, 0, 0]]))
    full = np.zeros((2, 3, 16, 16), dtype=np.int64)
    full[0, 0], full[0, 2] = 9, 3
    assert torch.equal(per_channel.trace["layer0"]["v"],
                       run_reference(net, zeros, record=True, input_bias=full).trace["layer0"]["v"])
    for bad, needle in ((np.zeros((3, 3, 16, 16)), "input bias for 3 recordings"),
                        (np.zeros((2, 4)), "input bias has shape (2, 4)"),
                        (np.full((2, 3), 0.5), "must hold integers"),
                        (np.full((2, 3), 5000), "13-bit bias mantissa")):
        with pytest.raises(InputError, match=needle.replace("(", r"\(").replace(")", r"\)")):
            run_reference(net, zeros, input_bias=bad)


def _with_input_neurons(path: Path) -> None:
    """The synthetic-data netx file with a CUBA neuron on its (2, 32, 32) input layer
    (``iDecay 4096``, ``vDecay 512``, ``vThMant 1``): a first frame's count ``c`` drives
    ``v`` by ``c << 6`` per step, over the threshold ``1 << 6`` within two steps (a
    synthetic recording's first frame has a few events only)."""
    with h5py.File(path, "r+") as f:
        n = f["layer/0"].create_group("neuron")
        n["type"], n["iDecay"], n["vDecay"], n["vThMant"] = (np.array(b"CUBA", dtype=object),
                                                             4096, 512, 1)


@pytest.fixture(scope="module")
def biased(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("input_bias")
    return (tmp, *import_stream(tmp, _with_input_neurons))


def test_verify_simulate_and_evaluate_take_the_input_bias(biased, capsys):
    """``--input-bias``: verify passes (Lava's run of each recording's own network equals
    the batched reference in every value, every spiking node firing, the input layer from
    its bias alone); simulate's reference and Lava backends predict the same at every step,
    and those predictions are recomputed here from ``with_input_bias`` one recording at a
    time; evaluate's final Top-1 is simulate's final accuracy over the whole recordings; and
    the bias is what drives the input layer (fed as counts, the same frames give other
    states)."""
    tmp, data, artifact = biased
    net = read_artifact(artifact)
    code = main(["verify", str(artifact), "--data", str(data), "--samples", "3", "--steps", "12",
                 "--input-bias", "--json", str(tmp / "verify.json")])
    report = json.loads((tmp / "verify.json").read_text())
    assert code == 0 and report["passed"] and report["input_bias"], capsys.readouterr().out
    assert report["mismatches"] == 0 and report["values_compared"] > 0
    sims = {}
    for backend in ("reference", "lava"):
        out = tmp / f"sim-{backend}.json"
        assert main(["simulate", str(artifact), "--data", str(data), "--backend", backend,
                     "--samples", "3", "--steps", "12", "--input-bias", "--out", str(out)]) == 0
        sims[backend] = json.loads(out.read_text())
    assert sims["reference"]["recordings"] == sims["lava"]["recordings"]

    from eevact.sim.cli import _load_dataset
    from eevact.sim.lava_runner import fit_steps
    dataset = _load_dataset(net, data, "test")
    frames = np.stack([fit_steps(np.asarray(dataset[i][0]), 12) for i in range(3)], axis=1)
    zeros, bias = recordings_as_input_bias(frames)
    assert int(bias.sum()) > 0
    scored = 0
    for i, rec in enumerate(sims["reference"]["recordings"]):
        one = run_reference(with_input_bias(net, bias[i]), zeros[:, i:i + 1], record=True)
        assert rec["predicted"] == one.readout["S"][:, 0].argmax(dim=1).tolist(), i
        scored += int((one.readout["S"] != 0).sum())
        plain = run_reference(net, frames[:, i:i + 1], record=True)   # the counts, not the bias
        assert not torch.equal(one.trace["layer0"]["v"], plain.trace["layer0"]["v"]), i
    assert scored > 0                                      # the output layer fired somewhere
    assert main(["evaluate", str(artifact), "--data", str(data), "--backend", "fixed",
                 "--input-bias", "--out", str(tmp / "eval")]) == 0
    evaluation = json.loads((tmp / "eval" / "eval.json").read_text())
    assert main(["simulate", str(artifact), "--data", str(data), "--backend", "reference",
                 "--input-bias", "--out", str(tmp / "sim-all.json")]) == 0    # whole recordings
    whole = json.loads((tmp / "sim-all.json").read_text())
    assert len(whole["recordings"]) == evaluation["n_samples"]
    assert evaluation["final"]["1"] == pytest.approx(whole["final_accuracy"])


@pytest.mark.parametrize("argv, needle", [
    (["simulate", "--backend", "reference", "--out", "{tmp}/s.json"], "no input layer of neurons"),
    (["verify", "--samples", "1", "--steps", "3", "--json", "{tmp}/v.json"], "no input layer of neurons"),
    (["evaluate", "--backend", "fixed", "--out", "{tmp}/e"], "no input layer of neurons"),
    (["evaluate", "--backend", "float", "--out", "{tmp}/f"], "use it with --backend fixed"),
])
def test_input_bias_refused_where_there_is_nothing_to_drive(argv, needle, tmp_path, capsys):
    """A network whose input goes straight into a synapse has no input neurons to bias."""
    data, artifact = import_stream(tmp_path)
    capsys.readouterr()
    command, *rest = argv
    assert main([command, str(artifact), "--data", str(data), "--input-bias",
                 *(a.format(tmp=tmp_path) for a in rest)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
