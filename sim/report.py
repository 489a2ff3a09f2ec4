"""Accuracy against quantization: the float model and its integer twins on one grid.

For a float ``model.pt`` and a grid of weight mantissa widths ``b`` (bits, 2..8) and weight
percentiles ``P`` ((0, 100]), every grid point quantizes the model in memory
(:func:`eevact.quantize.convert.quantize_checkpoint`): per synapse layer ``l``, readout
included, the state scale is

    s_l = 64·(2^(b−1) − 1) / P(|W·(1 − α)|)     (state units per float unit; capped so vth fits 17 bits)
    W_int = clip(rint(W·(1 − α)·s_l / 64), −2^(b−1), 2^(b−1) − 1)     (b-bit mantissa)

and the bit-exact integer reference is scored on the test split, from each recording's start,
by :func:`eevact.sim.evaluate_cli.score_network` — the loop ``eevact evaluate --backend
fixed`` runs — while the float row is :func:`eevact.train.float_eval.evaluate_checkpoint`, the
code of ``eevact evaluate --backend float``. So the row ``b = 8, P = 100`` is exactly what
``eevact evaluate --backend fixed`` reports for the same model.

A row's numbers: ``table`` (Top-1/3/5 at the table times 0.3/0.6/1.0/1.5/2.0 s that lie
within the longest recording), ``final`` (at its last step), ``top1_at_reference`` (Top-1 at
the last table time reached, or ``final`` when none is), ``topk`` curves over
``observation_times_s``, ``params`` and ``synops`` (per-sample MACs and ACs; the float model
counts each recording's own length, the reference each batch's padded length), and for the
integer rows the quantization: ``weights_clipped`` of ``weights_total``,
``weight_rel_error_max`` (the largest over layers of ``|W_int·64/s − W·(1−α)|`` over the
layer's largest ``|W·(1−α)|``), ``weight_rel_error_mean`` (the mean over layers of each
layer's mean of that error), ``scale_capped_layers`` (layers whose scale the threshold cap
reduced, so their largest mantissa is below ``2^(b−1) − 1``), per-layer ``layers`` and the
quantizer's ``warnings``.

Every input is checked (and every grid point quantized) before the first recording is run,
and nothing is written before every row is computed; each output is written atomically.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError
from eevact.paths import check_output_dir

REPORT_JSON = "report.json"
REPORT_MD = "report.md"
VS_QUANT_PNG = "accuracy_vs_quantization.png"
OVER_TIME_PNG = "accuracy_over_time.png"
OUTPUTS = (REPORT_JSON, REPORT_MD, VS_QUANT_PNG, OVER_TIME_PNG)
REPORT_FORMAT = "eevact-report/1"
#: What one integer row keeps of each layer's :class:`~eevact.quantize.convert.LayerReport`.
LAYER_FIELDS = ("scale", "weight_mantissa_max", "weights_total", "weights_clipped",
                "weight_rel_error_max", "weight_rel_error_mean", "threshold_rel_error",
                "scale_capped_by_threshold")


def grid_label(weight_bits: int | None, percentile: float | None) -> str:
    """A row's name: ``"float"`` or ``"8 bits, P100"``, ``"4 bits, P99.9"``."""
    if weight_bits is None:
        return "float"
    return f"{weight_bits} bits, P{percentile:g}"


def quantization_summary(qreport) -> dict:
    """The quantization columns of an integer row from a
    :class:`~eevact.quantize.convert.QuantReport` (module docstring)."""
    layers = qreport.layers
    return {
        "weights_clipped": int(qreport.weights_clipped),
        "weights_total": int(sum(r.weights_total for r in layers.values())),
        "biases_saturated": int(qreport.biases_saturated),
        "weight_rel_error_max": max((float(r.weight_rel_error_max) for r in layers.values()), default=0.0),
        "weight_rel_error_mean": (sum(float(r.weight_rel_error_mean) for r in layers.values()) / len(layers)
                                  if layers else 0.0),
        "scale_capped_layers": [name for name, r in layers.items() if r.scale_capped_by_threshold],
        "layers": {name: {f: getattr(r, f) for f in LAYER_FIELDS} for name, r in layers.items()},
        "warnings": list(qreport.warnings),
    }


