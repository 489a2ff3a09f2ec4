"""``eevact calibrate-trigger``, ``eevact stream`` and ``eevact evaluate-streams``: the
readout as a trigger on untrimmed event streams (:mod:`eevact.trigger.calibrate`,
:mod:`eevact.trigger.stream`, :mod:`eevact.trigger.stream_metrics`)."""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from eevact.errors import InputError
from eevact.paths import check_output_dir, check_output_file, recorded_path
from eevact.sim.evaluate_cli import add_device_argument

CAMERA_FORMAT_CHOICES = ("npy", "aedat4", "evt2", "evt3", "dat", "csv")  # eventdata.camera's
#: stream_metrics.START_OFFSETS_S (tested equal; named here so that ``--help`` imports no numpy)
START_OFFSETS_S = (0.1, 0.2, 0.5, 1.0)
STREAMS_JSON, STREAMS_MD, LATENCY_PNG = "streams.json", "streams.md", "latency.png"
#: what calibrate-trigger writes beside its --out artifact (``--out`` with this suffix)
CALIBRATION_PNG = ".calibration.png"


def register(subparsers) -> None:
    _register_calibrate(subparsers)
    _register_stream(subparsers)
    _register_evaluate(subparsers)


def _artifact(path: Path):
    from eevact.deploy.artifact import read_artifact

    if not path.is_file():
        raise InputError(f"artifact {path} does not exist")
    return read_artifact(path)


def add_threads_argument(p) -> None:
    p.add_argument("--threads", type=int, default=None, metavar="N",
                   help="CPU threads of the reference's compiled kernels and of torch (default: "
                        "every core); several streams on one machine: --threads 1 in each process, "
                        "whose thread pools would otherwise spin waiting for each other "
                        "(docs/design.md, 'Performance of the integer reference')")


def use_threads(n: int | None) -> None:
    """``--threads``: numba's and torch's thread counts for this process (None: left)."""
    if n is None:
        return
    import numba
    import torch

    if isinstance(n, bool) or not 1 <= n <= numba.config.NUMBA_NUM_THREADS:
        raise InputError(f"--threads must be in 1..{numba.config.NUMBA_NUM_THREADS} (this machine's "
                         f"cores), got {n}")
    numba.set_num_threads(n)
    torch.set_num_threads(n)


# --- calibrate-trigger ----------------------------------------------------------------------

