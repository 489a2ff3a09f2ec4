"""`eevact calibrate-trigger`: each candidate's scores against a direct loop over the IR's
trigger rule (for a plain readout and one that leaks, has biases and a start-up), the
documented choice among them, a leaky biased readout with its start-up worked out by hand,
the rest floor from idle streams, and the calibrated artifact, whose trigger run whole on
the training split scores as the command recorded."""
import dataclasses
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from eevact.cli import export_lava_main, main
from eevact.deploy.artifact import read_artifact, write_artifact
from eevact.quantize.ir import LIReadout
from eevact.trigger.calibrate import TriggerRule, apply_trigger, calibrate

sys.path.insert(0, str(Path(__file__).parent))
from test_stream import hand_net, write_hand_streams  # noqa: E402

T, N, n = 120, 42, 3
RULE = TriggerRule(early_hit=0.7, final_hit=0.7, coverage=0.3, top_k=1, rest_steps=5)


def _input():
    """dv = 4095 and no bias: the membrane is exactly 64·a. Recording r (class r % 3) is
    quiet until 10 + r % 17; a rival class gets a 10-step burst of strength 2..5 first,
    then the recording's own class strength 4..8 to the end: a low early level catches the
    rival, a high one only the strong recordings."""
    a = np.zeros((T, N, n), dtype=np.int32)
    labels = np.arange(N) % n
    for r in range(N):
        onset = 10 + r % 17
        a[onset - 6:onset + 4, r, (labels[r] + 1) % n] = 2 + r % 4
        a[onset:, r, labels[r]] = 4 + r % 5
    lengths = T - (np.arange(N) % 9) * 5
    return a, labels, lengths


def _loop(a, length, vth_early, vth_mean, early_on, mean_on, rest, M_rest, node=None):
    """The IR's rule (quantize/ir.py, LIReadout) for one recording, step by step; the
    membrane ``v = sign(v)·((|v|·(4096 − dv)) >> 12) + (a << 6) + bias`` from ``v_init``
    (``node``; without it ``dv = 4095``, no bias, ``v_init = 0``: ``v = 64·a``), ``S`` from 0
    and ``M`` from ``M_rest`` (a trigger starts as it restarts); the first early event
    (step, Top-1 class) and the first final event (step, class)."""
    keep = [1] * n if node is None else [4096 - int(d) for d in node.dv]
    bias = [0] * n if node is None else [int(b) for b in node.bias]
    v = [0] * n if node is None else [int(x) for x in np.broadcast_to(node.v_init, (n,))]
    S, M, armed, sent, q = [0] * n, M_rest, 1, 0, 0
    first_early = first_final = None
    for t in range(length):
        v = [(1 if x >= 0 else -1) * ((abs(x) * k) >> 12) + 64 * int(y) + b
             for x, k, y, b in zip(v, keep, a[t], bias)]
        S = [s + x for s, x in zip(S, v)]
        M += vth_mean
        over = [x > vth_early * 64 for x in v]
        early = [o and early_on and armed and not sent for o in over]
        final = [mean_on and armed and s > M for s in S]
        if any(early) and first_early is None:
            first_early = (t, max(range(n), key=lambda c: (v[c], -c)))
        if any(final) and first_final is None:
            first_final = (t, max((c for c in range(n) if final[c]), key=lambda c: (v[c], -c)))
        sent = sent or any(early)
        q = 0 if any(over) or any(final) else min(q + 1, rest)
        if any(final):
            armed, q, S, M = 0, 0, [0] * n, M_rest
        elif q == rest:
            armed, sent, S, M = 1, 0, [0] * n, M_rest
    return first_early, first_final