def reference_key(evaluation: dict) -> str | None:
    """The last table time (key of ``table``) the evaluation reached, ``None`` if none."""
    keys = list(evaluation["table"])
    return keys[-1] if keys else None


def make_row(evaluation: dict, *, weight_bits: int | None = None, percentile: float | None = None,
             quantization: dict | None = None) -> dict:
    """One row of the report from an early-recognition report
    (:func:`eevact.early.evaluate.early_recognition_report`) and, for an integer row, its
    :func:`quantization_summary`."""
    key = reference_key(evaluation)
    row = {
        "label": grid_label(weight_bits, percentile),
        "backend": evaluation["backend"],
        "weight_bits": weight_bits,
        "percentile": percentile,
        "table": evaluation["table"],
        "final": evaluation["final"],
        "top1_at_reference": evaluation["table"][key]["1"] if key is not None else evaluation["final"]["1"],
        "params": evaluation["params"],
        "synops": {k: float(evaluation["synops"][k]) for k in ("macs", "acs")},
        "pipeline_latency_steps": evaluation["info"].get("pipeline_latency_steps", 0),
        "agreement": (evaluation.get("agreement") or {}).get("agreement"),
        "topk": evaluation["topk"],
    }
    empty = {"weights_clipped": None, "weights_total": None, "biases_saturated": None,
             "weight_rel_error_max": None, "weight_rel_error_mean": None,
             "scale_capped_layers": [], "layers": {}, "warnings": []}
    row.update(quantization if quantization is not None else empty)
    return row


def check_grid(weight_bits, percentiles) -> tuple[tuple[int, ...], tuple[float, ...]]:
    """The grid's axes as tuples, each value once; InputError for a bit width outside 2..8
    or a percentile outside (0, 100]."""
    from eevact.quantize.convert import check_weight_bits

    bits = tuple(check_weight_bits(b) for b in weight_bits)
    pcts = []
    for p in percentiles:
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not math.isfinite(p) \
                or not 0.0 < p <= 100.0:
            raise InputError(f"weight percentile must be in (0, 100], got {p!r}")
        pcts.append(float(p))
    if not bits or not pcts:
        raise InputError("the quantization grid is empty: give at least one weight bit width "
                         "and one percentile")
    if len(set(bits)) != len(bits) or len(set(pcts)) != len(pcts):
        raise InputError(f"the grid lists a value twice: bits {list(bits)}, percentiles {pcts}")
    return bits, tuple(pcts)


