"""Quantization-aware fine-tuning (``eevact.analysis.fakequant``, ``eevact finetune``): on every
variant the float values the straight-through gradient is taken of stay within a measured
bound of the integer network's, and the forward pass returns the integer readout; the
gradient is the float model's where the two networks agree; a fine-tuned ``model.pt``
exports node for node to the network its fine-tuning's forward pass runs; an interrupted
fine-tuning resumes bit for bit; ``torchrun`` and bad input."""
import dataclasses
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from eevact.cli import export_lava_main, main
from eevact.eventdata.dataset import EventDataset, collate_padded
from eevact.eventdata.events import Encoding
from eevact.quantize.ir import ADLIF, EGRU, EGU, LIF, LIReadout, SYNAPSES
from eevact.quantize.widths import Widths
from eevact.analysis.fakequant import FakeQuantNet
from eevact.analysis.finetune import finetune
from eevact.sim.reference import run_reference
from eevact.train.losses import cem_loss
from eevact.train.network import load_checkpoint

MODELS = Path(__file__).resolve().parents[1] / "docs/results/integer-tiny/models"
#: the committed tiny models of every variant (trained on the default synthetic benchmark)
VARIANTS = {"plif": "e8d0f976", "plif+egu": "8df6dc83", "plif+egru": "ac179ecf",
            "adlif": "71dc10a5", "adlif+egu": "ee77e351", "adlif+egru": "c36712fc"}


def model_path(variant: str) -> Path:
    return next(MODELS.glob(f"{VARIANTS[variant]}*/model.pt"))


@pytest.fixture(scope="module")
def benchmark(tmp_path_factory):
    from eevact.eventdata.synth import generate
    return generate(tmp_path_factory.mktemp("synth") / "data", seed=0)


@pytest.fixture(scope="module")
def small_benchmark(tmp_path_factory):
    """The benchmark's classes with 24 training recordings (2 subjects × 12 classes), for
    tests that fine-tune several times."""
    from eevact.eventdata.synth import generate
    return generate(tmp_path_factory.mktemp("small") / "data", seed=0, n_subjects=3,
                    test_subjects=1, repeats=1, duration_us=(400_000, 500_000))


def batch(data, checkpoint, split="test", n=4, steps=200):
    dataset = EventDataset(data, split, Encoding.from_dict(checkpoint["encoding"]))
    frames, labels, lengths = next(iter(DataLoader(dataset, batch_size=n, collate_fn=collate_padded)))
    return frames[:steps], labels, lengths.clamp(max=steps)


def readout_unit(net) -> float:
    import math
    return 2.0 ** round(math.log2(net.scales[net.output_name]))


#: the per-variant tests' narrowed widths: 5-bit weights (6 in the readout), 8-bit decays
NARROW = Widths.of(weight_bits=5, decay_bits=8, layer_weight_bits={"readout": 6})

#: How far each float value the straight-through gradient is taken of (before its snap,
#: ``FakeQuantNet.record_surrogates``) may lie from the integer network's value over its
#: scale: max |float − integer/scale| as a fraction of the largest |integer/scale| of the
#: same node (a synapse's weights and bias; a gated unit's c and e together), at NARROW on 4
#: test recordings of 200 steps. Each bound is about twice the largest measured over the six
#: committed tiny models (variant, node; measured with this code):
SURROGATE_BOUNDS = {
    # folded weight vs W_int·64/(s·(1 − α_q)): its rounding to 5 bits and (1 − α)'s to 8-bit
    # decays (a slow adLIF's dv keeps few bits): 0.167 (adlif fusion.dense)
    "weight": 0.35,
    "bias": 0.02,     # 0.0082 (adlif ventral.3.conv)
    # the float synapse's output vs ((a << 6) + bias_int)/(s·(1 − α_q)): float32 rounding
    # alone, 5.1e-7 (plif ventral.2.lif); bound 20× that, not 2×, for other CPUs' kernels
    # summing in another order; a wrong delay, shape or scale is off by O(1)
    "x": 1e-5,
    # one float step of the gated fusion from the previous integer state, with float gates
    # and unquantized weights (the PWL tables and 5-bit weights are the gap): c 0.086
    # (adlif+egu fusion.egu), e 0.034 (adlif+egru fusion.egru: also an event at threshold)
    "c": 0.17,
    "e": 0.07,
    # one float step of the readout with its unquantized weights: 0.0055 (plif+egu readout.li);
    # the float steps starting from zero rather than the integer start-up state measured 0.33
    "v": 0.011,
}


