"""How well a trigger did on labelled streams: detection, latency, false and wrong triggers.

Matching (per stream): an action segment ``[start, end)`` owns the trigger events in its
window ``[start, end + grace)`` (the readout lags the input by the pipeline's latency and
its own integration). Its **early** event is the first early event in the window (a
*hit* when its Top-K set holds the action's class), its **final** event the first final
event (*correct* when its class is the action's); further final events in the same window
are *repeats*. Every event outside all action windows is a **false trigger**, counted per
kind of the segment it falls in (``idle``: noise only; ``background``: motion that is no
class) and divided by the minutes of that kind outside the windows.

Latency: from the action's onset (``start``) to its early / final event, in ms.

Measured as online action detection is measured, two more numbers (both with the
:func:`average_precision` below):

* **Point-level AP of action starts** (:func:`action_start_ap`; Shou et al., "Online
  Detection of Action Start in Untrimmed, Streaming Videos", ECCV 2018): every predicted
  start ``(t, class, score)`` of all streams, sorted by score (highest first), is a true
  positive when a ground-truth action of its class in its stream starts within the offset,
  ``|t − start| < offset`` (absolute distance, strictly below), and that start is not
  matched yet; of several such starts it takes the nearest (ties: the earlier). Each start
  is matched at most once, so a second prediction of the same start is a false positive.
  AP per class over that class's predictions, p-mAP the mean over the classes with
  ground-truth starts (a class without predictions scores 0; predictions of a class that
  has no start count in no AP). The predicted starts (:func:`predicted_starts`): each
  **final** trigger with its class, scored by that class's readout membrane ``v`` at the
  trigger step (the highest of the classes that crossed, which is how the class is chosen);
  and, second, each **early** trigger with its top-1 class and that class's ``v``.
* **Per-step mAP** (:func:`per_step_map`; the per-frame protocol of TVSeries, De Geest et
  al. ECCV 2016, and THUMOS'14 as in Gao et al.'s RED): every step of every stream has a
  score per class, the readout membrane ``v`` (int64, every step); for each class all steps
  are ranked by that class's score, a step is positive when its bin starts inside an action
  segment of that class (:func:`step_labels`; idle and background steps are negatives for
  every class), AP per class, mean over the classes with positive steps. No allowance for
  the readout's lag: a step counts where its bin lies.
"""
from __future__ import annotations

import numpy as np

GRACE_US = 500_000
#: Offsets (s) of the point-level AP of action starts (``evaluate-streams --offsets-s``):
#: Shou et al. use 1–10 s on 30 fps video; at 2 ms steps a trigger's latency is 0.1–1 s.
START_OFFSETS_S = (0.1, 0.2, 0.5, 1.0)


def match_stream(triggers: list[dict], segments, grace_us: int = GRACE_US) -> dict:
    """One stream's actions with their early/final events, and the false events."""
    actions = [s for s in segments if s.kind == "action"]
    windows = [(s.start_us, s.end_us + grace_us) for s in actions]
    rows = [{"label": s.label, "start_us": s.start_us, "end_us": s.end_us, "early": None,
             "final": None, "repeats": 0} for s in actions]
    false = {"idle": {"early": 0, "final": 0}, "background": {"early": 0, "final": 0}}
    for e in triggers:
        t = e["t_us"]
        owner = next((i for i, (a, b) in enumerate(windows) if a <= t < b), None)
        if owner is None:
            kind = next((s.kind for s in segments if s.start_us <= t < s.end_us), "idle")
            false["background" if kind == "background" else "idle"][e["kind"]] += 1
            continue
        row = rows[owner]
        latency_ms = (t - row["start_us"]) / 1000.0
        if e["kind"] == "early" and row["early"] is None:
            row["early"] = {"t_us": t, "latency_ms": latency_ms, "classes": e["classes"],
                            "hit": row["label"] in e["classes"]}
        elif e["kind"] == "final":
            if row["final"] is None:
                row["final"] = {"t_us": t, "latency_ms": latency_ms, "class": e["class"],
                                "correct": e["class"] == row["label"]}
            else:
                row["repeats"] += 1
    minutes = {"idle": 0.0, "background": 0.0}
    for s in segments:
        if s.kind == "action":
            continue
        covered = sum(max(0, min(s.end_us, b) - max(s.start_us, a)) for a, b in windows)
        minutes["background" if s.kind == "background" else "idle"] += \
            (s.end_us - s.start_us - covered) / 60e6
    return {"actions": rows, "false": false, "minutes": minutes}


def _distribution(values: list[float]) -> dict | None:
    if not values:
        return None
    v = np.asarray(values, dtype=np.float64)
    return {"n": int(v.size), "median": round(float(np.median(v)), 1),
            "p10": round(float(np.percentile(v, 10)), 1),
            "p90": round(float(np.percentile(v, 90)), 1),
            "mean": round(float(v.mean()), 1)}


