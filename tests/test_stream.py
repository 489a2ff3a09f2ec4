"""`eevact stream`: windows of frames equal the whole recording's encoding, trigger events are
named as documented, the reference and Lava (fed through its Injector) trigger identically
on the start of a stream (membranes at every step, several triggers, re-armed), and
interruptions and bad files leave valid output.
Through the command line, on a hand-made trigger whose schedule is worked out by hand
(:func:`hand_net`): ``--backend lava``, ``--format``, ``--window-steps``, ``--segments``."""
import json
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.deploy.artifact import write_artifact
from eevact.eventdata.camera import open_event_file
from eevact.eventdata.events import Encoding, encode
from eevact.eventdata.streams import render_stream, segments_path, write_segments
from eevact.quantize.convert import quantize_checkpoint
from eevact.trigger.calibrate import apply_trigger
from eevact.sim.reference import ReferenceStream
from eevact.trigger.stream import (READOUT_FILE, SUMMARY_FILE, TRIGGERS_FILE, WindowStats,
                                   frame_windows, stream_events, trigger_events)

sys.path.insert(0, str(Path(__file__).parent))
# one error line, exit 2, nothing written (every command's check of its input)
from test_output_paths import _fails_naming as _fails  # noqa: E402

SHORT = dict(gap_s=(0.3, 0.5), action_us=(400_000, 500_000))


def _stream(path, seconds=3.2, seed=3, subject=1):
    events, segments = render_stream(seed, subject, 0, int(seconds * 1e6), (128, 128), **SHORT)
    np.save(path, events)
    write_segments(segments_path(path), segments)
    return events, segments


def test_windows_are_the_whole_recordings_encoding(tmp_path):
    events, _ = _stream(tmp_path / "s.npy", seconds=4.0)
    enc = Encoding((128, 128), (128, 128), 4)
    # the events in uneven chunks, windows of an odd length
    half = events.size // 2
    cuts = [0, 1, 777, half, events.size]
    chunks = [events[a:b] for a, b in zip(cuts, cuts[1:])]
    stats = WindowStats()
    windows = list(frame_windows(iter(chunks), enc, 37, stats))
    t0 = int(events["t"][0]) // 2000 * 2000
    whole, _ = encode(events, enc, duration_us=int(events["t"][-1]) + 1 - t0, t0_us=t0)
    assert [w.shape[0] for w in windows[:-1]] == [37] * (len(windows) - 1)
    assert np.array_equal(np.concatenate(windows), whole) and whole.sum() > 10_000
    assert stats.events == events.size and stats.late == 0
    # a fixed length pads with empty bins; events out of order are dropped and counted
    padded = np.concatenate(list(frame_windows(iter(chunks), enc, 50, steps=whole.shape[0] + 30)))
    assert np.array_equal(padded[:whole.shape[0]], whole) and not padded[whole.shape[0]:].any()
    late = WindowStats()
    list(frame_windows(iter([events[half:], events[:100]]), enc, 50, late))
    assert late.late == 100 and late.events == events.size - half + 100


def test_trigger_events_are_named_as_documented():
    v = torch.tensor([[[5, 9, 1]], [[7, 2, 8]], [[0, 0, 0]]])
    early = torch.tensor([[[0, 1, 0]], [[0, 0, 0]], [[0, 0, 0]]])
    mean = torch.tensor([[[0, 0, 0]], [[1, 0, 1]], [[0, 0, 0]]])
    events = trigger_events({"v": v, "early": early, "mean": mean}, 10, 1000, 2000,
                            ["a", "b", "c"], 2, 64)
    assert events == [
        {"t_us": 1000 + 11 * 2000, "step": 10, "kind": "early", "classes": [1, 0], "names": ["b", "a"],
         "over": [1], "v": [9, 5], "level": 64},
        {"t_us": 1000 + 12 * 2000, "step": 11, "kind": "final", "class": 2, "name": "c",
         "crossed": [0, 2], "v": [7, 8]}]


