"""Trigger metrics over labelled streams, on a stream worked out by hand, and
`eevact evaluate-streams` end to end on a hand-made trigger (tests/test_stream.py,
``hand_net``) whose trigger steps, and so detections, latencies and false-trigger rates,
are worked out by hand; its ``--grace-s``, ``--split``, ``--limit`` and ``--backend lava``."""
import json
import sys
from pathlib import Path

import pytest

from eevact.eventdata.streams import Segment
from eevact.trigger.stream_metrics import match_stream, summarize, summary_markdown

sys.path.insert(0, str(Path(__file__).parent))
from test_stream import (TEST_BURSTS, TEST_STEPS, TRAIN_BURSTS, TRAIN_STEPS, hand_net,  # noqa: E402
                         write_hand_streams)

S = 1_000_000
SEGMENTS = [Segment(0, 1 * S, -1, "idle"), Segment(1 * S, 3 * S, 2, "action"),
            Segment(3 * S, 6 * S, -1, "background"), Segment(6 * S, 8 * S, 5, "action"),
            Segment(8 * S, 10 * S, -1, "idle")]


def _early(t_s, classes):
    return {"t_us": int(t_s * S), "kind": "early", "classes": classes}


def _final(t_s, c):
    return {"t_us": int(t_s * S), "kind": "final", "class": c}


TRIGGERS = [_early(0.5, [0, 1]),     # idle: false
            _early(1.2, [2, 1]),     # action 1: early, holds its class, 200 ms
            _final(1.8, 2),          # action 1: right, 800 ms
            _final(3.2, 2),          # within the 0.5 s grace: a repeat
            _early(4.0, [3]),        # background: false
            _final(5.0, 7),          # background: false
            _early(6.1, [1, 3]),     # action 2: early, misses class 5, 100 ms
            _final(6.9, 4),          # action 2: wrong class, 900 ms
            _final(9.0, 5)]          # idle (after the grace): false


def test_a_stream_scored_by_hand():
    m = match_stream(TRIGGERS, SEGMENTS, grace_us=500_000)
    a1, a2 = m["actions"]
    assert a1["early"] == {"t_us": 1_200_000, "latency_ms": 200.0, "classes": [2, 1], "hit": True}
    assert a1["final"] == {"t_us": 1_800_000, "latency_ms": 800.0, "class": 2, "correct": True}
    assert a1["repeats"] == 1 and a2["repeats"] == 0
    assert a2["early"]["hit"] is False and a2["final"]["correct"] is False
    assert m["false"] == {"idle": {"early": 1, "final": 1}, "background": {"early": 1, "final": 1}}
    # idle outside the windows: 1 s + (2 s - 0.5 s of grace); background: 3 s - 0.5 s
    assert m["minutes"]["idle"] == pytest.approx(2.5 / 60) and m["minutes"]["background"] == pytest.approx(2.5 / 60)
    s = summarize([m])
    assert (s["actions"], s["detection_rate"], s["correct_rate"]) == (2, 1.0, 0.5)
    assert (s["early_detection_rate"], s["early_topk_hit_rate"]) == (1.0, 0.5)
    assert (s["wrong_class_finals"], s["early_misses"], s["repeats"]) == (1, 1, 1)
    assert s["latency_ms"]["early"]["median"] == 150.0 and s["latency_ms"]["final"]["median"] == 850.0
    assert s["latency_ms"]["final_correct"]["n"] == 1
    assert s["false_per_minute"] == {"idle": {"early": 24.0, "final": 24.0},
                                     "background": {"early": 24.0, "final": 24.0}}
    md = summary_markdown(s, [("one", m)], "t")
    assert "| actions with a final trigger (detection) | 100.0 % |" in md and "| one | 2 | 2 (1) | 2 (1) | 2 | 2 |" in md


def test_no_triggers_no_detections():
    s = summarize([match_stream([], SEGMENTS)])
    assert s["detection_rate"] == 0.0 and s["latency_ms"]["final"] is None
    assert s["false_per_minute"]["idle"] == {"early": 0.0, "final": 0.0}


# The hand trigger's streams (tests/test_stream.py: TEST_SCHEDULE, TRAIN_SCHEDULE). A step k
# ends at t = (k + 1)·2 ms (t0 = 0), where its events are stamped.
#  test stream t0 (300 steps, 600 ms), its segments (ms) and what falls in them:
#   idle [0, 40)
#   action 0 [40, 100): early at step 21 (44 ms, [0], hit, 4 ms), final 23 (48 ms, right, 8 ms)
#   idle [100, 180): early 56 (114 ms) and final 58 (118 ms): inside the action's window
#       [40, 100 + grace) for a grace of 50 ms (the early one ignored, the final a repeat),
#       false idle triggers for a grace of 10 ms; early 81 (164 ms): a false idle early
#   background [180, 300): early 101 (204 ms) and final 103 (208 ms): false background triggers
#   action 2 [300, 400): early 154 (310 ms, [1], a miss, 10 ms), final 155 (312 ms, class 1,
#       wrong, 12 ms)
#   idle [400, 440)
#   action 1 [440, 520): class 1 at 512 only: no trigger
#   idle [520, 600)
TEST_SEGMENTS = [Segment(0, 40_000, -1, "idle"), Segment(40_000, 100_000, 0, "action"),
                 Segment(100_000, 180_000, -1, "idle"), Segment(180_000, 300_000, -1, "background"),
                 Segment(300_000, 400_000, 2, "action"), Segment(400_000, 440_000, -1, "idle"),
                 Segment(440_000, 520_000, 1, "action"), Segment(520_000, 600_000, -1, "idle")]