def surrogate_names(net) -> set[str]:
    """What FakeQuantNet keeps of ``net``'s forward pass (``FakeQuantNet._keep``)."""
    names = set()
    for name, node in net.nodes.items():
        if isinstance(node, (LIF, ADLIF)):
            synapse = net.predecessors(name)[0]
            names |= {f"{name}.x", f"{synapse}.weight", f"{synapse}.bias"}
        elif isinstance(node, (EGU, EGRU)):
            names |= {f"{name}.c", f"{name}.e"}
        elif isinstance(node, LIReadout):
            names.add(f"{name}.v")
    return names


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fake_quant_surrogates_track_the_integer_network(variant, benchmark, single_threaded):
    """Every float value the gradient is taken of, computed before the integer value is
    snapped in (so this holds independently of the snap), lies within SURROGATE_BOUNDS of
    the integer network's value over its scale, on every layer. The snap itself: the running
    sum of the returned membranes is the integer readout's S, exactly, at every step."""
    model, checkpoint = load_checkpoint(model_path(variant))
    fq = FakeQuantNet(model, NARROW, checkpoint["class_names"], checkpoint["encoding"])
    fq.record_surrogates = True
    frames, _, _ = batch(benchmark, checkpoint)
    with torch.no_grad():
        v = fq(frames.float())
    net = fq.last_network
    for name, node in net.nodes.items():
        if isinstance(node, SYNAPSES):
            assert int(abs(node.weight).max()) <= (32 if name == "readout.dense" else 16), name
    kept = fq.last_surrogates
    assert set(kept) == surrogate_names(net)
    largest = {}
    for name, (_, exact) in kept.items():
        node = name.rsplit(".", 1)[0]
        largest[node] = max(largest.get(node, 0.0), float(exact.abs().max()))
    for name, (value, exact) in kept.items():
        node, kind = name.rsplit(".", 1)
        assert value.shape == exact.shape, name
        assert largest[node] > 0 and int((exact != 0).sum()) > 0, name   # something to compare
        deviation = float((value - exact).abs().max()) / largest[node]
        assert deviation <= SURROGATE_BOUNDS[kind], (
            f"{variant} {name}: max |float − integer/scale| is {deviation:.3g} of the node's "
            f"largest value {largest[node]:.4g}, over the bound {SURROGATE_BOUNDS[kind]}")

    result = run_reference(net, frames, record=True)
    S = result.readout["S"]
    assert torch.equal(torch.cumsum(v, 0) * readout_unit(net), S.double())
    assert len(set(S.argmax(-1).reshape(-1).tolist())) > 1           # not one constant class
    for name, node in net.nodes.items():                             # every layer active
        if type(node).EVENTS and name != net.input_name:
            assert int((result.trace[name][type(node).EVENTS] != 0).sum()) > 0, name


@pytest.mark.parametrize("variant", ["plif", "adlif+egru"])
def test_gradient_follows_the_float_model_at_8_bits(variant, benchmark, single_threaded):
    """At 8 bits the integer network tracks the float one closely, so the straight-through
    gradient must point where the float model's does (cosine over all parameters), and every
    parameter the float loss reaches gets a finite gradient."""
    model, checkpoint = load_checkpoint(model_path(variant))
    frames, labels, lengths = batch(benchmark, checkpoint, "train", n=6, steps=150)
    for m in model.modules():       # the float model as the fake-quant one sees it
        if type(m).__name__ == "SequenceDropout":
            m.p = 0.0

    def gradient(forward):
        model.zero_grad()
        cem_loss(forward(frames.float()), labels, lengths).backward()
        return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}

    float_grad = gradient(model)
    fq_grad = gradient(FakeQuantNet(model, Widths(), checkpoint["class_names"], checkpoint["encoding"]))
    assert set(fq_grad) == set(float_grad)
    for name, g in fq_grad.items():
        assert torch.isfinite(g).all(), name
    flat = [torch.cat([d[n].reshape(-1).double() for n in sorted(float_grad)]) for d in (float_grad, fq_grad)]
    assert float(torch.nn.functional.cosine_similarity(*flat, dim=0)) > 0.85


