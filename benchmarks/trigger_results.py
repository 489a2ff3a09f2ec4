"""The trigger trained for its task, measured against issue 22's targets (``make trigger-results``).

For the tiny PLIF + EGU and adLIF + EGU networks, *before* (the committed models trained on
trimmed clips, ``docs/results/integer-tiny/models``) and *after* (trained on untrimmed
training streams with ``eevact train --streams``, ``configs/trigger/*.toml``), each
exported (``export-lava``: the 8-bit integer network), calibrated as a trigger (``eevact
calibrate-trigger``, on the training split's clips or on its streams) and scored on the
held-out test streams (``eevact evaluate-streams``, the integer reference) against the
targets:

* the class right for at least as many actions as the network's offline Top-1 at 2.0 s
  (``eevact evaluate --backend fixed`` on the test clips);
* false final triggers ≤ 0.1 per idle minute and ≤ 0.5 per background minute;
* an early trigger whose Top-5 set holds the class for ≥ 95 % of actions;
* median onset → early trigger ≤ 150 ms.

Also the rest objective of the non-action steps, measured: ``hinge`` against
``background`` on PLIF + EGU (:mod:`eevact.train.stream_objective`).

Writes ``OUT/<run>/`` (``summary.json``, ``streams/`` without the per-stream traces, the
trained ``model.pt`` and ``train_log.json`` of the after runs, ``trigger.calibration.png``),
``OUT/lava/`` (the first test stream's first ``--lava-seconds`` through the chosen after
run on Lava and the reference: identical trigger events?) and ``OUT/README.md``. Every
step whose output exists is kept (a run resumes); ``--only RUN ...`` limits the runs.
Streams: ``data/streams`` (its test split scores every run; its train split calibrates) and
``data/streams-train`` (2 streams per subject, the after runs' training data), written
seeded when missing.
"""
from __future__ import annotations

import argparse
import json
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from stream_results import eevact, lava_check  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "docs/results/integer-tiny/models"
#: The targets (issue 22, part 3).
TARGETS = {"false_final_idle": 0.1, "false_final_background": 0.5, "early_top5": 0.95,
           "early_latency_ms": 150.0}


@dataclass(frozen=True)
class Run:
    """One measured trigger: ``model`` (a committed ``model.pt`` prefix) or a training config
    with its rest objective, and the calibration (``clips`` or ``streams``)."""
    name: str
    variant: str
    calibration: str
    model: str | None = None
    config: str | None = None
    rest: str | None = None


RUNS = (
    Run("plif-egu-before", "PLIF + EGU", "clips", model="8df6dc83"),
    Run("plif-egu-before-streamcal", "PLIF + EGU", "streams", model="8df6dc83"),
    Run("plif-egu-hinge-clipcal", "PLIF + EGU", "clips", config="plif-egu", rest="hinge"),
    Run("plif-egu-hinge", "PLIF + EGU", "streams", config="plif-egu", rest="hinge"),
    Run("plif-egu-background", "PLIF + EGU", "streams", config="plif-egu", rest="background"),
    Run("adlif-egu-before", "adLIF + EGU", "clips", model="ee77e351"),
    Run("adlif-egu-before-streamcal", "adLIF + EGU", "streams", model="ee77e351"),
    Run("adlif-egu-hinge", "adLIF + EGU", "streams", config="adlif-egu", rest="hinge"),
)
#: The run whose trigger is checked on Lava.
LAVA_RUN = "plif-egu-hinge"
#: The after runs: their calibrated artifact and one stream's readout plot are kept (the
#: other runs keep their numbers; ``make trigger-results`` makes the rest again).
KEPT = ("plif-egu-hinge", "adlif-egu-hinge")


def prune(out: Path) -> None:
    """What is committed: no artifact or readout plot but those of :data:`KEPT` (and there
    the first test stream's plot only), no Lava-side plots (``check.json`` compares)."""
    for folder in (p for p in out.iterdir() if p.is_dir() and (p / "summary.json").is_file()):
        plots = sorted((folder / "streams").glob("*/readout.png"))
        for plot in plots[1:] if folder.name in KEPT else plots:
            plot.unlink()
        if folder.name not in KEPT:
            (folder / "trigger.h5").unlink(missing_ok=True)
    for plot in (out / "lava").glob("*/readout.png"):
        plot.unlink()


def model_path(run: Run, out: Path, streams_train: Path) -> Path:
    """The run's ``model.pt``, trained first when it is an after run (its folder is shared by
    the runs of the same config and objective)."""
    if run.model is not None:
        return next(MODELS.glob(f"{run.model}*/model.pt"))
    folder = out / "models" / f"{run.config}-{run.rest}"
    if not (folder / "model.pt").is_file():
        eevact("train", "--streams", str(streams_train), "--config",
               str(ROOT / "configs/trigger" / f"{run.config}.toml"), "--rest", run.rest,
               "--out", str(folder), "--quiet", *(["--resume"] if (folder / "train_state.pt").is_file() else []))
    (folder / "train_state.pt").unlink(missing_ok=True)    # optimizer state: not results
    return folder / "model.pt"


