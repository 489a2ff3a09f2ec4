"""The accuracy-vs-quantization report as people read it: ``report.md``, a self-contained
``report.html`` and the PNG plots, from the ``report.json`` dict of :mod:`eevact.analysis.report`.

Both documents are rendered from one list of blocks (headings, paragraphs, tables, figures),
so they say the same thing; the HTML carries its plots inline as base64 PNG and needs
nothing else to open. Plots use matplotlib's Agg canvas; every file is written atomically,
``report.json`` last (its presence means the report is complete).
"""
from __future__ import annotations

import base64
import html
import io
import json
import re
from pathlib import Path

from eevact.atomic import atomic_path, write_text

REPORT_JSON = "report.json"
REPORT_MD = "report.md"
REPORT_HTML = "report.html"
VS_QUANT_PNG = "accuracy_vs_quantization.png"
AGREEMENT_PNG = "agreement_vs_quantization.png"
LAYERS_PNG = "layer_sensitivity.png"
OVER_TIME_PNG = "accuracy_over_time.png"
SYNOPS_PNG = "synops_per_layer.png"
FINETUNE_PNG = "finetuning.png"
PLOTS = (VS_QUANT_PNG, AGREEMENT_PNG, LAYERS_PNG, OVER_TIME_PNG, SYNOPS_PNG, FINETUNE_PNG)
OUTPUTS = (REPORT_JSON, REPORT_MD, REPORT_HTML, *PLOTS)

SWEEP_TITLES = {"weights": "Weight mantissa bits", "decays": "Decay bits",
                "thresholds": "Threshold mantissa bits", "states": "State bits"}
AXIS_OF = {"weights": "weight_bits", "decays": "decay_bits", "thresholds": "threshold_bits",
           "states": "state_bits"}
#: A threshold width of None is each unit's own: 17 bits for the LIF's and adLIF's vth.
UNIT_THRESHOLD_BITS = 17


# --- numbers and cells --------------------------------------------------------------------

def _pct(accs: dict | None, ks=("1", "5")) -> str:
    return "–" if accs is None else " / ".join(f"{100 * accs[k]:.1f}" for k in ks if k in accs)