# Two readouts for the rule: without leak, bias or start-up (v = 64·a), and one that leaks
# (dv ≠ 4095), has a bias per class and the quantizer's start-up for a pipeline latency of 3
# (v_init, and S_init, M_init, which a trigger does not use: it starts as it restarts).
PLAIN = dict(dv=np.full(n, 4095), bias=np.zeros(n, dtype=np.int64))
LEAKY = dict(dv=np.array([1024, 2048, 3072]), bias=np.array([40, -30, 0]),
             v_init=np.array([-500, 400, 0]), S_init=np.array([300, -200, 0]), M_init=-900)


@pytest.mark.parametrize("params, latency", [(PLAIN, 0), (LEAKY, 3)], ids=["plain", "leaky"])
def test_every_candidate_scored_as_a_direct_loop_says_and_the_lowest_good_one_chosen(params, latency):
    a, labels, lengths = _input()
    node = LIReadout(n, **params, vth_early=1, vth_mean=300)
    result = calibrate(node, a, labels, lengths, RULE, latency=latency, startup=latency > 0)
    early = result["early"]["curve"]
    assert len(early) >= 4
    for row in early:
        firsts = [_loop(a[:, r], lengths[r], row["level"], 1 << 23, True, False, 5, 0, node)[0]
                  for r in range(N)]
        crossed = [(f, labels[r]) for r, f in enumerate(firsts) if f is not None]
        assert row["coverage"] == round(len(crossed) / N, 4)
        assert row["hit"] == (round(np.mean([c == y for (_, c), y in crossed]), 4) if crossed else 0)
    good = [r for r in early if r["coverage"] >= 0.3 and r["hit"] >= 0.7]
    assert good and result["vth_early"] == good[0]["level"] and result["early"]["met"]
    assert any(r["hit"] < 0.7 for r in early)  # the choice was not trivial

    final = result["final"]["curve"]
    assert {r["evidence_steps"] for r in final} == {0, 25, 50, 100, 200}
    for row in final[::7]:
        M_rest = row["level"] * row["evidence_steps"]
        firsts = [_loop(a[:, r], lengths[r], result["vth_early"], row["level"], True, True, 5, M_rest,
                        node)[1] for r in range(N)]
        fired = [(f, labels[r]) for r, f in enumerate(firsts) if f is not None]
        assert row["coverage"] == round(len(fired) / N, 4), row
        if fired:
            assert row["hit"] == round(np.mean([c == y for (_, c), y in fired]), 4), row
            assert row["latency_steps"] == float(np.median([t for (t, _), _ in fired]))
    met = [r for r in final if r["coverage"] >= 0.3 and r["hit"] >= 0.7]
    assert met, "no candidate meets the final targets: the input is too hard for the test"
    # per window the lowest good level; over windows the quickest of those
    per_window = {}
    for r in met:
        per_window.setdefault(r["evidence_steps"], r)
    best = min(per_window.values(), key=lambda r: (r["latency_steps"], r["level"]))
    assert (result["vth_mean"], result["evidence_steps"]) == (best["level"], best["evidence_steps"])
    assert result["M_rest"] == best["level"] * best["evidence_steps"]


def test_given_levels_are_kept_and_scored():
    a, labels, lengths = _input()
    node = LIReadout(n, dv=np.full(n, 4095), bias=np.zeros(n, dtype=np.int64), vth_early=1, vth_mean=1)
    result = calibrate(node, a, labels, lengths, RULE, vth_early=4, vth_mean=300, evidence_steps=10)
    assert (result["vth_early"], result["vth_mean"], result["M_rest"]) == (4, 300, 3000)
    assert result["early"]["chosen_by"] == result["final"]["chosen_by"] == "user"
    firsts = [_loop(a[:, r], lengths[r], 4, 300, True, True, 5, 3000)[1] for r in range(N)]
    fired = [(f, labels[r]) for r, f in enumerate(firsts) if f is not None]
    assert result["final"]["coverage"] == round(len(fired) / N, 4) and fired