def summarize(matched: list[dict]) -> dict:
    """Totals over streams (each a :func:`match_stream` result)."""
    rows = [r for m in matched for r in m["actions"]]
    n = len(rows)
    early = [r["early"] for r in rows if r["early"] is not None]
    final = [r["final"] for r in rows if r["final"] is not None]
    minutes = {k: sum(m["minutes"][k] for m in matched) for k in ("idle", "background")}
    false = {k: {e: sum(m["false"][k][e] for m in matched) for e in ("early", "final")}
             for k in ("idle", "background")}

    def rate(count, total):
        return round(count / total, 4) if total else None

    return {
        "streams": len(matched), "actions": n,
        "detection_rate": rate(len(final), n),
        "correct_rate": rate(sum(f["correct"] for f in final), n),
        "early_detection_rate": rate(len(early), n),
        "early_topk_hit_rate": rate(sum(e["hit"] for e in early), n),
        "wrong_class_finals": sum(not f["correct"] for f in final),
        "early_misses": sum(not e["hit"] for e in early),
        "repeats": sum(r["repeats"] for r in rows),
        "latency_ms": {"early": _distribution([e["latency_ms"] for e in early]),
                       "final": _distribution([f["latency_ms"] for f in final]),
                       "final_correct": _distribution([f["latency_ms"] for f in final if f["correct"]])},
        "false_triggers": false,
        "false_per_minute": {k: {e: rate(false[k][e], minutes[k]) for e in ("early", "final")}
                             for k in ("idle", "background")},
        "minutes_without_action": {k: round(v, 3) for k, v in minutes.items()},
    }


def average_precision(scores, positive, n_positive: int) -> float | None:
    """AP of a ranking: ``scores`` (higher first) of predictions that are true positives
    where ``positive``, against ``n_positive`` ground-truth items (some may have no
    prediction). The **all-point interpolated AP** of PASCAL VOC 2010+ and ActivityNet
    (``interpolated_prec_rec``): precision ``p`` and recall ``r`` after each threshold,
    ``p`` replaced by its envelope ``max_{r' ≥ r} p(r')``, AP = Σ (r_i − r_{i−1})·p_i.
    **Ties**: predictions of equal score enter the ranking together (one point of the curve
    per distinct score), so the AP does not depend on their order. None when there is no
    ground truth, 0 when there are no predictions."""
    if n_positive <= 0:
        return None
    scores = np.asarray(scores)
    if scores.size == 0:
        return 0.0
    order = np.argsort(scores, kind="stable")[::-1]   # no negation: int64 scores stay exact
    ranked = scores[order]
    hits = np.cumsum(np.asarray(positive, dtype=bool)[order])
    ends = np.flatnonzero(np.append(ranked[1:] != ranked[:-1], True))  # last of each score
    precision = hits[ends] / (ends + 1.0)
    recall = hits[ends] / float(n_positive)
    envelope = np.maximum.accumulate(precision[::-1])[::-1]
    return float(np.sum(np.diff(recall, prepend=0.0) * envelope))


def predicted_starts(triggers: list[dict], kind: str = "final") -> list[tuple[int, int, int]]:
    """``(t_us, class, score)`` of one stream's predicted action starts: ``final`` triggers
    with their class and its membrane (``max v``: the class is the highest of those that
    crossed), or ``early`` triggers with their top-1 class and its membrane (``v[0]``)."""
    if kind == "final":
        return [(e["t_us"], e["class"], max(e["v"])) for e in triggers if e["kind"] == "final"]
    if kind == "early":
        return [(e["t_us"], e["classes"][0], e["v"][0]) for e in triggers if e["kind"] == "early"]
    raise ValueError(f"unknown kind {kind!r} (final or early)")


def action_starts(segments) -> list[tuple[int, int]]:
    """``(start_us, class)`` of a stream's action segments: the ground-truth starts."""
    return [(s.start_us, s.label) for s in segments if s.kind == "action"]