def _num(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def _has_floor(result: dict) -> bool:
    """Whether the report carries noise floors (a model report with ``--noise-seeds`` > 0)."""
    return result.get("noise_floor") is not None


def _floor_cell(floor: dict | None) -> str:
    """``"96.20 % (min 96.05)"``: a floor's mean over seeds and its minimum."""
    if not floor:
        return "–"
    return f"{100 * floor['agreement_mean']:.2f} % (min {100 * floor['agreement_min']:.2f})"


#: How to read a noise floor (the report's text and the agreement plot's caption).
FLOOR_READING = ("disagreement below the floor is what any perturbation of this size causes: "
                 "a row at or above its floor loses no more agreement than random weight noise "
                 "of its size would, and only the points by which a row falls below its floor "
                 "are its integer network's own")


def _floor_text(result: dict) -> str:
    """What the noise floor is, how to read it, or why the report has none."""
    if _is_artifact(result):
        return ("No noise floor: it perturbs the float model's weights by the size of each "
                "row's rounding, and an exported network without its float model (`model.pt`) "
                "has none to perturb.")
    if "noise_floor" not in result:  # a report.json written before the floor existed
        return ("No noise floor: this report was made before `eevact report` measured it "
                "(run it again for one).")
    if not _has_floor(result):
        return "No noise floor: switched off (`--noise-seeds 0`)."
    nf = result["noise_floor"]
    text = (f"Noise floor: the float model's agreement with copies of itself whose weights of "
            f"each layer l are multiplied by (1 + ε_l·N(0, 1)), ε_l = RMS(W_deq − W) / RMS(W) "
            f"the relative error that row's rounding puts on layer l's weights (BN folded, "
            f"`eevact/analysis/noise_floor.py`); mean over {nf['seeds']} seeds (drawn from seed "
            f"{nf['seed']} and the row), the worst in brackets; no rounding, no integers. How "
            f"to read it: {FLOOR_READING}. The floor perturbs weights only, so the decays, "
            f"thresholds and states rows carry their weights' floor (the baseline's ε unless a "
            f"capped scale moved them)")
    if result.get("finetuned"):
        text += "; the fine-tuned rows have none (training moved their weights, not rounding)"
    return text + "."


def _width(row: dict, sweep: str):
    value = row["widths"][AXIS_OF[sweep]]
    return UNIT_THRESHOLD_BITS if sweep == "thresholds" and value is None else value


def _times(result: dict) -> list[str]:
    times = [str(float(t)) for t in result["table_times_s"]]
    return [t for t in times if any(t in r["table"] for r in result["rows"])]


def _is_artifact(result: dict) -> bool:
    """A report on an exported network (no float model; :func:`eevact.analysis.report.run_report`)."""
    return result.get("mode") == "artifact"


def _reference_row(result: dict) -> dict:
    """What every row is compared with: the float model, or an artifact report's artifact."""
    if _is_artifact(result):
        return _baseline(result)
    return next(r for r in result["rows"] if r["widths"] is None and not r["sweeps"])


def _reference_name(result: dict) -> str:
    return "the artifact" if _is_artifact(result) else "float"


def _finetune_rows(result: dict, tuned: dict) -> tuple[dict, dict, dict]:
    """``(before, after, after-float)`` rows of one fine-tuned model."""
    rows = result["rows"]
    before = next(r for r in rows if "before" in r["sweeps"] and r["widths"] == tuned["widths"])
    after = next(r for r in rows if "after" in r["sweeps"] and r.get("model") == tuned["model"])
    after_float = next(r for r in rows if "after-float" in r["sweeps"] and r.get("model") == tuned["model"])
    return before, after, after_float


def _baseline(result: dict) -> dict:
    return next(r for r in result["rows"] if "baseline" in r["sweeps"])


def _sweep_rows(result: dict, sweep: str) -> list[dict]:
    rows = [r for r in result["rows"] if sweep in r["sweeps"]]
    if sweep == "weights":
        return sorted(rows, key=lambda r: (-r["widths"]["weight_bits"], -r["widths"]["weight_percentile"]))
    if sweep == "layers":
        return rows
    return sorted(rows, key=lambda r: -_width(r, sweep))


def _layer_of(row: dict) -> str | None:
    layers = row["widths"]["layer_weight_bits"] if row["widths"] else {}
    return next(iter(layers), None)


# --- blocks --------------------------------------------------------------------------------

def blocks(result: dict) -> list[tuple]:
    """The report's content: ``("h1"|"h2"|"p", text)``, ``("table", head, rows)``,
    ``("img", file name, alt text)``. Text may hold ``code`` in backticks."""
    times = _times(result)
    at = result["reference_time_s"]
    ref = f"{at:g} s" if at is not None else "the end"
    flt, base = _reference_row(result), _baseline(result)
    artifact = _is_artifact(result)
    what = "Artifact" if artifact else "Model"
    out: list[tuple] = [
        ("h1", "Accuracy vs quantization"),
        ("p", f"{what} `{result['model']}` (SHA-256 `{result['model_sha256'][:12]}…`), data "
              f"`{result['data']}` ({result['data_format']}, {result['split']} split, "
              f"{result['n_samples']} recordings, dt {1000 * result['dt_s']:g} ms), "
              f"{result['readout']}-membrane readout, every recording from its start. "
              + ("An exported integer network, without its float model: every row is the "
                 "bit-exact integer reference of the artifact with its own integers rounded to "
                 "that row's widths (`eevact/quantize/narrow.py`: B-bit weight mantissas at each "
                 "layer's own scale, decays to their D leading bits, thresholds to T-bit "
                 "mantissas, states saturating at W bits); the row `artifact` is the file as "
                 "it is, and every comparison is with it." if artifact else
                 "Every integer row is the bit-exact integer reference of the model quantized "
                 "at that row's widths, exactly as `export-lava` with the same flags quantizes "
                 "it.")),
        ("h2", "Summary"),
    ]
    if artifact:
        summary = [f"The artifact's Top-1 at {ref} is {100 * base['top1_at_reference']:.1f} %."]
    else:
        delta = 100 * (base["top1_at_reference"] - flt["top1_at_reference"])
        summary = [f"At Loihi 2's widths (8-bit weights, 12-bit decays, 17-bit thresholds, "
                   f"24-bit states) the integer network's Top-1 at {ref} is "
                   f"{100 * base['top1_at_reference']:.1f} % against the float model's "
                   f"{100 * flt['top1_at_reference']:.1f} % ({delta:+.1f} points), and it "
                   f"predicts the float model's class at "
                   f"{_num(None if base['agreement'] is None else 100 * base['agreement'], '.2f')}"
                   f" % of all (recording, step) pairs"
                   + (f"; its noise floor, the agreement of copies of the float model with "
                      f"random weight noise of the size of its rounding, is "
                      f"{_floor_cell(base.get('noise_floor'))}." if base.get("noise_floor")
                      else ".")]
    for sweep, width in result["narrowest"].items():
        if not any(sweep in r["sweeps"] for r in result["rows"]):
            continue
        name = SWEEP_TITLES[sweep].lower()
        summary.append(f"Narrowest {name} within 1 point of {_reference_name(result)} at {ref}: "
                       + ("none in the grid" if width is None else f"{width}") + ".")
    out.append(("p", " ".join(summary)))
    floors = _has_floor(result)
    head = ["row", *[f"{t} s" for t in times], "final", "agreement",
            *(["noise floor"] if floors else []), "clipped", "err. mean", "warnings"]
    if artifact:
        out.append(("p", "Accuracy cells: Top-1 / Top-5 in % at each table time. Agreement: the "
                         "fraction of (recording, step) pairs where the row predicts the "
                         "artifact's class at the same step. Clipped: weights clipped to their "
                         "mantissa; err. mean: the mean over layers of each layer's mean "
                         "|narrowed − artifact| weight over its largest |weight|."))
    else:
        out.append(("p", "Accuracy cells: Top-1 / Top-5 in % at each table time. Agreement: the "
                         "fraction of (recording, step) pairs where the integer network predicts "
                         "the float model's class, aligned by its pipeline latency. Clipped: "
                         "weights clipped to their mantissa; err. mean: the mean over layers of "
                         "each layer's mean |dequantized − float| weight over its largest "
                         "|weight|."))
    out.append(("p", _floor_text(result)))
    for sweep in ("weights", "decays", "thresholds", "states"):
        rows = _sweep_rows(result, sweep)
        if len(rows) <= 1:
            continue
        out.append(("h2", SWEEP_TITLES[sweep]))
        first = [] if artifact else [_row_cells(flt, times, floors)]  # an artifact's is the baseline
        out.append(("table", head, first + [_row_cells(r, times, floors) for r in rows]))
    out.append(("img", VS_QUANT_PNG, f"Top-1 at {ref} against each width"))
    out += _floor_blocks(result)
    layer_rows = [r for r in _sweep_rows(result, "layers") if _layer_of(r) is not None]
    if layer_rows:
        bits = result["grid"]["layer_bits"]
        out.append(("h2", f"Per-layer sensitivity: one layer at {bits} bits, {_rest(result)}"))
        lhead = ["layer", f"Top-1 at {ref} (%)",
                 *([] if artifact else ["lost vs 8 bits (points)"]),
                 f"lost vs {_reference_name(result)} (points)", "agreement",
                 *(["noise floor"] if floors else [])]
        cells = []
        for r in sorted(layer_rows, key=lambda r: (r["agreement"] or 0.0, r["top1_at_reference"])):
            cells.append([f"`{_layer_of(r)}`", f"{100 * r['top1_at_reference']:.1f}",
                          *([] if artifact else [
                              f"{100 * (base['top1_at_reference'] - r['top1_at_reference']):+.1f}"]),
                          f"{100 * (flt['top1_at_reference'] - r['top1_at_reference']):+.1f}",
                          _num(None if r["agreement"] is None else 100 * r["agreement"], ".2f"),
                          *([_floor_cell(r.get("noise_floor"))] if floors else [])])
        out.append(("table", lhead, cells))
        out.append(("p", f"Sorted by agreement, which counts every (recording, step) pair: on "
                         f"{result['n_samples']} recordings one recording is "
                         f"{100 / result['n_samples']:.1f} points of Top-1."))
        out.append(("img", LAYERS_PNG, "Top-1 lost per layer, and disagreement per layer"
                    + (" against its noise floor" if floors else "")))
    if result.get("finetuned"):
        out.append(("h2", "Before and after fine-tuning"))
        out.append(("p", "Each fine-tuned model (`eevact finetune`) at the widths it was "
                         "fine-tuned for, beside the report's model quantized at the same widths "
                         "and the fine-tuned model's own float network. Agreement is with the "
                         "report's float model."))
        cells = [_row_cells(flt, times, floors)]
        for tuned in result["finetuned"]:
            cells += [_row_cells(r, times, floors) for r in _finetune_rows(result, tuned)]
        out.append(("table", head, cells))
        out.append(("img", FINETUNE_PNG, "Top-1 over observation time before and after fine-tuning"))
    out.append(("h2", "Accuracy over observation time"))
    out.append(("img", OVER_TIME_PNG, "Top-1 over observation time"))
    observed = [r for r in result["rows"] if r.get("observed")]
    if observed:
        out.append(("h2", "Observed on the test split"))
        out.append(("p", "Counted over every recording's valid steps in the integer reference "
                         "(`eevact/sim/observe.py`): saturations and wraps are exact counts of "
                         "(step, unit) pairs where a state met its clip or Lava's wrap rule "
                         "(0 means it never happened on this data, not that it cannot); rate: "
                         "non-zero outputs per unit and step; SynOps per sample"
                         + ("." if artifact else ", the float model's counted on its own spikes.")))
        out.append(("table", *_observed_table(base, None if artifact else flt)))
        if _unobserved_text(base["observed"]):
            out.append(("p", _unobserved_text(base["observed"])))
        out.append(("img", SYNOPS_PNG, "SynOps per layer" + ("" if artifact else ", float vs integer")))
        if len(observed) > 1:
            out.append(("p", "Saturations and wraps of every observed row, summed over nodes:"))
            out.append(("table", ["row", "saturations", "wraps"],
                        [[r["label"], *_totals(r["observed"])] for r in observed]))
    out.append(("h2", "Warnings"))
    warned = [r for r in result["rows"] if r["warnings"]]
    if not warned:
        out.append(("p", "None: no weight clipped, no bias saturated, no scale capped."))
    for r in warned:
        out.append(("p", f"**{r['label']}**: " + "; ".join(r["warnings"])))
    return out


def _floor_blocks(result: dict) -> list[tuple]:
    """The agreement section: the floor curve and the ε per layer (a model report with
    floors), the agreement plot, and how to read the floor or why there is none."""
    if not _has_floor(result):  # the text above says why
        return [("h2", "Agreement"),
                ("img", AGREEMENT_PNG, f"agreement with {_reference_name(result)} against each width")]
    out: list[tuple] = [("h2", "Agreement and its noise floor")]
    nf = result["noise_floor"]
    out.append(("p", f"The floor at one ε for every layer, over {nf['seeds']} seeds: what "
                     "weight noise alone costs this model's agreement with itself."))
    out.append(("table", ["ε (every layer)", "noise floor (mean)", "worst seed", "per seed"],
                [[f"{p['epsilon']:g}", f"{100 * p['agreement_mean']:.2f} %",
                  f"{100 * p['agreement_min']:.2f} %",
                  " / ".join(f"{100 * a:.2f}" for a in p["agreements"])] for p in nf["curve"]]))
    weights = [r for r in _sweep_rows(result, "weights")
               if r["widths"]["weight_percentile"] == 100.0 and r.get("weight_epsilon")]
    if weights:
        out.append(("p", "ε per layer, RMS(W_deq − W) / RMS(W), of the weights sweep at P100: "
                         "the size of each row's noise."))
        out.append(("table", ["layer", *[f"{r['widths']['weight_bits']} bits" for r in weights]],
                    [[f"`{layer}`", *[f"{r['weight_epsilon'][layer]:.3g}" for r in weights]]
                     for layer in weights[0]["weight_epsilon"]]))
    out.append(("img", AGREEMENT_PNG, "agreement with float against each width, each row's "
                                      "noise floor dashed (disagreement below the floor is what "
                                      "any perturbation of this size causes)"))
    return out


def _row_cells(r: dict, times: list[str], floors: bool = False) -> list[str]:
    cells = [r["label"], *[_pct(r["table"].get(t)) for t in times], _pct(r["final"]),
             "–" if r.get("agreement") is None else f"{100 * r['agreement']:.2f} %",
             *([_floor_cell(r.get("noise_floor"))] if floors else [])]
    if r["widths"] is None:
        return cells + ["–", "–", "–"]
    return cells + [f"{r['weights_clipped']} / {r['weights_total']}",
                    _num(r["weight_rel_error_mean"], ".4f"), str(len(r["warnings"]))]


FLOAT_SYNAPSE = {"fusion.dense": "fusion.linear", "readout.dense": "readout.linear"}


def _rest(result: dict) -> str:
    return "the rest as exported" if _is_artifact(result) else "the rest at 8"


def _observed_table(base: dict, flt: dict | None) -> tuple[list[str], list[list[str]]]:
    """The baseline's observed counts per node, beside the float model's SynOps (``flt``;
    None: no float column)."""
    head = ["node", "type", "saturations", "wraps", "rate", "SynOps integer (M)",
            *([] if flt is None else ["SynOps float (M)"])]
    float_layers = (flt or {}).get("float_synops_layers") or {}
    rows = []
    for name, c in base["observed"].items():
        if c["type"] in ("Flatten", "Concat", "Input"):
            continue
        sats = sum(v for k, v in c.items() if k.endswith("_saturations"))
        wraps = c.get("u_wraps", c.get("wraps"))
        fl = float_layers.get(FLOAT_SYNAPSE.get(name, name))
        rows.append([f"`{name}`", c["type"],
                     str(sats) if any(k.endswith("_saturations") for k in c) else "–",
                     "–" if wraps is None else str(wraps),
                     f"{100 * c['rate']:.2f} %" if "rate" in c else "–",
                     f"{c['synops_per_sample'] / 1e6:.3f}" if "synops" in c else "–",
                     *([] if flt is None else
                       ["–" if fl is None else f"{(fl['macs'] + fl['acs']) / 1e6:.3f}"])])
    return head, rows


def _unobserved_text(observed: dict) -> str | None:
    """The nodes whose unit counts no saturations, grouped by the unit's reason (its
    ``NeuronRule.unobserved``), or None."""
    reasons: dict[str, list[str]] = {}
    for name, c in observed.items():
        if c.get("unobserved"):
            reasons.setdefault(c["unobserved"], []).append(f"`{name}`")
    if not reasons:
        return None
    return "Saturations not counted (–): " + "; ".join(
        f"{', '.join(names)}: {why}" for why, names in reasons.items()) + "."


def _totals(observed: dict) -> list[str]:
    sats = sum(v for c in observed.values() for k, v in c.items() if k.endswith("_saturations"))
    wraps = sum(c.get("u_wraps", 0) + (c.get("wraps") or 0) for c in observed.values())
    return [str(sats), str(wraps)]


# --- markdown and HTML ---------------------------------------------------------------------

def render_markdown(result: dict) -> str:
    lines: list[str] = []
    for block in blocks(result):
        kind = block[0]
        if kind in ("h1", "h2"):
            lines += [("# " if kind == "h1" else "## ") + block[1], ""]
        elif kind == "p":
            lines += [block[1], ""]
        elif kind == "table":
            _, head, rows = block
            lines.append("| " + " | ".join(head) + " |")
            lines.append("|" + "---|" * len(head))
            lines += ["| " + " | ".join(row) + " |" for row in rows]
            lines.append("")
        elif kind == "img":
            lines += [f"![{block[2]}]({block[1]})", ""]
    return "\n".join(lines)


def _inline(text: str) -> str:
    """Escaped text with ``code`` and **bold** as HTML."""
    out = html.escape(text)
    out = re.sub(r"`([^`]*)`", r"<code>\1</code>", out)
    return re.sub(r"\*\*([^*]*)\*\*", r"<strong>\1</strong>", out)


STYLE = """body{font-family:system-ui,sans-serif;max-width:72rem;margin:2rem auto;padding:0 1rem;
color:#222}table{border-collapse:collapse;margin:1rem 0;font-size:.9rem}th,td{border:1px solid
#ccc;padding:.25rem .5rem;text-align:right}th{background:#f3f3f3}td:first-child,th:first-child{
text-align:left}img{max-width:100%;display:block;margin:1rem 0}code{background:#f5f5f5;
padding:0 .2rem}"""


def render_html(result: dict, plots: dict[str, bytes]) -> str:
    """One HTML page with every plot inline (``plots``: file name → PNG bytes)."""
    parts = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
             f"<title>{html.escape('Accuracy vs quantization: ' + result['model'])}</title>",
             f"<style>{STYLE}</style></head><body>"]
    for block in blocks(result):
        kind = block[0]
        if kind in ("h1", "h2", "p"):
            parts.append(f"<{kind}>{_inline(block[1])}</{kind}>")
        elif kind == "table":
            _, head, rows = block
            parts.append("<table><thead><tr>" + "".join(f"<th>{_inline(h)}</th>" for h in head)
                         + "</tr></thead><tbody>")
            parts += ["<tr>" + "".join(f"<td>{_inline(c)}</td>" for c in row) + "</tr>" for row in rows]
            parts.append("</tbody></table>")
        elif kind == "img":
            data = base64.b64encode(plots[block[1]]).decode("ascii")
            parts.append(f'<figure><img src="data:image/png;base64,{data}" alt="{html.escape(block[2])}" '
                         f'data-file="{block[1]}"><figcaption>{html.escape(block[2])}</figcaption></figure>')
    parts.append("</body></html>")
    return "\n".join(parts) + "\n"