def test_a_leaky_biased_readout_with_its_start_up_worked_out_by_hand():
    """Trigger steps by hand for a readout that leaks, has biases and the quantizer's start-up
    for a pipeline latency L = 3; the levels given (vth_early 30: compared with 30 << 6 =
    1920; vth_mean 1400; W = 1: M_rest = 1400), rest after 4 quiet steps, Top-1."""
    from eevact.quantize.startup import start_state
    from eevact.trigger.calibrate import replay, with_levels

    # keep = 4096 − dv: 2048 (v halves each step) for classes 0, 1, 1024 (v/4) for class 2.
    # The start that lands on v = 0 at step L − 1 = 2 under v' = decay(v) + bias:
    #   class 0, bias 100: decay(v) = 0 − 100 -> v = −200; decay = −300 -> −600; decay =
    #     −700 -> v_init = −1400; path −600, −200, 0; S_init = −Σ path = 800
    #   class 1, bias −60: 120, 360, v_init = 840; path 360, 120, 0; S_init = −480
    #   class 2, bias 0: 0. M_init = −vth_mean·L = −4200.
    assert start_state(100, 2048, 3) == (-1400, [-600, -200, 0])
    assert start_state(-60, 2048, 3) == (840, [360, 120, 0])
    node = LIReadout(3, dv=np.array([2048, 2048, 3072]), bias=np.array([100, -60, 0]),
                     vth_early=1, vth_mean=1400, v_init=np.array([-1400, 840, 0]),
                     S_init=np.array([800, -480, 0]), M_init=-4200)
    T = 10
    a = np.zeros((T, 3, 3), dtype=np.int32)
    a[5:, 0, 0] = 20                    # recording 0, class 0: 1280 per step from step 5
    a[5, 1, 1], a[5:, 1, 2] = 45, 30    # recording 1, class 2: a pulse of class 1 first
    labels, lengths = np.array([0, 2, 1]), np.array([10, 7, 10])   # recording 2: no input
    rule = TriggerRule(early_hit=0.5, final_hit=0.5, coverage=0.5, top_k=1, rest_steps=4)
    # Recording 0 (the trigger starts with S = 0, M = M_rest = 1400, q = 0, armed):
    #   v0: −600, −200, 0, 100, 150 (decay(100) + 100), 1455 (75 + 1280 + 100),
    #       2107 (727 + 1380), 2433 (1053 + 1380)
    #   v1: 360, 120, 0, −60, −90, −105, −112, −116;  v2: 0
    #   t0..t2: S1 = 360, 480, 480 against M = 2800, 4200, 5600; quiet, q = 1, 2, 3
    #   t3: q = 4: at rest, S = 0, M = 1400; t4, t5: quiet (1455 ≤ 1920), at rest again
    #   t6: 2107 > 1920: the early event, Top-1 class 0 (a hit); S0 = 2107 ≤ M = 2800
    #   t7: S0 = 2107 + 2433 = 4540 > M = 4200: the final event, class 0 (right)
    # Recording 1: as recording 0 to t4 (class 2 at 0), then
    #   t5: v = (175, 2775 = −45 + 2880 − 60, 1920): class 1 over (class 2 at the level is
    #       not over it): the early event, Top-1 class 1 (a miss); S = (175, 2775, 1920) ≤ 2800
    #   t6: v = (187, 1327, 2400 = 480 + 1920): S = (362, 4102, 4320), M = 4200: the final
    #       event for class 2 alone (right), at step 6 < its length 7
    # Recording 2: v0 → 199, v1 → −120, never over the early level; S restarts at every
    #   quiet step from t3, and S1 ≤ 480 < M before: no event.
    v = replay(with_levels(node, 30, 1400, True, True, 4, 3, True, 1400), a)
    assert v["v"][:8, 0].tolist() == [[-600, 360, 0], [-200, 120, 0], [0, 0, 0], [100, -60, 0],
                                      [150, -90, 0], [1455, -105, 0], [2107, -112, 0], [2433, -116, 0]]
    assert v["v"][5:7, 1].tolist() == [[175, 2775, 1920], [187, 1327, 2400]]
    assert [np.flatnonzero(v["early"][:, r].any(axis=1)).tolist()[:1] for r in range(3)] == [[6], [5], []]
    assert [np.flatnonzero(v["mean"][:, r].any(axis=1)).tolist()[:1] for r in range(3)] == [[7], [6], []]
    assert v["early"][5, 1].tolist() == [0, 1, 0] and v["mean"][6, 1].tolist() == [0, 0, 1]

    # early: 2 of 3 cross, 1 of them (recording 0) with the class; final: 2 of 3, both
    # right, at steps 7 and 6 (median 6.5: steps from the recording's first step, the
    # pipeline's 3 included)
    result = calibrate(node, a, labels, lengths, rule, vth_early=30, vth_mean=1400,
                       evidence_steps=1, latency=3, startup=True)
    assert (result["early"]["hit"], result["early"]["coverage"]) == (0.5, 0.6667)
    assert (result["final"]["hit"], result["final"]["coverage"]) == (1.0, 0.6667)
    assert result["final"]["latency_steps"] == 6.5 and result["M_rest"] == 1400
    assert result["early"]["met"] and result["final"]["met"]
    # a trigger starts as it restarts whatever the pipeline's latency: the same scores
    assert calibrate(node, a, labels, lengths, rule, vth_early=30, vth_mean=1400,
                     evidence_steps=1) == result
    # ... and the case tells: with the start-up's S_init, M_init the first step has
    # S = (200, −120, 0) > M = −2800 in every class, a final event at step 0 in every
    # recording, class 1 (the highest v, 360): 1 right of 3
    kept = dataclasses.replace(with_levels(node, 30, 1400, True, True, 4, 3, True, 1400),
                               S_init=node.S_init, M_init=node.M_init)
    assert replay(kept, a)["mean"][0].tolist() == [[1, 1, 1]] * 3
    # without arming the readout keeps the start-up, M_init in step with vth_mean
    plain = with_levels(node, 30, 1000, True, True, 0, 3, True)
    assert plain.M_init == -3000 and plain.S_init.tolist() == [800, -480, 0]
    assert plain.v_init.tolist() == [-1400, 840, 0]


