"""``eevact report`` on an exported network, beside the report on its float model
(``make report-artifact-results``).

A netx import has no float model, so its report narrows the artifact's own integers
(:mod:`eevact.quantize.narrow`). How much does that differ from quantizing the float model at
each width? This exports a committed tiny model at Loihi 2's widths (``export-lava``, 8-bit
weights), runs ``eevact report`` on the ``.h5`` with the default grid, and sets each of its
rows beside the row of the same widths in that model's committed float-model report
(``docs/results/finetune-tiny/<variant>/report/report.json``, same data): Top-1 at the
reference time and agreement, each with its own reference (the float model there, the
artifact here). Writes ``OUT/artifact.h5``, ``OUT/report/`` (the whole artifact report),
``OUT/comparison.json`` and ``OUT/README.md``. A finished report is kept (rerun with
``--fresh`` to recompute).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from finetune_targets import VARIANTS, model_of  # noqa: E402


def compare(artifact_report: dict, model_report: dict) -> list[dict]:
    """One entry per artifact row: its widths' row in the model report, side by side."""
    by_widths = {json.dumps(r["widths"], sort_keys=True): r for r in model_report["rows"]
                 if r["widths"] is not None and "after" not in r["sweeps"]}  # not fine-tuned
    out = []
    for row in artifact_report["rows"]:
        twin = by_widths.get(json.dumps(row["widths"], sort_keys=True))
        out.append({"label": row["label"], "sweeps": row["sweeps"], "widths": row["widths"],
                    "narrowed_top1": row["top1_at_reference"],
                    "narrowed_agreement_with_artifact": row["agreement"],
                    "narrowed_weights_clipped": row["weights_clipped"],
                    "quantized_top1": None if twin is None else twin["top1_at_reference"],
                    "quantized_agreement_with_float": None if twin is None else twin["agreement"]})
    return out


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.1f}"


def readme(variant: str, model: Path, artifact_report: dict, model_report: dict,
           rows: list[dict]) -> str:
    at = artifact_report["reference_time_s"]
    flt = next(r for r in model_report["rows"] if r["widths"] is None and not r["sweeps"])
    lines = [
        f"# `eevact report` on an exported network: the tiny {variant}",
        "",
        "Made by `make report-artifact-results` (`benchmarks/artifact_report.py`) on the "
        "synthetic benchmark's test split "
        f"({artifact_report['n_samples']} recordings; one recording is "
        f"{100 / artifact_report['n_samples']:.1f} points of Top-1).",
        "",
        f"The model `{model.relative_to(ROOT)}` was exported at Loihi 2's widths "
        "(`eevact export-lava`, 8-bit weights) and `eevact report artifact.h5` was run with "
        "the default grid: each row rounds the artifact's own integers "
        "(`quantize/narrow.py`), as the report does for a netx import, which has no float "
        "model. Beside it, the same widths from the model's float-model report "
        f"(`docs/results/finetune-tiny/{variant}/report/`), where every row is quantized from "
        f"the float weights. Top-1 at {at:g} s in %; agreement (over every (recording, step) "
        "pair) with each report's own reference: the artifact here, the float model there "
        f"(float Top-1 {_pct(flt['top1_at_reference'])} %). The whole artifact report: "
        "[report/report.md](report/report.md).",
        "",
        "| row | narrowed: Top-1 | narrowed: agreement with the artifact | quantized from "
        "float: Top-1 | quantized: agreement with float |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        if "layers" in r["sweeps"] and r["widths"]["layer_weight_bits"]:
            continue
        lines.append(f"| {r['label']} | {_pct(r['narrowed_top1'])} | "
                     f"{_pct(r['narrowed_agreement_with_artifact'])} | {_pct(r['quantized_top1'])} | "
                     f"{_pct(r['quantized_agreement_with_float'])} |")
    best = {}
    for r in rows:
        if r["sweeps"] and "weights" in r["sweeps"] and not r["widths"]["layer_weight_bits"]:
            b = best.setdefault(r["widths"]["weight_bits"], [0.0, 0.0])
            b[0] = max(b[0], r["narrowed_top1"])
            b[1] = max(b[1], r["quantized_top1"] or 0.0)
    same = all(r["narrowed_top1"] == next(
        q["narrowed_top1"] for q in rows if q["widths"] == {**r["widths"], "weight_percentile": 100.0})
        for r in rows if r["widths"]["weight_percentile"] != 100.0)
    lines += ["", "Best Top-1 of each weight width over the percentiles, narrowed / quantized "
              "from float: " + ", ".join(f"{bits} bits {_pct(n)} / {_pct(q)}"
                                          for bits, (n, q) in sorted(best.items(), reverse=True))
              + ". Narrowing can only round what the export rounded already, at a power-of-two "
              "step (each layer keeps its scale), where the quantizer gives every width a scale "
              "of its own. The percentile moves a narrowed layer's step only where it takes the "
              "largest kept weight below a power of two"
              + ("; on this network it never does (every P < 100 row has its P100 row's Top-1)."
                 if same else "."),
              "", "Narrowest width within 1 point of the reference: "
              + ", ".join(f"{k} {v if v is not None else '–'} (from float: "
                          f"{model_report['narrowest'][k] if model_report['narrowest'][k] is not None else '–'})"
                          for k, v in artifact_report["narrowest"].items()) + ".", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--variant", default="plif", choices=sorted(VARIANTS))
    p.add_argument("--data", type=Path, default=ROOT / "data/synth")
    p.add_argument("--out", type=Path, default=ROOT / "docs/results/report-artifact-tiny")
    p.add_argument("--fresh", action="store_true")
    args = p.parse_args(argv)

    from eevact.atomic import write_text
    from eevact.cli import main as eevact
    from eevact.analysis.report import run_report

    model = model_of(args.variant)
    model_report = json.loads((ROOT / "docs/results/finetune-tiny" / args.variant / "report"
                               / "report.json").read_text())
    args.out.mkdir(parents=True, exist_ok=True)
    artifact = args.out / "artifact.h5"
    if args.fresh or not artifact.is_file():
        assert eevact(["export-lava", str(model), "--out", str(artifact)]) == 0
    done = args.out / "report" / "report.json"
    if args.fresh or not done.is_file():
        report = run_report(artifact, args.data, args.out / "report", fresh=args.fresh)
    else:
        report = json.loads(done.read_text())
    rows = compare(report, model_report)
    write_text(args.out / "comparison.json", json.dumps(
        {"variant": args.variant, "model": str(model.relative_to(ROOT)),
         "reference_time_s": report["reference_time_s"], "narrowest": report["narrowest"],
         "narrowest_from_float": model_report["narrowest"], "rows": rows}, indent=1) + "\n")
    write_text(args.out / "README.md", readme(args.variant, model, report, model_report, rows))
    print((args.out / "README.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