# --- plots ---------------------------------------------------------------------------------

def _figure(width: float, height: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()


def plot_accuracy_vs_quantization(result: dict) -> bytes:
    """Top-1 at the reference time against each sweep's width (one panel per sweep; the
    weights panel has a line per percentile), the float model dashed."""
    sweeps = [s for s in ("weights", "decays", "thresholds", "states") if len(_sweep_rows(result, s)) > 1]
    fig = _figure(4.0 * max(1, len(sweeps)), 3.6)
    axes = fig.subplots(1, max(1, len(sweeps)), squeeze=False)[0]
    flt = 100 * _reference_row(result)["top1_at_reference"]
    at = result["reference_time_s"]
    for ax, sweep in zip(axes, sweeps):
        rows = _sweep_rows(result, sweep)
        if sweep == "weights":
            for pct in result["grid"]["percentiles"]:
                pts = sorted((r["widths"]["weight_bits"], 100 * r["top1_at_reference"])
                             for r in rows if r["widths"]["weight_percentile"] == pct)
                ax.plot([b for b, _ in pts], [a for _, a in pts], "o-", label=f"P{pct:g}")
        else:
            pts = sorted((_width(r, sweep), 100 * r["top1_at_reference"]) for r in rows)
            ax.plot([b for b, _ in pts], [a for _, a in pts], "o-",
                    label="narrowed" if _is_artifact(result) else "integer")
        ax.axhline(flt, color="k", linestyle="--", linewidth=1.0,
                   label="artifact" if _is_artifact(result) else "float")
        ax.set_xlabel(SWEEP_TITLES[sweep].lower())
        ax.set_ylim(0, 100)
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize="small")
    axes[0].set_ylabel(f"Top-1 at {at:g} s (%)" if at is not None else "final Top-1 (%)")
    fig.suptitle(f"accuracy vs quantization ({result['n_samples']} recordings)")
    return _png(fig)