def action_start_ap(streams, n_classes: int, offset_us: int) -> dict[int, float]:
    """Point-level AP of action starts (module docstring) at one offset: ``streams`` a list
    of ``(starts, predictions)`` per stream (:func:`action_starts`,
    :func:`predicted_starts`); the AP of every class that has a start. Greedy matching
    goes by score, highest first (equal scores: in stream order, then in time)."""
    n_true = np.zeros(n_classes, dtype=np.int64)
    for starts, _ in streams:
        for _, c in starts:
            n_true[c] += 1
    ranked = sorted(((-score, i, t, c) for i, (_, preds) in enumerate(streams)
                     for t, c, score in preds))
    matched: set[tuple[int, int]] = set()
    scores = [[] for _ in range(n_classes)]
    hits = [[] for _ in range(n_classes)]
    for neg, i, t, c in ranked:
        if not 0 <= c < n_classes:
            continue
        free = [(abs(t - start), start, j) for j, (start, label) in enumerate(streams[i][0])
                if label == c and (i, j) not in matched and abs(t - start) < offset_us]
        if free:
            matched.add((i, min(free)[2]))
        scores[c].append(-neg)
        hits[c].append(bool(free))
    return {c: average_precision(scores[c], hits[c], int(n_true[c]))
            for c in range(n_classes) if n_true[c]}


def action_start_pmap(streams, class_names, offsets_s=START_OFFSETS_S) -> dict:
    """:func:`action_start_ap` at every offset: ``map`` (one per offset, the mean over the
    classes with starts) and ``ap`` per class name (one per offset)."""
    per_offset = [action_start_ap(streams, len(class_names), int(round(o * 1e6))) for o in offsets_s]
    classes = sorted(per_offset[0]) if per_offset else []
    return {"predictions": sum(len(p) for _, p in streams),
            "map": [round(float(np.mean(list(ap.values()))), 4) if ap else None for ap in per_offset],
            "ap": {class_names[c]: [round(ap[c], 4) for ap in per_offset] for c in classes}}


def start_pmaps(streams, class_names, offsets_s=START_OFFSETS_S) -> dict:
    """Both p-mAPs of action starts over ``streams``, a list of ``(segments, triggers)``:
    ``final`` (final triggers) and ``early_top1`` (early triggers' top-1 class)."""
    starts = [action_starts(segments) for segments, _ in streams]
    return {"offsets_s": [float(o) for o in offsets_s], "starts": sum(map(len, starts)),
            **{key: action_start_pmap([(s, predicted_starts(t, kind)) for s, (_, t) in zip(starts, streams)],
                                      class_names, offsets_s)
               for key, kind in (("final", "final"), ("early_top1", "early"))}}


def step_labels(segments, steps: int, t0_us: int, bin_us: int) -> np.ndarray:
    """The class of each of ``steps`` steps (step ``k``'s bin starts at ``t0 + k·bin``): the
    label of the action segment ``[start, end)`` its bin starts in, −1 where none does."""
    labels = np.full(int(steps), -1, dtype=np.int64)
    for s in segments:
        if s.kind == "action":
            labels[slice(*segment_steps(s, t0_us, bin_us))] = s.label
    return labels


