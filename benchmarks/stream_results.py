"""The trigger on untrimmed synthetic streams, measured (``make stream-results``).

One tiny model of the family (the trained PLIF + EGU committed in
``docs/results/integer-tiny/models``) is exported (``export-lava``), its readout calibrated
as a trigger on the synthetic benchmark's training split with the idle floor from the
training-split streams (``eevact calibrate-trigger``), and scored on the test-split streams
(``eevact evaluate-streams``: subjects it never saw). Then one test stream runs on Lava too
(``eevact stream --backend lava``), and its trigger events and readout membranes are
compared with the reference's, step for step.

Writes ``OUT/``: ``trigger.h5`` (+ ``.calibration.png``), ``streams/`` (the metrics,
``streams.md``, ``latency.png`` and each stream's triggers and plot), ``lava/`` (the Lava
run) and ``README.md``. Streams are generated into ``data/streams`` unless given
(``--streams``; not committed: ``make stream-results`` writes them again, seeded).
``--rescore``: only ``evaluate-streams`` again, on the ``OUT/trigger.h5`` already there, and
the README (the Lava check read back from ``OUT/lava/check.json``): about a minute instead of
about 15, for when the metrics change and the trigger does not.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODEL = next((ROOT / "docs/results/integer-tiny/models").glob("8df6dc83*/model.pt"))
LAVA_STREAM_S = 30  # seconds of one test stream run on Lava (about 22 steps/s there)


def eevact(*args: str) -> None:
    cmd = [sys.executable, "-m", "eevact", *args]
    print("+", " ".join(str(a) for a in args), flush=True)
    subprocess.run(cmd, check=True)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/stream-tiny")
    parser.add_argument("--data", type=Path, default=ROOT / "data/synth")
    parser.add_argument("--streams", type=Path, default=None)
    parser.add_argument("--rescore", action="store_true",
                        help="only evaluate-streams on OUT/trigger.h5 and the README (Lava check kept)")
    args = parser.parse_args(argv)
    out, data = args.out, args.data
    streams = args.streams or ROOT / "data/streams"
    out.mkdir(parents=True, exist_ok=True)
    if not args.rescore and not (data / "index.csv").is_file():
        eevact("data", "synth", "--out", str(data))
    if not (streams / "streams.json").is_file():
        eevact("data", "synth", "--out", str(streams), "--streams")
    plain, trig = out / "plain.h5", out / "trigger.h5"
    if not args.rescore:
        eevact("export-lava", str(MODEL), "--out", str(plain))
        eevact("calibrate-trigger", str(plain), "--data", str(data), "--idle", str(streams), "--out", str(trig))
        plain.unlink()
    before = out / "streams" / "streams.json"
    before = json.loads(before.read_text()).get("steps_per_s") if before.is_file() else None
    eevact("evaluate-streams", str(trig), "--streams", str(streams), "--out", str(out / "streams"))
    if args.rescore:
        check = json.loads((out / "lava" / "check.json").read_text())
        summary = json.loads((out / "streams" / "streams.json").read_text())
        write_readme(out, summary, summary["trigger"], check,
                     rescored={"load": round(os.getloadavg()[0], 1), "cores": os.cpu_count(),
                               "steps_per_s_before": before})
        return 0

    check = lava_check(trig, streams, out / "lava", LAVA_STREAM_S)
    summary = json.loads((out / "streams" / "streams.json").read_text())
    trigger = json.loads(json.dumps(summary["trigger"]))
    write_readme(out, summary, trigger, check)
    print(json.dumps(check, indent=1))
    return 0 if check["identical_trigger_events"] and check["identical_readout_membranes"] else 1


def lava_check(trig: Path, streams: Path, out: Path, seconds: float) -> dict:
    """The first ``seconds`` of the first test stream of ``streams`` through the calibrated
    ``trig`` on both backends (``eevact stream``, reference and Lava); writes ``out/``
    (``reference/``, ``lava/``, ``check.json``) and returns the comparison: whether the
    trigger events (JSON lines) and the decimated readout membranes are identical."""
    import numpy as np
    from dataclasses import replace

    from eevact.eventdata.streams import read_segments, read_streams, segments_path, write_segments
    meta, entries = read_streams(streams)
    entry = next(e for e in entries if e["split"] == "test")
    events = np.load(entry["path"])
    cut = events[events["t"] < seconds * 1_000_000]
    out.mkdir(parents=True, exist_ok=True)
    clip = out / "stream.npy"
    np.save(clip, cut)
    segs = [s for s in read_segments(entry["segments"]) if s.start_us < seconds * 1_000_000]
    segs[-1] = replace(segs[-1], end_us=min(segs[-1].end_us, int(cut["t"].max()) + 1))
    write_segments(segments_path(clip), segs)
    timings = {}
    for backend in ("reference", "lava"):
        started = time.monotonic()
        eevact("stream", str(trig), "--events", str(clip), "--out", str(out / backend),
               "--backend", backend, "--quiet")
        timings[backend] = round(time.monotonic() - started, 1)
    clip.unlink()
    ref = np.load(out / "reference" / "readout.npz")
    lav = np.load(out / "lava" / "readout.npz")
    same_triggers = ((out / "reference" / "triggers.jsonl").read_text()
                     == (out / "lava" / "triggers.jsonl").read_text())
    lines = (out / "reference" / "triggers.jsonl").read_text().splitlines()
    check = {"stream": Path(entry["path"]).name, "seconds": seconds,
             "steps": json.loads((out / "lava" / "stream.json").read_text())["steps"],
             "trigger_events": len(lines),
             "early": sum('"early"' in x for x in lines), "final": sum('"final"' in x for x in lines),
             "identical_trigger_events": same_triggers,
             "identical_readout_membranes": bool(np.array_equal(ref["v"], lav["v"])),
             "membranes_compared": int(ref["v"].size), "wall_s": timings}
    (out / "check.json").write_text(json.dumps(check, indent=1) + "\n")
    return check


def write_readme(out: Path, s: dict, trigger: dict, check: dict, rescored: dict | None = None) -> None:
    """``rescored``: ``--rescore``'s load average and core count, and the speed the run
    before measured (the rescored speed is noted as measured under that load)."""
    pct = _pct
    speed = f"{s['steps_per_s']:.0f} steps/s ({s['steps_per_s'] * 0.002:.1f}× real time at 2 ms bins)"
    note = ""
    if rescored:
        speed += (f" under a 1-minute load average of {rescored['load']} on {rescored['cores']} cores "
                  f"(the run before: {rescored['steps_per_s_before']:.0f} steps/s)")
        note = "\n\n" + RESCORED
    fp = s["false_per_minute"]
    lat = s["latency_ms"]
    rule = trigger["rule"]
    pm, st = s["action_start_pmap"], s["per_step_map"]
    text = f"""# The trigger on untrimmed streams (tiny PLIF + EGU)

