"""``make demo``'s own entry point, ``python -m eevact.demo`` (eevact/demo.py): end to end on a
small setting (its flags for a smaller demo), the summary checked against the files the
steps wrote; the summary's rendering on evaluations made by hand, where float and fixed
differ; a failing step's exit code."""
import json
import re
import subprocess
import sys
from pathlib import Path

from eevact.demo import summarize

#: the smaller demo: 2 subjects (1 for the test split) x 12 classes x 1 recording, 1 epoch,
#: 2 recordings x 40 steps on Lava
SMALL = ["--subjects", "2", "--test-subjects", "1", "--repeats", "1", "--epochs", "1",
         "--verify-steps", "40"]


def _table(summary: str) -> dict[str, list[float]]:
    """The summary's table: observation time -> [float Top-1, fixed Top-1, float Top-5,
    fixed Top-5]."""
    rows = {}
    for line in summary.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("|") and re.fullmatch(r"\d+(\.\d+)?", cells[0]):
            rows[cells[0]] = [float(c) for c in cells[1:]]
    return rows


def _close(shown: float, value: float) -> bool:
    return abs(shown - value) <= 0.0005 + 1e-12  # printed with 3 decimals


def test_the_demo_runs_end_to_end_and_its_summary_matches_its_files(tmp_path):
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "eevact.demo", "--out", str(out), *SMALL],
                          capture_output=True, text=True, timeout=1800)
    assert (out / "verify.json").is_file(), done.stdout[-3000:] + done.stderr[-3000:]
    verify = json.loads((out / "verify.json").read_text())
    # exit 0 exactly when the verification passed (a silent node after one epoch fails it)
    assert done.returncode == (0 if verify["passed"] else 1), done.stderr[-3000:]
    summary = (out / "summary.md").read_text()
    assert summary in done.stdout

    # the flags reached the steps: 24 recordings (12 of them the test split), one epoch,
    # 2 recordings x 40 steps verified
    rows = (out / "data" / "index.csv").read_text().splitlines()[1:]
    assert len(rows) == 24 and sum(r.endswith(",test") for r in rows) == 12
    assert len(json.loads((out / "run" / "train_log.json").read_text())) == 1
    assert (verify["samples"], verify["steps"]) == (2, 40)

    float_eval = json.loads((out / "eval-float" / "eval.json").read_text())
    fixed_eval = json.loads((out / "eval-fixed" / "eval.json").read_text())
    assert (float_eval["backend"], fixed_eval["backend"]) == ("float", "fixed")
    assert float_eval["n_samples"] == fixed_eval["n_samples"] == 12
    table = _table(summary)
    assert list(table) == list(float_eval["table"]) == ["0.3", "0.6", "1.0", "1.5", "2.0"]
    for t, (f1, x1, f5, x5) in table.items():
        assert _close(f1, float_eval["table"][t]["1"]) and _close(x1, fixed_eval["table"][t]["1"]), t
        assert _close(f5, float_eval["table"][t]["5"]) and _close(x5, fixed_eval["table"][t]["5"]), t

    verdict = "bit-exact" if verify["bit_exact"] else f"NOT bit-exact ({verify['mismatches']} mismatches)"
    activity = (f"silent nodes (never fired): {', '.join(verify['silent_nodes'])}"
                if verify["silent_nodes"] else "every spiking node fired")
    assert (f"Lava vs reference: {verdict}, {activity}, over {verify['values_compared']:,} values "
            f"(2 recordings x 40 steps)") in summary
    assert f"Parameters: {float_eval['params']:,};" in summary

    listed = re.findall(r"^- [a-zA-Z ]+: (.+)$", summary, flags=re.M)
    assert sorted(listed) == sorted(str(out / p) for p in (
        "data", "run/model.pt", "eval-float", "eval-fixed", "net.h5", "verify.json"))
    assert all(Path(p).exists() for p in listed)


def _evaluation(top1: list[float], top5: list[float], params: int = 0) -> dict:
    times = ["0.3", "0.6", "1.0", "1.5", "2.0"]
    return {"table": {t: {"1": a, "3": 0.0, "5": b} for t, a, b in zip(times, top1, top5)},
            "params": params, "synops": {"macs": 1234.4, "acs": 98765.6}}


def test_the_summary_reads_each_number_from_its_own_file(tmp_path):
    """Evaluations written by hand, float and fixed apart at every time, a verification
    that is not bit-exact and has silent nodes: each number lands in its own column."""
    (tmp_path / "eval-float").mkdir()
    (tmp_path / "eval-fixed").mkdir()
    (tmp_path / "eval-float" / "eval.json").write_text(json.dumps(
        _evaluation([0.5, 0.25, 0.125, 0.0625, 1.0], [0.75, 0.875, 0.9375, 1.0, 1.0], 41554)))
    (tmp_path / "eval-fixed" / "eval.json").write_text(json.dumps(
        _evaluation([0.0, 0.3333, 0.6667, 0.1, 0.2], [0.4, 0.5, 0.6, 0.7, 0.8])))
    (tmp_path / "verify.json").write_text(json.dumps(
        {"bit_exact": False, "mismatches": 3, "silent_nodes": ["a.lif", "b.lif"],
         "values_compared": 1234567, "samples": 2, "steps": 7, "lava_steps_per_s": 12.34,
         "reference_steps_per_s": 5678.9}))
    summary = summarize(tmp_path)
    assert _table(summary) == {"0.3": [0.5, 0.0, 0.75, 0.4], "0.6": [0.25, 0.333, 0.875, 0.5],
                               "1.0": [0.125, 0.667, 0.938, 0.6], "1.5": [0.062, 0.1, 1.0, 0.7],
                               "2.0": [1.0, 0.2, 1.0, 0.8]}
    assert ("Lava vs reference: NOT bit-exact (3 mismatches), silent nodes (never fired): a.lif, "
            "b.lif, over 1,234,567 values (2 recordings x 7 steps); Lava 12.3 steps/s, reference "
            "5678.9 steps/s.") in summary
    assert "Parameters: 41,554; SynOps per sample (float): 1,234 MACs, 98,766 ACs." in summary


def test_a_failing_step_stops_the_demo_with_its_exit_code(tmp_path):
    """Bad input to the first step (data synth: the test split takes every subject): its one
    line, the demo's line naming the step, its exit code 2, nothing written."""
    out = tmp_path / "demo"
    done = subprocess.run([sys.executable, "-m", "eevact.demo", "--out", str(out), "--subjects", "1",
                           "--test-subjects", "1"], capture_output=True, text=True, timeout=600)
    assert done.returncode == 2
    assert done.stderr.splitlines() == [
        "eevact: error: test subjects (1) must be fewer than subjects (1), so that both splits "
        "hold subjects",
        "demo: step 'synthetic benchmark' failed with exit code 2"]
    assert not out.exists()
