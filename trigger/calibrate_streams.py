"""Choosing the trigger's levels on the training split's untrimmed streams
(``eevact calibrate-trigger --streams``).

What a camera-triggered system is deployed on is a stream, not a clip: long idle and
background stretches (``Segment.kind``) with an action now and then. An installer states
what false triggers the site can bear, so **the false-trigger budgets come first**, and
within them the trigger is made as early and as right as it gets.

The integer reference runs every ``train``-split stream of the stream folder **once**
(:func:`run_streams`: batch 1, binned as ``eevact stream`` bins it, the readout's input
``a`` (the Dense before it, int ``(T, classes)``) kept per step). For each candidate the
readout is then *replayed* on that input exactly (:func:`eevact.trigger.calibrate.replay`,
the reference's compiled rule, with the arming rule of ``rest_steps``), its outputs turned
into trigger events exactly as ``eevact stream`` names them
(:func:`eevact.trigger.stream.trigger_events`; a step ``k`` is reported at ``t0 +
(k+1)·bin`` µs) and scored by ``evaluate-streams``' matching
(:func:`eevact.trigger.stream_metrics.match_stream` with a grace of ``GRACE_US`` = 0.5 s,
:func:`~eevact.trigger.stream_metrics.summarize`): false triggers per idle and per
background minute (minutes outside the action windows ``[start, end + grace)``), actions
with an early trigger whose Top-``K`` set holds the class, actions whose final trigger has
the right class, latencies from onset (ms).

1. **Early level** ``vth_early`` (the final trigger switched off, so the early trigger is
   judged on its own): the lowest candidate whose false early triggers per idle minute and
   per background minute are both within ``--max-false-early IDLE BG`` (default
   :data:`MAX_FALSE_EARLY`: 1 per idle minute, 3 per background minute). The rest floor is
   its lower bound: the candidates start at ``(floor >> 6) + 1``, ``floor`` the highest
   class membrane in the idle segments of the same streams after
   :data:`~eevact.trigger.calibrate.IDLE_SETTLE_US` (:func:`idle_floor`).
2. **Mean level** ``vth_mean`` **and evidence window** ``W`` (``M_rest = vth_mean·W``, ``W``
   from :data:`~eevact.trigger.calibrate.EVIDENCE_STEPS`; with that early level, both
   triggers on, as deployed): among the pairs whose false final triggers per idle and per
   background minute are within ``--max-false-final IDLE BG`` (default
   :data:`MAX_FALSE_FINAL`: 0.1 per idle minute, 0.5 per background minute), the one with
   the most actions whose final trigger has the right class; ties: the lower median latency
   of those right finals, then the lower level, then the shorter window.

Where no candidate is within a budget, the one with the fewest false triggers of that kind
(idle and background counted together) is taken (ties as above) and ``met`` says false.
A kind of stretch the streams do not have (no idle minutes, say) sets no limit.

The defaults: an early trigger only wakes the next stage (buffers the frames, readies a
heavier model), so a false one costs little; one per idle minute keeps that stage asleep
most of the time, and three per background minute allows for people passing, which the
synthetic background (a drifting object) stands for and which no camera trigger can always
tell from an action's start. A final trigger acts (an alarm, a command): one per ten idle
minutes and one per two background minutes is what a site can bear without muting it.

Candidates are :data:`~eevact.trigger.calibrate.CANDIDATES` quantiles of what the streams
reach (:func:`eevact.trigger.calibrate._candidates`): the peak membrane of each segment of
the training streams, over its classes (early: ``>> 6``, the level's units; mean: state
units; a running mean since the readout last rested does not exceed its membrane's peak).
Levels given by the user are kept (``chosen_by``: ``"user"``) and scored the same way.
Everything goes into ``metadata["trigger"]``; ``early.scores`` are the early trigger's on
its own, ``final.scores`` those of the deployed trigger (both on): what ``evaluate-streams
--split train`` reports on the same streams.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eevact.errors import InputError
from eevact.quantize.ir import STATE_MAX, VTH_BITS, VTH_SHIFT, LIReadout
from eevact.trigger.calibrate import (CANDIDATES, EVIDENCE_STEPS, IDLE_QUANTILE, IDLE_SETTLE_US,
                                      REST_STEPS, TriggerRule, _candidates, replay, with_levels)
from eevact.trigger.stream_metrics import GRACE_US, match_stream, segment_steps, summarize

#: False early triggers allowed per minute: (idle, background).
MAX_FALSE_EARLY = (1.0, 3.0)
#: False final triggers allowed per minute: (idle, background).
MAX_FALSE_FINAL = (0.1, 0.5)
KINDS = ("idle", "background")


@dataclass(frozen=True)
class StreamRule:
    """The stream calibration's parameters: budgets in false triggers per minute ``(idle,
    background)``, the early class set ``top_k``, ``rest_steps``, the matching's grace (µs)."""
    max_false_early: tuple[float, float] = MAX_FALSE_EARLY
    max_false_final: tuple[float, float] = MAX_FALSE_FINAL
    top_k: int = 5
    rest_steps: int = REST_STEPS
    grace_us: int = GRACE_US

    def check(self, n_classes: int) -> "StreamRule":
        for name in ("max_false_early", "max_false_final"):
            budget = getattr(self, name)
            if len(budget) != 2 or not all(0.0 <= float(b) < math.inf for b in budget):
                raise InputError(f"--{name.replace('_', '-')} must be two non-negative finite "
                                 f"rates (idle, background per minute), got "
                                 f"{' '.join(str(b) for b in budget)}")
        TriggerRule(top_k=self.top_k, rest_steps=self.rest_steps).check(n_classes)
        return self