@pytest.fixture(scope="module")
def trigger_net(active_tiny_model, tmp_path_factory):
    """The tiny model's network as a trigger on a short stream with several actions, its
    levels set from the membranes the reference computes on that stream (so that it fires)."""
    root, data, model_path, model, encoding = active_tiny_model
    tmp = tmp_path_factory.mktemp("stream")
    events, segments = _stream(tmp / "s.npy")
    net, _ = quantize_checkpoint(model_path)
    frames = np.concatenate(list(frame_windows(open_event_file(tmp / "s.npy").chunks(), encoding, 50)))
    v = ReferenceStream(net, 1, count_synops=False).feed(frames[:, None]).readout["v"][:, 0].numpy()
    top = v.max(axis=1)
    apply_trigger(net, {"vth_early": int(np.quantile(top, 0.8)) >> 6,
                        "vth_mean": int(np.quantile(top, 0.6)), "M_rest": 0,
                        "rule": {"rest_steps": 15, "top_k": 3}})
    write_artifact(tmp / "trig.h5", net, report=None)
    return net, tmp, segments, model_path


def test_reference_and_lava_trigger_identically_on_a_stream(trigger_net):
    net, tmp, segments, model_path = trigger_net
    # the stream's first 0.6 s (300 steps: idle, then the first action's first 160 ms): Lava
    # runs this net at a few steps per second
    events = np.load(tmp / "s.npy")
    np.save(tmp / "first.npy", events[events["t"] < 600_000])
    runs = {}
    for backend in ("reference", "lava"):
        out = tmp / backend
        result = stream_events(net, open_event_file(tmp / "first.npy"), out, backend=backend,
                               segments=segments, trace_every=1)
        assert result.finished and (out / "readout.png").stat().st_size > 0
        runs[backend] = ((out / TRIGGERS_FILE).read_text(), np.load(out / READOUT_FILE), result)
    (ref_lines, ref_trace, ref), (lava_lines, lava_trace, lava) = runs["reference"], runs["lava"]
    assert ref.steps == lava.steps == 300
    assert np.array_equal(ref_trace["v"], lava_trace["v"]) and ref_trace["v"].shape == (300, 12)
    assert ref_lines == lava_lines
    events = [json.loads(line) for line in ref_lines.splitlines()]
    kinds = [e["kind"] for e in events]
    # several of each, and the trigger re-armed: an early event after a final one
    assert kinds.count("early") >= 2 and kinds.count("final") >= 2
    assert "early" in kinds[kinds.index("final") + 1:]
    summary = json.loads((tmp / "lava" / SUMMARY_FILE).read_text())
    assert summary["finished"] and summary["early"] == kinds.count("early")


def test_an_interrupted_stream_leaves_whole_lines_and_a_summary(trigger_net):
    net, tmp, segments, model_path = trigger_net
    seen = []

    def stop_at_second(event):
        seen.append(event)
        if len(seen) == 2:
            raise KeyboardInterrupt
    out = tmp / "interrupted"
    with pytest.raises(KeyboardInterrupt):
        stream_events(net, open_event_file(tmp / "s.npy"), out, on_event=stop_at_second)
    lines = (out / TRIGGERS_FILE).read_text().splitlines()
    assert [json.loads(x) for x in lines] == seen
    summary = json.loads((out / SUMMARY_FILE).read_text())
    assert summary["finished"] is False and 0 < summary["steps"] < 1600
    assert (out / "readout.png").stat().st_size > 0 and (out / READOUT_FILE).is_file()


