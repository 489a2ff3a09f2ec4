"""The probe of issue 21: a unit eevact does not have, added from its own folder only.

``tests/toy_unit/`` declares ``sublif`` (a leaky integrate-and-fire neuron with subtractive
reset: the float unit, its integer twin, its reference rule, its Lava Process, its quantizer,
its fake-quant forward and its NIR refusal) and registers each in the table the generic code
reads; no file outside that folder knows it. The commands then take it the whole way: the
trainer trains it, ``export-lava`` quantizes it, ``verify`` runs it on Lava's CPU simulator
against the reference (every value bit-exact, every node firing), ``finetune`` trains it
through its integer network, and ``export-nir`` refuses it by name.

The integer rule is also checked here by hand, so that the bit-exact verdict is not the
twin rules agreeing on a shared mistake: two steps worked out from the equations.
"""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))  # the toy unit's folder is a package beside this file
import toy_unit  # noqa: E402
from toy_unit import node as toy_node  # noqa: E402
from toy_unit.lava.process import sublif_step as lava_step  # noqa: E402
from toy_unit.rule import sublif_step as reference_step  # noqa: E402

from eevact.cli import export_lava_main, main  # noqa: E402


def test_the_integer_rule_by_hand():
    """keep = 4096 − 1024 = 3072, vth << 6 = 640, bias 10:
    t0: v̂ = 0 + (12 << 6) + 10 = 778 > 640 → spike, v = 778 − 640 = 138 (kept: subtractive)
    t1: v̂ = (138·3072 >> 12) + (−3 << 6) + 10 = 103 − 192 + 10 = −79 → no spike, v = −79
    t2: v̂ = −(79·3072 >> 12) + 0 + 10 = −59 + 10 = −49"""
    a = [12, -3, 0]
    expected = [(1, 138), (0, -79), (0, -49)]
    v_ref, v_lava = torch.zeros(1, dtype=torch.int64), np.zeros(1, dtype=np.int64)
    for a_t, (s_want, v_want) in zip(a, expected):
        s, v_ref = reference_step(torch.tensor([a_t]), v_ref, 3072, torch.tensor([10]), 640)
        s_l, v_lava = lava_step(np.array([a_t], np.int32), v_lava, 1024, 10, np.array([10]))
        assert (int(s), int(v_ref)) == (s_want, v_want) == (int(s_l[0]), int(v_lava[0]))


@pytest.fixture(scope="module", autouse=True)
def sublif_registered():
    with toy_unit.registered():
        yield


def test_the_toy_declares_everything_a_unit_needs():
    from test_node_types import float_missing, missing

    from eevact.train.units import FLOAT_UNITS

    assert missing(toy_node.SubLIF) == []
    assert float_missing(FLOAT_UNITS["sublif"]) == []


@pytest.fixture(scope="module")
def trained(tmp_path_factory, single_threaded):
    """The tiny net with ``neuron = "sublif"``: trained one epoch by the trainer itself
    (``run/model.pt``), and that model made to fire in every layer by conftest's
    ``_activate`` (``active/model.pt``: one epoch leaves most layers silent, and a silent
    layer proves nothing on Lava)."""
    from conftest import _activate
    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.synth import generate
    from eevact.train.network import load_checkpoint, save_checkpoint
    from eevact.train.training import train_model

    root = tmp_path_factory.mktemp("sublif")
    data = generate(root / "data", seed=0, n_subjects=3, test_subjects=1, repeats=1,
                    duration_us=(400_000, 500_000))
    model_path = train_model(data, preset="tiny", out_dir=root / "run", seed=0, epochs=1,
                             crop_ms=300, network={"neuron": "sublif"}, progress=False,
                             log=lambda s: None)
    model, ckpt = load_checkpoint(model_path)
    encoding = Encoding.from_dict(ckpt["encoding"])
    frames, _, _ = collate_padded(list(EventDataset(data, "test", encoding)))
    _activate(model.eval(), frames)
    active = save_checkpoint(root / "active" / "model.pt", model, model.config,
                             ckpt["class_names"], ckpt["encoding"], ckpt["metadata"])
    return root, data, model_path, active


def test_a_new_unit_from_its_own_folder_trains_exports_and_verifies_bit_exact(trained, tmp_path):
    root, data, trained_model, model = trained
    ckpt = torch.load(trained_model, weights_only=True)
    assert ckpt["config"]["neuron"] == "sublif"
    assert any(k.endswith("common.sublif.raw_alpha") for k in ckpt["state_dict"])
    assert json.loads((trained_model.parent / "train_log.json").read_text())  # it trained

    assert export_lava_main([str(model), "--out", str(tmp_path / "net.h5")]) == 0
    from eevact.deploy.artifact import read_artifact
    net = read_artifact(tmp_path / "net.h5")
    units = [n for n, node in net.nodes.items() if isinstance(node, toy_node.SubLIF)]
    assert "common.sublif" in units and "fusion.sublif" in units and len(units) >= 4

    code = main(["verify", str(tmp_path / "net.h5"), "--data", str(data), "--samples", "1",
                 "--steps", "100", "--json", str(tmp_path / "verify.json")])
    report = json.loads((tmp_path / "verify.json").read_text())
    assert report["bit_exact"] and report["mismatches"] == 0, report["first_divergence"]
    assert report["silent_nodes"] == [], report["silent_nodes"]
    for name in units:
        assert report["activity"][name]["events"] > 0, name
    assert report["passed"] and code == 0


def test_the_new_unit_fine_tunes_through_its_integers_and_nir_refuses_it(trained, tmp_path, capsys):
    root, data, _, model = trained
    out = tmp_path / "ft"
    assert main(["finetune", str(model), "--data", str(data), "--out", str(out), "--epochs", "1",
                 "--crop-ms", "100", "--batch-size", "12", "--weight-bits", "6", "--quiet"]) == 0
    before = torch.load(model, weights_only=True)["state_dict"]
    after = torch.load(out / "model.pt", weights_only=True)["state_dict"]
    moved = [k for k in before if k.endswith("raw_alpha") and not torch.equal(before[k], after[k])]
    assert any(".sublif." in k for k in moved), moved   # its decay got a gradient
    assert export_lava_main([str(out / "model.pt"), "--out", str(tmp_path / "ft.h5")]) == 0

    capsys.readouterr()
    assert main(["export-nir", str(model), "--out", str(tmp_path / "net.nir")]) == 2
    err = capsys.readouterr().err.strip()
    assert "sublif's subtractive reset has no NIR primitive" in err and "common" in err
    assert len(err.splitlines()) == 1 and not (tmp_path / "net.nir").exists()