@dataclass
class TrainStream:
    """One stream as the calibration sees it: its segments, where step 0's bin starts
    (µs, the file's clock) and the readout's input ``a`` int32 ``(T, classes)``."""
    name: str
    segments: list
    t0_us: int
    a: np.ndarray


def train_entries(net, root, split: str = "train") -> list[dict]:
    """The ``split`` entries of the stream folder ``root`` (``read_streams``) with their
    segment lists (``segment_list``), checked before any stream runs: the folder's classes
    are the network's, there is at least one, and some segment is idle (the rest floor)."""
    from eevact.eventdata.streams import read_segments, read_streams

    meta, entries = read_streams(root)
    if list(meta.get("class_names", [])) != list(net.class_names):
        raise InputError(f"streams {root} have classes {meta.get('class_names')}, the network "
                         f"{net.class_names}")
    entries = [{**e, "segment_list": read_segments(e["segments"], len(net.class_names))}
               for e in entries if e.get("split") == split]
    if not entries:
        raise InputError(f"the stream folder {root} holds no {split} streams")
    if not any(s.kind == "idle" for e in entries for s in e["segment_list"]):
        raise InputError(f"the {split} streams of {root} have no idle segments")
    return entries


def run_streams(net, entries: list[dict], progress: bool = True) -> list[TrainStream]:
    """The integer reference once over each stream of ``entries`` (:func:`train_entries`) at
    batch 1, every state carried (:class:`~eevact.sim.reference.ReferenceStream`), binned
    from the first event's bin as ``eevact stream`` bins
    (:func:`~eevact.trigger.stream.frame_windows`), keeping the readout's input ``a`` at
    every step."""
    import torch
    from tqdm import tqdm

    from eevact.eventdata.camera import open_event_file
    from eevact.eventdata.events import Encoding
    from eevact.sim.reference import ReferenceStream
    from eevact.trigger.stream import WINDOW_STEPS, frame_windows, noting_first_bin

    encoding = Encoding.from_dict(net.encoding)
    out = []
    for e in tqdm(entries, desc="calibrate (reference over the streams)", unit="stream",
                  disable=not progress):
        segments = e["segment_list"]
        pieces: list[np.ndarray] = []

        def keep(step0, name, node, ins, recorded, pieces=pieces):
            if name == net.output_name:
                pieces.append(ins[0][:, 0].to(torch.int32).numpy())
        stream, t0 = ReferenceStream(net, 1, count_synops=False, observe=keep), []
        chunks = noting_first_bin(open_event_file(e["path"]).chunks(), encoding.bin_us, t0)
        for frames in frame_windows(chunks, encoding, WINDOW_STEPS * 10):
            stream.feed(frames[:, None])
        out.append(TrainStream(Path(e["path"]).stem, segments, t0[0], np.concatenate(pieces)))
    return out