def plot_layer_sensitivity(result: dict) -> bytes:
    """Per layer at the low width (the rest at 8 bits): Top-1 points lost against the 8-bit
    baseline, and the disagreement with the reference (100 − agreement, %) beside the
    baseline's, each row's noise floor (100 − floor: mean, a line to the worst seed) drawn
    on its bar. Agreement counts every (recording, step) pair, so it resolves what a small
    test split's Top-1 (one recording = 100/N points) cannot."""
    base = _baseline(result)
    rows = [r for r in _sweep_rows(result, "layers") if _layer_of(r) is not None]
    rows = sorted(rows, key=lambda r: (r["agreement"] or 0.0, r["top1_at_reference"]), reverse=True)
    fig = _figure(9.0, 0.3 * max(4, len(rows)) + 1.4)
    left, right = fig.subplots(1, 2, sharey=True)
    names = [_layer_of(r) for r in rows]
    left.barh(names, [100 * (base["top1_at_reference"] - r["top1_at_reference"]) for r in rows],
              color="tab:red")
    left.set_xlabel(f"Top-1 lost at {result['reference_time_s']:g} s (points)"
                    if result["reference_time_s"] is not None else "final Top-1 lost (points)")
    right.barh(names, [100 * (1.0 - (r["agreement"] or 0.0)) for r in rows], color="tab:purple",
               label="row")
    right.axvline(100 * (1.0 - (base["agreement"] or 0.0)), color="0.4", linestyle=":",
                  linewidth=1.0, label="baseline")
    floored = [(i, r["noise_floor"]) for i, r in enumerate(rows) if r.get("noise_floor")]
    if floored:
        for i, f in floored:
            right.plot([100 * (1 - f["agreement_mean"]), 100 * (1 - f["agreement_min"])],
                       [names[i], names[i]], color="k", linewidth=1.2)
        right.plot([100 * (1 - f["agreement_mean"]) for _, f in floored],
                   [names[i] for i, _ in floored], "k|", markersize=12, markeredgewidth=2,
                   label="noise floor")
    right.set_xlabel(f"disagreement with {_reference_name(result)} (%)")
    right.legend(loc="lower right", fontsize="small")
    for ax in (left, right):
        ax.axvline(0, color="k", linewidth=0.8)
        ax.grid(True, axis="x", alpha=0.3)
    fig.suptitle(f"one layer at {result['grid']['layer_bits']} bits, {_rest(result)}")
    return _png(fig)