@pytest.fixture(scope="module")
def finetuned(benchmark, tmp_path_factory):
    """The tiny PLIF model fine-tuned for one short epoch at 4-bit weights and 8-bit decays."""
    out = tmp_path_factory.mktemp("ft") / "run"
    argv = ["finetune", str(model_path("plif")), "--data", str(benchmark), "--out", str(out),
            "--weight-bits", "4", "--decay-bits", "8", "--epochs", "1", "--crop-ms", "100",
            "--batch-size", "6", "--quiet"]
    assert main(argv) == 0
    return out


def assert_same_network(ran, exported) -> None:
    """``exported`` is ``ran`` node for node: the same node names in the same order and
    types, every field of every node's dataclass equal (integer arrays in shape and every
    value, scalars and tuples), and the same edges, recurrent edges, time step, classes,
    encoding and scales. A difference is named by node, field and first differing value."""
    assert list(exported.nodes) == list(ran.nodes)
    compared = 0
    for name, node in ran.nodes.items():
        other = exported.nodes[name]
        assert type(other) is type(node), f"{name}: {type(node).__name__} ran, {type(other).__name__} exported"
        for f in dataclasses.fields(node):
            a, b = np.asarray(getattr(node, f.name)), np.asarray(getattr(other, f.name))
            assert a.shape == b.shape, f"{name}.{f.name}: shape {a.shape} ran, {b.shape} exported"
            differ = np.flatnonzero(a != b)
            assert differ.size == 0, (f"{name}.{f.name}: {differ.size} of {a.size} values differ, "
                                      f"first at {np.unravel_index(differ[0], a.shape)}: "
                                      f"{a.flat[differ[0]]} ran, {b.flat[differ[0]]} exported")
            compared += a.size
    assert exported.edges == ran.edges and exported.recurrent_edges == ran.recurrent_edges
    assert exported.dt_us == ran.dt_us and exported.class_names == ran.class_names
    assert exported.encoding == ran.encoding and exported.scales == ran.scales
    assert compared > 10_000, compared                                  # every weight included


def test_finetuned_model_exports_to_the_integers_it_saw(finetuned, benchmark, tmp_path, single_threaded):
    """export-lava of the fine-tuned model.pt (no width flag: it takes the recorded widths)
    writes, node for node and field by field, the integer network that the fine-tuning's
    forward pass (FakeQuantNet at those widths, in training mode as the loop runs it) runs
    for the saved weights; and that network is a working 4-bit one."""
    from eevact.deploy.artifact import read_artifact

    model, checkpoint = load_checkpoint(finetuned / "model.pt")
    record = checkpoint["metadata"]["finetune"]
    assert record["widths"]["weight_bits"] == 4 and record["widths"]["decay_bits"] == 8
    log = json.loads((finetuned / "train_log.json").read_text())
    assert len(log) == 1 and log[0]["samples"] == 216
    source, _ = load_checkpoint(model_path("plif"))
    moved = [n for n, p in model.state_dict().items() if not torch.equal(p, source.state_dict()[n])]
    assert "common.conv.weight" in moved and "readout.linear.weight" in moved
    assert export_lava_main([str(finetuned / "model.pt"), "--out", str(tmp_path / "net.h5")]) == 0
    net = read_artifact(tmp_path / "net.h5")

    fq = FakeQuantNet(model, Widths.from_dict(record["widths"]), checkpoint["class_names"],
                      checkpoint["encoding"]).train()
    frames, _, _ = batch(benchmark, checkpoint, n=8, steps=400)
    with torch.no_grad():
        fq(frames[:50, :2].float())              # the network does not depend on the batch
    assert_same_network(fq.last_network, net)
    # at 4 bits (|w| ≤ 7) and 8-bit decays (a multiple of 16 in 12 bits) ...
    assert max(int(abs(n.weight).max()) for n in net.nodes.values() if isinstance(n, SYNAPSES)) == 7
    assert all(int(d) % 16 == 0 for d in net.nodes[net.output_name].dv)
    # ... it still tells recordings apart
    S = run_reference(net, frames).readout["S"]
    assert len(set(S[-1].argmax(-1).tolist())) > 1
    assert isinstance(net.nodes[net.output_name], LIReadout)