def _register_calibrate(sub) -> None:
    p = sub.add_parser(
        "calibrate-trigger", help="choose the readout's early and final trigger levels",
        description="Makes the readout of an exported network a trigger that re-arms: runs the "
                    "integer reference once over the training split, replays the readout exactly "
                    "on its recorded input for candidate levels, and writes a copy of the "
                    "artifact with the levels, rest_steps and the calibration in its metadata "
                    "(docs/design.md, 'The trigger'). With --streams (untrimmed training streams, "
                    "what a camera trigger is deployed on) the false-trigger budgets come first: "
                    "the early level is the lowest whose false early triggers per idle and per "
                    "background minute are within --max-false-early, the mean level and "
                    "evidence window the pair within --max-false-final with the most actions "
                    "whose final trigger has the right class (ties: lower median latency, then "
                    "lower level). With --data (trimmed clips) the lowest early level whose Top-K "
                    "set at the first crossing holds the true class in --early-hit of the "
                    "recordings that cross, and the lowest mean level whose first final trigger is "
                    "right in --final-hit of those that trigger (each with at least --coverage of "
                    "the recordings triggering). Either way the early level is kept above the "
                    "readout's idle level (the streams' idle segments: --streams or --idle; else "
                    "its zero-input level) so that it can rest.")
    p.add_argument("artifact", type=Path, help="exported network (.h5, from export-lava)")
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--streams", type=Path, default=None, metavar="STREAMS",
                        help="calibrate on the train-split streams of this stream folder "
                             "(streams.json, eevact data synth --streams or data splice)")
    source.add_argument("--data", type=Path, default=None,
                        help="calibrate on the trimmed clips of this dataset's train split")
    p.add_argument("--out", type=Path, required=True, help="artifact to write (.h5)")
    p.add_argument("--idle", type=Path, default=None, metavar="STREAMS",
                   help="--data: stream folder whose train-split idle segments set the readout's "
                        "resting level (default: its zero-input level); --streams uses its own")
    p.add_argument("--max-false-early", type=float, nargs=2, default=None, metavar=("IDLE", "BG"),
                   help="--streams: false early triggers allowed per idle and per background "
                        "minute (default 1 3: an early trigger only wakes the next stage)")
    p.add_argument("--max-false-final", type=float, nargs=2, default=None, metavar=("IDLE", "BG"),
                   help="--streams: false final triggers allowed per idle and per background "
                        "minute (default 0.1 0.5: a final trigger acts)")
    p.add_argument("--early-hit", type=float, default=None, metavar="P",
                   help="--data: fraction of first early crossings whose Top-K set must hold the "
                        "class (default 0.8)")
    p.add_argument("--final-hit", type=float, default=None, metavar="Q",
                   help="--data: fraction of first final triggers that must be right (default 0.8)")
    p.add_argument("--coverage", type=float, default=None, metavar="C",
                   help="--data: fraction of training recordings that must trigger (default 0.5)")
    p.add_argument("--top-k", type=int, default=5, metavar="K", help="size of the early class set (default 5)")
    p.add_argument("--rest-steps", type=int, default=250, metavar="N",
                   help="quiet steps (no class above the early level) after which the trigger "
                        "re-arms and its running mean restarts (default 250: 0.5 s at 2 ms bins)")
    p.add_argument("--vth-early", type=int, default=None, metavar="L",
                   help="use this early level (17-bit, compared as L << 6) instead of calibrating it")
    p.add_argument("--vth-mean", type=int, default=None, metavar="L",
                   help="use this mean level (state units) instead of calibrating it")
    p.add_argument("--evidence-steps", type=int, default=None, metavar="W",
                   help="the final trigger's evidence window: M restarts at vth_mean*W, so the mean "
                        "counts W extra steps at 0 (default: chosen among 0, 25, 50, 100, 200 by "
                        "the rule)")
    p.add_argument("--batch-size", type=int, default=16,
                   help="--data: recordings run together (default 16)")
    from eevact.eventdata.cli import add_format_argument
    add_format_argument(p)
    add_threads_argument(p)
    p.set_defaults(func=calibrate_command)


#: options that belong to one source only (``calibrate-trigger``), by the source's flag
_ONLY_FOR = {"--data": ("idle", "early_hit", "final_hit", "coverage"),
             "--streams": ("max_false_early", "max_false_final")}


def calibrate_command(args) -> int:
    use_threads(args.threads)
    from eevact.eventdata.formats import dataset_inputs
    from eevact.eventdata.streams import META_FILE as STREAMS_INDEX

    used = "--streams" if args.streams is not None else "--data"
    for flag, names in _ONLY_FOR.items():
        given = [n for n in names if getattr(args, n) is not None]
        if flag != used and given:
            raise InputError(f"--{given[0].replace('_', '-')} applies to {flag} only, not {used}")
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be positive, got {args.batch_size}")
    if args.evidence_steps is not None and args.evidence_steps < 0:
        raise InputError(f"--evidence-steps must be non-negative, got {args.evidence_steps}")
    inputs = [("ARTIFACT", args.artifact), *dataset_inputs("--data", args.data),
              ("--idle", None if args.idle is None else args.idle / STREAMS_INDEX),
              ("--streams", None if args.streams is None else args.streams / STREAMS_INDEX)]
    check_output_file(args.out, "--out", inputs=inputs)
    check_output_file(args.out.with_suffix(CALIBRATION_PNG), "--out", inputs=inputs)
    net = _artifact(args.artifact)
    trigger = (_calibrate_streams if args.streams is not None else _calibrate_clips)(net, args)
    return _write_trigger(net, trigger, args)