#  train stream r0 (100 steps, 200 ms): idle [0, 40), action 2 [40, 140): early 21 (44 ms, [2],
#  hit, 4 ms), final 22 (46 ms, right, 6 ms); idle [140, 200)
TRAIN_SEGMENTS = [Segment(0, 40_000, -1, "idle"), Segment(40_000, 140_000, 2, "action"),
                  Segment(140_000, 200_000, -1, "idle")]


def _action(label, start_ms, end_ms, early=None, final=None, repeats=0):
    """A per-stream action row; ``early`` = (t ms, classes, hit), ``final`` = (t ms, class,
    right); latencies are t − start."""
    return {"label": label, "start_us": start_ms * 1000, "end_us": end_ms * 1000,
            "early": None if early is None else {"t_us": early[0] * 1000,
                                                 "latency_ms": float(early[0] - start_ms),
                                                 "classes": early[1], "hit": early[2]},
            "final": None if final is None else {"t_us": final[0] * 1000,
                                                 "latency_ms": float(final[0] - start_ms),
                                                 "class": final[1], "correct": final[2]},
            "repeats": repeats}


TEST_ACTIONS = [_action(0, 40, 100, (44, [0], True), (48, 0, True), repeats=1),
                _action(2, 300, 400, (310, [1], False), (312, 1, False)),
                _action(1, 440, 520)]
TRAIN_ACTIONS = [_action(2, 40, 140, (44, [2], True), (46, 2, True))]


@pytest.fixture(scope="module")
def hand_streams(tmp_path_factory):
    """A stream folder with the train stream r0 (listed first) and the test stream t0, and
    the hand trigger ``trig.h5`` beside it."""
    from eevact.deploy.artifact import write_artifact

    root = tmp_path_factory.mktemp("hand-streams")
    write_hand_streams(root / "streams", [("r0", "train", TRAIN_BURSTS, TRAIN_STEPS, TRAIN_SEGMENTS),
                                          ("t0", "test", TEST_BURSTS, TEST_STEPS, TEST_SEGMENTS)])
    write_artifact(root / "trig.h5", hand_net(), report=None)
    return root


def _evaluate(root, out, *flags):
    from eevact.cli import main

    assert main(["evaluate-streams", str(root / "trig.h5"), "--streams", str(root / "streams"),
                 "--out", str(out), *flags]) == 0
    return json.loads((out / "streams.json").read_text())