def run_report(model: str | Path, data_dir: str | Path, out_dir: str | Path, *,
               weight_bits=(8, 6, 4), percentiles=(100.0, 99.9), readout: str = "mean",
               batch_size: int = 8, data_format: str = "folder", progress: bool = True) -> dict:
    """The whole report: evaluates, then writes :data:`OUTPUTS` into ``out_dir``; returns
    the ``report.json`` dict (module docstring).

    Rows: the float model first, then ``(b, P)`` for ``b`` in ``weight_bits``, ``P`` in
    ``percentiles`` (outer loop over bits), in the given orders.
    """
    from tqdm import tqdm

    from eevact import __version__
    from eevact.quantize.convert import quantize_checkpoint, sha256_of
    from eevact.sim.evaluate_cli import (ARTIFACT_SUFFIXES, READOUT_CHOICES, open_test_split,
                                         score_network)
    from eevact.early.evaluate import TABLE_TIMES_S
    from eevact.train.float_eval import evaluate_checkpoint

    model, data_dir, out_dir = Path(model), Path(data_dir), Path(out_dir)
    if readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    if batch_size < 1:
        raise InputError(f"batch size must be positive, got {batch_size}")
    bits, pcts = check_grid(weight_bits, percentiles)
    if model.suffix in ARTIFACT_SUFFIXES:
        raise InputError(f"{model} is an exported integer network: the report quantizes the "
                         "float model.pt itself")
    if not model.is_file():
        raise InputError(f"model file not found: {model}")
    check_output_dir(out_dir, "--out", files=OUTPUTS)

    # every grid point quantized first: an unquantizable model fails before any evaluation
    provenance = {"created_by": f"eevact {__version__} report"}
    grid = [(b, p, *quantize_checkpoint(model, weight_bits=b, weight_percentile=p, provenance=provenance))
            for b in bits for p in pcts]
    dataset = open_test_split(grid[0][2], data_dir, data_format, source=model)
    info = {"model": str(model), "data": str(data_dir), "format": data_format, "split": "test"}

    bar = tqdm(total=1 + len(grid), desc="report", unit="model", disable=not progress)
    try:
        bar.set_postfix_str("float")
        float_scores: dict = {}
        float_eval = evaluate_checkpoint(model, data_dir, readouts=(readout,), batch_size=batch_size,
                                         progress=False, data_format=data_format,
                                         scores_out=float_scores)[readout]
        bar.update()
        evaluations = {"float": float_eval}
        rows = [make_row(float_eval)]
        for b, p, net, qreport in grid:
            label = grid_label(b, p)
            bar.set_postfix_str(label)
            evaluation = score_network(net, dataset, batch_size, readout=readout, progress=False,
                                       info={**info, "weight_bits": b, "weight_percentile": p},
                                       float_scores=float_scores[readout])
            evaluations[label] = evaluation
            rows.append(make_row(evaluation, weight_bits=b, percentile=p,
                                 quantization=quantization_summary(qreport)))
            bar.update()
    finally:
        bar.close()

    key = reference_key(float_eval)
    result = {
        "format": REPORT_FORMAT,
        "created_by": f"eevact {__version__} report",
        "model": str(model),
        "model_sha256": sha256_of(model),
        "data": str(data_dir),
        "data_format": data_format,
        "split": "test",
        "readout": readout,
        "n_samples": float_eval["n_samples"],
        "dt_s": float_eval["dt_s"],
        "table_times_s": [float(t) for t in TABLE_TIMES_S],
        "reference_time_s": float(key) if key is not None else None,
        "grid": {"weight_bits": list(bits), "percentiles": list(pcts)},
        "class_names": float_eval.get("class_names"),
        "observation_times_s": float_eval["observation_times_s"],
        "rows": rows,
    }
    write_outputs(result, evaluations, out_dir)
    return result


def write_outputs(result: dict, evaluations: dict, out_dir: Path) -> None:
    """The plots, then ``report.md``, then ``report.json`` (last: its presence means the
    report is complete), each atomically."""
    from eevact.early.evaluate import plot_comparison

    out_dir = Path(out_dir)
    plot_accuracy_vs_quantization(result, out_dir / VS_QUANT_PNG)
    plot_comparison(evaluations, out_dir / OVER_TIME_PNG, k=1, x="time",
                    title=f"Top-1 over observation time ({result['readout']} membrane)")
    write_text(out_dir / REPORT_MD, render_markdown(result))
    write_text(out_dir / REPORT_JSON, json.dumps(result, indent=2) + "\n")