def offline_top1(plain: Path, data: Path, out: Path) -> float:
    """The integer network's Top-1 on the test clips after 2.0 s (``eevact evaluate``),
    kept in ``out/offline.json`` (``out``: a folder per model)."""
    path = out / "offline.json"
    if not path.is_file():
        scratch = out / "eval"
        eevact("evaluate", str(plain), "--backend", "fixed", "--data", str(data), "--out", str(scratch))
        report = json.loads((scratch / "eval.json").read_text())
        path.write_text(json.dumps({"top1_at_2s": report["table"]["2.0"]["1"]}) + "\n")
        shutil.rmtree(scratch)
    return json.loads(path.read_text())["top1_at_2s"]


#: Seconds after each test action's onset at which the readout's top class is scored.
OVER_TIME_S = (0.1, 0.2, 0.5, 1.0, 2.0)


def class_over_time(streams: Path, scored: Path) -> dict:
    """What limits the class a final trigger can name: per offset ``d`` of
    :data:`OVER_TIME_S` after each test action's onset, the fraction of the actions whose
    readout names the class, (a) by the highest membrane ``v`` at ``onset + d`` and (b) by
    the highest mean of ``v`` over ``(onset, onset + d]`` (what the running-mean trigger
    compares, started at the onset). From ``evaluate-streams``' decimated traces
    (``scored/<stream>/readout.npz``: every 10th step)."""
    import numpy as np

    from eevact.eventdata.streams import read_segments, read_streams

    meta, entries = read_streams(streams)
    hits = {d: [0, 0, 0] for d in OVER_TIME_S}          # v right, mean right, actions
    for e in (e for e in entries if e["split"] == "test"):
        trace = np.load(scored / Path(e["path"]).stem / "readout.npz")
        t, v = trace["t_us"], trace["v"]
        for seg in (s for s in read_segments(e["segments"]) if s.is_action):
            for d in OVER_TIME_S:
                inside = (t > seg.start_us) & (t <= seg.start_us + int(d * 1e6))
                if not inside.any():
                    continue
                h = hits[d]
                h[0] += int(v[inside][-1].argmax() == seg.label)
                h[1] += int(v[inside].mean(axis=0).argmax() == seg.label)
                h[2] += 1
    return {f"{d:g}": {"v_top1": round(h[0] / h[2], 4), "mean_top1": round(h[1] / h[2], 4), "actions": h[2]}
            for d, h in hits.items() if h[2]}


def score(trig: Path, streams: Path, folder: Path) -> dict:
    """``evaluate-streams`` of ``trig`` into ``folder/streams`` and the class over time from
    its traces, which are then deleted (180 kB per stream; the plots and triggers stay)."""
    eevact("evaluate-streams", str(trig), "--streams", str(streams), "--out", str(folder / "streams"))
    over_time = class_over_time(streams, folder / "streams")
    for trace in (folder / "streams").glob("*/readout.npz"):
        trace.unlink()
    return over_time