def idle_floor(tops: list[np.ndarray], streams: list[TrainStream], bin_us: int,
               split: str = "train", root=None) -> dict:
    """The rest floor: the :data:`IDLE_QUANTILE` quantile of ``tops`` (per stream, the
    highest class membrane at each step) over the steps wholly inside an ``idle`` segment,
    :data:`IDLE_SETTLE_US` after it starts (the network still answers the action before):
    steps ``⌈(start + settle − t0)/bin⌉ ≤ k < ⌊(end − t0)/bin⌋``."""
    levels = []
    for top, s in zip(tops, streams):
        for seg in s.segments:
            if seg.kind == "idle":
                a = max(0, -(-(seg.start_us + IDLE_SETTLE_US - s.t0_us) // bin_us))
                b = min(top.size, (seg.end_us - s.t0_us) // bin_us)
                if a < b:
                    levels.append(top[a:b])
    if not levels:
        raise InputError(f"the {split} streams{'' if root is None else f' of {root}'} have no "
                         "idle segments")
    levels = np.concatenate(levels)
    return {"source": f"idle segments of the {split} streams", "streams": len(streams),
            "steps": int(levels.size), "quantile": IDLE_QUANTILE, "settle_us": IDLE_SETTLE_US,
            "v": int(np.quantile(levels, IDLE_QUANTILE, method="higher"))}


def stream_scores(node: LIReadout, streams: list[TrainStream], class_names, bin_us: int,
                  rule: StreamRule) -> dict:
    """``evaluate-streams``' summary of the readout ``node`` replayed on every stream: its
    trigger events as ``eevact stream`` names them, matched to the segments."""
    import torch

    from eevact.trigger.stream import trigger_events

    level = int(node.vth_early) << VTH_SHIFT
    matched = []
    for s in streams:
        out = replay(node, s.a[:, None])
        events = trigger_events({k: torch.from_numpy(out[k]) for k in ("v", "early", "mean")}, 0,
                                s.t0_us, bin_us, class_names, rule.top_k, level)
        matched.append(match_stream(events, s.segments, rule.grace_us))
    return summarize(matched)


def _rate(scores: dict, kind: str, trigger: str) -> float:
    """False ``trigger`` events per minute of ``kind``; 0 when the streams have none of it."""
    return scores["false_per_minute"][kind][trigger] or 0.0


def _row(level: int, scores: dict, trigger: str, **extra) -> dict:
    false = scores["false_triggers"]
    row = {"level": int(level), **extra,
           "false_idle": _rate(scores, "idle", trigger),
           "false_background": _rate(scores, "background", trigger),
           "false": sum(false[k][trigger] for k in KINDS)}
    if trigger == "early":
        latency = scores["latency_ms"]["early"]
        row.update(detected=scores["early_detection_rate"], hit=scores["early_topk_hit_rate"])
    else:
        latency = scores["latency_ms"]["final_correct"]
        row.update(detected=scores["detection_rate"], correct_rate=scores["correct_rate"],
                   correct=0 if latency is None else latency["n"])
    row["latency_ms"] = None if latency is None else latency["median"]
    return row


def _within(row: dict, budget) -> bool:
    return row["false_idle"] <= budget[0] and row["false_background"] <= budget[1]


def _final_key(row: dict):
    """Most right-class finals, then the lower median latency, lower level, shorter window."""
    latency = math.inf if row["latency_ms"] is None else row["latency_ms"]
    return (-row["correct"], latency, row["level"], row["evidence_steps"])


def choose_early(rows: list[dict], budget) -> tuple[dict, bool]:
    """The lowest level within ``budget``, else the fewest false early triggers (lower level)."""
    ok = [r for r in rows if _within(r, budget)]
    if ok:
        return min(ok, key=lambda r: r["level"]), True
    return min(rows, key=lambda r: (r["false"], r["level"])), False


def choose_final(rows: list[dict], budget) -> tuple[dict, bool]:
    """Within ``budget`` the best by :func:`_final_key`, else the fewest false final
    triggers (then :func:`_final_key`)."""
    ok = [r for r in rows if _within(r, budget)]
    if ok:
        return min(ok, key=_final_key), True
    return min(rows, key=lambda r: (r["false"], *_final_key(r))), False


class _Replayer:
    """Scores of the readout with given levels on the streams (the module's rule)."""

    def __init__(self, node, streams, class_names, bin_us, rule, latency, startup):
        self.node, self.streams, self.class_names = node, streams, class_names
        self.bin_us, self.rule, self.latency, self.startup = bin_us, rule, latency, startup

    def readout(self, early, mean, early_on, mean_on, window=0, rest=None) -> LIReadout:
        rest = self.rule.rest_steps if rest is None else rest
        return with_levels(self.node, early, mean, early_on, mean_on, rest, self.latency,
                           self.startup, int(mean) * int(window))

    def scores(self, early, mean, mean_on, window=0) -> dict:
        return stream_scores(self.readout(early, mean, True, mean_on, window), self.streams,
                             self.class_names, self.bin_us, self.rule)

    def early_rows(self, levels, progress=False) -> list[dict]:
        from tqdm import tqdm
        return [_row(level, self.scores(level, STATE_MAX, False), "early")
                for level in tqdm(levels, desc="early level", unit="level", disable=not progress)]

    def final_rows(self, vth_early, levels, windows, progress=False) -> list[dict]:
        from tqdm import tqdm
        pairs = [(w, m) for w in windows for m in levels]
        return [_row(m, self.scores(vth_early, m, True, w), "final", evidence_steps=int(w))
                for w, m in tqdm(pairs, desc="mean level and window", unit="pair",
                                 disable=not progress)]


def segment_peaks(v: list[np.ndarray], streams: list[TrainStream], bin_us: int) -> np.ndarray:
    """The highest membrane ``v`` (over classes) of each segment with steps, every stream."""
    peaks = []
    for vs, s in zip(v, streams):
        for seg in s.segments:
            first, last = segment_steps(seg, s.t0_us, bin_us)
            if first < min(last, vs.shape[0]):
                peaks.append(int(vs[first:last].max()))
    return np.asarray(peaks, dtype=np.int64)


def calibrate_streams(node: LIReadout, streams: list[TrainStream], class_names, bin_us: int,
                      rule: StreamRule, vth_early: int | None = None, vth_mean: int | None = None,
                      evidence_steps: int | None = None, *, latency: int = 0,
                      startup: bool = False, progress: bool = False) -> dict:
    """The levels by the module's rule; returns ``metadata["trigger"]``: ``rule`` (``split``
    train, ``source`` streams, the budgets), ``rest_floor``, ``vth_early``, ``vth_mean``,
    ``evidence_steps``, ``M_rest``, and per level ``{"chosen_by", "met", "scores", "curve":
    [{"level"[, "evidence_steps"], "false_idle", "false_background", "false", "detected",
    "hit" | "correct_rate", "correct", "latency_ms"}, …]}`` (false triggers per minute, their
    count, fractions of the actions, median latency in ms)."""
    rule = rule.check(int(node.n_classes))
    run = _Replayer(node, streams, class_names, bin_us, rule, latency, startup)
    v = [stream_membranes(node, s) for s in streams]   # the levels do not change v
    floor = idle_floor([x.max(axis=1) for x in v], streams, bin_us)
    windows = EVIDENCE_STEPS if evidence_steps is None else (int(evidence_steps),)
    result = {"rule": {"split": "train", "source": "streams", "streams": len(streams),
                       "max_false_early": dict(zip(KINDS, map(float, rule.max_false_early))),
                       "max_false_final": dict(zip(KINDS, map(float, rule.max_false_final))),
                       "top_k": int(rule.top_k), "rest_steps": int(rule.rest_steps),
                       "grace_s": rule.grace_us / 1e6, "candidates": CANDIDATES,
                       "evidence_steps_tried": [int(w) for w in windows]},
              "rest_floor": floor}
    peaks = segment_peaks(v, streams, bin_us)
    vth_max = (1 << VTH_BITS) - 1
    rows, chosen_by = [], "user"
    if vth_early is None:
        lowest = min(vth_max, (floor["v"] >> VTH_SHIFT) + 1)
        rows = run.early_rows(_candidates(peaks >> VTH_SHIFT, lowest, vth_max), progress)
        vth_early, chosen_by = choose_early(rows, rule.max_false_early)[0]["level"], "rule"
    scores = run.scores(vth_early, STATE_MAX, False)
    result["early"] = {"chosen_by": chosen_by,
                       "met": _within(_row(vth_early, scores, "early"), rule.max_false_early),
                       "scores": scores, "curve": rows}
    rows, chosen_by = [], "user"
    window = windows[0] if evidence_steps is not None else 0
    if vth_mean is None:
        rows = run.final_rows(vth_early, _candidates(peaks, 0, STATE_MAX), windows, progress)
        best = choose_final(rows, rule.max_false_final)[0]
        vth_mean, window, chosen_by = best["level"], best["evidence_steps"], "rule"
    scores = run.scores(vth_early, vth_mean, True, window)
    result["final"] = {"chosen_by": chosen_by,
                       "met": _within(_row(vth_mean, scores, "final", evidence_steps=int(window)),
                                      rule.max_false_final),
                       "scores": scores, "curve": rows}
    result["vth_early"], result["vth_mean"] = int(vth_early), int(vth_mean)
    result["evidence_steps"] = int(window)
    result["M_rest"] = int(vth_mean) * int(window)
    return result


def stream_membranes(node: LIReadout, stream: TrainStream) -> np.ndarray:
    """The readout's membranes ``v`` int64 ``(T, classes)`` on the stream (its levels and
    arming do not change them)."""
    return replay(node, stream.a[:, None])["v"][:, 0]