def segment_steps(segment, t0_us: int, bin_us: int) -> tuple[int, int]:
    """``(first, last)``: the steps ``first ≤ k < last`` whose bin starts in the segment's
    ``[start, end)``, ``first = max(0, ⌈(start − t0)/bin⌉)``, ``last = max(0, ⌈(end − t0)/bin⌉)``."""
    return (max(0, -((t0_us - segment.start_us) // bin_us)),
            max(0, -((t0_us - segment.end_us) // bin_us)))


def per_step_map(scores: np.ndarray, labels: np.ndarray, class_names) -> dict:
    """Per-step mAP (module docstring): ``scores`` ``(steps, classes)`` of all streams' steps,
    ``labels`` their classes (:func:`step_labels`). Exact: one sort per class."""
    ap = {c: average_precision(scores[:, c], labels == c, int(np.sum(labels == c)))
          for c in range(scores.shape[1])}
    ap = {c: a for c, a in ap.items() if a is not None}
    return {"steps": int(labels.size), "positive_steps": int(np.sum(labels >= 0)),
            "map": round(float(np.mean(list(ap.values()))), 4) if ap else None,
            "ap": {class_names[c]: round(a, 4) for c, a in sorted(ap.items())}}


def summary_markdown(summary: dict, per_stream: list[tuple[str, dict]], title: str) -> str:
    """The summary and one row per stream as markdown."""
    s = summary
    pct = _pct

    def dist(d):
        return "–" if d is None else f"{d['median']:.0f} ms (p10 {d['p10']:.0f}, p90 {d['p90']:.0f}; n = {d['n']})"

    fp = s["false_per_minute"]
    lines = [f"# {title}", "",
             f"{s['streams']} streams, {s['actions']} actions, "
             f"{s['minutes_without_action']['idle']:.1f} min idle and "
             f"{s['minutes_without_action']['background']:.1f} min background activity "
             "outside the action windows.", "",
             "| metric | value |", "|---|---|",
             f"| actions with a final trigger (detection) | {pct(s['detection_rate'])} |",
             f"| ... with the right class | {pct(s['correct_rate'])} |",
             f"| actions with an early trigger | {pct(s['early_detection_rate'])} |",
             f"| ... whose Top-K set holds the class | {pct(s['early_topk_hit_rate'])} |",
             f"| latency onset → early trigger, median | {dist(s['latency_ms']['early'])} |",
             f"| latency onset → final trigger, median | {dist(s['latency_ms']['final'])} |",
             f"| wrong-class final triggers | {s['wrong_class_finals']} |",
             f"| repeated final triggers within an action | {s['repeats']} |",
             f"| false early / final triggers per minute, idle | "
             f"{_num(fp['idle']['early'])} / {_num(fp['idle']['final'])} |",
             f"| false early / final triggers per minute, background | "
             f"{_num(fp['background']['early'])} / {_num(fp['background']['final'])} |",
             "", "| stream | actions | final (right class) | early (Top-K hit) | false, idle | false, background |",
             "|---|---|---|---|---|---|"]
    for name, m in per_stream:
        rows = m["actions"]
        fin = [r["final"] for r in rows if r["final"]]
        ear = [r["early"] for r in rows if r["early"]]
        f = m["false"]
        lines.append(f"| {name} | {len(rows)} | {len(fin)} ({sum(x['correct'] for x in fin)}) | "
                     f"{len(ear)} ({sum(x['hit'] for x in ear)}) | "
                     f"{f['idle']['early'] + f['idle']['final']} | "
                     f"{f['background']['early'] + f['background']['final']} |")
    if "action_start_pmap" in s and "per_step_map" in s:
        lines += online_markdown(s["action_start_pmap"], s["per_step_map"])
    return "\n".join(lines) + "\n"


def online_markdown(pmap: dict, step: dict) -> list[str]:
    """The section of ``streams.md`` with the p-mAPs of action starts and the per-step mAP."""
    pct = _pct
    fin, ear = pmap["final"], pmap["early_top1"]
    offsets = [f"{o:g} s" for o in pmap["offsets_s"]]
    lines = ["", "## Measured as online action detection", "",
             f"Point-level AP of action starts (Shou et al., ECCV 2018): a predicted start is "
             f"right when a start of its class lies less than the offset away (|t − start|), "
             f"each of the {pmap['starts']} starts matched once, in score order; all-point "
             f"interpolated AP per class, p-mAP the mean over the {len(fin['ap'])} classes with "
             f"starts. Predictions: final triggers (score: the class's membrane) and early "
             f"triggers' top-1 class (its membrane).", "",
             f"| offset | p-mAP, final triggers (n = {fin['predictions']}) | "
             f"p-mAP, early top-1 (n = {ear['predictions']}) |", "|---|---|---|"]
    lines += [f"| {o} | {pct(a)} | {pct(b)} |" for o, a, b in zip(offsets, fin["map"], ear["map"])]
    lines += ["", f"Per-step mAP (the per-frame protocol of TVSeries / THUMOS'14; score: each "
                  f"class's readout membrane at every step, ties ranked together): "
                  f"**{pct(step['map'])}** over {step['steps']:,} steps "
                  f"({step['positive_steps']:,} inside actions), {len(step['ap'])} classes.", "",
              f"| class | AP of final-trigger starts at {' / '.join(offsets)} | per-step AP |",
              "|---|---|---|"]
    for name in dict.fromkeys([*step["ap"], *fin["ap"]]):   # both in class order
        aps = " / ".join(pct(a) for a in fin["ap"][name]) if name in fin["ap"] else "–"
        lines.append(f"| {name} | {aps} | {pct(step['ap'].get(name))} |")
    return lines


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f} %"


def _num(x) -> str:
    return "–" if x is None else f"{x:.2f}"


def plot_latency(summary_rows: list[dict], path) -> None:
    """Histograms of the onset → early and onset → final latencies."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from eevact.atomic import atomic_path

    early = [r["early"]["latency_ms"] for r in summary_rows if r["early"]]
    final_ok = [r["final"]["latency_ms"] for r in summary_rows if r["final"] and r["final"]["correct"]]
    final_bad = [r["final"]["latency_ms"] for r in summary_rows if r["final"] and not r["final"]["correct"]]
    fig, ax = plt.subplots(figsize=(7, 3.6))
    top = max(early + final_ok + final_bad + [1.0])
    bins = np.linspace(0, top, 30)
    ax.hist(early, bins=bins, alpha=0.6, label=f"early ({len(early)})", color="tab:orange")
    ax.hist([final_ok, final_bad], bins=bins, alpha=0.6, stacked=True,
            label=[f"final, right class ({len(final_ok)})", f"final, wrong class ({len(final_bad)})"],
            color=["tab:green", "tab:red"])
    ax.set_xlabel("latency from action onset (ms)")
    ax.set_ylabel("actions")
    ax.legend(fontsize=8)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
