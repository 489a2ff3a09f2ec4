"""Early event-based recognition evaluation (paper, section "Early Event-based Recognition").

The score function ``f(E_S)`` is evaluated after every time step ``S`` of a recording; a
sample is Top-k correct at ``S`` when its label is among the k best-scoring classes. The
metrics here take plain tensors (scores ``(T, B, n)``, labels ``(B,)``, lengths ``(B,)``)
so the float model and the integer backends are measured by the same code.

Conventions:

* Output ``t`` (0-based) has seen bins ``0..t``, so its observation time is
  ``(t + 1)·dt``.
* A recording shorter than the longest one keeps its last output (step ``length − 1``)
  for every later ``t``: after its end the system has nothing new to say, and what it
  said last stands. Steps at and after ``length`` are padding and are never read.
* Ties count against the sample: the label is Top-k correct only when fewer than ``k``
  *other* classes score at least as high as it. A network that has not yet produced any
  output (all scores equal) is therefore wrong, not lucky.
* "Mean membrane" readout: the score at ``t`` is the mean of the readout membrane over
  steps ``0..t`` (:func:`cumulative_mean`); "last membrane" readout uses ``v[t]``. Both
  readouts come from one forward pass (:func:`float_outputs`), so a model read out two
  ways is run once.
* Effective SynOps over time: ``M(t) = (1/B) Σ_b Σ_{τ ≤ min(t, length_b − 1)} macs[τ, b]``
  (``A(t)`` likewise for ACs), the per-sample mean of what the network has spent up to
  output ``t``; a recording that ended contributes its total from then on, like its held
  output. The table's SynOps are ``M``/``A`` at the last table time (2.0 s) or, when the
  longest recording is shorter, at its end (the report says which).
"""
from __future__ import annotations

import json
from pathlib import Path

import torch

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError

#: Observation times (s) of the paper's tables.
TABLE_TIMES_S = (0.3, 0.6, 1.0, 1.5, 2.0)
#: Top-K of the framework (paper: k = 1, 3, 5).
DEFAULT_KS = (1, 3, 5)
READOUTS = ("mean", "last")
EVAL_JSON = "eval.json"
EVAL_PNG = "accuracy_over_time.png"


def cumulative_mean(v: torch.Tensor) -> torch.Tensor:
    """``m[t] = (1/(t+1)) · Σ_{τ≤t} v[τ]`` along the leading time axis."""
    steps = torch.arange(1, v.shape[0] + 1, dtype=v.dtype, device=v.device)
    return v.cumsum(dim=0) / steps.view(-1, *([1] * (v.dim() - 1)))


def readout_scores(v: torch.Tensor, readout: str = "mean") -> torch.Tensor:
    """Scores ``(T, B, n)`` from readout membranes by the named readout (``mean``/``last``)."""
    if readout == "mean":
        return cumulative_mean(v)
    if readout == "last":
        return v
    raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUTS)})")


