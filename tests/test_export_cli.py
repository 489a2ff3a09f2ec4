"""``export-lava`` / ``eevact export-lava``: exit codes, the artifact it writes, bad input."""
import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.cli import export_lava_main, main
from eevact.deploy.artifact import read_artifact, read_report
from eevact.deploy.cli import build_export_parser
from eevact.train.network import PRESETS, TwoStreamNet, save_checkpoint

ENCODING = {"sensor_size": [8, 8], "crop_size": [8, 8], "downsample": 1, "bin_us": 2000,
            "max_count": 15}
CLASSES = [f"action{i}" for i in range(10)]


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory):
    torch.manual_seed(21)
    model = TwoStreamNet(PRESETS["tiny"].replace(input_size=[8, 8])).eval()
    path = tmp_path_factory.mktemp("ckpt") / "model.pt"
    return save_checkpoint(path, model, model.config, CLASSES, ENCODING, {"note": "cli test"})


def test_eevact_export_lava_writes_a_valid_artifact(checkpoint, tmp_path, capsys):
    out, report_json = tmp_path / "net.h5", tmp_path / "report.json"
    code = main(["export-lava", str(checkpoint), "--out", str(out), "--report-json", str(report_json)])
    assert code == 0
    net = read_artifact(out)
    assert net.class_names == CLASSES and net.dt_us == 2000 and len(net.nodes) == 26
    assert net.metadata["source_sha256"] == hashlib.sha256(checkpoint.read_bytes()).hexdigest()
    assert net.metadata["command"].startswith("export-lava ") and str(out) in net.metadata["command"]
    assert net.metadata["tool_version"] and net.metadata["created_at"]
    report = json.loads(report_json.read_text())
    assert report == read_report(out)
    assert set(report["layers"]) >= {"common", "fusion", "readout"}
    printed = capsys.readouterr().out
    assert "26 nodes" in printed and str(out) in printed and "biases saturated: 0" in printed
    # the summary's weight count is the IR's
    n_weights = sum(n.weight.size for n in net.nodes.values() if hasattr(n, "weight"))
    assert f"{n_weights:,} integer weights" in printed


def test_console_script_entry_and_trigger_levels(checkpoint, tmp_path):
    out = tmp_path / "trig.h5"
    assert export_lava_main([str(checkpoint), "--out", str(out), "--early-threshold", "0.5",
                             "--mean-threshold", "0.125"]) == 0
    net = read_artifact(out)
    scale = net.scales["readout.li"]
    li = net.nodes["readout.li"]
    assert li.vth_early == int(np.rint(scale * 0.5 / 64)) and li.vth_mean == int(np.rint(scale * 0.125))
    assert net.metadata["quantization"]["early_threshold"] == 0.5


def test_export_parser_sets_func():
    args = build_export_parser().parse_args(["m.pt", "--out", "x.h5"])
    assert callable(args.func) and args.early_threshold is None and args.report_json is None


def _fails(argv, tmp_path, capsys, match):
    out = tmp_path / "never.h5"
    code = export_lava_main(argv + ["--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2
    assert err.startswith("export-lava: error: ") and err.count("\n") == 1 and match in err, err
    assert not out.exists() and list(tmp_path.glob(".never.h5*")) == []


def test_bad_inputs_exit_2_without_output(checkpoint, tmp_path, capsys):
    _fails([str(tmp_path / "missing.pt")], tmp_path, capsys, "does not exist")
    text = tmp_path / "notes.pt"
    text.write_text("hello")
    _fails([str(text)], tmp_path, capsys, "cannot be read")
    foreign = tmp_path / "foreign.pt"
    torch.save({"format": "other/1"}, foreign)
    _fails([str(foreign)], tmp_path, capsys, "unknown format")
    _fails([str(checkpoint), "--early-threshold", "1e9"], tmp_path, capsys, "early threshold")


def test_unmappable_layer_exits_2(checkpoint, tmp_path, capsys):
    ckpt = torch.load(checkpoint, weights_only=True)
    ckpt["state_dict"]["ventral.2.plif.theta"] = torch.tensor(-1.0)  # Lava's vth is unsigned
    bad = tmp_path / "negative-threshold.pt"
    torch.save(ckpt, bad)
    _fails([str(bad)], tmp_path, capsys, "ventral.2")


def test_installed_script_reports_bad_file_without_traceback(tmp_path):
    script = Path(sys.executable).parent / "export-lava"
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"\x00garbage")
    run = subprocess.run([str(script), str(bad), "--out", str(tmp_path / "o.h5")],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 2
    assert "Traceback" not in run.stderr and run.stderr.count("\n") == 1 and str(bad) in run.stderr
    assert not (tmp_path / "o.h5").exists()