class Interrupt(Exception):
    """Stands for Ctrl-C between two epochs."""


#: timing fields of a train_log.json entry: the only ones a resumed run may change
TIMING = ("seconds", "samples_per_s")


def assert_identical(a, b, where: str = "") -> None:
    """``a`` and ``b`` equal bit for bit: nested dicts, lists and tuples compared entry by
    entry, tensors with ``torch.equal`` (dtype and shape too), ``TIMING`` keys skipped."""
    if isinstance(a, dict):
        assert isinstance(b, dict) and set(a) == set(b), (where, set(a) ^ set(b))
        for key in a:
            if key not in TIMING:
                assert_identical(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, (list, tuple)):
        assert type(b) is type(a) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b)):
            assert_identical(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert isinstance(b, torch.Tensor) and a.dtype == b.dtype and torch.equal(a, b), where
    else:
        assert type(b) is type(a) and b == a, (where, a, b)


def test_resume_is_bit_identical_to_a_straight_run(small_benchmark, tmp_path, capsys, single_threaded):
    """Two epochs interrupted after the first and resumed with --resume write the model.pt,
    the train_state.pt (weights, Adam state, cosine schedule, RNG state, history, settings)
    and the train_log.json of a run never interrupted, bit for bit (timings aside). --resume
    with nothing to resume says so in one line and fine-tunes MODEL from its start; resuming
    with other epochs or widths is refused, naming the difference, and writes nothing."""
    source = model_path("plif")
    common = [str(source), "--data", str(small_benchmark), "--weight-bits", "4", "--decay-bits", "8",
              "--crop-ms", "100", "--batch-size", "12", "--epochs", "2"]
    straight, cut = tmp_path / "straight", tmp_path / "cut"
    # the straight run: --resume into a new folder starts from MODEL, as a plain run does
    # (the comparison below holds only if it did: the cut run's first epoch is a plain run's)
    assert main(["finetune", *common, "--out", str(straight), "--resume"]) == 0
    said = [line for line in capsys.readouterr().err.splitlines() if "resum" in line]
    assert said == [f"nothing to resume in {straight} (no train_state.pt): fine-tuning {source} from its start"]

    def stop_after_first_epoch(msg):
        if msg.startswith("epoch 1/2"):
            raise Interrupt(msg)

    with pytest.raises(Interrupt):
        finetune(source, small_benchmark, cut, Widths.of(weight_bits=4, decay_bits=8), epochs=2,
                 crop_ms=100, batch_size=12, log=stop_after_first_epoch, progress=False)
    assert not (cut / "model.pt").exists()
    after_one = torch.load(cut / "train_state.pt", weights_only=True)
    assert after_one["epoch"] == 1
    assert main(["finetune", *common, "--out", str(cut), "--resume"]) == 0
    assert f"resuming {cut / 'train_state.pt'} after epoch 1/2" in capsys.readouterr().err

    def load(run, name):
        return torch.load(run / name, weights_only=True)

    assert_identical(load(straight, "model.pt"), load(cut, "model.pt"), "model.pt")
    assert_identical(load(straight, "train_state.pt"), load(cut, "train_state.pt"), "train_state.pt")
    logs = [json.loads((run / "train_log.json").read_text()) for run in (straight, cut)]
    assert_identical(*logs, "train_log.json")
    assert [e["epoch"] for e in logs[1]] == [1, 2] and all(e["samples"] == 24 for e in logs[1])
    # the second epoch trained: the weights moved after the state the resume started from
    final = load(cut, "model.pt")["state_dict"]
    assert not torch.equal(final["common.conv.weight"], after_one["model"]["common.conv.weight"])
    assert load(cut, "train_state.pt")["optimizer"]["state"]          # Adam's moments compared

    # a finished run cannot be extended by resuming with more epochs (the cosine schedule
    # spans the epochs asked for), nor resumed at other widths; nothing is written
    before = (cut / "model.pt").read_bytes()
    longer = [a if a != "2" else "3" for a in common]
    assert main(["finetune", *longer, "--out", str(cut), "--resume", "--quiet"]) == 2
    assert "epochs was 2, now 3" in capsys.readouterr().err
    other = [a if a != "8" else "6" for a in common]
    assert main(["finetune", *other, "--out", str(cut), "--resume", "--quiet"]) == 2
    assert "cannot resume" in capsys.readouterr().err
    assert (cut / "model.pt").read_bytes() == before


def test_bad_input_exits_2(benchmark, tmp_path, capsys):
    model = str(model_path("plif"))
    for argv, message in [
        ([model, "--weight-bits", "9"], "weight bits"),
        ([model, "--decay-bits", "1"], "decay bits"),
        ([model, "--layer-bits", "fusio=4"], "no layer named fusio"),
        ([str(tmp_path / "missing.pt")], "missing.pt"),
        ([model, "--epochs", "0"], "epochs"),
    ]:
        code = main(["finetune", *argv[:1], "--data", str(benchmark), "--out", str(tmp_path / "o"),
                     *argv[1:], "--quiet"])
        err = capsys.readouterr().err.strip()
        assert code == 2 and err.startswith("eevact: error:") and message in err, (argv, err)
        assert not (tmp_path / "o" / "model.pt").exists()


def test_torchrun_two_processes(benchmark, tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
           "--master_addr", "127.0.0.1", "--master_port", str(port), "-m", "eevact", "finetune",
           str(model_path("plif")), "--data", str(benchmark), "--out", str(out), "--weight-bits", "6",
           "--epochs", "1", "--crop-ms", "60", "--batch-size", "6", "--threads", "1", "--quiet"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert done.returncode == 0, done.stderr[-3000:]
    _, checkpoint = load_checkpoint(out / "model.pt")
    assert checkpoint["metadata"]["world_size"] == 2
    assert checkpoint["metadata"]["finetune"]["widths"]["weight_bits"] == 6
    log = json.loads((out / "train_log.json").read_text())
    assert log[0]["samples"] == 216 and log[0]["samples_per_rank"] == [108, 108]


def test_report_shows_before_and_after(finetuned, benchmark, tmp_path):
    out = tmp_path / "rep"
    assert main(["report", str(model_path("plif")), "--data", str(benchmark), "--out", str(out),
                 "--finetuned", str(finetuned / "model.pt"), "--weight-bits", "8",
                 "--percentiles", "100", "--decay-bits", "none", "--threshold-bits", "none",
                 "--state-bits", "none", "--layer-bits", "none", "--observe", "none", "--batch-size", "24",
                 "--noise-seeds", "0"]) == 0  # the floor is tested in test_report.py
    report = json.loads((out / "report.json").read_text())
    rows = {r["label"]: r for r in report["rows"]}
    assert list(rows) == ["float", "8 bits, P100", "4 bits, P100, decays 8",
                          "fine-tuned run: 4 bits, P100, decays 8", "fine-tuned run: float"]
    assert rows["4 bits, P100, decays 8"]["sweeps"] == ["before"]
    # the "after" row is what `eevact evaluate --backend fixed` says of the fine-tuned model,
    # which quantizes it at its own widths
    assert main(["evaluate", str(finetuned / "model.pt"), "--data", str(benchmark), "--out",
                 str(tmp_path / "ev"), "--backend", "fixed", "--batch-size", "24"]) == 0
    evaluation = json.loads((tmp_path / "ev" / "eval.json").read_text())
    assert rows["fine-tuned run: 4 bits, P100, decays 8"]["table"] == evaluation["table"]
    md = (out / "report.md").read_text()
    assert "## Before and after fine-tuning" in md and "| fine-tuned run: float |" in md
    assert (out / "finetuning.png").stat().st_size > 0
    assert main(["report", str(model_path("plif")), "--data", str(benchmark), "--out",
                 str(tmp_path / "bad"), "--finetuned", str(model_path("plif"))]) == 2