def test_the_rest_floor_is_the_highest_settled_idle_membrane_of_the_training_streams(tmp_path):
    """The hand trigger of tests/test_stream.py (``v_c = 512·n_c``: n_c pixels of class c)."""
    from eevact.eventdata.streams import Segment
    from eevact.trigger.calibrate import rest_floor_from_streams

    # train stream (700 steps of 2 ms): idle [0, 1200) ms, action [1200, 1400) ms. The settled
    # idle steps are ceil(250 ms / 2 ms) = 125 .. 599 (475 steps): class 1 at 512 at step 502
    # (the second window of 500 steps) is the highest; class 2 at 1024 at step 124 is still
    # settling, class 0 at 1536 is in the action. A test stream's idle 1536 is not counted.
    idle_then_action = [Segment(0, 1_200_000, -1, "idle"), Segment(1_200_000, 1_400_000, 0, "action")]
    write_hand_streams(tmp_path / "streams", [
        ("r", "train", [(2, 2, [124]), (1, 1, [502]), (0, 3, range(620, 631))], 700, idle_then_action),
        ("t", "test", [(0, 3, range(300, 310))], 700, idle_then_action)])
    floor = rest_floor_from_streams(hand_net(), tmp_path / "streams", progress=False)
    assert floor == {"source": "idle segments of the train streams", "streams": 1, "steps": 475,
                     "quantile": 1.0, "settle_us": 250_000, "v": 512}
    # the early candidates start above the floor: (321 >> 6) + 1 = 6 (4 without it)
    a, labels, lengths = _input()
    node = LIReadout(n, **PLAIN, vth_early=1, vth_mean=300)
    levels = [r["level"] for r in calibrate(node, a, labels, lengths, RULE, vth_mean=300,
                                            rest_floor={"v": 321})["early"]["curve"]]
    assert min(levels) == 6
    assert min(r["level"] for r in calibrate(node, a, labels, lengths, RULE, vth_mean=300)["early"]["curve"]) == 4


