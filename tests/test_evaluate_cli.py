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
    # not a comparison of two zeros: the predictions differ between recordings, some are right
    assert len(set(mean.argmax(dim=1).tolist())) > 1 and 0 < top1 < 1
    # Top-5: fewer than 5 other classes score ≥ the label's (ties count against it)
    rivals = (mean >= mean.gather(1, labels.view(-1, 1))).sum(dim=1) - 1
    top5 = float((rivals < 5).double().mean())
    assert report["table"]["0.3"]["5"] == pytest.approx(top5) and 0 < top5 < 1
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
    # what is compared is not constant: Top-1 changes over time and is above 0 somewhere
    for k in ("1", "5"):
        assert len(set(a["topk"][k])) > 1 and max(a["topk"][k]) > 0, k
    assert a["synops"]["acs"] > 0
    assert a["info"]["pipeline_latency_steps"] == 7  # 1 common + 4 stream + fusion + readout synapses


def test_fixed_evaluation_reports_agreement_with_the_float_model(setup):
    """Agreement = the fraction of (recording, step) pairs where the integer readout's argmax
    at step τ + 7 (its latency) equals the float model's at τ; recomputed here from the two
    networks run directly. From an .h5 it needs --float-model."""
    from eevact.deploy.artifact import read_artifact
    from eevact.sim.reference import run_reference

    root, data, model, encoding = setup
    assert main(["evaluate", str(root / "run" / "model.pt"), "--data", str(data),
                 "--out", str(root / "agree-pt"), "--backend", "fixed"]) == 0
    assert main(["evaluate", str(root / "net.h5"), "--data", str(data), "--out", str(root / "agree-h5"),
                 "--backend", "fixed", "--float-model", str(root / "run" / "model.pt")]) == 0
    assert main(["evaluate", str(root / "net.h5"), "--data", str(data), "--out", str(root / "no-float"),
                 "--backend", "fixed"]) == 0
    a = json.loads((root / "agree-pt" / "eval.json").read_text())["agreement"]
    b = json.loads((root / "agree-h5" / "eval.json").read_text())["agreement"]
    assert json.loads((root / "no-float" / "eval.json").read_text())["agreement"] is None
    assert a == b
    items = list(EventDataset(data, "test", encoding))
    agree = pairs = 0
    net = read_artifact(root / "net.h5")
    for frames, _ in items:
        with torch.no_grad():
            v = model(frames[:, None].float())[:, 0]
        pred_float = (v.cumsum(dim=0)).argmax(dim=1)               # running mean: same argmax as sum
        pred_int = run_reference(net, frames[:, None]).readout["S"][:, 0].argmax(dim=1)
        n = frames.shape[0] - 7
        agree += int((pred_float[:n] == pred_int[7:7 + n]).sum())
        pairs += n
    assert a["pairs"] == pairs and a["latency_steps"] == 7
    assert a["agreement"] == pytest.approx(agree / pairs)
    assert 0 < a["agreement"] < 1  # neither never nor trivially always (an untrained, near-tied net)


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
    assert len(set(v[step].argmax(dim=1).tolist())) > 1          # not one class for all
    rivals = (v[step] >= v[step].gather(1, labels.view(-1, 1))).sum(dim=1) - 1
    top5 = float((rivals < 5).double().mean())
    assert report["table"]["0.3"]["5"] == pytest.approx(top5) and 0 < top5 < 1
    assert main(["evaluate", str(root / "net.h5"), "--data", str(data), "--out", str(root / "fixed-last"),
                 "--backend", "fixed", "--readout", "last"]) == 0
    fixed = json.loads((root / "fixed-last" / "eval.json").read_text())
    from eevact.deploy.artifact import read_artifact
    membrane = run_reference(read_artifact(root / "net.h5"), frames).readout["v"]
    # the label must beat every other class strictly (ties count against it)
    own = membrane[step].gather(1, labels.view(-1, 1))
    wins = ((membrane[step] >= own).sum(dim=1) == 1).double().mean()
    assert fixed["readout"] == "last" and fixed["table"]["0.3"]["1"] == pytest.approx(float(wins))
    assert len(set(membrane[step].argmax(dim=1).tolist())) > 1
    top5 = float(((membrane[step] >= own).sum(dim=1) - 1 < 5).double().mean())
    assert fixed["table"]["0.3"]["5"] == pytest.approx(top5) and 0 < top5 < 1


def test_simulate_predictions_are_the_argmax_of_the_readout_sums(setup):
    """`eevact simulate --backend reference` against an argmax worked out here with numpy from
    the integer reference's readout: each recording run alone over its own length, the class
    with the largest running sum S (= mean membrane × t) at every step, the first (lowest
    index) on ties."""
    import numpy as np
    from eevact.deploy.artifact import read_artifact
    from eevact.sim.reference import run_reference
    root, data, _, encoding = setup
    out = root / "simulate.json"
    assert main(["simulate", str(root / "net.h5"), "--data", str(data), "--backend", "reference",
                 "--out", str(out)]) == 0
    report = json.loads(out.read_text())
    net = read_artifact(root / "net.h5")
    dataset = EventDataset(data, "test", encoding)
    assert len(report["recordings"]) == len(dataset) == 12
    finals, correct = [], []
    for rec, (frames, label) in zip(report["recordings"], dataset):
        S = run_reference(net, torch.as_tensor(np.asarray(frames))[:, None]).readout["S"][:, 0].numpy()
        best = S.max(axis=1, keepdims=True)
        predicted = [int(np.flatnonzero(row == top)[0]) for row, top in zip(S, best[:, 0])]
        assert rec["label"] == int(label) and rec["steps"] == len(frames) == len(S)
        assert rec["predicted"] == predicted
        assert rec["final"] == predicted[-1] and rec["correct"] == (predicted[-1] == int(label))
        finals.append(predicted[-1])
        correct.append(predicted[-1] == int(label))
    assert report["final_accuracy"] == pytest.approx(sum(correct) / len(correct))
    # something to check: the recordings are told apart, and a tie at the start is broken
    # toward class 0 (S = 0 for every class before the readout receives anything)
    assert len(set(finals)) > 1 and 0 < report["final_accuracy"] < 1
    assert all(r["predicted"][0] == 0 for r in report["recordings"])
