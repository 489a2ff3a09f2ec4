"""`eevact report` and the quantizer's weight_bits knob: hand-worked b-bit mantissas, the
report's rows against `eevact evaluate` (the narrowed ones against `export-lava` with the
row's flags, agreement recounted from `simulate`), mantissa ranges, Lava bit-exactness at 4
bits, the sweeps and the per-layer sensitivity, `narrowest` on rows built by hand, resuming,
`--fresh` and the kept points of another model or dataset, `--jobs`, the HTML in a real
browser, bad-input exits, and the agreement's noise floor (each row's ε per layer from the
exported integers, the floor recounted by a direct loop, ε = 0, determinism, switched off,
none for an artifact)."""
import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from eevact.cli import export_lava_main, main
from eevact.deploy.artifact import read_artifact, read_report
from eevact.errors import InputError
from eevact.quantize.convert import (WEIGHT_BITS_MIN, check_weight_bits, quantize_checkpoint,
                                     quantize_plif_layer, quantize_readout, quantize_weights,
                                     weight_range, weight_scale)
from eevact.quantize.ir import LIF, SYNAPSES, WEIGHT_BITS
from eevact.analysis.report_render import OUTPUTS
from eevact.eventdata.dataset import read_meta
from eevact.eventdata.events import Encoding
from eevact.train.network import TwoStreamNet, preset_config, save_checkpoint

# w_eff = W·(1 − α) with α = 0.5 below: [[0.4, −0.2, 0.05], [−0.4, 0.125, 0.025]]
HAND_W = np.array([[0.8, -0.4, 0.1], [-0.8, 0.25, 0.05]])


def test_hand_worked_4_bit_mantissas():
    w_eff = HAND_W * 0.5
    # 4 bits: range [−8, 7]; max |w_eff| = 0.4 → s = 64·7/0.4 = 1120; W·s/64 = W·17.5
    assert weight_range(4) == (-8, 7) and weight_range(8) == (-128, 127) and weight_range(2) == (-2, 1)
    assert weight_scale(w_eff, 100.0, 4) == pytest.approx(1120.0, rel=1e-12)
    # the PLIF layer lowers it to an exact threshold: 1120·θ/64 = 17.5 → 17 steps, s = 1088,
    # W·17 = rint([[6.8, −3.4, 0.85], [−6.8, 2.125, 0.425]])
    q = quantize_plif_layer(HAND_W, np.zeros(2), 0.5, 1.0, synapse="s", neuron="n", shape=(2,),
                            max_input=1, weight_percentile=100.0, weight_bits=4)
    np.testing.assert_array_equal(q.weight, [[7, -3, 1], [-7, 2, 0]])
    assert q.lif.vth == 17 and q.report.scale == 1088.0
    assert q.report.weight_mantissa_max == 7 and q.report.weights_clipped == 0
    # the readout (no threshold) keeps s = 1120: rint([[7.0, −3.5, 0.875], [−7.0, 2.1875, 0.4375]])
    # (−3.5 → −4: half to even)
    w_int, _, report = quantize_readout(HAND_W, np.zeros(2), np.array([0.5, 0.5]), synapse="r",
                                        neuron="li", early_threshold=None, mean_threshold=None,
                                        weight_bits=4)
    np.testing.assert_array_equal(w_int, [[7, -4, 1], [-7, 2, 0]])
    assert report.scale == pytest.approx(1120.0, rel=1e-12)
    # a scale twice as large (s = 2240: W·35) clips the two ±0.4: [[14, −7, 1.75], [−14, 4.375, 0.875]]
    w_int, clipped, err_max, err_mean = quantize_weights(w_eff, 2240.0, 4)
    np.testing.assert_array_equal(w_int, [[7, -7, 2], [-8, 4, 1]])
    assert clipped == 2
    # dequantized W_int·64/2240 against w_eff, over 0.4: 0.4 → 0.2 is the worst (0.5)
    deq = np.array([[7, -7, 2], [-8, 4, 1]]) * 64 / 2240
    assert err_max == pytest.approx(0.5)
    assert err_mean == pytest.approx(float(np.mean(np.abs(deq - w_eff) / 0.4)))
    # 8 bits: s = 64·127/0.4 = 20320, W·317.5 → rint([[127, −63.5, 15.875], [−127, 39.6875, 7.9375]])
    w8, clipped8, _, _ = quantize_weights(w_eff, weight_scale(w_eff, 100.0), 8)
    np.testing.assert_array_equal(w8, [[127, -64, 16], [-127, 40, 8]])
    assert clipped8 == 0


@pytest.mark.parametrize("bits", [1, 9, 0, 2.5, True, "4"])
def test_weight_bits_outside_2_to_8_is_input_error(bits):
    with pytest.raises(InputError, match="weight bits") as info:
        check_weight_bits(bits)
    assert "\n" not in str(info.value)


def test_cli_constants_agree_with_the_quantizer():
    from eevact.quantize import widths
    from eevact.quantize import ir
    from eevact.quantize.ir import DECAY_BITS, VTH_BITS
    from eevact.analysis import report, report_cli
    assert report_cli.WEIGHT_BITS_RANGE == (WEIGHT_BITS_MIN, WEIGHT_BITS) == (2, 8)
    assert report_cli.DECAY_BITS_RANGE == (widths.DECAY_BITS_MIN, DECAY_BITS)
    assert report_cli.THRESHOLD_BITS_RANGE == (widths.THRESHOLD_BITS_MIN, VTH_BITS)
    assert report_cli.STATE_BITS_RANGE == (ir.STATE_BITS_MIN, ir.STATE_BITS)
    assert report_cli.OBSERVE_CHOICES == report.OBSERVE_CHOICES


