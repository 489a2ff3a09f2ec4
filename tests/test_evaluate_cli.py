"""`eevact evaluate` end to end on a small dataset: float and fixed backends, from model.pt
and from the exported artifact, and its bad-input exits."""
import json

import pytest
import torch

from eevact.cli import export_lava_main, main
from eevact.eventdata.dataset import EventDataset, collate_padded


@pytest.fixture(scope="module")
def setup(active_tiny_model):
    root, data, model_path, model, encoding = active_tiny_model
    assert export_lava_main([str(model_path), "--out", str(root / "net.h5")]) == 0
    return root, data, model, encoding


def test_float_evaluation_matches_the_model_run_directly(setup):
    root, data, model, encoding = setup
    assert main(["evaluate", str(root / "run" / "model.pt"), "--data", str(data),
                 "--out", str(root / "float")]) == 0
    report = json.loads((root / "float" / "eval.json").read_text())
    assert (root / "float" / "accuracy_over_time.png").stat().st_size > 0
    frames, labels, lengths = collate_padded(list(EventDataset(data, "test", encoding)))
    with torch.no_grad():
        v = model(frames.float())
    # Top-1 of the running mean membrane at 0.3 s (step 149), computed here by hand
    step = 149
    mean = v[:step + 1].mean(dim=0)
    top1 = float((mean.argmax(dim=1) == labels).double().mean())
    assert report["table"]["0.3"]["1"] == pytest.approx(top1)
    assert report["topk"]["1"][step] == pytest.approx(top1)
    assert len(report["observation_times_s"]) == len(report["topk"]["5"]) == int(lengths.max())
    assert report["params"] == sum(p.numel() for p in model.parameters())
    assert report["synops"]["acs"] > 0 and report["synops"]["macs"] > 0


def test_fixed_evaluation_is_the_same_from_model_and_from_artifact(setup):
    root, data, _, _ = setup
    for name, source in (("fixed-pt", root / "run" / "model.pt"), ("fixed-h5", root / "net.h5")):
        assert main(["evaluate", str(source), "--data", str(data), "--out", str(root / name),
                     "--backend", "fixed", "--batch-size", "2"]) == 0
    a = json.loads((root / "fixed-pt" / "eval.json").read_text())
    b = json.loads((root / "fixed-h5" / "eval.json").read_text())
    assert a["backend"] == "fixed" and a["topk"] == b["topk"] and a["synops"] == b["synops"]
    assert a["info"]["pipeline_latency_steps"] == 7  # 1 common + 4 stream + fusion + readout synapses


def test_bad_inputs_exit_2_without_output(setup, capsys):
    root, data, _, _ = setup
    cases = [
        ["evaluate", str(root / "missing.pt"), "--data", str(data), "--out", str(root / "x1")],
        ["evaluate", str(root / "net.h5"), "--data", str(data), "--out", str(root / "x2")],
        ["evaluate", str(root / "run" / "model.pt"), "--data", str(root / "nodata"), "--out", str(root / "x3")],
        ["evaluate", str(root / "run" / "model.pt"), "--data", str(data), "--out", str(root / "x4"),
         "--batch-size", "0"],
    ]
    for argv in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("eevact: error: ") and "\n" not in err
        assert not (root / argv[argv.index("--out") + 1]).exists()


def test_last_membrane_readout_on_both_backends(setup):
    from eevact.sim.evaluate_cli import READOUT_CHOICES
    from eevact.sim.reference import run_reference
    from eevact.early.evaluate import READOUTS
    assert READOUT_CHOICES == READOUTS
    root, data, model, encoding = setup
    frames, labels, lengths = collate_padded(list(EventDataset(data, "test", encoding)))
    step = 149                                                  # 0.3 s
    assert main(["evaluate", str(root / "run" / "model.pt"), "--data", str(data),
                 "--out", str(root / "float-last"), "--readout", "last"]) == 0
    report = json.loads((root / "float-last" / "eval.json").read_text())
    with torch.no_grad():
        v = model(frames.float())
    top1 = float((v[step].argmax(dim=1) == labels).double().mean())   # v[t] itself, not its mean
    assert report["readout"] == "last" and report["table"]["0.3"]["1"] == pytest.approx(top1)
    assert main(["evaluate", str(root / "net.h5"), "--data", str(data), "--out", str(root / "fixed-last"),
                 "--backend", "fixed", "--readout", "last"]) == 0
    fixed = json.loads((root / "fixed-last" / "eval.json").read_text())
    from eevact.deploy.artifact import read_artifact
    membrane = run_reference(read_artifact(root / "net.h5"), frames).readout["v"]
    # the label must beat every other class strictly (ties count against it)
    own = membrane[step].gather(1, labels.view(-1, 1))
    wins = ((membrane[step] >= own).sum(dim=1) == 1).double().mean()
    assert fixed["readout"] == "last" and fixed["table"]["0.3"]["1"] == pytest.approx(float(wins))
