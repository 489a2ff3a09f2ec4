"""`eevact calibrate-trigger --streams`: the level search on a hand-made stream worked out
by hand (the budgets decide the early level; the most right-class finals within the final
budget, then the lower latency, decide the mean level and window; ``met: false`` when no
candidate is within), the command end to end on synthetic streams, whose recorded false
triggers ``evaluate-streams`` reproduces on the same streams, and its bad input."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from eevact.cli import main
from eevact.eventdata.streams import Segment
from eevact.quantize.ir import LIReadout
from eevact.trigger.calibrate_streams import (StreamRule, TrainStream, _Replayer, calibrate_streams,
                                              choose_final)

sys.path.insert(0, str(Path(__file__).parent))
from test_output_paths import _fails_naming as _fails  # noqa: E402

# --- the hand case ---------------------------------------------------------------------------
# Two classes; the readout keeps 4096 − dv = 1 of v per step ((|v|·1) >> 12 = 0: every v
# here is below 4096) and has no bias: v = 64·a exactly, so class c
# crosses an early level L (compared with L << 6) when a_c > L. Bins of 100 ms, so that
# 600 steps are a minute; t0 = 0, a step k is reported at (k + 1)·100 ms. Rest after 5
# quiet steps, Top-1, grace 0.5 s.
BIN_US = 100_000
SEGMENTS = [Segment(0, 30_000_000, -1, "idle"),                 # steps 0..299
            Segment(30_000_000, 35_000_000, 1, "action"),       # steps 300..349
            Segment(35_000_000, 65_500_000, -1, "background")]  # steps 350..654
STEPS = 655
# (class, a, steps)
BUMPS = [(0, 20, range(100, 103)),     # idle noise: v = 1280
         (0, 25, range(303, 307)),     # a rival class at the action's onset: v = 1600
         (1, 50, range(305, 340)),     # the action, class 1: v = 3200
         (0, 30, range(400, 403)), (0, 30, range(450, 453)),   # background: v = 1920
         (1, 40, range(500, 505)),     # v = 2560
         (0, 45, range(600, 602))]     # v = 2880


def hand_stream() -> TrainStream:
    a = np.zeros((STEPS, 2), dtype=np.int32)
    for c, height, at in BUMPS:
        a[list(at), c] = height
    return TrainStream("hand", SEGMENTS, 0, a)


NODE = LIReadout(2, dv=np.full(2, 4095), bias=np.zeros(2, dtype=np.int64), vth_early=1, vth_mean=1)
RULE = StreamRule(top_k=1, rest_steps=5)   # the default budgets: early 1 / 3, final 0.1 / 0.5


def test_the_early_level_is_the_lowest_within_the_false_early_budget_by_hand():
    """Minutes outside the action window [30, 35.5) s: idle 30 s = 0.5 min, background
    65.5 − 35.5 = 30 s = 0.5 min; one false trigger there is 2 per minute.

    Rest floor: the idle steps from ⌈250 ms / 100 ms⌉ = 3 to 300 (297 steps), highest v
    1280 (the idle bump) -> early candidates from (1280 >> 6) + 1 = 21. Segment peaks
    (a): idle 20, action 50, background 45; the quantiles at 0, 0.98/95, …, 0.98 run
    through 20 + 25x (x ≤ 1) and 45 + 5(x − 1) (x ≤ 1.96), in steps of 0.52 and 0.10,
    so every integer from 20 (clipped to 21) to ⌊45 + 5·0.96⌋ = 49 is a candidate.

    With the final off, at a level L: the action's first crossing is at step 303 (the
    rival class 0, a 25 > L, Top-1 [0]: a miss, 400 ms) for L ≤ 24, else at 305 (class 1,
    Top-1 [1]: a hit, 600 ms); over to 339, re-armed at 344. Background: 400 and 450 cross
    for L ≤ 29, 500 for L ≤ 39, 600 for L ≤ 44, each re-armed before the next: 4, 2, 1, 0
    false early triggers = 8, 4, 2, 0 per background minute; none in idle. Within 3 per
    background minute: the lowest is 40."""
    result = calibrate_streams(NODE, [hand_stream()], ["a", "b"], BIN_US, RULE, vth_mean=1 << 30)
    assert result["rest_floor"] == {"source": "idle segments of the train streams", "streams": 1,
                                    "steps": 297, "quantile": 1.0, "settle_us": 250_000, "v": 1280}
    curve = result["early"]["curve"]
    assert [r["level"] for r in curve] == list(range(21, 50))
    by_level = {r["level"]: r for r in curve}
    for levels, background, hit, latency in ((range(21, 25), 8.0, 0.0, 400.0),
                                             (range(25, 30), 8.0, 1.0, 600.0),
                                             (range(30, 40), 4.0, 1.0, 600.0),
                                             (range(40, 45), 2.0, 1.0, 600.0),
                                             (range(45, 50), 0.0, 1.0, 600.0)):
        for level in levels:
            row = by_level[level]
            assert (row["false_idle"], row["false_background"], row["false"]) == \
                (0.0, background, int(background / 2)), row
            assert (row["detected"], row["hit"], row["latency_ms"]) == (1.0, hit, latency), row
    assert result["vth_early"] == 40 and result["early"]["chosen_by"] == "rule"
    assert result["early"]["met"] is True
    s = result["early"]["scores"]
    assert s["false_triggers"] == {"idle": {"early": 0, "final": 0}, "background": {"early": 1, "final": 0}}
    assert s["minutes_without_action"] == {"idle": 0.5, "background": 0.5}
    assert s["false_per_minute"]["background"]["early"] == 2.0
    assert (s["early_detection_rate"], s["early_topk_hit_rate"]) == (1.0, 1.0)

    # other budgets: 1 per background minute -> 45; 8 -> 21; 0 per idle minute changes nothing
    for budget, level in (((1.0, 1.0), 45), ((0.0, 8.0), 21), ((0.0, 4.0), 30)):
        rule = StreamRule(max_false_early=budget, top_k=1, rest_steps=5)
        assert calibrate_streams(NODE, [hand_stream()], ["a", "b"], BIN_US, rule,
                                 vth_mean=1 << 30)["vth_early"] == level, budget


def test_no_early_level_within_the_budget_takes_the_fewest_false_triggers():
    """The last background bump at a = 60 (v = 3840) instead: every candidate (21 .. 59,
    now below 50 + 10·0.96) crosses it; the fewest false early triggers, 1 (levels 40 ..
    59: only this bump; the one at 500, a = 40, crosses below 40), at the lowest of them,
    40, and met is false (budget 0 per background minute)."""
    stream = hand_stream()
    stream.a[600:602, 0] = 60
    rule = StreamRule(max_false_early=(1.0, 0.0), top_k=1, rest_steps=5)
    result = calibrate_streams(NODE, [stream], ["a", "b"], BIN_US, rule, vth_mean=1 << 30)
    assert max(r["level"] for r in result["early"]["curve"]) == 59
    assert result["vth_early"] == 40 and result["early"]["met"] is False
    assert result["early"]["scores"]["false_per_minute"]["background"]["early"] == 2.0


def test_the_mean_level_and_window_by_hand():
    """Early level 40 (v > 2560), both triggers on. At rest S and M restart at every quiet
    step, so a quiet bump of height h fires the final trigger iff h > m·(W + 1) (m the mean
    level, M_rest = m·W); the bump at 600 (2880, over the early level) fires at 600 iff
    2880 > m(W + 1), else at 601 iff 5760 > m(W + 2). The action: the rival (1600, quiet)
    fires a wrong final at 303 iff 1600 > m(W + 1) (and then the readout is disarmed: no
    early trigger); else class 1 fires at the first n = k − 304 ≥ 1 with 3200·n > m(W + n),
    latency (k + 1)·100 ms − 30 s.

    | m, W    | false finals (idle, background)        | action            |
    | 1000, 0 | 1280; 1920 ×2, 2560, 2880: (1, 4)       | class 0 at 303    |
    | 2000, 0 | 2560, 2880: (0, 2)                      | class 1 at 305    |
    | 2900, 0 | none (2880 ≤ 2900, 5760 ≤ 5800)         | 305, 600 ms       |
    | 3300, 0 | none                                    | never (3200 ≤ m)  |
    | 1000, 2 | 5760 > 4000 at 601: (0, 1)              | 305 (3200 > 3000) |
    | 2000, 2 | none (5760 ≤ 8000)                      | n > 3.3: 308, 900 ms |
    | 2900, 2 | none                                    | n > 19.3: 324, 2500 ms |
    | 3300, 2 | none                                    | never             |
    Within 0.1 / 0.5 per minute (no false final at all): one right class each for
    (2900, 0), (2000, 2), (2900, 2); the lowest latency: (2900, 0)."""
    run = _Replayer(NODE, [hand_stream()], ["a", "b"], BIN_US, RULE, 0, False)
    rows = run.final_rows(40, [1000, 2000, 2900, 3300], (0, 2))
    table = {(r["level"], r["evidence_steps"]): (r["false_idle"], r["false_background"], r["correct"],
                                                 r["detected"], r["latency_ms"]) for r in rows}
    assert table == {(1000, 0): (2.0, 8.0, 0, 1.0, None), (2000, 0): (0.0, 4.0, 1, 1.0, 600.0),
                     (2900, 0): (0.0, 0.0, 1, 1.0, 600.0), (3300, 0): (0.0, 0.0, 0, 0.0, None),
                     (1000, 2): (0.0, 2.0, 1, 1.0, 600.0), (2000, 2): (0.0, 0.0, 1, 1.0, 900.0),
                     (2900, 2): (0.0, 0.0, 1, 1.0, 2500.0), (3300, 2): (0.0, 0.0, 0, 0.0, None)}
    best, met = choose_final(rows, RULE.max_false_final)
    assert (best["level"], best["evidence_steps"], met) == (2900, 0, True)
    # nothing within 0 false finals per background minute among (1000, 0), (2000, 0): the
    # fewest false finals (2000: 2), met false
    best, met = choose_final([r for r in rows if r["evidence_steps"] == 0 and r["level"] < 2900],
                             (0.1, 0.0))
    assert (best["level"], met) == (2000, False)

    # given levels are kept and scored as the deployed trigger: (40, 2900, W 0) has the early
    # trigger at 305 and the one false early at 600, no false final
    result = calibrate_streams(NODE, [hand_stream()], ["a", "b"], BIN_US, RULE, vth_early=40,
                               vth_mean=2900, evidence_steps=0)
    assert (result["early"]["chosen_by"], result["final"]["chosen_by"]) == ("user", "user")
    assert (result["vth_mean"], result["evidence_steps"], result["M_rest"]) == (2900, 0, 0)
    s = result["final"]["scores"]
    assert s["false_triggers"] == {"idle": {"early": 0, "final": 0}, "background": {"early": 1, "final": 0}}
    assert (s["detection_rate"], s["correct_rate"], s["latency_ms"]["final"]["median"]) == (1.0, 1.0, 600.0)
    assert result["early"]["met"] and result["final"]["met"]


# --- the command ---------------------------------------------------------------------------

def _lowest_within(curve, budget):
    """The rule for the early level, written out: the lowest level within both budgets."""
    ok = [r["level"] for r in curve if r["false_idle"] <= budget["idle"]
          and r["false_background"] <= budget["background"]]
    return min(ok) if ok else None


def test_calibrate_trigger_on_synthetic_streams_and_evaluate_streams_agrees(active_tiny_model, tmp_path,
                                                                            capsys):
    """The tiny network calibrated on 2 synthetic training streams of 12 s (outside the
    action windows 6 s of idle and 3 s of background in all: one false trigger there is 10
    and 19 per minute, so the budgets, 10 and 20, allow one of each): the written
    readout holds the levels the rule picks from the recorded curves, and ``evaluate-streams
    --split train`` on the same streams (every stream run again by ``eevact stream``, nothing
    shared with the calibration's replay) reports the false triggers per minute, detections
    and latencies that the calibration recorded for the deployed trigger."""
    from eevact.deploy.artifact import read_artifact
    from test_calibrate import exported_with_streams

    plain, streams = exported_with_streams(active_tiny_model, tmp_path, seed=2, n_subjects=3,
                                           duration_s=12.0, gap_s=(1.0, 2.0))
    out = tmp_path / "trig.h5"
    assert main(["calibrate-trigger", str(plain), "--streams", str(streams), "--out", str(out),
                 "--rest-steps", "40", "--top-k", "3", "--max-false-early", "10", "20",
                 "--max-false-final", "10", "20"]) == 0
    printed = capsys.readouterr().out
    net = read_artifact(out)
    ro, trigger = net.nodes[net.output_name], net.metadata["trigger"]
    rule = trigger["rule"]
    assert (rule["split"], rule["source"], rule["streams"]) == ("train", "streams", 2)
    assert rule["max_false_early"] == rule["max_false_final"] == {"idle": 10.0, "background": 20.0}
    assert rule["data"].endswith("streams") and trigger["rest_floor"]["streams"] == 2
    assert (ro.vth_early, ro.vth_mean, ro.M_rest, ro.rest_steps) == \
        (trigger["vth_early"], trigger["vth_mean"], trigger["M_rest"], 40)
    assert ro.vth_early << 6 > trigger["rest_floor"]["v"]
    # the early level: the lowest candidate within its budget
    early = trigger["early"]
    assert len(early["curve"]) >= 10 and early["met"]
    assert _lowest_within(early["curve"], rule["max_false_early"]) == trigger["vth_early"]
    assert any(r["false"] > 0 for r in early["curve"])  # the budget had work to do
    # the mean level and window: within the budget, the most right-class finals, then latency
    final = trigger["final"]
    ok = [r for r in final["curve"] if r["false_idle"] <= 10 and r["false_background"] <= 20]
    assert final["met"] and ok and len(ok) < len(final["curve"])
    most = max(r["correct"] for r in ok)
    quickest = min((r for r in ok if r["correct"] == most),
                   key=lambda r: (np.inf if r["latency_ms"] is None else r["latency_ms"], r["level"]))
    assert most > 0 and (trigger["vth_mean"], trigger["evidence_steps"]) == (quickest["level"],
                                                                                quickest["evidence_steps"])
    assert {r["evidence_steps"] for r in final["curve"]} == {0, 25, 50, 100, 200}
    assert rule["evidence_steps_tried"] == [0, 25, 50, 100, 200]
    assert out.with_suffix(".calibration.png").stat().st_size > 0

    assert main(["evaluate-streams", str(out), "--streams", str(streams), "--split", "train",
                 "--out", str(tmp_path / "eval")]) == 0
    s = json.loads((tmp_path / "eval" / "streams.json").read_text())
    recorded = final["scores"]
    for key in ("actions", "false_triggers", "false_per_minute", "minutes_without_action",
                "detection_rate", "correct_rate", "early_detection_rate", "early_topk_hit_rate",
                "latency_ms", "repeats"):
        assert s[key] == recorded[key], key
    # something happened: the trigger fired both ways and caught actions
    fired = sum(json.loads((tmp_path / "eval" / n / "stream.json").read_text())["final"]
                for n in s["per_stream"])
    assert s["actions"] >= 4 and s["detection_rate"] > 0 and s["early_detection_rate"] > 0 and fired
    assert early["scores"]["early_detection_rate"] > 0
    fp = recorded["false_per_minute"]
    assert (f"early level {ro.vth_early} (rule): false early triggers "
            f"{early['scores']['false_per_minute']['idle']['early']:.2f}/idle min") in printed
    assert (f"mean level {ro.vth_mean} (rule): false final triggers {fp['idle']['final']:.2f}/idle min, "
            f"{fp['background']['final']:.2f}/background min (budget 10 / 20)") in printed
    assert "rest floor" in printed and "idle segments of the train streams" in printed


def test_calibrate_trigger_streams_bad_input(tmp_path, capsys):
    """One line, exit 2, nothing written: no stream folder, no train streams, other classes,
    no idle segment, budgets that are no rates, options of the clip path, both sources."""
    from eevact.deploy.artifact import write_artifact
    from test_stream import hand_net, write_hand_streams

    net = tmp_path / "net.h5"
    write_artifact(net, hand_net(False), report=None)
    idle_action = [Segment(0, 1_000_000, -1, "idle"), Segment(1_000_000, 1_400_000, 0, "action")]
    write_hand_streams(tmp_path / "ok", [("r", "train", [(0, 3, range(520, 540))], 700, idle_action)])
    write_hand_streams(tmp_path / "test-only", [("t", "test", [], 700, idle_action)])
    write_hand_streams(tmp_path / "no-idle", [("r", "train", [], 700, [Segment(0, 1_400_000, 0, "action")])])
    other = json.loads((tmp_path / "ok" / "streams.json").read_text())
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "streams.json").write_text(json.dumps({**other, "class_names": ["x", "y", "z"]}))
    (tmp_path / "empty").mkdir()
    out = str(tmp_path / "trig.h5")

    for folder, expected in (("empty", "no streams.json"), ("test-only", "holds no train streams"),
                             ("other", "have classes ['x', 'y', 'z']"),
                             ("no-idle", "have no idle segments")):
        _fails(["calibrate-trigger", str(net), "--out", out, "--streams", str(tmp_path / folder),
                "--top-k", "1"], tmp_path, capsys, expected)
    streams = str(tmp_path / "ok")
    for flags, expected in ((["--max-false-early", "-1", "3"], "--max-false-early must be two non-negative"),
                            (["--max-false-final", "0", "inf"], "--max-false-final must be two non-negative"),
                            (["--early-hit", "0.5"], "--early-hit applies to --data only"),
                            (["--idle", streams], "--idle applies to --data only"),
                            (["--top-k", "4"], "--top-k must be in 1..3"),
                            (["--evidence-steps", "-1"], "--evidence-steps must be non-negative")):
        _fails(["calibrate-trigger", str(net), "--out", out, "--streams", streams, "--top-k", "1", *flags],
               tmp_path, capsys, expected)
    _fails(["calibrate-trigger", str(net), "--out", out, "--data", streams, "--max-false-final", "1", "1"],
           tmp_path, capsys, "--max-false-final applies to --streams only")
    for both in (["--data", streams, "--streams", streams], []):  # argparse: usage and the error
        with pytest.raises(SystemExit) as exc:
            main(["calibrate-trigger", str(net), "--out", out, *both])
        err = capsys.readouterr().err
        assert exc.value.code == 2 and ("not allowed with argument" in err if both else
                                        "one of the arguments --streams --data is required" in err), err
    # the same folder calibrates (the hand trigger of tests/test_stream.py: one action of
    # class 0 at 1536 after 1 s of silence)
    assert main(["calibrate-trigger", str(net), "--out", out, "--streams", streams, "--top-k", "1",
                 "--rest-steps", "10"]) == 0
    assert "early level" in capsys.readouterr().out