def plot_accuracy_vs_quantization(result: dict, path: str | Path) -> Path:
    """Top-1 (%) at the reference time against weight bits, one line per percentile, the
    float model as a horizontal line; PNG (matplotlib's Agg canvas, written atomically)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.2), dpi=120, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    rows = result["rows"]
    fixed = [r for r in rows if r["weight_bits"] is not None]
    for pct in result["grid"]["percentiles"]:
        points = sorted((r["weight_bits"], r["top1_at_reference"]) for r in fixed if r["percentile"] == pct)
        ax.plot([b for b, _ in points], [100 * a for _, a in points], "o-", label=f"P{pct:g}")
    float_row = next(r for r in rows if r["weight_bits"] is None)
    ax.axhline(100 * float_row["top1_at_reference"], color="k", linestyle="--", linewidth=1.0,
               label="float")
    bits = sorted(result["grid"]["weight_bits"])
    ax.set_xticks(bits)
    ax.set_xlim(bits[0] - 0.5, bits[-1] + 0.5)
    ax.set_xlabel("weight mantissa (bits)")
    at = result["reference_time_s"]
    ax.set_ylabel(f"Top-1 accuracy at {at:g} s (%)" if at is not None else "final Top-1 accuracy (%)")
    ax.set_ylim(0, 100)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize="small", title="weight percentile")
    ax.set_title(f"accuracy vs quantization ({result['readout']} membrane, "
                 f"{result['n_samples']} recordings)")
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png")
    return path


def _pct(accs: dict | None) -> str:
    if accs is None:
        return "–"
    return " / ".join(f"{100 * accs[k]:.1f}" for k in sorted(accs, key=int))


def _num(value, fmt: str) -> str:
    return "–" if value is None else format(value, fmt)


def render_markdown(result: dict) -> str:
    """``report.md``: provenance, one table row per grid point (Top-1/3/5 in % at each table
    time and at the end, quantization columns, SynOps), then the warnings of each row."""
    times = [str(float(t)) for t in result["table_times_s"]]
    times = [t for t in times if any(t in r["table"] for r in result["rows"])]
    at = result["reference_time_s"]
    lines = [
        "# Accuracy vs quantization",
        "",
        f"Model `{result['model']}` (SHA-256 `{result['model_sha256'][:12]}…`), data `{result['data']}` "
        f"({result['data_format']}, {result['split']} split, {result['n_samples']} recordings, "
        f"dt {1000 * result['dt_s']:g} ms), {result['readout']}-membrane readout, every recording "
        f"from its start.",
        "",
        "Accuracy cells are Top-1 / Top-3 / Top-5 in %. `bits`: signed weight mantissa width of "
        "every synapse layer (readout included); `P`: the |weight| percentile mapped to the "
        "largest mantissa 2^(bits−1)−1. Weight error: |dequantized − float| over the layer's "
        "largest |weight|, the largest over layers and the mean of the layers' means. Agreement: "
        "the fraction of (recording, step) pairs where the integer network predicts the float "
        "model's class, aligned by its pipeline latency. SynOps: "
        "per-sample MACs and ACs (millions).",
        "",
    ]
    head = (["model", "bits", "P"] + [f"{t} s" for t in times]
            + ["final", "agreement", "clipped", "err. max", "err. mean", "MACs (M)", "ACs (M)",
               "warnings"])
    lines.append("| " + " | ".join(head) + " |")
    lines.append("|" + "---|" * len(head))
    for r in result["rows"]:
        cells = ["float" if r["weight_bits"] is None else "integer",
                 _num(r["weight_bits"], "d"), _num(r["percentile"], "g")]
        cells += [_pct(r["table"].get(t)) for t in times]
        cells.append(_pct(r["final"]))
        cells.append("–" if r.get("agreement") is None else f"{100 * r['agreement']:.2f} %")
        clipped = (None if r["weights_clipped"] is None
                   else f"{r['weights_clipped']} / {r['weights_total']}")
        cells += [clipped or "–", _num(r["weight_rel_error_max"], ".4f"),
                  _num(r["weight_rel_error_mean"], ".4f"),
                  f"{r['synops']['macs'] / 1e6:.3f}", f"{r['synops']['acs'] / 1e6:.3f}",
                  str(len(r["warnings"])) if r["weight_bits"] is not None else "–"]
        lines.append("| " + " | ".join(cells) + " |")
    ref = f"{at:g} s" if at is not None else "the end of the longest recording"
    lines += ["", f"Top-1 at {ref} (`accuracy_vs_quantization.png`): "
              + ", ".join(f"{r['label']} {100 * r['top1_at_reference']:.1f} %" for r in result["rows"]) + ".",
              "", "## Warnings", ""]
    warned = [r for r in result["rows"] if r["warnings"] or r["scale_capped_layers"]]
    if not warned:
        lines.append("None: no weight clipped, no bias saturated, no scale capped.")
    for r in warned:
        lines.append(f"- **{r['label']}**: " + "; ".join(r["warnings"]))
    return "\n".join(lines) + "\n"