def plot_agreement(result: dict) -> bytes:
    """Agreement with the reference against each sweep's width (one panel per sweep, the
    weights panel a line per percentile), each row's noise floor dashed in its colour with a
    band down to the worst seed; with floors, a last panel with the floor curve (one ε for
    every layer, log scale)."""
    sweeps = [s for s in ("weights", "decays", "thresholds", "states") if len(_sweep_rows(result, s)) > 1]
    floors = _has_floor(result)
    panels = len(sweeps) + floors
    fig = _figure(4.0 * max(1, panels), 3.8)
    axes = fig.subplots(1, max(1, panels), squeeze=False)[0]
    low = 100.0

    def line(ax, rows, x, label, colour):
        nonlocal low
        rows = sorted(rows, key=x)
        pts = [(x(r), 100 * r["agreement"]) for r in rows if r.get("agreement") is not None]
        ax.plot([b for b, _ in pts], [a for _, a in pts], "o-", color=colour, label=label)
        low = min([low] + [a for _, a in pts])
        fl = [(x(r), 100 * r["noise_floor"]["agreement_mean"], 100 * r["noise_floor"]["agreement_min"])
              for r in rows if r.get("noise_floor")]
        if fl:
            ax.plot([b for b, _, _ in fl], [m for _, m, _ in fl], "--", color=colour, linewidth=1.0,
                    label=f"{label}: noise floor")
            ax.fill_between([b for b, _, _ in fl], [w for _, _, w in fl], [m for _, m, _ in fl],
                            color=colour, alpha=0.15, linewidth=0)
            low = min([low] + [w for _, _, w in fl])

    for ax, sweep in zip(axes, sweeps):
        rows = _sweep_rows(result, sweep)
        name = "narrowed" if _is_artifact(result) else "integer"
        if sweep == "weights":
            for i, pct in enumerate(result["grid"]["percentiles"]):
                line(ax, [r for r in rows if r["widths"]["weight_percentile"] == pct],
                     lambda r: r["widths"]["weight_bits"], f"P{pct:g}", f"C{i}")
        else:
            line(ax, rows, lambda r, sweep=sweep: _width(r, sweep), name, "C0")
        ax.set_xlabel(SWEEP_TITLES[sweep].lower())
    if floors:
        ax = axes[len(sweeps)]
        curve = result["noise_floor"]["curve"]
        eps = [p["epsilon"] for p in curve]
        ax.plot(eps, [100 * p["agreement_mean"] for p in curve], "o--", color="k",
                label="noise floor (mean)")
        ax.fill_between(eps, [100 * p["agreement_min"] for p in curve],
                        [100 * p["agreement_mean"] for p in curve], color="k", alpha=0.15,
                        linewidth=0, label="down to the worst seed")
        ax.set_xscale("log")
        ax.set_xlabel("ε, every layer")
        ax.set_title("noise floor alone", fontsize="medium")
        bottom = min(100 * p["agreement_min"] for p in curve)  # its own scale: it is near 100
        ax.set_ylim(max(0.0, bottom - 0.25 * (100 - bottom) - 0.2), 100.0 + 0.05 * (100 - bottom) + 0.05)
    for i, ax in enumerate(axes[:max(1, panels)]):
        if i < len(sweeps) or not floors:
            ax.set_ylim(max(0.0, low - 0.1 * (100 - low) - 0.5), 100.0 + 0.02 * (100 - low) + 0.1)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(loc="best", fontsize="small")
    axes[0].set_ylabel(f"agreement with {_reference_name(result)} (%)")
    fig.suptitle("agreement vs quantization" + (
        "; dashed: noise floor (disagreement below it is what any perturbation of this size "
        "causes)" if floors else ""), fontsize="medium")
    return _png(fig)