def _calibrate_clips(net, args) -> dict:
    from eevact.sim.evaluate_cli import open_test_split
    from eevact.trigger.calibrate import (TriggerRule, calibrate, collect_readout_input, readout_context,
                                          rest_floor_from_streams, rest_floor_zero_input)

    defaults = TriggerRule()
    rule = TriggerRule(*(defaults.early_hit if args.early_hit is None else args.early_hit,
                         defaults.final_hit if args.final_hit is None else args.final_hit,
                         defaults.coverage if args.coverage is None else args.coverage),
                       args.top_k, args.rest_steps).check(len(net.class_names))
    dataset = open_test_split(net, args.data, args.format, source=args.artifact, split="train")
    floor = (rest_floor_from_streams(net, args.idle) if args.idle is not None
             else rest_floor_zero_input(net))
    a, labels, lengths = collect_readout_input(net, dataset, args.batch_size)
    node, latency, startup = readout_context(net)
    trigger = calibrate(node, a, labels, lengths, rule, args.vth_early, args.vth_mean,
                        args.evidence_steps, latency=latency, startup=startup, rest_floor=floor)
    trigger["rule"]["data"] = recorded_path(args.data)
    return trigger


def _calibrate_streams(net, args) -> dict:
    from eevact.eventdata.events import Encoding
    from eevact.trigger.calibrate import readout_context
    from eevact.trigger.calibrate_streams import (MAX_FALSE_EARLY, MAX_FALSE_FINAL, StreamRule,
                                                  calibrate_streams, run_streams, train_entries)

    rule = StreamRule(tuple(args.max_false_early or MAX_FALSE_EARLY),
                      tuple(args.max_false_final or MAX_FALSE_FINAL), args.top_k,
                      args.rest_steps).check(len(net.class_names))
    streams = run_streams(net, train_entries(net, args.streams))
    node, latency, startup = readout_context(net)
    trigger = calibrate_streams(node, streams, net.class_names, Encoding.from_dict(net.encoding).bin_us,
                                rule, args.vth_early, args.vth_mean, args.evidence_steps,
                                latency=latency, startup=startup, progress=True)
    trigger["rule"]["data"] = recorded_path(args.streams)
    return trigger


def _write_trigger(net, trigger: dict, args) -> int:
    """The calibrated artifact and its plot written, one line per level and one for the rest."""
    from eevact.deploy.artifact import read_report, write_artifact
    from eevact.trigger.calibrate import apply_trigger, write_calibration_plot

    apply_trigger(net, trigger)
    write_artifact(args.out, net, report=read_report(args.artifact))
    plot = write_calibration_plot(trigger, args.out.with_suffix(CALIBRATION_PNG))
    rule = trigger["rule"]
    for key, name in (("early", "early level"), ("final", "mean level")):
        c = trigger[key]
        level = trigger["vth_early"] if key == "early" else trigger["vth_mean"]
        if rule.get("source") == "streams":
            print(f"{name} {level} ({c['chosen_by']}): {_stream_line(key, c['scores'], rule)}"
                  f"{'' if c['met'] else '  (budget not met: the fewest false triggers found)'}")
        else:
            note = "" if c["met"] else "  (target not met: the best level found)"
            print(f"{name} {level} ({c['chosen_by']}): hit {100 * c['hit']:.1f} %, "
                  f"coverage {100 * c['coverage']:.1f} %{note}")
    floor = trigger["rest_floor"]
    print(f"evidence window {trigger['evidence_steps']} steps (M_rest {trigger['M_rest']}); "
          f"rest floor {floor['v']} ({floor['source']}); rest_steps {rule['rest_steps']} "
          f"-> {args.out}, {plot}")
    return 0