Made by `make stream-results` (`benchmarks/stream_results.py`). The trained tiny PLIF + EGU
model (`docs/results/integer-tiny/models/8df6dc83…`) exported with `export-lava`, its readout
calibrated as a trigger on the synthetic benchmark's training split (`eevact
calibrate-trigger`, idle floor from the training-split streams of `eevact data synth
--streams`), scored on the {s['streams']} test-split streams ({s['actions']} actions; subjects it
never saw) with `eevact evaluate-streams`.{note}

Calibration (`trigger.h5`, plot `trigger.calibration.png`): early level `vth_early =
{trigger['vth_early']}` (compared as `<< 6`), mean level `vth_mean = {trigger['vth_mean']}`,
rest after {rule['rest_steps']} quiet steps, Top-{rule['top_k']} early set; targets early hit
{rule['early_hit']}, final hit {rule['final_hit']}, coverage {rule['coverage']}.

| metric | value |
|---|---|
| actions with a final trigger | {pct(s['detection_rate'])} |
| ... with the right class | {pct(s['correct_rate'])} |
| actions with an early trigger | {pct(s['early_detection_rate'])} |
| ... whose Top-{rule['top_k']} set holds the class | {pct(s['early_topk_hit_rate'])} |
| latency onset → early, median (p10, p90) | {_lat(lat['early'])} |
| latency onset → final, median (p10, p90) | {_lat(lat['final'])} |
| wrong-class final triggers | {s['wrong_class_finals']} |
| false early / final per minute, idle | {_n(fp['idle']['early'])} / {_n(fp['idle']['final'])} |
| false early / final per minute, background | {_n(fp['background']['early'])} / {_n(fp['background']['final'])} |
| reference speed, batch 1 | {speed} |

Measured as online action detection is measured (`evaluate-streams`; definitions in
`docs/design.md`, "The trigger"): the point-level mAP of action starts (Shou et al., ECCV
2018; all-point interpolated AP, mean over the {len(pm['final']['ap'])} classes with starts,
{pm['starts']} starts) and the per-step mAP (the per-frame protocol of TVSeries / THUMOS'14;
score: each class's readout membrane at every one of {st['steps']:,} steps).

| offset | p-mAP, final triggers as starts ({pm['final']['predictions']}) | p-mAP, early triggers' top-1 class ({pm['early_top1']['predictions']}) |
|---|---|---|
{_pmap_rows(pm)}

Per-step mAP: **{pct(st['map'])}** ({st['positive_steps']:,} steps inside actions); both
metrics took {s['online_metrics_seconds']} s to compute. Per class: `streams/streams.md`.

Per stream: `streams/streams.md`; each stream's triggers (`triggers.jsonl`) and readout plot
(`readout.png`, segments shaded, triggers marked) in `streams/<stream>/`; latencies in
`streams/latency.png`.

## The same stream on Lava

The first {check['seconds']} s of test stream `{check['stream']}` ({check['steps']} steps) ran on
both backends with `eevact stream` (`--backend lava`: Lava's CPU simulator, the input sent
step by step through Lava's `Injector`): {check['trigger_events']} trigger events
({check['early']} early, {check['final']} final), identical JSON lines:
**{check['identical_trigger_events']}** (the events come from both trigger outputs at every
step); the readout membranes of every class at every 10th step (the decimated trace
`readout.npz` that `eevact stream` keeps) identical: **{check['identical_readout_membranes']}**
({check['membranes_compared']:,} values). `tests/test_stream.py` compares the membranes at
every step on a shorter stream.
Wall time: reference {check['wall_s']['reference']} s, Lava {check['wall_s']['lava']} s
(`lava/check.json`).

What limits the numbers: the tiny model was trained for classification on trimmed
recordings, so its readout membranes during actions are often barely above their level in
idle noise; the calibration reports (`met: false`) where no level reaches the targets on the
training split.
"""
    (out / "README.md").write_text(text)


RESCORED = """The stream metrics (`streams/`) were made again by `benchmarks/stream_results.py
--rescore` (the same `trigger.h5`, the same seeded streams: `evaluate-streams` only); the
calibration and the Lava check below are from the last full run."""


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _pmap_rows(pm: dict) -> str:
    return "\n".join(f"| {o:g} s | {_pct(a)} | {_pct(b)} |" for o, a, b in
                     zip(pm["offsets_s"], pm["final"]["map"], pm["early_top1"]["map"]))


def _lat(d) -> str:
    return "–" if d is None else f"{d['median']:.0f} ms ({d['p10']:.0f}, {d['p90']:.0f})"


def _n(x) -> str:
    return "–" if x is None else f"{x:.2f}"


if __name__ == "__main__":
    raise SystemExit(main())