def test_evaluate_streams_command_scores_a_trigger_worked_out_by_hand(hand_streams, tmp_path, capsys):
    from eevact.cli import main

    s = _evaluate(hand_streams, tmp_path / "g50", "--grace-s", "0.05")
    assert s["streams"] == 1 and s["split"] == "test" and list(s["per_stream"]) == ["t0"]
    t0 = s["per_stream"]["t0"]
    assert t0["actions"] == TEST_ACTIONS
    assert t0["false"] == {"idle": {"early": 1, "final": 0}, "background": {"early": 1, "final": 1}}
    # without action, outside the windows [40, 150), [300, 450), [440, 570) ms: idle
    # 40 + (80 − 50) + (40 − 40) + (80 − 50) = 100 ms, background 120 ms
    assert t0["minutes"]["idle"] == pytest.approx(0.100 / 60) and \
        t0["minutes"]["background"] == pytest.approx(0.120 / 60)
    # 3 actions: 2 with a final trigger, 1 of them right; 2 with an early one, 1 holding the
    # class; latencies early 4, 10 ms, final 8, 12 ms (p10 = 4 + 0.1·6, p90 = 4 + 0.9·6 ms)
    assert (s["actions"], s["detection_rate"], s["correct_rate"]) == (3, 0.6667, 0.3333)
    assert (s["early_detection_rate"], s["early_topk_hit_rate"]) == (0.6667, 0.3333)
    assert (s["wrong_class_finals"], s["early_misses"], s["repeats"]) == (1, 1, 1)
    assert s["latency_ms"] == {
        "early": {"n": 2, "median": 7.0, "p10": 4.6, "p90": 9.4, "mean": 7.0},
        "final": {"n": 2, "median": 10.0, "p10": 8.4, "p90": 11.6, "mean": 10.0},
        "final_correct": {"n": 1, "median": 8.0, "p10": 8.0, "p90": 8.0, "mean": 8.0}}
    # 1 false idle early in 0.1 s = 1/600 min; 1 early and 1 final in 0.12 s = 1/500 min
    assert s["false_per_minute"] == {"idle": {"early": 600.0, "final": 0.0},
                                     "background": {"early": 500.0, "final": 500.0}}
    assert s["minutes_without_action"] == {"idle": 0.002, "background": 0.002}
    assert s["trigger"] == {"vth_early": 12, "vth_mean": 600, "top_k": 1,
                            "rule": {"rest_steps": 10, "top_k": 1}}
    assert s["grace_s"] == 0.05 and s["steps"] == 300 and s["backend"] == "reference"
    md = (tmp_path / "g50" / "streams.md").read_text()
    assert "Trigger on 1 test streams" in md and "| t0 | 3 | 2 (1) | 2 (1) | 1 | 2 |" in md
    assert "| actions with a final trigger (detection) | 66.7 % |" in md
    assert "| false early / final triggers per minute, idle | 600.00 / 0.00 |" in md
    assert (tmp_path / "g50" / "latency.png").stat().st_size > 0
    assert (tmp_path / "g50" / "t0" / "readout.png").stat().st_size > 0
    assert "detection 66.7 %, right class 33.3 %" in capsys.readouterr().out

    # a grace of 10 ms: windows [40, 110), [300, 410), [440, 530) ms; the early (114 ms)
    # and final (118 ms) after action 0 are false idle triggers, not a repeat; idle
    # 40 + 70 + 30 + 70 = 210 ms: 2 early and 1 final in 0.0035 min
    s = _evaluate(hand_streams, tmp_path / "g10", "--grace-s", "0.01")
    t0 = s["per_stream"]["t0"]
    assert t0["actions"][0]["repeats"] == 0 and s["repeats"] == 0
    assert t0["actions"][0]["early"] == TEST_ACTIONS[0]["early"]
    assert t0["false"] == {"idle": {"early": 2, "final": 1}, "background": {"early": 1, "final": 1}}
    assert s["false_per_minute"]["idle"] == {"early": 571.4286, "final": 285.7143}
    assert s["false_per_minute"]["background"] == {"early": 500.0, "final": 500.0}
    assert s["minutes_without_action"]["idle"] == 0.004  # 0.0035 rounded to 3 places

    # a network whose readout is no trigger is refused
    from eevact.deploy.artifact import write_artifact
    write_artifact(tmp_path / "plain.h5", hand_net(trigger=False), report=None)
    capsys.readouterr()
    assert main(["evaluate-streams", str(tmp_path / "plain.h5"), "--streams",
                 str(hand_streams / "streams"), "--out", str(tmp_path / "x")]) == 2
    assert "not a trigger" in capsys.readouterr().err


def test_evaluate_streams_split_limit_and_lava(hand_streams, tmp_path):
    train = _evaluate(hand_streams, tmp_path / "train", "--split", "train", "--grace-s", "0.05")
    assert train["split"] == "train" and list(train["per_stream"]) == ["r0"]
    assert train["per_stream"]["r0"]["actions"] == TRAIN_ACTIONS
    # idle outside [40, 190) ms: 40 + 10 ms
    assert train["per_stream"]["r0"]["minutes"]["idle"] == pytest.approx(0.050 / 60)
    assert (train["actions"], train["detection_rate"], train["correct_rate"]) == (1, 1.0, 1.0)
    assert train["false_per_minute"]["idle"] == {"early": 0.0, "final": 0.0}

    both = _evaluate(hand_streams, tmp_path / "all", "--split", "all", "--grace-s", "0.05")
    assert list(both["per_stream"]) == ["r0", "t0"] and both["per_stream"]["t0"]["actions"] == TEST_ACTIONS
    # 4 actions: finals for 3 (2 right), earlies for 3 (2 hits); early latencies 4, 10, 4 ms,
    # final 8, 12, 6 ms; 1 false idle early in 150 ms of idle
    assert (both["actions"], both["detection_rate"], both["correct_rate"]) == (4, 0.75, 0.5)
    assert (both["early_detection_rate"], both["early_topk_hit_rate"]) == (0.75, 0.5)
    assert both["latency_ms"]["early"]["median"] == 4.0 and both["latency_ms"]["final"]["median"] == 8.0
    assert both["false_per_minute"]["idle"] == {"early": 400.0, "final": 0.0}
    assert both["steps"] == TRAIN_STEPS + TEST_STEPS

    first = _evaluate(hand_streams, tmp_path / "limit", "--split", "all", "--limit", "1")
    assert list(first["per_stream"]) == ["r0"] and first["grace_s"] == 0.5

    lava = _evaluate(hand_streams, tmp_path / "lava", "--split", "all", "--grace-s", "0.05",
                     "--backend", "lava")
    assert lava["backend"] == "lava" and lava["per_stream"] == both["per_stream"]
    for name in ("r0", "t0"):
        lines = (tmp_path / "lava" / name / "triggers.jsonl").read_text()
        assert lines and lines == (tmp_path / "all" / name / "triggers.jsonl").read_text()