def plot_synops(result: dict) -> bytes:
    """SynOps per sample of every synapse layer, float model vs integer baseline (an artifact
    report: the artifact's alone)."""
    base = _baseline(result)
    names = [n for n, c in (base.get("observed") or {}).items() if "synops" in c]
    fig = _figure(7.2, 3.8)
    ax = fig.add_subplot()
    xs = range(len(names))
    integer = [base["observed"][n]["synops_per_sample"] / 1e6 for n in names]
    if _is_artifact(result):
        ax.bar(list(xs), integer, 0.6, label="artifact")
    else:
        float_layers = _reference_row(result).get("float_synops_layers") or {}
        ax.bar([x - 0.2 for x in xs], integer, 0.4, label="integer (8 bits)")
        fl = [float_layers.get(FLOAT_SYNAPSE.get(n, n)) for n in names]
        ax.bar([x + 0.2 for x in xs], [0 if f is None else (f["macs"] + f["acs"]) / 1e6 for f in fl],
               0.4, label="float")
    ax.set_xticks(list(xs), names, rotation=45, ha="right", fontsize="small")
    ax.set_ylabel("SynOps per sample (M)")
    ax.legend(fontsize="small")
    ax.grid(True, axis="y", alpha=0.3)
    return _png(fig)


def plot_over_time(result: dict) -> bytes:
    """Top-1 over observation time: float (not in an artifact report), the baseline and each
    weight width at P100."""
    times = result["observation_times_s"]
    fig = _figure(7.2, 4.2)
    ax = fig.add_subplot()
    shown = [*([] if _is_artifact(result) else [_reference_row(result)]), _baseline(result)] + [
        r for r in _sweep_rows(result, "weights")
        if r["widths"]["weight_percentile"] == 100.0 and r["widths"]["weight_bits"] in (6, 4, 2)]
    for r in shown:
        curve = r["topk"]["1"]
        ax.plot(times[:len(curve)], [100 * a for a in curve], linewidth=1.2,
                label="float" if r["widths"] is None else r["label"])
    for seconds in result["table_times_s"]:
        if times and seconds <= times[-1]:
            ax.axvline(seconds, color="0.85", linewidth=0.8, zorder=0)
    ax.set_xlabel("observation time (s)")
    ax.set_ylabel("Top-1 accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    return _png(fig)


def plot_finetuning(result: dict) -> bytes:
    """Top-1 over observation time: the float model, and per fine-tuned model the report's
    model at its widths (dashed) and the fine-tuned one (solid), in one colour."""
    times = result["observation_times_s"]
    fig = _figure(7.2, 4.2)
    ax = fig.add_subplot()
    ax.plot(times, [100 * a for a in _reference_row(result)["topk"]["1"]], color="k", linewidth=1.2,
            label="float")
    for i, tuned in enumerate(result["finetuned"]):
        before, after, _ = _finetune_rows(result, tuned)
        colour = f"C{i}"
        for r, style, what in ((before, "--", "before"), (after, "-", "after")):
            curve = r["topk"]["1"]
            ax.plot(times[:len(curve)], [100 * a for a in curve], style, color=colour,
                    linewidth=1.2, label=f"{what}: {before['label']}")
    ax.set_xlabel("observation time (s)")
    ax.set_ylabel("Top-1 accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    ax.set_title("fine-tuning")
    return _png(fig)


def write_outputs(result: dict, out_dir: str | Path) -> None:
    """The plots, ``report.md``, ``report.html``, then ``report.json``, each atomically."""
    out_dir = Path(out_dir)
    plots = {VS_QUANT_PNG: plot_accuracy_vs_quantization(result),
             AGREEMENT_PNG: plot_agreement(result),
             OVER_TIME_PNG: plot_over_time(result)}
    if any(_layer_of(r) for r in result["rows"] if r["widths"]):
        plots[LAYERS_PNG] = plot_layer_sensitivity(result)
    if _baseline(result).get("observed"):
        plots[SYNOPS_PNG] = plot_synops(result)
    if result.get("finetuned"):
        plots[FINETUNE_PNG] = plot_finetuning(result)
    for name, png in plots.items():
        with atomic_path(out_dir / name) as tmp:
            tmp.write_bytes(png)
    for name in PLOTS:  # a plot this report has none of must not survive from an older one
        if name not in plots:
            (out_dir / name).unlink(missing_ok=True)
    write_text(out_dir / REPORT_MD, render_markdown(result))
    write_text(out_dir / REPORT_HTML, render_html(result, plots))
    write_text(out_dir / REPORT_JSON, json.dumps(result) + "\n")