def held_scores(scores: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Scores with each sample's last valid output repeated after its recording ends."""
    t = scores.shape[0]
    lengths = torch.as_tensor(lengths, device=scores.device)
    if (lengths < 1).any() or (lengths > t).any():
        raise InputError(f"recording lengths must lie in [1, {t}] steps, got {lengths.tolist()}")
    steps = torch.arange(t, device=scores.device).unsqueeze(1)
    index = torch.minimum(steps, (lengths - 1).unsqueeze(0))           # (T, B)
    return scores.gather(0, index.unsqueeze(-1).expand_as(scores))


def topk_over_time(scores: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor,
                   ks=DEFAULT_KS) -> dict[int, torch.Tensor]:
    """Top-k accuracy at every output update: ``{k: (T,) float64}``, averaged over samples.

    ``scores``: ``(T, B, n)``; ``labels``, ``lengths``: ``(B,)``. Sample ``b`` is correct at
    ``t`` when fewer than ``k`` other classes score ≥ its label (ties count against it),
    using its output at ``min(t, length_b − 1)``.
    """
    if scores.dim() != 3:
        raise InputError(f"scores must be (T, B, n_classes), got shape {tuple(scores.shape)}")
    labels = torch.as_tensor(labels, device=scores.device).long()
    if labels.shape != (scores.shape[1],):
        raise InputError(f"labels must be ({scores.shape[1]},), got {tuple(labels.shape)}")
    held = held_scores(scores, lengths)
    own = held.gather(2, labels.view(1, -1, 1).expand(held.shape[0], -1, 1))   # (T, B, 1)
    rivals = (held >= own).sum(dim=2) - 1                                          # (T, B)
    return {int(k): (rivals < int(k)).double().mean(dim=1) for k in ks}


def time_key(seconds: float) -> str:
    """The table's key for an observation time: ``0.3 → "0.3"``, ``1 → "1.0"``."""
    return str(float(seconds))


def table_step(seconds: float, dt_s: float) -> int:
    """The output step whose observation time ``(t + 1)·dt`` is ``seconds``: ``round(seconds/dt) − 1``."""
    return round(seconds / dt_s) - 1


def synops_at_times(over_time: dict, dt_s: float, t_max: int, table_times_s=TABLE_TIMES_S) -> tuple[dict, dict]:
    """Cumulative SynOps at the table times and at the reference time of the table.

    ``over_time``: ``{"macs": (T,), "acs": (T,)}`` per-sample means, cumulative. Returns
    ``(table, at)``: ``table`` maps each table time within the longest recording (``t_max``
    steps) to ``{"macs", "acs"}``; ``at`` is ``{"time_s", "macs", "acs", "note"}`` at the
    last table time, or at the longest recording's end (and a note saying so) when that
    time lies beyond it.
    """
    macs = [float(m) for m in over_time["macs"]][:t_max]
    acs = [float(a) for a in over_time["acs"]][:t_max]
    table = {}
    for seconds in table_times_s:
        step = table_step(seconds, dt_s)
        if 0 <= step < t_max:
            table[time_key(seconds)] = {"macs": macs[step], "acs": acs[step]}
    last = max(table_times_s)
    step = table_step(last, dt_s)
    if step < t_max:
        at = {"time_s": float(last), "macs": macs[step], "acs": acs[step], "note": ""}
    else:
        end = t_max * dt_s
        at = {"time_s": end, "macs": macs[-1], "acs": acs[-1],
              "note": f"the longest recording ends at {end:g} s, before {last:g} s: SynOps at its end"}
    return table, at


def early_recognition_report(scores: torch.Tensor, labels: torch.Tensor, lengths: torch.Tensor, *,
                             dt_s: float, ks=DEFAULT_KS, table_times_s=TABLE_TIMES_S,
                             params: int | None = None, synops: dict | None = None,
                             synops_over_time: dict | None = None,
                             backend: str = "float", readout: str = "mean",
                             class_names: list[str] | None = None, info: dict | None = None) -> dict:
    """The evaluation as a JSON-ready dict.

    ``observation_times_s``: ``(t + 1)·dt`` for every step up to the longest recording;
    ``topk``: ``{"1": [...], "3": [...], "5": [...]}`` over those times; ``table``:
    accuracies at the ``table_times_s`` that lie within the longest recording; ``final``: at
    its last step; ``params``; ``synops``: per-sample ``{"macs", "acs"}`` over whole
    recordings, averaged over samples (plus a per-layer breakdown when given);
    ``synops_over_time``: ``{"macs": [...], "acs": [...]}`` cumulative per-sample means at
    each observation time (module docstring), with ``synops_table`` at the table times and
    ``synops_at`` at 2.0 s or the longest recording's end (:func:`synops_at_times`), all
    ``None`` when not given; ``backend``, ``readout``, ``info``: provenance.
    """
    if dt_s <= 0:
        raise InputError(f"time step must be positive, got {dt_s} s")
    lengths = torch.as_tensor(lengths)
    t_max = int(lengths.max())
    curves = topk_over_time(scores[:t_max], labels, lengths, ks)
    table = {}
    for seconds in table_times_s:
        step = table_step(seconds, dt_s)
        if 0 <= step < t_max:
            table[time_key(seconds)] = {str(k): float(c[step]) for k, c in curves.items()}
    over_time = synops_table = synops_at = None
    if synops_over_time is not None:
        if min(len(synops_over_time["macs"]), len(synops_over_time["acs"])) < t_max:
            raise InputError(f"SynOps over time must cover the {t_max} steps of the longest recording")
        synops_table, synops_at = synops_at_times(synops_over_time, dt_s, t_max, table_times_s)
        over_time = {key: [float(v) for v in synops_over_time[key]][:t_max] for key in ("macs", "acs")}
    report = {
        "backend": backend,
        "readout": readout,
        "n_samples": int(lengths.numel()),
        "dt_s": float(dt_s),
        "observation_times_s": [(t + 1) * dt_s for t in range(t_max)],
        "topk": {str(k): [float(a) for a in c] for k, c in curves.items()},
        "table": table,
        "final": {str(k): float(c[-1]) for k, c in curves.items()},
        "params": None if params is None else int(params),
        "synops": _plain(synops) if synops is not None else None,
        "synops_over_time": over_time,
        "synops_table": synops_table,
        "synops_at": synops_at,
    }
    if class_names is not None:
        report["class_names"] = list(class_names)
    report["info"] = dict(info or {})
    return report


def _plain(value):
    """Tensors and nested dicts of them → floats / lists, for JSON."""
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, torch.Tensor):
        return float(value) if value.numel() == 1 else [float(v) for v in value.flatten()]
    return value