def _stream_line(key: str, s: dict, rule: dict) -> str:
    """A level's stream scores in one line: false triggers per minute against the budget,
    then the actions it catches (early: its own scores; final: the deployed trigger's)."""
    trigger = "early" if key == "early" else "final"
    rates = s["false_per_minute"]
    budget = rule[f"max_false_{trigger}"]
    line = (f"false {trigger} triggers {_rate(rates['idle'][trigger])}/idle min, "
            f"{_rate(rates['background'][trigger])}/background min (budget {budget['idle']:g} / "
            f"{budget['background']:g}); ")
    if key == "early":
        return line + (f"early trigger in {_pct(s['early_detection_rate'])} of {s['actions']} "
                       f"actions, Top-{rule['top_k']} hit {_pct(s['early_topk_hit_rate'])}")
    latency = s["latency_ms"]["final_correct"]
    latency = "–" if latency is None else f"{latency['median']:.0f} ms"
    return line + (f"right class in {_pct(s['correct_rate'])} of {s['actions']} actions, median "
                   f"latency {latency}")


def _rate(x) -> str:
    return "–" if x is None else f"{x:.2f}"


# --- stream -----------------------------------------------------------------------------------

def _register_stream(sub) -> None:
    p = sub.add_parser(
        "stream", help="run a calibrated network as a trigger on an event stream",
        description="Runs the integer network (a calibrated trigger: eevact calibrate-trigger) on "
                    "one event file at batch 1, step by step in flat memory, and writes the "
                    "trigger events as JSON lines as they happen (OUT/triggers.jsonl: t_us, "
                    "early with its Top-K class set, final with its class, membranes), the "
                    "readout over time (OUT/readout.npz, OUT/readout.png with the segments and "
                    "triggers marked when a segment list is found) and OUT/stream.json. Ctrl-C "
                    "stops it with every line written so far intact.")
    p.add_argument("artifact", type=Path, help="calibrated network (.h5)")
    p.add_argument("--events", type=Path, required=True, metavar="REC",
                   help="event file: .npy (tonic layout), .aedat4, .raw (EVT 2/3), .dat, .csv")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--backend", choices=("reference", "lava"), default="reference",
                   help="reference: the batched integer reference (default); lava: Lava's CPU "
                        "simulator fed through its Injector (bit-exact, far slower)")
    p.add_argument("--format", choices=CAMERA_FORMAT_CHOICES, default=None,
                   help="event file format (default: from the file)")
    p.add_argument("--segments", type=Path, default=None, metavar="CSV",
                   help="segment list (start_us,end_us,label,kind) for the plot (default: "
                        "REC.segments.csv beside the stream when there is one)")
    p.add_argument("--window-steps", type=int, default=50, metavar="N",
                   help="steps binned and run together (default 50 = 0.1 s at 2 ms bins): "
                        "a trigger is reported at most N steps after its step")
    p.add_argument("--quiet", action="store_true", help="no progress bar, no line per trigger")
    add_device_argument(p)
    add_threads_argument(p)
    p.set_defaults(func=stream_command)


def _segments_for(events: Path, given: Path | None, n_classes: int):
    from eevact.eventdata.streams import read_segments, segments_path

    path = given if given is not None else segments_path(events)
    if given is None and not path.is_file():
        return None
    return read_segments(path, n_classes)