def test_rule_parameters_are_checked():
    from eevact.errors import InputError
    with pytest.raises(InputError, match="--early-hit must be a fraction"):
        TriggerRule(early_hit=1.5).check(3)
    with pytest.raises(InputError, match="--top-k must be in 1..3"):
        TriggerRule(top_k=4).check(3)
    with pytest.raises(InputError, match="--rest-steps must be in 1..65535"):
        TriggerRule(rest_steps=0, top_k=2).check(3)


def _scores(net, data, kind: str, top_k: int = 1) -> dict:
    """The first ``kind`` ("early" or "mean") event of ``net``'s readout in each training
    recording, run whole by the reference, scored in a loop: early, a hit when the class is
    among the ``top_k`` highest membranes there; mean, when it is the class of the highest
    membrane among those that crossed. ``hit`` over the recordings with an event,
    ``coverage`` over all (both rounded to 4 places), ``median_step`` of the first events."""
    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.events import Encoding
    from eevact.sim.reference import run_reference

    frames, labels, lengths = collate_padded(list(EventDataset(data, "train", Encoding.from_dict(net.encoding))))
    out = run_reference(net, frames, count_synops=False).readout
    v, fired = out["v"].numpy(), out[kind].numpy()
    hits, steps = [], []
    for r, (label, length) in enumerate(zip(labels.tolist(), lengths.tolist())):
        t = next((t for t in range(length) if fired[t, r].any()), None)
        if t is None:
            continue
        classes = range(v.shape[2])
        if kind == "early":
            hit = label in sorted(classes, key=lambda c: (-v[t, r, c], c))[:top_k]
        else:
            hit = label == max((c for c in classes if fired[t, r, c]), key=lambda c: (v[t, r, c], -c))
        hits.append(hit)
        steps.append(t)
    return {"crossed": len(hits), "hit": round(float(np.mean(hits)), 4) if hits else 0.0,
            "coverage": round(len(hits) / len(labels), 4),
            "median_step": float(np.median(steps)) if steps else None}


def test_calibrate_trigger_command_writes_a_trigger_artifact(active_tiny_model, tmp_path, capsys):
    root, data, model_path, model, encoding = active_tiny_model
    plain = tmp_path / "net.h5"
    assert export_lava_main([str(model_path), "--out", str(plain)]) == 0
    out = tmp_path / "trig.h5"
    assert main(["calibrate-trigger", str(plain), "--data", str(data), "--out", str(out),
                 "--rest-steps", "40", "--top-k", "3"]) == 0
    printed = capsys.readouterr().out
    assert "early level" in printed and "zero input" in printed
    net = read_artifact(out)
    ro = net.nodes[net.output_name]
    trigger = net.metadata["trigger"]
    assert ro.rest_steps == 40 and ro.early_on == ro.mean_on == 1 and trigger["top_k"] == 3
    assert (ro.vth_early, ro.vth_mean, ro.M_rest) == (trigger["vth_early"], trigger["vth_mean"],
                                                      trigger["M_rest"])
    assert ro.M_init == ro.M_rest and not np.asarray(ro.S_init).any()
    assert trigger["rule"]["recordings"] == 12 and trigger["rest_floor"]["source"] == "zero input"
    assert ro.vth_early << 6 > trigger["rest_floor"]["v"]
    assert out.with_suffix(".calibration.png").stat().st_size > 0
    # the rest of the network is the exported one, the readout's start-up membrane kept
    before = read_artifact(plain)
    assert [k for k in before.nodes] == [k for k in net.nodes]
    assert json.dumps(before.encoding) == json.dumps(net.encoding)
    assert np.array_equal(ro.v_init, before.nodes[net.output_name].v_init)

    # the written trigger run whole by the reference on the training split: the chosen
    # levels' scores as the calibration defines them (early: its final trigger off)
    early = _scores(dataclasses.replace(net, nodes={**net.nodes, net.output_name:
                                                    dataclasses.replace(ro, mean_on=0)}),
                    data, "early", top_k=3)
    final = _scores(net, data, "mean")
    assert early["crossed"] > 0 and final["crossed"] > 0
    assert (trigger["early"]["hit"], trigger["early"]["coverage"]) == (early["hit"], early["coverage"])
    assert (trigger["final"]["hit"], trigger["final"]["coverage"]) == (final["hit"], final["coverage"])
    assert trigger["final"]["latency_steps"] == final["median_step"]
    assert (f"early level {ro.vth_early} (rule): hit {100 * early['hit']:.1f} %, coverage "
            f"{100 * early['coverage']:.1f} %") in printed
    assert (f"mean level {ro.vth_mean} (rule): hit {100 * final['hit']:.1f} %, coverage "
            f"{100 * final['coverage']:.1f} %") in printed
    assert main(["calibrate-trigger", str(plain), "--data", str(data), "--out", str(out),
                 "--final-hit", "2"]) == 2
    assert "--final-hit must be a fraction" in capsys.readouterr().err


