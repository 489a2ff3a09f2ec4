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
"""
from __future__ import annotations

import numpy as np

GRACE_US = 500_000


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


def summary_markdown(summary: dict, per_stream: list[tuple[str, dict]], title: str) -> str:
    """The summary and one row per stream as markdown."""
    s = summary

    def pct(x):
        return "–" if x is None else f"{100 * x:.1f} %"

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
    return "\n".join(lines) + "\n"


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