def measure(run: Run, out: Path, data: Path, streams: Path, streams_train: Path) -> dict:
    folder = out / run.name
    summary_path = folder / "summary.json"
    if summary_path.is_file():
        row = json.loads(summary_path.read_text())
        if "class_over_time" not in row:        # a summary from before this measurement
            row["class_over_time"] = score(folder / "trigger.h5", streams, folder)
            summary_path.write_text(json.dumps(row, indent=1) + "\n")
        return row
    folder.mkdir(parents=True, exist_ok=True)
    model = model_path(run, out, streams_train)
    plain, trig = folder / "plain.h5", folder / "trigger.h5"
    if not plain.is_file():
        eevact("export-lava", str(model), "--out", str(plain))
    cache = out / "models" / (run.model or f"{run.config}-{run.rest}")
    cache.mkdir(parents=True, exist_ok=True)
    top1 = offline_top1(plain, data, cache)
    if not trig.is_file():
        source = (["--data", str(data), "--idle", str(streams)] if run.calibration == "clips"
                  else ["--streams", str(streams)])
        eevact("calibrate-trigger", str(plain), *source, "--out", str(trig))
    over_time = score(trig, streams, folder)
    s = json.loads((folder / "streams" / "streams.json").read_text())
    fp, lat = s["false_per_minute"], s["latency_ms"]["early"]
    row = {"run": run.name, "variant": run.variant, "calibration": run.calibration,
           "trained_on": "clips" if run.model else f"streams ({run.rest})",
           "model": str(model.relative_to(ROOT)), "offline_top1_at_2s": top1,
           "actions": s["actions"], "correct_rate": s["correct_rate"],
           "detection_rate": s["detection_rate"], "early_detection_rate": s["early_detection_rate"],
           "early_top5": s["early_topk_hit_rate"], "early_latency_ms": None if lat is None else lat["median"],
           "final_latency_ms": (s["latency_ms"]["final"] or {}).get("median"),
           "false_per_minute": fp, "pmap_final": s["action_start_pmap"]["final"]["map"],
           "per_step_map": s["per_step_map"]["map"],
           "trigger": {k: s["trigger"].get(k) for k in ("vth_early", "vth_mean", "evidence_steps")},
           "class_over_time": over_time}
    row["targets"] = {
        "class_right": row["correct_rate"] is not None and row["correct_rate"] >= top1,
        "false_final_idle": (fp["idle"]["final"] or 0) <= TARGETS["false_final_idle"],
        "false_final_background": (fp["background"]["final"] or 0) <= TARGETS["false_final_background"],
        "early_top5": (row["early_top5"] or 0) >= TARGETS["early_top5"],
        "early_latency": row["early_latency_ms"] is not None and row["early_latency_ms"] <= TARGETS["early_latency_ms"]}
    plain.unlink()
    summary_path.write_text(json.dumps(row, indent=1) + "\n")
    return row


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/trigger-tiny")
    parser.add_argument("--data", type=Path, default=ROOT / "data/synth")
    parser.add_argument("--streams", type=Path, default=ROOT / "data/streams")
    parser.add_argument("--streams-train", type=Path, default=ROOT / "data/streams-train")
    parser.add_argument("--only", nargs="+", default=None, metavar="RUN",
                        help=f"runs to measure (default all: {', '.join(r.name for r in RUNS)})")
    parser.add_argument("--lava-seconds", type=float, default=20.0)
    parser.add_argument("--no-lava", action="store_true")
    args = parser.parse_args(argv)
    if not (args.data / "index.csv").is_file():
        eevact("data", "synth", "--out", str(args.data))
    if not (args.streams / "streams.json").is_file():
        eevact("data", "synth", "--out", str(args.streams), "--streams")
    if not (args.streams_train / "streams.json").is_file():
        eevact("data", "synth", "--out", str(args.streams_train), "--streams", "--streams-per-subject", "2")
    runs = [r for r in RUNS if args.only is None or r.name in args.only]
    rows = [measure(r, args.out, args.data, args.streams, args.streams_train) for r in runs]
    check = args.out / "lava" / "check.json"
    if not args.no_lava and not check.is_file() and any(r.name == LAVA_RUN for r in runs):
        lava_check(args.out / LAVA_RUN / "trigger.h5", args.streams, args.out / "lava", args.lava_seconds)
    all_rows = [json.loads((args.out / r.name / "summary.json").read_text()) for r in RUNS
                if (args.out / r.name / "summary.json").is_file()]
    prune(args.out)
    (args.out / "README.md").write_text(readme(all_rows, json.loads(check.read_text()) if check.is_file() else None))
    print(json.dumps(rows, indent=1))
    return 0


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _mark(ok: bool) -> str:
    return "✓" if ok else "✗"


def limits(r: dict) -> list[str]:
    """For a kept run, each missed target and the measured quantity that limits it."""
    t, out = r["targets"], []
    ot = r.get("class_over_time") or {}
    if not t["class_right"] and ot:
        fin = r["final_latency_ms"]
        near = min(ot, key=lambda d: abs(float(d) * 1000 - (fin or 0)))
        best = max(ot, key=lambda d: ot[d]["mean_top1"])
        out.append(f"class right {_pct(r['correct_rate'])} < offline {_pct(r['offline_top1_at_2s'])}: the final "
                   f"trigger fires a median {fin:.0f} ms after the onset; about then ({near} s) the readout's mean "
                   f"since the onset names the class for {_pct(ot[near]['mean_top1'])} of the actions, at "
                   f"{best} s for {_pct(ot[best]['mean_top1'])}: the level is crossed before the readout is sure")
    if not t["early_top5"]:
        out.append(f"early Top-5 {_pct(r['early_top5'])} of the actions (early trigger for "
                   f"{_pct(r['early_detection_rate'])})")
    if not t["early_latency"]:
        out.append(f"onset → early median {r['early_latency_ms']} ms")
    fp = r["false_per_minute"]
    if not (t["false_final_idle"] and t["false_final_background"]):
        out.append(f"false finals {fp['idle']['final']} / idle min, {fp['background']['final']} / background min")
    return out