def stream_command(args) -> int:
    use_threads(args.threads)
    from eevact.eventdata.camera import open_event_file
    from eevact.eventdata.events import Encoding
    from eevact.trigger.stream import OUTPUT_FILES, SUMMARY_FILE, stream_events

    if args.window_steps < 1:
        raise InputError(f"--window-steps must be positive, got {args.window_steps}")
    check_output_dir(args.out, "--out", files=OUTPUT_FILES,
                     inputs=[("ARTIFACT", args.artifact), ("--events", args.events),
                             ("--segments", args.segments)])
    net = _artifact(args.artifact)
    encoding = Encoding.from_dict(net.encoding)
    events = open_event_file(args.events, args.format, encoding.sensor_size)
    segments = _segments_for(args.events, args.segments, len(net.class_names))

    def say(e):
        if e["kind"] == "early":
            print(f"{e['t_us'] / 1e6:9.3f} s  early  {', '.join(e['names'])}", flush=True)
        else:
            print(f"{e['t_us'] / 1e6:9.3f} s  FINAL  {e['name']}", flush=True)

    result = stream_events(net, events, args.out, backend=args.backend,
                           window_steps=args.window_steps, segments=segments,
                           progress=not args.quiet, on_event=None if args.quiet else say,
                           device=args.device)
    print(f"{result.steps} steps in {result.seconds:.1f} s ({result.steps_per_s:.0f} steps/s), "
          f"{sum(e['kind'] == 'early' for e in result.triggers)} early and "
          f"{sum(e['kind'] == 'final' for e in result.triggers)} final triggers "
          f"-> {args.out / SUMMARY_FILE}")
    return 0


# --- evaluate-streams -------------------------------------------------------------------------

def _register_evaluate(sub) -> None:
    p = sub.add_parser(
        "evaluate-streams", help="trigger metrics over a folder of labelled streams",
        description="Streams every stream of a stream folder (eevact data synth --streams) "
                    "through the calibrated network and scores the triggers against the "
                    "segment lists: detection rate, latency from action onset to the first early "
                    "and final trigger (distribution), false triggers per minute in idle and "
                    "background stretches, wrong-class triggers; and as online action "
                    "detection is measured: the point-level AP of action starts (Shou et al. "
                    "2018: final triggers, and early triggers' top-1 class, as predicted starts "
                    "scored by the class's membrane, right within --offsets-s of a start of "
                    "their class, p-mAP over the classes) and the per-step mAP (TVSeries / "
                    "THUMOS'14 per-frame protocol: every step ranked by each class's readout "
                    "membrane), both with the all-point interpolated AP. Writes "
                    "OUT/streams.json, OUT/streams.md, OUT/latency.png and each stream's own "
                    "output in OUT/<stream>/ (docs/design.md, 'The trigger').")
    p.add_argument("artifact", type=Path, help="calibrated network (.h5)")
    p.add_argument("--streams", type=Path, required=True, metavar="DIR", help="stream folder")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--split", choices=("train", "test", "all"), default="test",
                   help="which streams (default test: subjects the network never saw)")
    p.add_argument("--backend", choices=("reference", "lava"), default="reference",
                   help="reference (default) or lava (bit-exact, far slower)")
    p.add_argument("--grace-s", type=float, default=0.5, metavar="S",
                   help="an action owns the triggers up to S seconds after it ends (default 0.5)")
    p.add_argument("--offsets-s", type=float, nargs="+", default=list(START_OFFSETS_S), metavar="S",
                   help="offsets of the point-level AP of action starts: a predicted start is "
                        "right when |t - start| < S of a start of its class; one p-mAP per "
                        "offset, in increasing order (default "
                        f"{' '.join(f'{o:g}' for o in START_OFFSETS_S)})")
    p.add_argument("--limit", type=int, default=None, metavar="N", help="only the first N streams")
    add_device_argument(p)
    add_threads_argument(p)
    p.set_defaults(func=evaluate_streams_command)