def test_report_help_explains_every_flag_and_imports_no_torch():
    code = ("import sys; from eevact.cli import build_parser; p = build_parser(); "
            "print('torch' in sys.modules, 'numpy' in sys.modules)")
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert run.stdout.split() == ["False", "False"], run.stderr
    run = subprocess.run([sys.executable, "-m", "eevact", "report", "--help"], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0
    for flag in ("MODEL", "--data", "--out", "--format", "--weight-bits", "--percentiles",
                 "--decay-bits", "--threshold-bits", "--state-bits", "--layer-bits", "--observe",
                 "--jobs", "--noise-seeds", "--seed",
                 "--fresh", "--readout", "--batch-size"):
        assert flag in run.stdout, flag


GRID = ["--weight-bits", "8,4", "--percentiles", "100,99", "--decay-bits", "6",
        "--threshold-bits", "6", "--state-bits", "14", "--layer-bits", "2"]
LAYERS = ["common", "ventral.0", "ventral.1", "ventral.2", "ventral.3", "dorsal.0", "dorsal.1",
          "dorsal.2", "dorsal.3", "fusion", "readout"]


@pytest.fixture(scope="module")
def setup(active_tiny_model):
    """A small synthetic dataset, an untrained tiny model on it, and one report."""
    root, data, model_path, _, _ = active_tiny_model
    assert main(["report", str(model_path), "--data", str(data), "--out", str(root / "rep"),
                 *GRID, "--batch-size", "4"]) == 0
    report = json.loads((root / "rep" / "report.json").read_text())
    return root, data, model_path, report


def test_report_writes_every_output(setup):
    root, _, _, report = setup
    for name in OUTPUTS:
        if name != "finetuning.png":            # only with --finetuned (tests/test_finetune.py)
            assert (root / "rep" / name).stat().st_size > 0, name
    labels = [r["label"] for r in report["rows"]]
    assert labels == ["float", "8 bits, P100", "8 bits, P99", "4 bits, P100", "4 bits, P99",
                      "8 bits, P100, decays 6", "8 bits, P100, thresholds 6",
                      "8 bits, P100, states 14",
                      *[f"8 bits, P100, {layer} 2" for layer in LAYERS]]
    assert report["rows"][1]["sweeps"] == ["baseline", "weights", "decays", "thresholds",
                                           "states", "layers"]
    assert report["grid"] == {"weight_bits": [8, 4], "percentiles": [100.0, 99.0],
                              "decay_bits": [6], "threshold_bits": [6], "state_bits": [14],
                              "layer_bits": 2}
    assert report["layers"] == LAYERS
    assert list(root.joinpath("rep").glob(".*.tmp")) == []
    assert not (root / "rep" / ".report-partial").exists()      # removed once complete
    md = (root / "rep" / "report.md").read_text()
    tables = [line for line in md.splitlines() if line.startswith("| ")]
    # three sweeps (header, float, baseline, each other row), the layer table, the observed one
    assert len([t for t in tables if t.startswith("| row | 0.3 s |")]) == 4
    row = next(r for r in report["rows"] if r["label"] == "4 bits, P99")
    cell = " / ".join(f"{100 * row['table']['0.3'][k]:.1f}" for k in ("1", "5"))
    assert f"| 4 bits, P99 | {cell} |" in md
    for layer in LAYERS:
        assert f"| `{layer}` |" in md
    # the narrowed integers are in the rows: the decay row differs from the baseline somewhere
    rows = {r["label"]: r for r in report["rows"]}
    assert rows["8 bits, P100, decays 6"]["widths"]["decay_bits"] == 6
    assert rows["8 bits, P100, readout 2"]["widths"]["layer_weight_bits"] == {"readout": 2}
    # the 0.4–0.5 s recordings reach the 0.3 s table time only: that is the plots' reference
    assert report["reference_time_s"] == 0.3
    for r in report["rows"]:
        assert r["top1_at_reference"] == r["table"]["0.3"]["1"]


def test_rows_equal_what_evaluate_reports(setup):
    root, data, model_path, report = setup
    for backend in ("float", "fixed"):
        assert main(["evaluate", str(model_path), "--data", str(data), "--out", str(root / backend),
                     "--backend", backend, "--batch-size", "4"]) == 0
    float_eval = json.loads((root / "float" / "eval.json").read_text())
    fixed_eval = json.loads((root / "fixed" / "eval.json").read_text())
    rows = {r["label"]: r for r in report["rows"]}
    for row, evaluation in ((rows["float"], float_eval), (rows["8 bits, P100"], fixed_eval)):
        assert row["table"] == evaluation["table"]
        assert row["agreement"] == (evaluation.get("agreement") or {}).get("agreement")
        assert row["final"] == evaluation["final"]
        assert row["topk"] == {k: [round(a, 6) for a in c] for k, c in evaluation["topk"].items()}
        assert row["synops"] == {k: evaluation["synops"][k] for k in ("macs", "acs")}
        assert row["params"] == evaluation["params"]
        # compared values that could not all be zero or constant: the model tells recordings
        # apart, so Top-1/Top-5 change over time and are above 0 somewhere
        for k in ("1", "5"):
            assert len(set(evaluation["topk"][k])) > 1 and max(evaluation["topk"][k]) > 0, k
        assert evaluation["synops"]["acs"] > 0
    assert report["observation_times_s"] == float_eval["observation_times_s"]
    assert report["n_samples"] == fixed_eval["n_samples"] == 12


def test_mantissas_lie_in_range_and_reach_the_top(setup):
    _, _, model_path, report = setup
    for bits in range(2, 9):
        lo, hi = -(2 ** (bits - 1)), 2 ** (bits - 1) - 1
        net, qreport = quantize_checkpoint(model_path, weight_bits=bits)
        assert net.metadata["quantization"]["weight_bits"] == bits
        assert qreport.to_dict()["weight_bits"] == bits
        synapses = {n: node for n, node in net.nodes.items() if isinstance(node, SYNAPSES)}
        assert len(synapses) == 11                                 # 9 conv + fusion + readout
        for layer, r in qreport.layers.items():
            w = synapses[r.synapse].weight
            assert w.min() >= lo and w.max() <= hi, (bits, layer)
            assert r.weight_mantissa_max == int(np.abs(w).max())
            if not r.scale_capped_by_threshold:
                assert r.weight_mantissa_max == hi, (bits, layer)
            assert r.weights_clipped == 0                          # percentile 100 clips nothing
    for row in report["rows"][1:]:
        if row["widths"]["layer_weight_bits"] or row["widths"]["threshold_bits"]:
            continue  # one layer narrower, or scales capped by a narrower threshold
        hi = 2 ** (row["weight_bits"] - 1) - 1
        for layer, r in row["layers"].items():
            assert r["weight_mantissa_max"] <= hi + 1          # −2^(b−1) is a mantissa too
            if row["percentile"] == 100.0 and not r["scale_capped_by_threshold"]:
                assert r["weight_mantissa_max"] == hi, (row["label"], layer)
        assert row["scale_capped_layers"] == [n for n, r in row["layers"].items()
                                              if r["scale_capped_by_threshold"]]
        if row["percentile"] == 100.0:
            assert row["weights_clipped"] == 0
        assert row["weight_rel_error_max"] == max(r["weight_rel_error_max"] for r in row["layers"].values())
    # fewer bits, coarser steps: the mean relative error grows from 8 to 4 bits
    rows = {r["label"]: r for r in report["rows"]}
    # at 8 bits the 1 % largest |weights| lie beyond 127.5 steps of the 99th percentile and clip
    # (at 4 bits they may round back onto 7: 7·w/P99(|w|) < 7.5)
    assert rows["8 bits, P99"]["weights_clipped"] > 0
    assert rows["4 bits, P100"]["weight_rel_error_mean"] > rows["8 bits, P100"]["weight_rel_error_mean"]


def test_4_bit_export_is_bit_exact_on_lava(setup):
    root, data, model_path, _ = setup
    out = root / "net4.h5"
    # trigger levels low enough to fire within the verified steps: the readout shows activity too
    assert export_lava_main([str(model_path), "--out", str(out), "--weight-bits", "4",
                             "--early-threshold", "0.02", "--mean-threshold", "0"]) == 0
    net = read_artifact(out)
    assert net.metadata["quantization"]["weight_bits"] == 4
    assert "--weight-bits 4" in net.metadata["command"] and read_report(out)["weight_bits"] == 4
    assert max(int(np.abs(n.weight).max()) for n in net.nodes.values() if isinstance(n, SYNAPSES)) == 7
    verdict = root / "verify4.json"
    # 30 steps: the deepest layer (ventral.3) first fires at step 11 (7 synapse delays)
    assert main(["verify", str(out), "--data", str(data), "--samples", "2", "--steps", "30",
                 "--fast", "--json", str(verdict)]) == 0
    result = json.loads(verdict.read_text())
    assert result["bit_exact"] and result["mismatches"] == 0 and result["values_compared"] > 0
    assert result["passed"] and result["fast"]["bit_exact"] and result["fast"]["values_compared"] == 2 * 30 * 4 * 12
    # every layer was active in the compared run: each LIF spiked, each synapse sent, the
    # readout triggered both outputs
    lifs = [n for n, node in net.nodes.items() if isinstance(node, LIF)]
    assert len(lifs) == 10 and result["silent_nodes"] == []
    assert sorted(n for n, a in result["activity"].items() if a["spiking"]) == sorted(lifs)
    for name, node in net.nodes.items():
        if isinstance(node, (LIF, *SYNAPSES)):
            assert result["activity"][name]["events"] > 0, name
    assert min(result["activity"][net.output_name]["triggers"].values()) > 0


def test_bad_inputs_exit_2_without_output(setup, tmp_path, capsys):
    root, data, model_path, _ = setup
    text = tmp_path / "notes.pt"
    text.write_text("not a checkpoint")
    artifact = tmp_path / "net.h5"
    artifact.write_bytes(b"an exported network is not a float model")
    # a model trained on other classes than the dataset's
    meta = read_meta(data)
    encoding = Encoding.from_dict(meta["encoding"])
    config = preset_config("tiny").replace(n_classes=len(meta["class_names"]),
                                           input_size=encoding.frame_shape[1:])
    others = [f"other-{c}" for c in meta["class_names"]]
    foreign = save_checkpoint(tmp_path / "foreign.pt", TwoStreamNet(config), config, others,
                              encoding.to_dict(), {})
    model, out = str(model_path), str(tmp_path / "out")
    cases = [
        ([str(tmp_path / "missing.pt")], "missing.pt"),
        ([str(text)], "notes.pt"),
        ([str(artifact)], "net.h5"),
        ([str(foreign)], "other-"),
        ([model, "--format", "csv"], "format"),
        ([model, "--weight-bits", "8,9"], "--weight-bits"),
        ([model, "--weight-bits", "1"], "--weight-bits"),
        ([model, "--weight-bits", "four"], "--weight-bits"),
        ([model, "--weight-bits", "8,,4"], "--weight-bits"),
        ([model, "--percentiles", "0"], "--percentiles"),
        ([model, "--percentiles", "100,100.5"], "--percentiles"),
        ([model, "--percentiles", "nan"], "--percentiles"),
        ([model, "--readout", "max"], "readout"),
        ([model, "--decay-bits", "13"], "--decay-bits"),
        ([model, "--decay-bits", "12,12"], "--decay-bits"),
        ([model, "--threshold-bits", "1"], "--threshold-bits"),
        ([model, "--threshold-bits", "18"], "--threshold-bits"),
        ([model, "--state-bits", "11"], "--state-bits"),
        ([model, "--state-bits", "25"], "--state-bits"),
        ([model, "--layer-bits", "4,5"], "--layer-bits"),
        ([model, "--layer-bits", "9"], "--layer-bits"),
        ([model, "--jobs", "0"], "--jobs"),
        ([model, "--observe", "some"], "--observe"),
        ([model, "--batch-size", "0"], "--batch-size"),
        ([model, "--noise-seeds", "-1"], "--noise-seeds"),
        ([model, "--noise-seeds", "two"], "--noise-seeds"),
        ([model, "--seed", "-3"], "--seed"),
        ([model, "--data", str(tmp_path / "nowhere")], "nowhere"),
    ]
    for argv, message in cases:
        full = ["report", *argv[:1], "--data", str(data), "--out", out, *argv[1:]]
        assert main(full) == 2, argv
        err = capsys.readouterr().err.strip()
        assert err.startswith("eevact: error: ") and "\n" not in err and message in err, (argv, err)
        assert not (tmp_path / "out").exists(), argv
    # export-lava refuses bits outside 2..8 the same way
    assert export_lava_main([model, "--out", str(tmp_path / "never.h5"), "--weight-bits", "9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("export-lava: error: ") and err.count("\n") == 1 and "weight bits" in err
    assert not (tmp_path / "never.h5").exists()


def test_observed_counts_agree_with_a_recorded_run(setup):
    """The baseline row's observed spikes and SynOps against an independent count from a fully
    recorded reference run (the trace's non-zero spikes over valid steps, fan-outs from the
    weights), and every layer active."""
    from torch.utils.data import DataLoader

    from eevact.early.synops import conv_fanout
    from eevact.eventdata.dataset import collate_padded
    from eevact.quantize.ir import Conv
    from eevact.sim.evaluate_cli import open_test_split
    from eevact.sim.reference import run_reference

    _, data, model_path, report = setup
    observed = report["rows"][1]["observed"]
    # the baseline and the narrower state are observed; at 14 bits states saturate
    observed_rows = [r for r in report["rows"] if r["observed"] is not None]
    assert [r["label"] for r in observed_rows] == ["8 bits, P100", "8 bits, P100, states 14"]
    narrow = observed_rows[1]["observed"]
    assert sum(v for c in narrow.values() for k, v in c.items() if k.endswith("saturations")) > 0
    net, _ = quantize_checkpoint(model_path)
    frames, _, lengths = next(iter(DataLoader(open_test_split(net, data), batch_size=64,
                                              collate_fn=collate_padded)))
    trace = run_reference(net, frames, record=True).trace
    valid = torch.arange(frames.shape[0])[:, None] < lengths[None, :]

    def masked(x):
        return (x != 0) & valid.reshape(*valid.shape, *([1] * (x.dim() - 2)))

    for name, node in net.nodes.items():
        if isinstance(node, LIF):
            assert observed[name]["events"] == int(masked(trace[name]["s"]).sum()) > 0, name
            assert observed[name]["v_saturations"] == 0 and observed[name]["u_wraps"] == 0
        if isinstance(node, Conv):  # every conv reads the input or a LIF directly
            x = trace[net.predecessors(name)[0]]["s"]
            fan = conv_fanout(torch.as_tensor(node.weight), tuple(node.in_shape), node.stride,
                              node.padding)
            assert observed[name]["synops"] == int(masked(x).mul(fan).sum()) > 0, name
    assert "readout.li" in observed and observed["readout.li"]["v_saturations"] == 0


def _rows(report):
    """What must not depend on resuming or --jobs: every row (the noise floors and ε
    included) and the floor curve."""
    return report["rows"], report["noise_floor"]


def test_interrupted_report_resumes_and_jobs_give_identical_rows(setup, tmp_path, monkeypatch):
    from eevact.analysis import report as report_module

    root, data, model_path, full = setup
    grid = report_module.Grid(weight_bits=(8, 4), percentiles=(100.0, 99.0), decay_bits=(6,),
                              threshold_bits=(6,), state_bits=(14,), layer_bits=2)
    calls = []
    real = report_module._evaluate_point

    def interrupted(*args):
        if len(calls) == 3:
            raise KeyboardInterrupt
        calls.append(args)
        return real(*args)

    monkeypatch.setattr(report_module, "_evaluate_point", interrupted)
    out = tmp_path / "rep"
    with pytest.raises(KeyboardInterrupt):
        report_module.run_report(model_path, data, out, grid=grid, batch_size=4, progress=False)
    assert not (out / "report.json").exists()                  # nothing written but the partial
    assert len(list((out / ".report-partial").glob("*.json"))) == 1 + 1 + 3   # manifest, float, 3
    monkeypatch.setattr(report_module, "_evaluate_point", real)
    counted = []
    monkeypatch.setattr(report_module, "_evaluate_point",
                        lambda *a: counted.append(a) or real(*a))
    resumed = report_module.run_report(model_path, data, out, grid=grid, batch_size=4,
                                       progress=False)
    assert len(counted) == len(full["rows"]) - 1 - 3           # only the points not yet done
    # the floors were not reached before the interruption: recomputed, they equal the setup's
    assert all(r["noise_floor"]["agreements"] for r in full["rows"][1:])
    assert _rows(resumed) == _rows(full)
    monkeypatch.setattr(report_module, "_evaluate_point", real)
    # two processes: the same rows (the resumed and the one-process report are one baseline)
    both = report_module.run_report(model_path, data, tmp_path / "jobs", grid=grid, batch_size=4,
                                    jobs=2, progress=False)
    assert _rows(both) == _rows(full)


def test_html_opens_in_a_real_browser_with_every_plot_and_table(setup, tmp_path):
    """Headless Chromium loads report.html (a copy with a script appended that records each
    image's decoded size): every plot decodes from its inline PNG, every table is there, and
    the page asks for nothing outside itself."""
    import re

    root, _, _, report = setup
    chromium = shutil.which("chromium")
    assert chromium is not None, "make test installs Debian's chromium (Makefile: browser)"
    page = (root / "rep" / "report.html").read_text()
    assert not re.search(r'(src|href)="(?!data:)', page)        # self-contained
    probe = tmp_path / "probe.html"
    probe.write_text(page + '<script>window.addEventListener("load",()=>{for(const i of '
                     'document.images){i.setAttribute("data-natural",i.naturalWidth+"x"+'
                     'i.naturalHeight)};document.body.setAttribute("data-loaded","1")})</script>')
    run = subprocess.run([chromium, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                          "--no-first-run", "--disable-background-networking",
                          "--disable-component-update", "--disable-sync",
                          f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=5000",
                          "--dump-dom", probe.as_uri()], capture_output=True, text=True, timeout=120)
    dom = run.stdout
    assert 'data-loaded="1"' in dom, run.stderr[-2000:]
    images = re.findall(r'<img [^>]*>', dom)
    files = sorted(re.search(r'data-file="([^"]+)"', i).group(1) for i in images)
    plots = [name for name in OUTPUTS[3:] if (root / "rep" / name).exists()]
    assert len(plots) == 5 and files == sorted(plots)               # every plot, once
    for img in images:
        w, h = map(int, re.search(r'data-natural="(\d+)x(\d+)"', img).groups())
        assert w > 300 and h > 200, img[:200]
    # four sweeps, the floor curve, ε per layer, the layer table, the observed table and the
    # observed rows' totals
    assert dom.count("<table") == 9
    assert dom.count("<tr>") == (page.count("<tr>"))
    for layer in LAYERS:
        assert f"<td><code>{layer}</code></td>" in dom


#: The rows of the setup report that narrow one thing, and the export-lava flags that write
#: the same network (the issue's 4-bit weights at P99, 6-bit decays, narrow states: the grid
#: varies one width at a time, so these are three rows; the setup grid's states are 14 bits).
NARROWED_FLAGS = {"4 bits, P99": ["--weight-bits", "4", "--weight-percentile", "99"],
                  "8 bits, P100, decays 6": ["--decay-bits", "6"],
                  "8 bits, P100, states 14": ["--state-bits", "14"]}
#: Synapse layers between the input and the readout: 1 common + 4 stream + fusion + readout.
TINY_LATENCY = 7


def test_narrowed_rows_equal_evaluate_of_the_exported_file(setup, active_tiny_model):
    """Each narrowed row against ``export-lava`` with the row's flags, then ``evaluate
    --backend fixed`` of the written file (Top-1/3/5 over time, the table, the final
    accuracy), and its agreement recounted here: the fraction of (recording, step) pairs
    where the exported network's prediction at step τ + 7 (``simulate``'s per-step argmax of
    S) equals the float model's at τ (the float model run here on each recording alone)."""
    from eevact.eventdata.dataset import EventDataset

    root, data, model_path, report = setup
    _, _, _, model, encoding = active_tiny_model
    rows = {r["label"]: r for r in report["rows"]}
    items = list(EventDataset(data, "test", encoding))
    with torch.no_grad():  # the running mean's argmax is the running sum's
        float_pred = [model(frames[:, None].float())[:, 0].cumsum(dim=0).argmax(dim=1)
                      for frames, _ in items]
    out = root / "narrowed"
    out.mkdir()
    for i, (label, flags) in enumerate(NARROWED_FLAGS.items()):
        row = rows[label]
        artifact = out / f"{i}.h5"
        assert export_lava_main([str(model_path), "--out", str(artifact), *flags]) == 0
        assert main(["evaluate", str(artifact), "--data", str(data), "--backend", "fixed",
                     "--out", str(out / f"eval{i}"), "--batch-size", "4"]) == 0
        evaluation = json.loads((out / f"eval{i}" / "eval.json").read_text())
        assert row["table"] == evaluation["table"], label
        assert row["final"] == evaluation["final"], label
        assert row["topk"] == {k: [round(a, 6) for a in c]
                               for k, c in evaluation["topk"].items()}, label
        # the narrowing changed what the network predicts: not the baseline row again
        assert row["topk"] != rows["8 bits, P100"]["topk"], label
        assert main(["simulate", str(artifact), "--data", str(data), "--backend", "reference",
                     "--out", str(out / f"sim{i}.json")]) == 0
        recordings = json.loads((out / f"sim{i}.json").read_text())["recordings"]
        assert len(recordings) == len(items) == 12
        agree = pairs = 0
        for (frames, target), recording, pred in zip(items, recordings, float_pred):
            assert recording["steps"] == frames.shape[0] and recording["label"] == target
            n = frames.shape[0] - TINY_LATENCY
            fixed = torch.tensor(recording["predicted"][TINY_LATENCY:])
            agree += int((pred[:n] == fixed).sum())
            pairs += n
        assert row["agreement"] == agree / pairs, label
        assert 0 < agree < pairs, (label, agree, pairs)   # it disagrees, and not everywhere


def _hand_row(sweeps, top1, **widths):
    """A report row as far as ``narrowest`` reads it (make_row's keys, the baseline's widths
    except ``widths``)."""
    w = {"weight_bits": 8, "weight_percentile": 100.0, "decay_bits": 12, "threshold_bits": None,
         "layer_weight_bits": {}, "state_bits": 24, **widths}
    return {"label": str(widths), "sweeps": list(sweeps), "widths": w, "top1_at_reference": top1}


def test_narrowest_on_rows_built_by_hand(setup):
    """``narrowest`` (README: the narrowest width whose Top-1 at the reference time, and every
    wider width's, stays within 1 point of the reference): read from the widest width down,
    the first one more than a point away ends it, so a narrower width that passes again after
    a failing one is not chosen; ``None`` when the widest fails; several rows of one width
    count by their best; a drop of exactly 1 point passes."""
    from eevact.analysis.report import narrowest

    n = 200  # Top-1 as k/n of 200 recordings: a recording is 0.5 points
    ref = 100 / n
    float_row = {"label": "float", "sweeps": [], "widths": None, "top1_at_reference": ref}
    base = _hand_row(["baseline", "weights", "decays", "thresholds", "states", "layers"], ref)

    def drop(points):
        return (100 - 2 * points) / n    # Top-1 `points` below the reference (a multiple of 0.5)

    # weights: 8, 6, 4 bits with drops 0, 1.5, 7 points: 6 is out, so 8
    weights = [float_row, base, _hand_row(["weights"], drop(1.5), weight_bits=6),
               _hand_row(["weights"], drop(7), weight_bits=4)]
    assert narrowest(weights, ref, "weights", "weight_bits") == 8
    # another percentile of 6 bits, 0.5 points down: 6's best is within, 4 still is not
    better = [*weights, _hand_row(["weights"], drop(0.5), weight_bits=6, weight_percentile=99.9)]
    assert narrowest(better, ref, "weights", "weight_bits") == 6
    # rows of other sweeps do not count: a 4-bit row of the fine-tuning comparison ("before")
    # and a layer at 2 bits, both at the reference, leave it at 6
    others = [*better, _hand_row(["before"], ref, weight_bits=4),
              _hand_row(["layers"], ref, layer_weight_bits={"fusion": 2})]
    assert narrowest(others, ref, "weights", "weight_bits") == 6
    # non-monotone: 10 bits 3 points down, 8 and 6 back at 0 and 0.5: the search ends at 10
    decays = [float_row, base, _hand_row(["decays"], drop(3), decay_bits=10),
              _hand_row(["decays"], ref, decay_bits=8),
              _hand_row(["decays"], drop(0.5), decay_bits=6)]
    assert narrowest(decays, ref, "decays", "decay_bits") == 12
    # none within: the widest (the baseline) 2 points down, every narrower one at the reference
    behind = [float_row, _hand_row(base["sweeps"], drop(2)),
              _hand_row(["decays"], ref, decay_bits=6)]
    assert narrowest(behind, ref, "decays", "decay_bits") is None
    # ties: two widths at the same Top-1 (and one above the reference) both pass, the narrower
    # wins; the baseline's threshold width None is the 17-bit vth
    thresholds = [float_row, base, _hand_row(["thresholds"], drop(1), threshold_bits=12),
                  _hand_row(["thresholds"], drop(1), threshold_bits=8),
                  _hand_row(["thresholds"], drop(-2), threshold_bits=6),
                  _hand_row(["thresholds"], drop(1.5), threshold_bits=4)]
    assert narrowest(thresholds, ref, "thresholds", "threshold_bits") == 6
    assert narrowest([float_row, base], ref, "thresholds", "threshold_bits") == 17
    # exactly 1 point, in the float values a report holds: 13/100 against 12/100 is
    # 100·(0.13 − 0.12) = 1.0000000000000009 points, one recording of 100, within
    assert 100 * (13 / 100 - 12 / 100) > 1
    states = [_hand_row(base["sweeps"], 13 / 100), _hand_row(["states"], 12 / 100, state_bits=20),
              _hand_row(["states"], 11 / 100, state_bits=16)]
    assert narrowest(states, 13 / 100, "states", "state_bits") == 20

    # the setup report's own narrowest, read off its rows here: the float row is the
    # reference, each sweep's widths from the widest down while within a point
    _, _, _, report = setup
    rows = report["rows"]
    assert rows[0]["label"] == "float"
    for sweep, axis in (("weights", "weight_bits"), ("decays", "decay_bits"),
                        ("thresholds", "threshold_bits"), ("states", "state_bits")):
        by_width = {}
        for r in rows[1:]:
            if sweep in r["sweeps"]:
                width = r["widths"][axis] or 17
                by_width[width] = max(by_width.get(width, 0.0), r["top1_at_reference"])
        expected = None
        for width in sorted(by_width, reverse=True):
            if rows[0]["top1_at_reference"] - by_width[width] > 0.01 + 1e-12:
                break
            expected = width
        assert report["narrowest"][sweep] == expected, sweep


#: One grid point (the baseline) besides the float row: what a resume test needs.
BASELINE_ONLY = ["--weight-bits", "8", "--percentiles", "100", "--decay-bits", "none",
                 "--threshold-bits", "none", "--state-bits", "none", "--layer-bits", "none",
                 "--batch-size", "4"]
#: Top-1 values no row of 12 recordings can have (not a multiple of 1/12): a kept row's
#: number that shows up in report.json was read back, not recomputed.
TAMPERED = {"float": 0.4242, "8 bits, P100": 0.1717}


def test_fresh_and_a_changed_model_or_dataset_recompute_the_kept_points(setup, tmp_path,
                                                                         monkeypatch, capsys):
    """A report interrupted after its last point keeps the float row and the baseline in
    OUT/.report-partial; both kept rows are then tampered with. Resumed as it is, the report
    reads them back (the tampered numbers are in report.json, nothing is said); with
    ``--fresh``, after the model.pt's bytes changed (the same network saved with other
    metadata) or after the dataset changed (a train recording rewritten), every point is
    recomputed (the numbers the setup report computed) and one line on stderr says why."""
    from eevact.analysis import report_render
    from eevact.analysis.report import PARTIAL_DIR

    _, data, model_path, full = setup
    truth = {r["label"]: r["top1_at_reference"] for r in full["rows"][:2]}
    assert set(truth) == set(TAMPERED) and not set(truth.values()) & set(TAMPERED.values())
    model = tmp_path / "model.pt"
    shutil.copyfile(model_path, model)
    dataset = tmp_path / "data"
    shutil.copytree(data, dataset)

    def interrupted(*args):
        raise KeyboardInterrupt

    monkeypatch.setattr(report_render, "write_outputs", interrupted)
    # no noise floor: its kept values resume like points (the resume/--jobs test), here only
    # the two rows are tampered with
    argv = ["report", str(model), "--data", str(dataset), *BASELINE_ONLY, "--noise-seeds", "0"]
    assert main([*argv, "--out", str(tmp_path / "first")]) != 0
    monkeypatch.undo()
    kept = tmp_path / "kept"
    shutil.copytree(tmp_path / "first" / PARTIAL_DIR, kept)
    rows = [p for p in kept.glob("*.json") if p.name != "manifest.json"]
    for path in rows:
        row = json.loads(path.read_text())
        row["top1_at_reference"] = TAMPERED[row["label"]]
        path.write_text(json.dumps(row))
    assert len(rows) == 2

    def resumed(name, *extra):
        out = tmp_path / name
        shutil.copytree(kept, out / PARTIAL_DIR)
        capsys.readouterr()
        assert main([*argv, "--out", str(out), *extra]) == 0
        err = capsys.readouterr().err.replace("\r", "\n").splitlines()
        report = json.loads((out / "report.json").read_text())
        assert not (out / PARTIAL_DIR).exists()
        return ({r["label"]: r["top1_at_reference"] for r in report["rows"]},
                [line for line in err if PARTIAL_DIR in line])

    discarded = ("the 2 finished point(s) kept in {} are discarded and every point is "
                 "recomputed")
    assert resumed("resumed") == (TAMPERED, [])
    assert resumed("fresh", "--fresh") == (
        truth, [f"report: --fresh: {discarded.format(tmp_path / 'fresh' / PARTIAL_DIR)}"])
    # the same network saved again with other metadata: other bytes, other SHA-256
    checkpoint = torch.load(model, weights_only=True)
    checkpoint["metadata"]["note"] = "saved again"
    torch.save(checkpoint, model)
    assert resumed("model-changed") == (
        truth, ["report: the model changed since they were computed: "
                + discarded.format(tmp_path / "model-changed" / PARTIAL_DIR)])
    shutil.copyfile(model_path, model)                     # the kept points' model again
    assert resumed("model-back") == (TAMPERED, [])
    # a train recording (the report reads the test split only) loses its last event
    index = (dataset / "index.csv").read_text().splitlines()
    train = next(line.split(",")[0] for line in index[1:] if line.endswith(",train"))
    events = np.load(dataset / train)
    np.save(dataset / train, events[:-1])
    assert resumed("data-changed") == (
        truth, ["report: the dataset changed since they were computed: "
                + discarded.format(tmp_path / "data-changed" / PARTIAL_DIR)])


def test_data_fingerprint_follows_the_files_but_not_the_reports_partial_folder(tmp_path):
    """A file added, grown or renamed below the dataset changes the fingerprint; the same
    files copied with their times elsewhere, or files written into the report's own partial
    folder inside the dataset (``--out`` there), do not."""
    from eevact.analysis.report import PARTIAL_DIR, data_fingerprint

    data = tmp_path / "data"
    (data / "recordings").mkdir(parents=True)
    (data / "index.csv").write_text("path,label,subject,split\n")
    (data / "recordings" / "a.npy").write_bytes(b"12345")
    partial = data / "rep" / PARTIAL_DIR
    first = data_fingerprint(data, skip=partial)
    assert data_fingerprint(data) == first                    # nothing there to skip yet
    partial.mkdir(parents=True)
    (partial / "manifest.json").write_text("{}")
    assert data_fingerprint(data, skip=partial) == first
    assert data_fingerprint(data) != first
    shutil.rmtree(partial)
    shutil.copytree(data, tmp_path / "copy")                  # copy2 keeps sizes and times
    assert data_fingerprint(tmp_path / "copy") == first
    (data / "recordings" / "a.npy").write_bytes(b"123456")
    grown = data_fingerprint(data)
    assert grown != first
    (data / "recordings" / "a.npy").rename(data / "recordings" / "b.npy")
    assert data_fingerprint(data) not in (first, grown)


# --- the agreement's noise floor -----------------------------------------------------------

#: The tiny network's synapse layers: the quantizer's layer, its synapse and neuron nodes in
#: an exported file, and the float model's weight tensor.
def _tiny_layers(model):
    out = {"common": ("common.conv", "common.lif", model.common)}
    for stream in ("ventral", "dorsal"):
        for i, block in enumerate(getattr(model, stream)):
            out[f"{stream}.{i}"] = (f"{stream}.{i}.conv", f"{stream}.{i}.lif", block)
    out["fusion"] = ("fusion.dense", "fusion.lif", model.fusion)
    out["readout"] = ("readout.dense", "readout.li", model.readout)
    return out


def _float_weight(block) -> np.ndarray:
    """The weights the quantizer rounds, by hand: BN folded into a conv (γ/√(σ² + ε) per
    output channel), then (1 − α) per row, α = sigmoid of the raw decay (per class for the
    readout)."""
    if hasattr(block, "conv"):
        bn = block.bn
        k = (bn.weight.detach().double() / torch.sqrt(bn.running_var.double() + bn.eps)).numpy()
        w = block.conv.weight.detach().double().numpy() * k[:, None, None, None]
        alpha = torch.sigmoid(block.plif.raw_alpha.detach()).double().numpy()
    elif hasattr(block, "li"):
        w = block.linear.weight.detach().double().numpy()
        alpha = torch.sigmoid(block.li.raw_alpha.detach()).double().numpy()[:, None]
    else:
        w = block.linear.weight.detach().double().numpy()
        alpha = torch.sigmoid(block.plif.raw_alpha.detach()).double().numpy()
    return w * (1.0 - alpha)


def test_weight_epsilon_of_a_row_recomputed_from_the_exported_integers(setup, active_tiny_model,
                                                                      tmp_path):
    """ε per layer of the 4-bit P99 row and of the 6-bit-threshold row (capped scales) is
    RMS(W_deq − W) / RMS(W), recomputed here from the float model's weights (BN folded by
    hand) and the integers of ``export-lava`` with the row's flags: W_deq = W_int·64/s with
    the layer's scale s as the file stores it."""
    _, _, model_path, report = setup
    _, _, _, model, _ = active_tiny_model
    rows = {r["label"]: r for r in report["rows"]}
    layers = _tiny_layers(model)
    assert list(layers) == LAYERS
    eps_of = {}
    for label, flags in (("4 bits, P99", ["--weight-bits", "4", "--weight-percentile", "99"]),
                         ("8 bits, P100", []),
                         ("8 bits, P100, thresholds 6", ["--threshold-bits", "6"])):
        artifact = tmp_path / f"{len(eps_of)}.h5"
        assert export_lava_main([str(model_path), "--out", str(artifact), *flags]) == 0
        net = read_artifact(artifact)
        eps = {}
        for layer, (synapse, neuron, block) in layers.items():
            node = net.nodes[synapse]
            assert getattr(node, "weight_exp", 0) == 0
            w = _float_weight(block)
            w_deq = np.asarray(node.weight, np.float64) * 64 / net.scales[neuron]
            eps[layer] = float(np.sqrt(np.sum((w_deq - w) ** 2) / np.sum(w ** 2)))
        assert rows[label]["weight_epsilon"] == pytest.approx(eps, rel=1e-9), label
        eps_of[label] = eps
    # something measured: every layer's rounding is coarser at 4 bits, and the thresholds
    # row's capped scales moved some layer's weights off the baseline's
    base = eps_of["8 bits, P100"]
    assert all(0 < base[k] < eps_of["4 bits, P99"][k] for k in LAYERS)
    assert eps_of["8 bits, P100, thresholds 6"] != pytest.approx(base, rel=1e-6)
    # rows that do not touch the weights carry the baseline's ε; the float row none
    assert rows["8 bits, P100, decays 6"]["weight_epsilon"] == rows["8 bits, P100"]["weight_epsilon"]
    assert rows["float"]["weight_epsilon"] is None and rows["float"]["noise_floor"] is None


@pytest.mark.parametrize("widths", [dict(), dict(weight_bits=4, weight_percentile=99.9)],
                         ids=["8 bits", "4 bits P99.9"])
def test_dequantized_weights_give_the_quantizers_own_weight_errors(widths):
    """For every committed tiny variant (PLIF and adLIF layers, dense, EGU and EGRU fusion,
    the graded readout), the dequantized weights the floor's ε is measured on give back the
    quantizer's own per-layer statistic, mean |W_deq − W| over the largest |W| (per part of
    a gated layer, as eevact/quantize/gated.py counts it): a wrong scale, exponent or decay
    in either would not."""
    from pathlib import Path

    from eevact.quantize.widths import Widths
    from eevact.analysis.noise_floor import quantized_weights
    from eevact.train.network import load_checkpoint

    models = sorted(Path(__file__).parents[1].glob("docs/results/integer-tiny/models/*/model.pt"))
    kinds = set()
    for path in models:
        model, _ = load_checkpoint(path)
        kinds.add((model.config.neuron, model.config.fusion_unit))
        net, qreport = quantize_checkpoint(path, widths=Widths.of(**widths))
        parts = quantized_weights(model, net, qreport)
        assert list(parts) == list(qreport.layers)
        for layer, r in qreport.layers.items():
            errors = np.concatenate([(np.abs(deq - w) / np.abs(w).max()).ravel()
                                     for w, deq in parts[layer]])
            assert errors.size == r.weights_total, (path, layer)
            assert float(errors.mean()) == pytest.approx(r.weight_rel_error_mean, rel=1e-9), (path, layer)
            assert r.weight_rel_error_mean > 0
    assert kinds == {("plif", "dense"), ("adlif", "dense"), ("plif", "egu"), ("adlif", "egu"),
                     ("plif", "egru"), ("adlif", "egru")}


def _seed(seed: int, row: str, k: int, layer: str) -> int:
    """docs (eevact/analysis/noise_floor.py): SHA-256 of "{seed}/{row}/{k}/{layer}", its first 8
    bytes big-endian, the top bit cleared."""
    import hashlib
    digest = hashlib.sha256(f"{seed}/{row}/{k}/{layer}".encode()).digest()
    return int.from_bytes(digest[:8], "big") % (1 << 63)


def _noisy(model, epsilon: dict, row: str, k: int, seed: int = 0):
    """The float model with W·(1 + ε_l·n) on every synapse weight, n ~ N(0, 1) in float64
    from the documented generator, rounded to float32; BN, biases and decays as they are."""
    import copy
    out = copy.deepcopy(model)
    with torch.no_grad():
        for layer, (_, _, block) in _tiny_layers(out).items():
            weight = (block.conv if hasattr(block, "conv") else block.linear).weight
            g = torch.Generator().manual_seed(_seed(seed, row, k, layer))
            n = torch.randn(weight.shape, dtype=torch.float64, generator=g)
            weight.copy_((weight.double() * (1 + epsilon[layer] * n)).float())
    return out


def test_noise_floor_recounted_by_a_direct_loop(setup, active_tiny_model):
    """The floor of the 4-bit P99 row (its own ε per layer, both seeds) and the curve's
    point at ε = 1e-3 (seed 0): the model copied with the documented noise, run on each test
    recording alone, and the (recording, step) pairs where its running-mean argmax equals
    the float model's counted here; the report's fractions are these, exactly."""
    from eevact.eventdata.dataset import EventDataset

    root, data, _, report = setup
    _, _, _, model, encoding = active_tiny_model
    items = list(EventDataset(data, "test", encoding))

    def predictions(net):
        with torch.no_grad():  # the running mean's argmax is the running sum's
            return [net(frames[:, None].float())[:, 0].cumsum(dim=0).argmax(dim=1)
                    for frames, _ in items]

    reference = predictions(model)

    def agreement(net):
        agree = pairs = 0
        for pred, ref in zip(predictions(net), reference):
            agree += int((pred == ref).sum())
            pairs += ref.numel()
        return agree, pairs

    row = next(r for r in report["rows"] if r["label"] == "4 bits, P99")
    floor = row["noise_floor"]
    counts = [agreement(_noisy(model, row["weight_epsilon"], row["label"], k)) for k in (0, 1)]
    assert floor["agreements"] == [a / n for a, n in counts]
    assert floor["pairs"] == counts[0][1] == sum(frames.shape[0] for frames, _ in items)
    assert floor["agreement_mean"] == (counts[0][0] / counts[0][1] + counts[1][0] / counts[1][1]) / 2
    assert floor["agreement_min"] == min(a for a, _ in counts) / counts[0][1]
    # noise of the 4-bit size flips some predictions, not all; the two seeds differ
    assert all(0 < a < n for a, n in counts) and counts[0] != counts[1]
    curve = {p["epsilon"]: p for p in report["noise_floor"]["curve"]}
    assert list(curve) == [1e-4, 1e-3, 4e-3] and report["noise_floor"]["seeds"] == 2
    a, n = agreement(_noisy(model, {layer: 1e-3 for layer in LAYERS}, "epsilon 0.001", 0))
    assert curve[1e-3]["agreements"][0] == a / n
    # the tables show it beside the agreement
    md = (root / "rep" / "report.md").read_text()
    cell = f"{100 * floor['agreement_mean']:.2f} % (min {100 * floor['agreement_min']:.2f})"
    assert f"{100 * row['agreement']:.2f} % | {cell} |" in md
    assert "| agreement | noise floor |" in md and "disagreement below the floor" in md


def test_noise_floor_at_zero_is_one_and_deterministic(setup, active_tiny_model):
    """At ε = 0 every copy is the float model bit for bit and the floor is exactly 1; the
    same sizes, row and seed give the same floor twice; another row's noise differs."""
    from eevact.analysis import noise_floor

    _, data, model_path, _ = setup
    _, _, _, model, _ = active_tiny_model
    float_model, dataset = noise_floor.open_float(model_path, data)
    scores: dict = {}
    from eevact.train.float_eval import evaluate_checkpoint
    evaluate_checkpoint(model_path, data, batch_size=4, progress=False, scores_out=scores)
    zero = {layer: 0.0 for layer in LAYERS}
    same = noise_floor.perturbed(float_model, zero, 0, "row", 0).state_dict()
    assert all(torch.equal(v, same[k]) for k, v in float_model.state_dict().items())
    result = noise_floor.floor(float_model, dataset, scores["mean"], zero, seed=0, row="row",
                               seeds=2, batch_size=4)
    assert result["agreements"] == [1.0, 1.0] and result["agreement_min"] == 1.0
    eps = {layer: 0.05 for layer in LAYERS}
    first = noise_floor.floor(float_model, dataset, scores["mean"], eps, seed=0, row="row",
                              seeds=1, batch_size=4)
    assert first == noise_floor.floor(float_model, dataset, scores["mean"], eps, seed=0,
                                      row="row", seeds=1, batch_size=4)
    assert first["agreements"][0] < 1.0
    a = dict(noise_floor.perturbed(float_model, eps, 0, "row", 0).named_parameters())
    b = dict(noise_floor.perturbed(float_model, eps, 0, "other row", 0).named_parameters())
    c = dict(noise_floor.perturbed(float_model, eps, 1, "row", 0).named_parameters())
    for name in ("common.conv.weight", "readout.linear.weight"):
        assert not torch.equal(a[name], b[name]) and not torch.equal(a[name], c[name])
    # biases, batch norm and decays untouched
    for name in ("common.conv.bias", "common.bn.weight", "common.plif.raw_alpha",
                 "readout.linear.bias"):
        if name in a:
            assert torch.equal(a[name], dict(float_model.named_parameters())[name]), name


def test_noise_seeds_0_leaves_the_floor_out(setup, tmp_path):
    """``--noise-seeds 0``: no floor anywhere (rows, curve, tables), the text says it is
    switched off; the rows' ε is still recorded."""
    _, data, model_path, full = setup
    out = tmp_path / "off"
    assert main(["report", str(model_path), "--data", str(data), "--out", str(out),
                 *BASELINE_ONLY, "--noise-seeds", "0", "--observe", "none"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["noise_floor"] is None
    assert [r["noise_floor"] for r in report["rows"]] == [None, None]
    assert report["rows"][1]["weight_epsilon"] == full["rows"][1]["weight_epsilon"]
    assert report["rows"][1]["agreement"] == full["rows"][1]["agreement"]
    md = (out / "report.md").read_text()
    assert "noise floor |" not in md and "switched off (`--noise-seeds 0`)" in md
    # a report.json from before the floor existed, rendered again, says so instead
    from eevact.analysis.report_render import render_markdown
    del report["noise_floor"]
    for row in report["rows"]:
        del row["noise_floor"], row["weight_epsilon"]
    old = render_markdown(report)
    assert "made before `eevact report` measured it" in old and "switched off" not in old


def test_an_artifact_report_has_no_floor_and_says_why(setup, tmp_path):
    """An exported .h5 has no float model to perturb: no floor, no ε, one sentence why."""
    _, data, model_path, _ = setup
    artifact = tmp_path / "net.h5"
    assert export_lava_main([str(model_path), "--out", str(artifact)]) == 0
    out = tmp_path / "rep"
    assert main(["report", str(artifact), "--data", str(data), "--out", str(out),
                 *BASELINE_ONLY, "--observe", "none"]) == 0
    report = json.loads((out / "report.json").read_text())
    assert report["mode"] == "artifact" and report["noise_floor"] is None
    assert [(r["weight_epsilon"], r["noise_floor"]) for r in report["rows"]] == [(None, None)]
    md = (out / "report.md").read_text()
    assert "No noise floor: it perturbs the float model's weights" in md
    assert "noise floor |" not in md