def readme(rows: list[dict], check: dict | None) -> str:
    lines = ["| run | trained on | calibrated on | offline Top-1 at 2.0 s | class right | false final / idle min | "
             "false final / background min | early Top-5 holds class | onset → early, median | "
             "p-mAP@1 s (final) | per-step mAP |", "|" + "---|" * 11]
    for r in rows:
        t, fp = r["targets"], r["false_per_minute"]
        lat = "–" if r["early_latency_ms"] is None else f"{r['early_latency_ms']:.0f} ms"
        lines.append(
            f"| `{r['run']}` | {r['trained_on']} | {r['calibration']} | {_pct(r['offline_top1_at_2s'])} | "
            f"{_pct(r['correct_rate'])} {_mark(t['class_right'])} | {fp['idle']['final'] or 0:.2f} "
            f"{_mark(t['false_final_idle'])} | {fp['background']['final'] or 0:.2f} "
            f"{_mark(t['false_final_background'])} | {_pct(r['early_top5'])} {_mark(t['early_top5'])} | "
            f"{lat} {_mark(t['early_latency'])} | {_pct(r['pmap_final'][-1])} | {_pct(r['per_step_map'])} |")
    over = ["| run | final trigger, median after onset | " + " | ".join(f"{d:g} s: v / mean" for d in OVER_TIME_S)
            + " |", "|" + "---|" * (2 + len(OVER_TIME_S))]
    for r in rows:
        ot = r.get("class_over_time")
        if not ot:
            continue
        fin = "–" if r["final_latency_ms"] is None else f"{r['final_latency_ms']:.0f} ms"
        over.append(f"| `{r['run']}` | {fin} | " + " | ".join(
            f"{_pct(ot[f'{d:g}']['v_top1'])} / {_pct(ot[f'{d:g}']['mean_top1'])}" if f"{d:g}" in ot else "–"
            for d in OVER_TIME_S) + " |")
    missed = [f"* `{r['run']}`: " + "; ".join(limits(r)) + "." for r in rows if r["run"] in KEPT and limits(r)]
    missed = missed or ["* none"]
    lava = "Not run yet." if check is None else (
        f"The first {check['seconds']:g} s of test stream `{check['stream']}` ({check['steps']} steps) through "
        f"`{LAVA_RUN}/trigger.h5` with `eevact stream --backend lava` (Lava's CPU simulator) and "
        f"`--backend reference`: {check['trigger_events']} trigger events ({check['early']} early, "
        f"{check['final']} final), identical JSON lines: **{check['identical_trigger_events']}**; "
        f"the decimated readout membranes ({check['membranes_compared']:,} values) identical: "
        f"**{check['identical_readout_membranes']}**. Wall time: reference {check['wall_s']['reference']} s, "
        f"Lava {check['wall_s']['lava']} s (`lava/check.json`).")
    return f"""# The trigger trained for its task (issue 22, tiny networks)

Made by `make trigger-results` (`benchmarks/trigger_results.py`; its docstring lists every
command it runs). Every number is the 8-bit integer network on the reference backend,
scored by `eevact evaluate-streams` on the 3 held-out test streams of `data/streams`
(subjects no run trained or calibrated on). *Before*: the committed models trained on
trimmed clips (`docs/results/integer-tiny/models`); *after*: trained by `eevact train
--streams data/streams-train --config configs/trigger/<variant>.toml` (2 training streams
per subject). Calibrated on clips: `calibrate-trigger --data data/synth --idle
data/streams`; on streams: `calibrate-trigger --streams data/streams` (its train split).

Targets (issue 22): class right ≥ offline Top-1 at 2.0 s; false final triggers ≤
{TARGETS['false_final_idle']} per idle minute and ≤ {TARGETS['false_final_background']} per
background minute; early Top-5 set holding the class for ≥ {100 * TARGETS['early_top5']:.0f} %
of actions; median onset → early ≤ {TARGETS['early_latency_ms']:.0f} ms. ✓ met, ✗ missed.

{chr(10).join(lines)}

What limits the class a final trigger names: the fraction of the test actions whose readout
names the class at a time after the onset, by the highest membrane `v` then and by the
highest mean of `v` since the onset (the quantity the running-mean trigger compares;
`class_over_time` in `summary.json`, from `evaluate-streams`' traces, every 10th step):

{chr(10).join(over)}

Missed targets of the after runs, and what limits each (measured above):

{chr(10).join(missed)}

Per run: `<run>/summary.json`, `<run>/streams/streams.md` (per stream and class),
`<run>/streams/latency.png`, `<run>/streams/<stream>/readout.png`.

## The same stream on Lava

{lava}
"""


if __name__ == "__main__":
    raise SystemExit(main())