def test_a_trigger_survives_the_artifact_round_trip(tmp_path, active_tiny_model):
    from eevact.quantize.convert import quantize_checkpoint
    net, _ = quantize_checkpoint(active_tiny_model[2])
    apply_trigger(net, {"vth_early": 77, "vth_mean": 5000, "M_rest": 12345,
                        "rule": {"rest_steps": 9, "top_k": 2}})
    write_artifact(tmp_path / "t.h5", net, report=None)
    back = read_artifact(tmp_path / "t.h5").nodes[net.output_name]
    assert (back.vth_early, back.vth_mean, back.rest_steps, back.M_rest, back.M_init) == \
        (77, 5000, 9, 12345, 12345)


def exported_with_streams(active_tiny_model, tmp_path, **streams):
    """``tmp_path/net.h5``, the tiny model exported, and synthetic streams in
    ``tmp_path/streams`` (``generate_streams(**streams)``, one test subject)."""
    from eevact.eventdata.streams import generate_streams

    plain = tmp_path / "net.h5"
    assert export_lava_main([str(active_tiny_model[2]), "--out", str(plain)]) == 0
    return plain, generate_streams(tmp_path / "streams", test_subjects=1, **streams)


def test_calibrate_trigger_idle_takes_the_rest_floor_from_the_streams(active_tiny_model, tmp_path, capsys):
    """``--idle STREAMS``: the rest floor is the idle streams' (the function behind it is
    worked by hand above), recorded and printed as such, and the early level the command
    chooses lies above it."""
    from eevact.trigger.calibrate import rest_floor_from_streams

    data = active_tiny_model[1]
    plain, streams = exported_with_streams(active_tiny_model, tmp_path, seed=1, n_subjects=2,
                                           duration_s=10.0, gap_s=(1.0, 1.5))
    out = tmp_path / "trig.h5"
    assert main(["calibrate-trigger", str(plain), "--data", str(data), "--out", str(out),
                 "--idle", str(streams), "--rest-steps", "40"]) == 0
    printed = capsys.readouterr().out
    floor = rest_floor_from_streams(read_artifact(plain), streams, progress=False)
    assert floor["source"] == "idle segments of the train streams" and floor["steps"] > 100
    net = read_artifact(out)
    assert net.metadata["trigger"]["rest_floor"] == floor
    assert f"rest floor {floor['v']} (idle segments of the train streams)" in printed
    assert net.nodes[net.output_name].vth_early << 6 > floor["v"]