def test_stream_command_and_its_bad_input(trigger_net, tmp_path, capsys):
    import faery

    net, tmp, segments, model_path = trigger_net
    assert main(["stream", str(tmp / "trig.h5"), "--events", str(tmp / "s.npy"),
                 "--out", str(tmp_path / "ok"), "--quiet"]) == 0
    assert "1600 steps" in capsys.readouterr().out
    stream_events(net, open_event_file(tmp / "s.npy"), tmp_path / "ref")
    assert (tmp_path / "ok" / TRIGGERS_FILE).read_text() == (tmp_path / "ref" / TRIGGERS_FILE).read_text()
    # the same stream as a Prophesee DAT file, cut inside its last event
    ev = np.load(tmp / "s.npy")
    fe = np.zeros(ev.size, dtype=faery.EVENTS_DTYPE)
    fe["t"], fe["x"], fe["y"], fe["on"] = ev["t"], ev["x"], ev["y"], ev["p"]
    faery.events_stream_from_array(fe, dimensions=(128, 128)).to_file(tmp_path / "s.dat")
    data = (tmp_path / "s.dat").read_bytes()
    (tmp_path / "cut.dat").write_bytes(data[:-3])
    assert main(["stream", str(tmp / "trig.h5"), "--events", str(tmp_path / "cut.dat"),
                 "--out", str(tmp_path / "cut"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cut.dat: truncated" in err[0] and "byte offset" in err[0]
    lines = (tmp_path / "cut" / TRIGGERS_FILE).read_text().splitlines()
    assert lines and all(json.loads(x) for x in lines)  # what was written stays valid
    assert json.loads((tmp_path / "cut" / SUMMARY_FILE).read_text())["finished"] is False
    # an exported network whose readout is no trigger
    plain = tmp_path / "plain.h5"
    assert main(["export-lava", str(model_path), "--out", str(plain)]) == 0
    capsys.readouterr()
    assert main(["stream", str(plain), "--events", str(tmp / "s.npy"), "--out", str(tmp_path / "p")]) == 2
    assert "not a trigger" in capsys.readouterr().err


def _naive_ap(scores, positive) -> float:
    """All-point interpolated AP the slow way, for a check: at each distinct score ``τ``
    (highest first) the precision and recall of ``score ≥ τ``, each precision replaced by the
    highest at that recall or above, summed over the recall steps."""
    points = []
    for tau in sorted(set(scores.tolist()), reverse=True):
        kept = scores >= tau
        points.append((positive[kept].sum() / positive.sum(), positive[kept].sum() / kept.sum()))
    ap, last = 0.0, 0.0
    for i, (r, _) in enumerate(points):
        ap += (r - last) * max(p for _, p in points[i:])
        last = r
    return ap


def test_evaluate_streams_online_metrics_on_the_tiny_network(trigger_net, tmp_path):
    """``evaluate-streams`` on the tiny network's stream: the per-step mAP is that of every
    step's membranes (``stream --trace-every 1``'s readout) against the segments, by a slow
    AP of its own; the p-mAPs count every trigger and do not fall as the offset grows."""
    from eevact.eventdata.streams import FORMAT

    net, tmp, segments, _ = trigger_net
    root = tmp_path / "streams"
    (root / "streams").mkdir(parents=True)
    np.save(root / "streams" / "s.npy", np.load(tmp / "s.npy"))
    write_segments(root / "streams" / "s.segments.csv", segments)
    (root / "streams.json").write_text(json.dumps(
        {"format": FORMAT, "class_names": list(net.class_names),
         "streams": [{"path": "streams/s.npy", "segments": "streams/s.segments.csv", "split": "test"}]}))
    offsets = ["0.02", "0.05", "0.1", "0.2", "0.5", "1", "3"]
    assert main(["evaluate-streams", str(tmp / "trig.h5"), "--streams", str(root),
                 "--out", str(tmp_path / "out"), "--offsets-s", *offsets]) == 0
    s = json.loads((tmp_path / "out" / "streams.json").read_text())
    events = [json.loads(x) for x in (tmp_path / "out" / "s" / TRIGGERS_FILE).read_text().splitlines()]
    pm = s["action_start_pmap"]
    assert pm["offsets_s"] == [float(o) for o in offsets]
    assert pm["starts"] == sum(seg.kind == "action" for seg in segments) >= 3
    for key, kind in (("final", "final"), ("early_top1", "early")):
        assert pm[key]["predictions"] == sum(e["kind"] == kind for e in events) > 0
        assert all(b >= a for a, b in zip(pm[key]["map"], pm[key]["map"][1:])), pm[key]["map"]
        assert pm[key]["map"][-1] > 0   # 3 s: some trigger is near a start of its class
    # every step's membranes, recorded by stream itself
    result = stream_events(net, open_event_file(tmp / "s.npy"), tmp_path / "every", trace_every=1)
    v = np.load(tmp_path / "every" / READOUT_FILE)["v"]
    step = s["per_step_map"]
    assert step["steps"] == result.steps == v.shape[0] == 1600
    begin = result.t0_us + 2000 * np.arange(v.shape[0])   # each step's bin start
    aps = {}
    for c, name in enumerate(net.class_names):
        positive = np.zeros(v.shape[0], dtype=bool)
        for seg in segments:
            if seg.kind == "action" and seg.label == c:
                positive |= (begin >= seg.start_us) & (begin < seg.end_us)
        if positive.any():
            aps[name] = round(_naive_ap(v[:, c], positive), 4)
    assert step["ap"] == aps and len(aps) >= 3
    assert step["map"] == pytest.approx(np.mean(list(aps.values())), abs=1e-4)
    assert 0 < step["map"] < 1 and s["online_metrics_seconds"] >= 0


@pytest.mark.parametrize("key", ["c36712fc", "ee77e351"])  # adLIF + EGRU, adLIF + EGU
def test_a_stream_fed_in_pieces_is_the_whole_run(key):
    """Every state carries across feeds: gated units, adaptation, recurrence, the readout."""
    from eevact.sim.reference import run_reference

    model = next((Path(__file__).parents[1] / "docs/results/integer-tiny/models").glob(f"{key}*/model.pt"))
    net, _ = quantize_checkpoint(model)
    events, _ = render_stream(3, 1, 0, 1_000_000, (128, 128), gap_s=(0.1, 0.1),
                              action_us=(400_000, 400_000))
    frames = np.concatenate(list(frame_windows(iter([events]), Encoding.from_dict(net.encoding), 100)))
    x = torch.from_numpy(frames[:300]).unsqueeze(1)
    whole = run_reference(net, x, record=True)
    stream = ReferenceStream(net, 1, record=True)
    parts = [stream.feed(x[a:b]) for a, b in ((0, 7), (7, 157), (157, 158), (158, 300))]
    assert stream.steps == 300
    for node, vars_ in whole.trace.items():
        for var, values in vars_.items():
            got = torch.cat([p.trace[node][var] for p in parts])
            assert torch.equal(got, values), (node, var)
    fired = {n: int((d["s"] != 0).sum()) for n, d in whole.trace.items() if "s" in d}
    assert all(fired.values()), fired  # every spiking node active, so the carry mattered


# --- a trigger whose schedule is worked out by hand (also tests/test_stream_metrics.py) -------

HAND_ENCODING = {"sensor_size": [9, 1], "crop_size": [9, 1], "downsample": 1, "bin_us": 2000,
                 "max_count": 15}
HAND_TRIGGER = {"vth_early": 12, "vth_mean": 600, "M_rest": 1200,
                "rule": {"rest_steps": 10, "top_k": 1}}


def hand_net(trigger: bool = True):
    """A row of 9 pixels, class ``c`` owning pixels ``3c..3c+2``: ON events → a 1×1 conv
    (weight 1; OFF events weigh 0) → a relay LIF (``du = dv = 4095``, ``vth = 0``: it spikes
    at every step its pixel has an event, and resets) → a dense of weight 8 from a class's
    pixels → a readout with ``dv = 4095`` and no bias, so ``v_c = (8·n_c) << 6 = 512·n_c``
    exactly, ``n_c`` the pixels of class ``c`` with an event in the bin two steps before
    (conv and dense delay one step each). As a trigger (``HAND_TRIGGER``): early level
    ``12 << 6 = 768`` (two pixels or more), mean level 600 after ``M_rest = 1200`` (an
    evidence window of 2 steps), re-armed after 10 quiet steps, Top-1."""
    from eevact.quantize.ir import Conv, Dense, Flatten, Input, LIF, LIReadout

    w = np.zeros((3, 9), dtype=np.int64)
    for c in range(3):
        w[c, 3 * c:3 * c + 3] = 8
    nodes = {"input": Input((2, 1, 9), max_count=15),
             "conv": Conv(np.array([[[[0]], [[1]]]]), (1, 1), (0, 0), (2, 1, 9), (1, 1, 9)),
             "lif": LIF((1, 1, 9), du=4095, dv=4095, vth=0, bias_mant=np.zeros(1, dtype=np.int64)),
             "flat": Flatten((1, 1, 9)), "dense": Dense(w),
             "readout": LIReadout(3, dv=np.full(3, 4095), bias=np.zeros(3, dtype=np.int64),
                                  vth_early=1, vth_mean=1)}
    net = hand_chain(nodes)
    if trigger:
        apply_trigger(net, HAND_TRIGGER)
    return net


def hand_chain(nodes: dict):
    """``nodes`` in a chain, in their order, on the 9-pixel sensor with the hand classes."""
    from eevact.quantize.ir import IntNetwork

    names = list(nodes)
    net = IntNetwork(nodes=nodes, edges=list(zip(names, names[1:])), dt_us=2000,
                     class_names=["left", "right", "still"], encoding=dict(HAND_ENCODING))
    net.validate()
    return net


# (class, pixels n, readout steps at which v_c = 512·n). By hand, with
# S − M = t·(v − 600) − 1200 after t steps at a constant v since the last restart:
# v = 1024 fires the final trigger at the 3rd step (424·3 > 1200), v = 1536 at the 2nd
# (936·2 > 1200), v = 512 never (below both levels).
#  0..20: quiet; at rest from step 9 (q = 10), S and M restart at every quiet step.
#  21: class 0 at 1024: early, Top-1 [0]; 23: final, class 0; disarmed, over to 40, quiet
#      from 41, re-armed at 50.
#  56: class 0 again: early; 58: final; quiet from 61, re-armed at 70.
#  81, 82: class 1 at 1024 for 2 steps: early at 81; S − M = 848 − 1200 < 0 and S stays
#      while M grows: no final; re-armed at 92.
#  101..103: class 2 at 1024: early 101, final 103; re-armed at 113.
#  154: class 1 at 1536 (3 steps) and class 2 at 1024 (to 174) cross together: early, Top-1
#      [1] (the higher v); 155: final for class 1 (class 2: 848 < 1200); re-armed at 184.
#  226..255: class 1 at 512: neither level, nothing.
TEST_BURSTS = [(0, 2, range(21, 41)), (0, 2, range(56, 61)), (1, 2, range(81, 83)),
               (2, 2, range(101, 104)), (1, 3, range(154, 157)), (2, 2, range(154, 175)),
               (1, 1, range(226, 256))]
TEST_SCHEDULE = [("early", 21, [0]), ("final", 23, 0), ("early", 56, [0]), ("final", 58, 0),
                 ("early", 81, [1]), ("early", 101, [2]), ("final", 103, 2),
                 ("early", 154, [1]), ("final", 155, 1)]
TEST_STEPS = 300          # events from t = 0 (bin 0) to 599 ms (bin 299)
# class 2 at 1536 for 6 steps: early at 21, final at 22 (2nd step); re-armed at 36.
TRAIN_BURSTS = [(2, 3, range(21, 27))]
TRAIN_SCHEDULE = [("early", 21, [2]), ("final", 22, 2)]
TRAIN_STEPS = 100


def write_hand_stream(path, bursts, steps):
    """The events of ``bursts`` (at the bins two steps before the readout steps, one ON event
    per pixel, 100 µs into the bin) and an OFF event at 0 and in the last bin (they weigh 0;
    they fix ``t0 = 0`` and the length): a ``.npy`` of ``steps`` bins of 2 ms."""
    from eevact.eventdata.events import EVENT_DTYPE

    rows = [(0, 0, False), ((steps - 1) * 2000 + 500, 0, False)]
    for c, n, at in bursts:
        rows += [((step - 2) * 2000 + 100 + 10 * i, 3 * c + i, True) for step in at for i in range(n)]
    rows.sort()
    events = np.zeros(len(rows), dtype=EVENT_DTYPE)
    events["t"], events["x"], events["p"] = zip(*rows)
    np.save(path, events)
    return events


def write_hand_streams(root, streams) -> None:
    """A stream folder at ``root`` (``streams.json``, ``eevact data synth --streams``'s layout)
    with, per ``(name, split, bursts, steps, segments)``, ``streams/<name>.npy``
    (:func:`write_hand_stream`) and its segment list, in that order."""
    from eevact.eventdata.streams import FORMAT

    (root / "streams").mkdir(parents=True)
    entries = []
    for name, split, bursts, steps, segments in streams:
        write_hand_stream(root / "streams" / f"{name}.npy", bursts, steps)
        write_segments(root / "streams" / f"{name}.segments.csv", segments)
        entries.append({"path": f"streams/{name}.npy", "segments": f"streams/{name}.segments.csv",
                        "split": split, "duration_us": steps * 2000})
    (root / "streams.json").write_text(json.dumps(
        {"format": FORMAT, "class_names": hand_net(False).class_names, "streams": entries}))


def hand_membranes(bursts, steps) -> np.ndarray:
    """``v`` ``(steps, 3)`` by the rule of :func:`hand_net`: 512·n at a burst's steps."""
    v = np.zeros((steps, 3), dtype=np.int64)
    for c, n, at in bursts:
        v[list(at), c] = 512 * n
    return v


def schedule(lines: str):
    """``(kind, step, Top-K classes or final class)`` of each line of a triggers.jsonl."""
    events = [json.loads(x) for x in lines.splitlines()]
    return [(e["kind"], e["step"], e["classes"] if e["kind"] == "early" else e["class"]) for e in events]


@pytest.fixture(scope="module")
def hand(tmp_path_factory):
    """A folder with the hand trigger ``trig.h5`` and the stream ``s.npy`` (no segment file
    beside it)."""
    tmp = tmp_path_factory.mktemp("hand")
    write_hand_stream(tmp / "s.npy", TEST_BURSTS, TEST_STEPS)
    write_artifact(tmp / "trig.h5", hand_net(), report=None)
    return tmp


def _stream_cli(hand, out, *flags, events=None):
    argv = ["stream", str(hand / "trig.h5"), "--events", str(events or hand / "s.npy"),
            "--out", str(out), "--quiet", *flags]
    assert main(argv) == 0
    return ((out / TRIGGERS_FILE).read_text(), np.load(out / READOUT_FILE)["v"],
            json.loads((out / SUMMARY_FILE).read_text()))


def test_stream_command_on_lava_triggers_as_worked_out_by_hand(hand, tmp_path, capsys):
    ref_lines, ref_v, ref_summary = _stream_cli(hand, tmp_path / "ref")
    lava_lines, lava_v, lava_summary = _stream_cli(hand, tmp_path / "lava", "--backend", "lava")
    assert capsys.readouterr().out.count("300 steps in") == 2
    assert schedule(ref_lines) == TEST_SCHEDULE
    assert lava_lines == ref_lines
    # every 10th step's membranes (the decimated trace) are 512·n of the bursts, 0 elsewhere
    assert np.array_equal(ref_v, hand_membranes(TEST_BURSTS, TEST_STEPS)[::10])
    assert np.array_equal(lava_v, ref_v) and ref_v.any()
    assert (ref_summary["backend"], lava_summary["backend"]) == ("reference", "lava")
    assert lava_summary["steps"] == TEST_STEPS and lava_summary["finished"]
    assert (lava_summary["early"], lava_summary["final"]) == (5, 4)


def test_stream_format_flag_reads_a_file_its_name_does_not_tell(hand, tmp_path, capsys):
    import faery

    ev = np.load(hand / "s.npy")
    fe = np.zeros(ev.size, dtype=faery.EVENTS_DTYPE)
    fe["t"], fe["x"], fe["y"], fe["on"] = ev["t"], ev["x"], ev["y"], ev["p"]
    faery.events_stream_from_array(fe, dimensions=(9, 1)).to_file(tmp_path / "s.dat")
    (tmp_path / "s.dat").rename(tmp_path / "s.events")
    _fails(["stream", str(hand / "trig.h5"), "--events", str(tmp_path / "s.events"),
            "--out", str(tmp_path / "guessed"), "--quiet"], tmp_path, capsys,
           "cannot tell the event format", "--format")
    lines, v, summary = _stream_cli(hand, tmp_path / "dat", "--format", "dat",
                                    events=tmp_path / "s.events")
    assert schedule(lines) == TEST_SCHEDULE and summary["format"] == "dat"


def test_stream_window_steps_flag_changes_the_windows_not_the_triggers(hand, tmp_path, capsys):
    lines, v, summary = _stream_cli(hand, tmp_path / "w50")
    lines7, v7, summary7 = _stream_cli(hand, tmp_path / "w7", "--window-steps", "7")
    # 300 steps in windows of 7: states carry across 43 windows, a final one of 6 steps
    assert (summary["window_steps"], summary7["window_steps"]) == (50, 7)
    assert schedule(lines7) == TEST_SCHEDULE and lines7 == lines and np.array_equal(v7, v)
    capsys.readouterr()
    _fails(["stream", str(hand / "trig.h5"), "--events", str(hand / "s.npy"), "--out",
            str(tmp_path / "w0"), "--window-steps", "0"], tmp_path, capsys, "--window-steps must be positive")


def test_stream_threads_flag_sets_the_pools_not_the_triggers(hand, tmp_path, capsys):
    import numba
    import torch

    before = (numba.get_num_threads(), torch.get_num_threads())
    try:
        lines1, v1, _ = _stream_cli(hand, tmp_path / "t1", "--threads", "1")
        assert (numba.get_num_threads(), torch.get_num_threads()) == (1, 1)
    finally:
        numba.set_num_threads(before[0])
        torch.set_num_threads(before[1])
    assert schedule(lines1) == TEST_SCHEDULE and np.array_equal(v1, hand_membranes(TEST_BURSTS, TEST_STEPS)[::10])
    capsys.readouterr()
    _fails(["stream", str(hand / "trig.h5"), "--events", str(hand / "s.npy"), "--out",
            str(tmp_path / "t0"), "--threads", "0"], tmp_path, capsys, "--threads must be in 1..")


def test_stream_segments_flag_draws_the_segments_given(hand, tmp_path, capsys):
    import shutil

    from eevact.eventdata.streams import Segment

    shutil.copy(hand / "s.npy", tmp_path / "s.npy")
    _stream_cli(hand, tmp_path / "none", events=tmp_path / "s.npy")
    segments = [Segment(0, 40_000, -1, "idle"), Segment(40_000, 100_000, 0, "action"),
                Segment(100_000, 600_000, -1, "background")]
    write_segments(tmp_path / "mine.csv", segments)
    _stream_cli(hand, tmp_path / "given", "--segments", str(tmp_path / "mine.csv"),
                events=tmp_path / "s.npy")
    # the same list beside the stream, where the command looks without the flag
    shutil.copy(tmp_path / "mine.csv", segments_path(tmp_path / "s.npy"))
    _stream_cli(hand, tmp_path / "beside", events=tmp_path / "s.npy")
    # a list that goes on past the stream's 600 ms: what lies beyond is not drawn (its
    # names once landed outside the axes, and matplotlib warned that it could not lay out)
    write_segments(tmp_path / "longer.csv", segments[:2] + [
        Segment(100_000, 700_000, -1, "background"), Segment(700_000, 900_000, 1, "action"),
        Segment(900_000, 3_000_000, -1, "idle")])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _stream_cli(hand, tmp_path / "longer", "--segments", str(tmp_path / "longer.csv"),
                    events=tmp_path / "s.npy")
    plot = {k: (tmp_path / k / "readout.png").read_bytes() for k in ("none", "given", "beside", "longer")}
    assert plot["given"] != plot["none"] and plot["given"] == plot["beside"] == plot["longer"]
    (tmp_path / "bad.csv").write_text("start_us,end_us,label,kind\n0,40000,7,action\n")
    capsys.readouterr()
    _fails(["stream", str(hand / "trig.h5"), "--events", str(tmp_path / "s.npy"), "--out",
            str(tmp_path / "bad"), "--segments", str(tmp_path / "bad.csv")], tmp_path, capsys,
           "bad.csv:2: action label 7 is not a class index")


def test_a_graded_dense_reading_the_streamed_input_is_bit_exact_on_lava():
    """A network whose first synapse is a graded Dense (``num_message_bits`` 4, as a netx
    import with a dense first layer has) streamed on Lava: Lava's stock Injector model sends
    floats, which Lava's Dense cannot shift (``TypeError: ufunc 'right_shift'``); ours sends
    int32 (:mod:`eevact.deploy.injector`). Every readout value equals the reference's, and
    the readout is driven: by hand, class c reads the ON counts of pixels 3c..3c+2 at weight
    8, so v is 0 only on steps whose six-pixel window two steps earlier was empty."""
    from eevact.quantize.ir import Dense, Flatten, Input, LIReadout
    from eevact.sim.lava_runner import stream_lava
    from eevact.sim.reference import run_reference

    w = np.zeros((3, 18), dtype=np.int64)
    for c in range(3):
        w[c, 9 + 3 * c:12 + 3 * c] = 8          # ON channel (index 1) of the class's pixels
    nodes = {"input": Input((2, 1, 9), max_count=15), "flat": Flatten((2, 1, 9)),
             "dense": Dense(w, num_message_bits=4),
             "readout": LIReadout(3, dv=np.full(3, 200), bias=np.zeros(3, dtype=np.int64),
                                  vth_early=60, vth_mean=2000)}
    net = hand_chain(nodes)
    frames = np.random.default_rng(0).integers(0, 4, (30, 2, 1, 9))
    got = []
    stream_lava(net, [frames], 30, got.append)
    ref = run_reference(net, torch.from_numpy(frames)[:, None], record=True).readout
    for var in ("v", "S", "early", "mean"):
        lava = np.concatenate([g[var] for g in got])
        assert np.array_equal(lava, ref[var].numpy()), var
    assert int((ref["v"][2:] != 0).all(-1).sum()) >= 20        # driven from step 2 on
    assert 0 < int(ref["early"].sum()) < ref["early"].numel() and int(ref["mean"].sum()) > 0
