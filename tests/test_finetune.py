"""Quantization-aware fine-tuning (``eevact.sim.fakequant``, ``eevact finetune``): the
fake-quantized forward pass is the integer network, value for value, on every variant; its
gradient is the float model's where the two networks agree; a fine-tuned ``model.pt``
exports to exactly the integers the fine-tuning saw; resume, ``torchrun`` and bad input."""
import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from torch.utils.data import DataLoader

from eevact.cli import export_lava_main, main
from eevact.eventdata.dataset import EventDataset, collate_padded
from eevact.eventdata.events import Encoding
from eevact.quantize.ir import LIReadout, SYNAPSES
from eevact.quantize.widths import Widths
from eevact.sim.fakequant import FakeQuantNet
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


def batch(data, checkpoint, split="test", n=4, steps=200):
    dataset = EventDataset(data, split, Encoding.from_dict(checkpoint["encoding"]))
    frames, labels, lengths = next(iter(DataLoader(dataset, batch_size=n, collate_fn=collate_padded)))
    return frames[:steps], labels, lengths.clamp(max=steps)


def readout_unit(net) -> float:
    import math
    return 2.0 ** round(math.log2(net.scales[net.output_name]))


@pytest.mark.parametrize("variant", sorted(VARIANTS))
def test_fake_quant_forward_is_the_integer_network(variant, benchmark, single_threaded):
    """At narrowed widths the running sum of the fake-quant membranes is the integer
    readout's S, exactly, at every step; so are the predictions (which change over time)."""
    model, checkpoint = load_checkpoint(model_path(variant))
    widths = Widths.of(weight_bits=5, decay_bits=8, layer_weight_bits={"readout": 6})
    fq = FakeQuantNet(model, widths, checkpoint["class_names"], checkpoint["encoding"])
    frames, _, _ = batch(benchmark, checkpoint)
    with torch.no_grad():
        v = fq(frames.float())
    net = fq.last_network
    for name, node in net.nodes.items():
        if isinstance(node, SYNAPSES):
            assert int(abs(node.weight).max()) <= (32 if name == "readout.dense" else 16), name
    result = run_reference(net, frames, record=True)
    S = result.readout["S"]
    assert torch.equal(torch.cumsum(v, 0) * readout_unit(net), S.double())
    assert torch.equal(torch.cumsum(v, 0).argmax(-1), S.argmax(-1))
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


def test_finetuned_model_exports_to_the_integers_it_saw(finetuned, benchmark, tmp_path, single_threaded):
    from eevact.deploy.artifact import read_artifact

    model, checkpoint = load_checkpoint(finetuned / "model.pt")
    record = checkpoint["metadata"]["finetune"]
    assert record["widths"]["weight_bits"] == 4 and record["widths"]["decay_bits"] == 8
    log = json.loads((finetuned / "train_log.json").read_text())
    assert len(log) == 1 and log[0]["samples"] == 216
    source, _ = load_checkpoint(model_path("plif"))
    moved = [n for n, p in model.state_dict().items() if not torch.equal(p, source.state_dict()[n])]
    assert "common.conv.weight" in moved and "readout.linear.weight" in moved
    # export-lava with no width flag takes the fine-tuned widths
    assert export_lava_main([str(finetuned / "model.pt"), "--out", str(tmp_path / "net.h5")]) == 0
    net = read_artifact(tmp_path / "net.h5")
    assert max(int(abs(n.weight).max()) for n in net.nodes.values() if isinstance(n, SYNAPSES)) == 7
    assert all(int(d) % 16 == 0 for d in net.nodes[net.output_name].dv)
    fq = FakeQuantNet(model, Widths.from_dict(record["widths"]), checkpoint["class_names"],
                      checkpoint["encoding"])
    frames, _, _ = batch(benchmark, checkpoint, n=8, steps=400)
    with torch.no_grad():
        v = fq(frames.float())
    S = run_reference(net, frames).readout["S"]
    predicted = torch.cumsum(v, 0).argmax(-1)
    assert torch.equal(predicted, S.argmax(-1))                      # every step, every recording
    assert len(set(predicted[-1].tolist())) > 1
    assert isinstance(net.nodes[net.output_name], LIReadout)


def test_resume_continues_and_refuses_other_widths(finetuned, benchmark, tmp_path, capsys):
    out = tmp_path / "run"
    common = [str(model_path("plif")), "--data", str(benchmark), "--out", str(out),
              "--weight-bits", "4", "--decay-bits", "8", "--crop-ms", "100", "--batch-size", "6",
              "--quiet"]
    assert main(["finetune", *common, "--epochs", "1"]) == 0
    # the one-epoch run is the fixture's: same seed, settings, data
    assert torch.equal(torch.load(out / "model.pt", weights_only=True)["state_dict"]["common.conv.weight"],
                       torch.load(finetuned / "model.pt", weights_only=True)["state_dict"]["common.conv.weight"])
    other = [a if a != "8" else "6" for a in common]
    assert main(["finetune", *other, "--epochs", "1", "--resume"]) == 2
    assert "cannot resume" in capsys.readouterr().err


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
                 "--state-bits", "none", "--layer-bits", "none", "--observe", "none", "--batch-size", "24"]) == 0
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
