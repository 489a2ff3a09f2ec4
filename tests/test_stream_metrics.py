"""Trigger metrics over labelled streams, on a stream worked out by hand, and
`eevact evaluate-streams` end to end on a hand-made trigger (tests/test_stream.py,
``hand_net``) whose trigger steps, and so detections, latencies and false-trigger rates,
are worked out by hand; its ``--grace-s``, ``--split``, ``--limit`` and ``--backend lava``.
The online-detection metrics (the all-point interpolated AP, the point-level AP of action
starts, the per-step mAP) on schedules and score tables worked out by hand, and on the hand
trigger's stream through the command (``--offsets-s``)."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from eevact.eventdata.streams import Segment
from eevact.trigger.stream_metrics import (action_start_ap, action_start_pmap, action_starts,
                                           average_precision, match_stream, per_step_map,
                                           predicted_starts, step_labels, summarize,
                                           summary_markdown)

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


# --- online detection: AP, point-level AP of action starts, per-step mAP ---------------------

def test_average_precision_all_point_interpolated_with_ties_ranked_together():
    # scores 2, 2, 1 with hits T, F, T, 2 positives. Ties together: after score 2 two
    # predictions, one hit: P 1/2, R 1/2; after score 1: P 2/3, R 1. Envelope 2/3, 2/3:
    # AP = 1/2·2/3 + 1/2·2/3 = 2/3, in either order of the tied pair (taken one by one, the hit
    # first would give P 1 at R 1/2 and AP 1/2·1 + 1/2·2/3 = 5/6).
    assert average_precision([2, 2, 1], [True, False, True], 2) == pytest.approx(2 / 3)
    assert average_precision([2, 2, 1], [False, True, True], 2) == pytest.approx(2 / 3)
    # scores 3, 2, 2, 2, 1, hits F, T, F, T, T, 4 positives (one never predicted): after 3:
    # P 0, R 0; after 2: P 2/4, R 2/4; after 1: P 3/5, R 3/4. Envelope at R 1/2 and 3/4: 3/5
    # (the later point is higher): AP = 1/2·3/5 + 1/4·3/5 = 0.45.
    assert average_precision([3, 2, 2, 2, 1], [False, True, False, True, True], 4) == pytest.approx(0.45)
    # int64 scores at the ends of the range are ranked exactly (no negation)
    big = np.iinfo(np.int64)
    assert average_precision(np.array([big.min, big.max]), [False, True], 1) == 1.0
    assert average_precision([], [], 3) == 0.0 and average_precision([1], [False], 0) is None


# Two streams, classes 0..3 (class 3 has no start, class 2 no prediction). Times in s.
#   stream A starts: class 0 at 1.0, class 1 at 5.0, class 0 at 8.0
#   stream B starts: class 2 at 2.0, class 0 at 3.0, class 0 at 3.4
# predictions (stream, t, class, score), highest score first:
#   p1 A 1.15 c0 90   0.15 from A's 1.0
#   p2 A 1.30 c0 80   0.30 from A's 1.0: the duplicate (1.0 is taken by p1 when both qualify)
#   p3 B 3.25 c0 70   0.25 from 3.0, 0.15 from 3.4: takes the nearest, 3.4
#   p4 A 5.10 c0 60   the wrong class: the start at 5.0 is class 1 (c0 starts 4.1 / 2.9 away)
#   p5 B 3.50 c0 55   0.10 from 3.4 (taken by p3), 0.50 from 3.0: a hit only below offset 1 s
#                     (had p3 taken 3.0, p5 would be one at 0.5 s: the nearest rule matters)
#   p6 A 5.60 c1 50   0.60 from A's class 1 start: a hit at 1 s only
#   p7 A 7.70 c0 40   0.30 from A's 8.0
#   p8 B 2.10 c3 30   class 3 has no start: in no AP
S_US = 1_000_000
STARTS = [[(1 * S_US, 0), (5 * S_US, 1), (8 * S_US, 0)],
          [(2 * S_US, 2), (3 * S_US, 0), (3_400_000, 0)]]
PREDICTIONS = [[(1_150_000, 0, 90), (1_300_000, 0, 80), (5_100_000, 0, 60), (5_600_000, 1, 50),
                (7_700_000, 0, 40)],
               [(3_250_000, 0, 70), (3_500_000, 0, 55), (2_100_000, 3, 30)]]


def test_point_level_ap_of_action_starts_worked_out_by_hand():
    streams = list(zip(STARTS, PREDICTIONS))
    # class 0: 4 starts; its predictions in score order p1 p2 p3 p4 p5 p7 (distinct scores,
    # one point each). Hits per offset (distance strictly below the offset):
    #   0.1 s: none (p1 0.15, p3 0.15, p5 0.10 is not below 0.1, p7 0.30)      AP 0
    #   0.2 s: p1, p3 -> 1 0 1 0 0 0: P 1, 1/2, 2/3, 1/2, 2/5, 1/3 at R 1/4, 1/4, 1/2, ...
    #          envelope 1 at R 1/4, 2/3 at R 1/2: AP = 1/4·1 + 1/4·2/3 = 5/12
    #   0.5 s: p1, p3, p7 (p2 duplicate, p5: 3.0 is 0.5 away, not below) -> 1 0 1 0 0 1:
    #          P 1 (R 1/4), 2/3 (R 1/2), 3/6 (R 3/4); envelope 1, 2/3, 1/2:
    #          AP = 1/4 + 1/4·2/3 + 1/4·1/2 = 13/24
    #   1.0 s: p1, p3, p5 (3.0 at 0.5), p7 -> 1 0 1 0 1 1: P 1 (R 1/4), 2/3 (R 1/2), 3/5
    #          (R 3/4), 4/6 (R 1); envelope 1, 2/3, 2/3, 2/3: AP = 1/4 + 3/4·2/3 = 3/4
    # class 1: 1 start, p6 0.60 away: AP 0, 0, 0, 1. class 2: 1 start, no prediction: AP 0.
    expected_c0 = [0.0, 5 / 12, 13 / 24, 3 / 4]
    for offset_s, c0, c1 in zip((0.1, 0.2, 0.5, 1.0), expected_c0, (0, 0, 0, 1)):
        ap = action_start_ap(streams, 4, int(offset_s * S_US))
        assert set(ap) == {0, 1, 2}   # class 3 has no start
        assert ap[0] == pytest.approx(c0) and ap[1] == c1 and ap[2] == 0.0
    # p-mAP over classes 0, 1, 2: 0; 5/36 = 0.1389; 13/72 = 0.1806; (3/4 + 1)/3 = 0.5833
    got = action_start_pmap(streams, ["a", "b", "c", "d"], (0.1, 0.2, 0.5, 1.0))
    assert got["map"] == [0.0, 0.1389, 0.1806, 0.5833] and got["predictions"] == 8
    assert got["ap"] == {"a": [0.0, 0.4167, 0.5417, 0.75], "b": [0.0, 0.0, 0.0, 1.0],
                         "c": [0.0, 0.0, 0.0, 0.0]}


def test_predicted_starts_and_ground_truth_starts():
    triggers = [{"t_us": 10, "kind": "early", "classes": [2, 0], "v": [900, 100]},
                {"t_us": 12, "kind": "final", "class": 1, "crossed": [0, 1], "v": [700, 800]}]
    assert predicted_starts(triggers, "final") == [(12, 1, 800)]
    assert predicted_starts(triggers, "early") == [(10, 2, 900)]
    assert action_starts(SEGMENTS) == [(1 * S, 2), (6 * S, 5)]


def test_step_labels_take_the_segment_a_bin_starts_in():
    # t0 = 1 ms, 2 ms bins: steps start at 1, 3, 5, 7, 9, 11 ms. Action 0 [2, 7) ms holds the
    # starts 3 and 5 (7 is its end, excluded); action 1 [7, 9.001) ms holds 7 and 9; the idle
    # segment none.
    segments = [Segment(0, 2000, -1, "idle"), Segment(2000, 7000, 0, "action"),
                Segment(7000, 9001, 1, "action"), Segment(9001, 20_000, -1, "idle")]
    assert step_labels(segments, 6, 1000, 2000).tolist() == [-1, 0, 0, 1, 1, -1]
    assert step_labels(segments, 2, 1000, 2000).tolist() == [-1, 0]   # a run cut short


def test_per_step_map_on_a_score_table_worked_out_by_hand():
    labels = np.array([0, 0, -1, 1, 1, -1])
    scores = np.array([[5, 0, 1], [3, 0, 2], [3, 0, 3], [3, 7, 4], [0, 0, 5], [5, 0, 6]])
    # class 0 (positives steps 0, 1): score 5 (steps 0, 5): 1 hit of 2, P 1/2, R 1/2; score 3
    # (steps 1, 2, 3): 2 of 5, P 2/5, R 1; score 0: 2 of 6, P 1/3, R 1. Envelope 1/2, 2/5:
    # AP = 1/2·1/2 + 1/2·2/5 = 0.45.
    # class 1 (positives 3, 4): score 7 (step 3): P 1, R 1/2; score 0 (all 6): P 2/6, R 1:
    # AP = 1/2 + 1/2·1/3 = 2/3. class 2: no positive step, in no mean.
    # mAP = (0.45 + 2/3)/2 = 0.5583
    got = per_step_map(scores, labels, ["a", "b", "c"])
    assert got == {"steps": 6, "positive_steps": 4, "map": 0.5583, "ap": {"a": 0.45, "b": 0.6667}}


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


def test_evaluate_streams_online_detection_worked_out_by_hand(hand_streams, tmp_path, capsys):
    """The hand trigger's test stream t0 (schedule above; ``v_c = 512·n_c`` at a burst's
    steps, 0 elsewhere: tests/test_stream.py ``TEST_BURSTS``), through the command."""
    from eevact.cli import main

    s = _evaluate(hand_streams, tmp_path / "o", "--grace-s", "0.05",
                  "--offsets-s", "0.2", "0.1", "0.01", "0.005")   # sorted by the command
    # Starts: class 0 at 40 ms, class 2 at 300 ms, class 1 at 440 ms.
    # Final triggers (t ms, class, v): (48, 0, 1024), (118, 0, 1024), (208, 2, 1024),
    # (312, 1, 1536). Class 0: 48 is 8 ms from 40 (a hit from 10 ms on), 118 the duplicate (a
    # false positive at every offset; tied with 48, so one point: P 1/2 at R 1): AP 1/2 from
    # 10 ms, 0 at 5 ms. Class 2: 208 is 92 ms from 300: AP 1 from 0.1 s. Class 1: 312 is 128
    # ms from 440: AP 1 at 0.2 s. p-mAP at 5, 10, 100, 200 ms: 0, 1/6, (1/2 + 1)/3 = 1/2,
    # (1/2 + 1 + 1)/3 = 5/6.
    # Early triggers' top-1 (t ms, class, v): (44, 0, 1024), (114, 0, 1024), (164, 1, 1024),
    # (204, 2, 1024), (310, 1, 1536). Class 0: 44 is 4 ms from 40: AP 1/2 at every offset
    # (114 the tied duplicate). Class 1: 310 (130 ms from 440, the higher score, first) and
    # 164 (276 ms): AP 0 below 0.2 s, then 310 hits and 164 is a false positive ranked
    # below it: AP 1. Class 2: 204 is 96 ms from 300: AP 1 from 0.1 s. p-mAP: 1/6, 1/6, 1/2, 5/6.
    pm = s["action_start_pmap"]
    assert pm["offsets_s"] == [0.005, 0.01, 0.1, 0.2] and pm["starts"] == 3
    assert pm["final"] == {"predictions": 4, "map": [0.0, 0.1667, 0.5, 0.8333],
                           "ap": {"left": [0.0, 0.5, 0.5, 0.5], "right": [0.0, 0.0, 0.0, 1.0],
                                  "still": [0.0, 0.0, 1.0, 1.0]}}
    assert pm["early_top1"] == {"predictions": 5, "map": [0.1667, 0.1667, 0.5, 0.8333],
                                "ap": {"left": [0.5, 0.5, 0.5, 0.5], "right": [0.0, 0.0, 0.0, 1.0],
                                       "still": [0.0, 0.0, 1.0, 1.0]}}
    # Per step (300 steps; step k's bin starts at 2k ms): positives class 0 steps 20..49 (30),
    # class 2 150..199 (50), class 1 220..259 (40).
    #  class 0: 1024 at 21..40 (all positive) and 56..60: 20 hits of 25, P 4/5, R 2/3; then 0
    #    everywhere else: P 30/300, R 1. AP = 2/3·4/5 + 1/3·1/10 = 17/30 = 0.5667
    #  class 1: 1536 at 154..156 and 1024 at 81, 82 (all negative: P 0, R 0); 512 at
    #    226..255 (all positive): 30 of 35, P 6/7, R 3/4; 0: P 40/300, R 1.
    #    AP = 3/4·6/7 + 1/4·2/15 = 71/105 = 0.6762
    #  class 2: 1024 at 101..103 (background) and 154..174 (positive): 21 of 24, P 7/8,
    #    R 21/50; 0: P 50/300, R 1. AP = 21/50·7/8 + 29/50·1/6 = 0.4642
    #  mAP = (17/30 + 71/105 + 0.46417)/3 = 0.5690
    assert s["per_step_map"] == {"steps": 300, "positive_steps": 120, "map": 0.569,
                                 "ap": {"left": 0.5667, "right": 0.6762, "still": 0.4642}}
    md = (tmp_path / "o" / "streams.md").read_text()
    assert "## Measured as online action detection" in md and "| 0.2 s | 83.3 % | 83.3 % |" in md
    assert "| 0.005 s | 0.0 % | 16.7 % |" in md and "**56.9 %** over 300 steps" in md
    assert "| right | 0.0 % / 0.0 % / 0.0 % / 100.0 % | 67.6 % |" in md
    assert "per-step mAP 56.9 %" in capsys.readouterr().out
    from eevact.trigger import stream_cli, stream_metrics
    assert stream_cli.START_OFFSETS_S == stream_metrics.START_OFFSETS_S   # --offsets-s's default
    for bad in (["--offsets-s", "0"], ["--offsets-s", "0.1", "nan"], ["--offsets-s", "inf"]):
        assert main(["evaluate-streams", str(hand_streams / "trig.h5"), "--streams",
                     str(hand_streams / "streams"), "--out", str(tmp_path / "bad"), *bad]) == 2
        err = capsys.readouterr().err
        assert "--offsets-s must be positive and finite" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "bad").exists()