def plot_accuracy_over_time(report: dict, path: str | Path) -> Path:
    """Accuracy-over-observation-time plot (one curve per Top-k, table times marked), PNG."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.0), dpi=120)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    times = report["observation_times_s"]
    for k, curve in report["topk"].items():
        ax.plot(times, [100 * a for a in curve], label=f"Top-{k}")
    for key, accs in report["table"].items():
        ax.axvline(float(key), color="0.8", linewidth=0.8, zorder=0)
        for k, acc in accs.items():
            ax.plot(float(key), 100 * acc, "o", color="k", markersize=3)
    ax.set_xlabel("observation time (s)")
    ax.set_ylabel("accuracy (%)")
    ax.set_ylim(0, 100)
    ax.set_xlim(0, times[-1] if times else 1)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(f"early recognition ({report['backend']}, {report['readout']} membrane)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _as_labelled(reports) -> dict:
    if isinstance(reports, dict) and "topk" in reports:
        return {f"{reports['backend']}, {reports['readout']} membrane": reports}
    return dict(reports)


def plot_comparison(reports, path: str | Path, *, k: int = 1, x: str = "time",
                    title: str | None = None) -> Path:
    """One Top-``k`` curve per report (``{label: report}``, or a single report), PNG.

    ``x = "time"``: accuracy over observation time (s) with the table times marked;
    ``x = "synops"``: accuracy over the effective SynOps spent so far, ``M(t) + A(t)`` per
    sample (G, log scale; module docstring).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    if x not in ("time", "synops"):
        raise InputError(f"unknown plot axis {x!r} (choose from time, synops)")
    reports = _as_labelled(reports)
    fig = Figure(figsize=(7.2, 4.4), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    x_end = 0.0
    for label, report in reports.items():
        curve = report["topk"].get(str(k))
        if curve is None:
            raise InputError(f"report {label!r} holds no Top-{k} curve (has {', '.join(report['topk'])})")
        if x == "time":
            xs = report["observation_times_s"]
        else:
            over = report.get("synops_over_time")
            if over is None:
                raise InputError(f"report {label!r} holds no SynOps over time")
            xs = [(m + a) * 1e-9 for m, a in zip(over["macs"], over["acs"])]
            keep = [i for i, v in enumerate(xs) if v > 0]
            xs, curve = [xs[i] for i in keep], [curve[i] for i in keep]
        ax.plot(xs, [100 * a for a in curve], label=label, linewidth=1.2)
        x_end = max(x_end, xs[-1] if xs else 0.0)
    if x == "time":
        for seconds in TABLE_TIMES_S:
            if seconds <= x_end:
                ax.axvline(seconds, color="0.85", linewidth=0.8, zorder=0)
        ax.set_xlabel("observation time (s)")
        ax.set_xlim(0, x_end or 1)
    else:
        if x_end > 0:
            ax.set_xscale("log")
        ax.set_xlabel("effective SynOps per sample so far (G, MACs + ACs)")
    ax.set_ylabel(f"Top-{k} accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    if reports:
        ax.legend(loc="best", fontsize="small")
    ax.set_title(title or (f"Top-{k} accuracy over observation time" if x == "time"
                           else f"Top-{k} accuracy over SynOps"))
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def plot_accuracy_over_synops(reports, path: str | Path, *, k: int = 1, title: str | None = None) -> Path:
    """Accuracy-over-SynOps plot (paper, "Early Event-based Recognition"): Top-``k`` over the
    cumulative effective SynOps per sample; one curve per report (:func:`plot_comparison`)."""
    return plot_comparison(reports, path, k=k, x="synops", title=title)


def write_report(report: dict, out_dir: str | Path) -> tuple[Path, Path]:
    """Writes ``eval.json`` and ``accuracy_over_time.png`` into ``out_dir`` (atomically)."""
    out_dir = Path(out_dir)
    json_path = out_dir / EVAL_JSON
    write_text(json_path, json.dumps(report, indent=2) + "\n")
    return json_path, plot_accuracy_over_time(report, out_dir / EVAL_PNG)


def predicted_classes(scores: torch.Tensor) -> torch.Tensor:
    """``argmax`` over classes of ``scores (T, B, n)`` → ``(T, B)`` int64; a tie goes to the
    lowest class index (``torch.argmax`` returns the first maximum), as in the integer
    readout's documented rule."""
    return torch.as_tensor(scores).argmax(dim=-1)


def prediction_agreement(float_scores: torch.Tensor, fixed_scores: torch.Tensor,
                         lengths: torch.Tensor, latency: int) -> dict:
    """How often the integer network predicts what the float one predicts.

    The integer network lags by its pipeline ``latency`` (one step per synapse layer): its
    output at step ``τ + latency`` has seen the input frames the float output at ``τ`` saw.
    Over every recording ``b`` and every ``τ`` in ``[0, length_b − latency)``, the pair
    agrees when both predicted classes (:func:`predicted_classes`) are equal. Returns
    ``{"agreement": fraction, "pairs": count, "latency_steps": latency}``; Top-1 on a
    72-recording split moves in steps of 1.4 points, this in steps of 1/pairs.
    """
    latency = int(latency)
    if latency < 0:
        raise InputError(f"latency must be ≥ 0, got {latency}")
    pred_f, pred_q = predicted_classes(float_scores), predicted_classes(fixed_scores)
    lengths = torch.as_tensor(lengths)
    if pred_f.shape[1] != pred_q.shape[1] or pred_f.shape[1] != lengths.numel():
        raise InputError(f"agreement needs the same recordings: float {tuple(pred_f.shape)}, "
                         f"fixed {tuple(pred_q.shape)}, {lengths.numel()} lengths")
    agree = pairs = 0
    for b, n in enumerate(lengths.tolist()):
        m = max(0, int(n) - latency)
        if m:
            agree += int((pred_f[:m, b] == pred_q[latency:latency + m, b]).sum())
            pairs += m
    return {"agreement": agree / pairs if pairs else None, "pairs": pairs, "latency_steps": latency}