def evaluate_streams_command(args) -> int:
    use_threads(args.threads)
    import numpy as np

    from eevact.atomic import write_text
    from eevact.eventdata.camera import open_event_file
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.streams import META_FILE as STREAMS_INDEX, read_segments, read_streams
    from eevact.trigger.stream import stream_events
    from eevact.trigger.stream_metrics import (match_stream, per_step_map, plot_latency, start_pmaps,
                                               step_labels, summarize, summary_markdown)

    if args.grace_s < 0:
        raise InputError(f"--grace-s must be non-negative, got {args.grace_s}")
    if not all(0 < o < np.inf for o in args.offsets_s):   # also refuses nan
        raise InputError(f"--offsets-s must be positive and finite, got {' '.join(map(str, args.offsets_s))}")
    offsets = sorted(set(args.offsets_s))
    check_output_dir(args.out, "--out", files=(STREAMS_JSON, STREAMS_MD, LATENCY_PNG),
                     inputs=[("ARTIFACT", args.artifact), ("--streams", args.streams / STREAMS_INDEX)])
    net = _artifact(args.artifact)
    meta, entries = read_streams(args.streams)
    if list(meta.get("class_names", [])) != list(net.class_names):
        raise InputError(f"streams {args.streams} have other classes than {args.artifact}")
    entries = [e for e in entries if args.split == "all" or e.get("split") == args.split]
    if args.limit is not None:
        entries = entries[:max(0, args.limit)]
    if not entries:
        raise InputError(f"{args.streams} holds no {args.split} streams")
    bin_us = Encoding.from_dict(net.encoding).bin_us
    per_stream, seconds, steps = [], 0.0, 0
    scored, step_v, step_y = [], [], []   # (segments, triggers); every step's v and class
    for e in entries:
        name = Path(e["path"]).stem
        segments = read_segments(e["segments"], len(net.class_names))
        windows = []
        result = stream_events(net, open_event_file(e["path"]), args.out / name,
                               backend=args.backend, segments=segments, progress=True,
                               on_readout=lambda v, _: windows.append(v.copy()), device=args.device)
        per_stream.append((name, match_stream(result.triggers, segments, int(args.grace_s * 1e6))))
        scored.append((segments, result.triggers))
        step_v.append(np.concatenate(windows))   # a stream has events, so one window at least
        step_y.append(step_labels(segments, result.steps, result.t0_us, bin_us))
        seconds += result.seconds
        steps += result.steps
    summary = summarize([m for _, m in per_stream])
    started = time.perf_counter()
    summary["action_start_pmap"] = start_pmaps(scored, net.class_names, offsets)
    summary["per_step_map"] = per_step_map(np.concatenate(step_v), np.concatenate(step_y),
                                           net.class_names)
    summary["online_metrics_seconds"] = round(time.perf_counter() - started, 3)
    summary.update({"artifact": recorded_path(args.artifact), "streams_dir": recorded_path(args.streams),
                    "split": args.split, "backend": args.backend, "grace_s": args.grace_s,
                    "steps": steps, "seconds": round(seconds, 2),
                    "steps_per_s": round(steps / seconds, 1) if seconds else None,
                    "trigger": {k: v for k, v in net.metadata.get("trigger", {}).items()
                                if k in ("vth_early", "vth_mean", "top_k", "rule")},
                    "per_stream": {n: m for n, m in per_stream}})
    write_text(args.out / STREAMS_JSON, json.dumps(summary, indent=1) + "\n")
    write_text(args.out / STREAMS_MD,
               summary_markdown(summary, per_stream, f"Trigger on {len(per_stream)} {args.split} streams"))
    plot_latency([r for _, m in per_stream for r in m["actions"]], args.out / LATENCY_PNG)
    print(f"{summary['actions']} actions in {len(per_stream)} streams: detection "
          f"{_pct(summary['detection_rate'])}, right class {_pct(summary['correct_rate'])}, "
          f"false final triggers/min idle {summary['false_per_minute']['idle']['final']}, "
          f"p-mAP of starts at {'/'.join(f'{o:g}' for o in offsets)} s "
          f"{'/'.join(_pct(x) for x in summary['action_start_pmap']['final']['map'])}, "
          f"per-step mAP {_pct(summary['per_step_map']['map'])} -> {args.out / STREAMS_MD}")
    return 0


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"
