"""The accuracy-vs-quantization targets of the tiny model family, measured (``make bench-targets``).

For each variant (the trained tiny models committed in ``docs/results/integer-tiny/models``)
this fine-tunes the model at 6-bit and at 4-bit weights (``eevact finetune``, defaults:
4 epochs, Adam 1e-3, the training preset's batch and crop), runs ``eevact report`` on the
model with the default grid and both fine-tuned models (``--finetuned``), and checks:

* 8 bits without fine-tuning: agreement with float ≥ 98 %, Top-1 within 3 points of float at
  every table time;
* 6 bits fine-tuned: Top-1 within 2 points of float at 2.0 s;
* 4 bits fine-tuned: Top-1 within 5 points of float at 2.0 s;
* the decay and threshold sweeps: the narrowest width that keeps Top-1 within 1 point.

A target missed names what limits it, measured: for the 8-bit agreement, the parameter group
whose float twin (only that group quantized) agrees least with the float model
(``benchmarks/quantization_budget.py``, ``docs/results/integer-tiny/budget-<variant>.json``);
for the fine-tuned widths, the layer whose low-width weights cost the most in the report's
per-layer sensitivity. Writes, per variant,
``OUT/<variant>/ft6``, ``ft4`` (the fine-tuned runs, resumable) and ``report/``, then
``OUT/targets.json`` and ``OUT/README.md``. Every step resumes: a finished fine-tuning
or report is kept.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "docs/results/integer-tiny/models"
VARIANTS = {"plif": "e8d0f976", "plif+egu": "8df6dc83", "adlif+egu": "ee77e351",
            "adlif+egru": "c36712fc"}
#: (bits, points of Top-1 at 2.0 s the fine-tuned model may lose against float)
FINETUNE_TARGETS = ((6, 2.0), (4, 5.0))
NO_FINETUNE = {"agreement": 0.98, "points": 3.0}


def model_of(variant: str) -> Path:
    return next(MODELS.glob(f"{VARIANTS[variant]}*/model.pt"))


def run_variant(variant: str, data: Path, out: Path, epochs: int | None) -> dict:
    from eevact.quantize.widths import Widths
    from eevact.analysis.finetune import finetune
    from eevact.analysis.report import run_report

    model = model_of(variant)
    seconds = {}
    tuned = []
    for bits, _ in FINETUNE_TARGETS:
        run = out / variant / f"ft{bits}"
        if not (run / "model.pt").is_file():
            started = time.monotonic()
            finetune(model, data, run, Widths.of(weight_bits=bits), epochs=epochs, resume=True,
                     log=lambda m: print(f"[{variant} ft{bits}] {m}", file=sys.stderr))
            seconds[f"finetune_{bits}"] = round(time.monotonic() - started, 1)
        tuned.append(run / "model.pt")
    report_dir = out / variant / "report"
    if (report_dir / "report.json").is_file():
        report = json.loads((report_dir / "report.json").read_text())
    else:
        started = time.monotonic()
        report = run_report(model, data, report_dir, finetuned=tuned)
        seconds["report"] = round(time.monotonic() - started, 1)
    return judge(variant, report, seconds)


def _top1(row: dict, at: str = "2.0") -> float:
    return 100 * row["table"][at]["1"]


def judge(variant: str, report: dict, seconds: dict) -> dict:
    """Each target's value, whether it is met, and what limits a missed one (measured)."""
    rows = report["rows"]
    flt = next(r for r in rows if r["widths"] is None and not r["sweeps"])
    base = next(r for r in rows if "baseline" in r["sweeps"])
    layers = [r for r in rows if "layers" in r["sweeps"] and r["widths"]["layer_weight_bits"]]
    worst = min(layers, key=lambda r: (r["agreement"], r["top1_at_reference"])) if layers else None
    limit = (None if worst is None else
             f"{next(iter(worst['widths']['layer_weight_bits']))} at "
             f"{report['grid']['layer_bits']} bits alone costs "
             f"{100 * (base['top1_at_reference'] - worst['top1_at_reference']):+.1f} points of "
             f"Top-1 and {100 * (base['agreement'] - worst['agreement']):.2f} of agreement")
    deltas = {t: _top1(base, t) - _top1(flt, t) for t in flt["table"]}
    out = {"variant": variant, "float_top1_2s": _top1(flt), "seconds": seconds,
           "n_samples": report["n_samples"],
           "no_finetune_8_bits": {
               "agreement": base["agreement"], "top1_minus_float": deltas,
               "met": base["agreement"] >= NO_FINETUNE["agreement"]
               and all(d >= -NO_FINETUNE["points"] for d in deltas.values())},
           "narrowest_within_1_point": report["narrowest"]}
    for tuned in report["finetuned"]:
        bits = tuned["widths"]["weight_bits"]
        allowed = dict(FINETUNE_TARGETS)[bits]
        before = next(r for r in rows if "before" in r["sweeps"] and r["widths"] == tuned["widths"])
        after = next(r for r in rows if "after" in r["sweeps"] and r.get("model") == tuned["model"])
        entry = {"before_top1_2s": _top1(before), "after_top1_2s": _top1(after),
                 "after_minus_float": _top1(after) - _top1(flt), "allowed": -allowed,
                 "before_agreement": before["agreement"], "after_agreement": after["agreement"]}
        entry["met"] = entry["after_minus_float"] >= -allowed
        if not entry["met"]:
            entry["limited_by"] = limit
        out[f"finetuned_{bits}_bits"] = entry
    if not out["no_finetune_8_bits"]["met"]:
        out["no_finetune_8_bits"]["limited_by"] = budget_limit(variant)
    return out


#: Budget rows that are not one parameter group (the whole network, start-up variants).
NOT_A_GROUP = ("no integer group", "all parameters", "integer network", "start-up")


def budget_limit(variant: str) -> str:
    """The parameter group whose float twin agrees least with the float model (the
    committed quantization budget of the variant's model)."""
    path = ROOT / "docs/results/integer-tiny" / f"budget-{variant.replace('+', '-')}.json"
    rows = json.loads(path.read_text())["agreement"]
    groups = {k: v for k, v in rows.items() if not k.startswith(NOT_A_GROUP)}
    group = min(groups, key=groups.get)
    return (f"{group}: the float twin with only that group quantized (8 bits) agrees "
            f"{100 * groups[group]:.2f} %, every parameter {100 * rows['all parameters']:.2f} %, "
            f"the integer network {100 * rows['integer network']:.2f} % "
            f"({path.relative_to(ROOT)})")


def write_readme(results: list[dict], out: Path) -> None:
    lines = ["# Quantization targets of the tiny model family", "",
             "Made by `make bench-targets` (`benchmarks/finetune_targets.py`); numbers from the "
             "synthetic benchmark's test split. Each variant's full report (every sweep, the "
             "per-layer sensitivity, the observed saturations and SynOps, before and after "
             "fine-tuning) is `<variant>/report/report.html` (and `.md`).", "",
             "Targets: 8 bits without fine-tuning, agreement with float ≥ 98 % and Top-1 within 3 "
             "points at every table time; fine-tuned (`eevact finetune`, 4 epochs), Top-1 at "
             "2.0 s within 2 points of float at 6 bits and within 5 at 4 bits. Differences are in "
             "points of Top-1 (one recording of the 72 is 1.4 points); \"before\" is the same "
             "model quantized at that width without fine-tuning. Narrowest: the narrowest "
             "width whose Top-1 at 2.0 s, and every wider one's, stays within 1 point of float "
             "(– where the Loihi 2 width itself is more than a point below float).", "",
             "| variant | float Top-1 2.0 s | 8 bits: agreement | 8 bits: worst Top-1 − float | "
             "6 bits FT: Top-1 − float (before) | 4 bits FT: Top-1 − float (before) | narrowest "
             "decays / thresholds / states |", "|---|---|---|---|---|---|---|"]
    for r in results:
        nf = r["no_finetune_8_bits"]
        cells = [r["variant"], f"{r['float_top1_2s']:.1f} %",
                 f"{100 * nf['agreement']:.2f} % {'✓' if nf['agreement'] >= 0.98 else '✗'}",
                 f"{min(nf['top1_minus_float'].values()):+.1f} "
                 f"{'✓' if min(nf['top1_minus_float'].values()) >= -3 else '✗'}"]
        for bits, _ in FINETUNE_TARGETS:
            e = r[f"finetuned_{bits}_bits"]
            cells.append(f"{e['after_minus_float']:+.1f} ({e['before_top1_2s'] - r['float_top1_2s']:+.1f}) "
                         f"{'✓' if e['met'] else '✗'}")
        n = r["narrowest_within_1_point"]
        cells.append(" / ".join("–" if n[k] is None else str(n[k])
                                for k in ("decays", "thresholds", "states")) + " bits")
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "What limits each missed target, measured:", ""]
    for r in results:
        for key in ("no_finetune_8_bits", *[f"finetuned_{b}_bits" for b, _ in FINETUNE_TARGETS]):
            if not r[key]["met"]:
                lines.append(f"- {r['variant']}, {key.replace('_', ' ')}: {r[key].get('limited_by')}")
    (out / "README.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=ROOT / "data/synth")
    p.add_argument("--out", type=Path, default=ROOT / "docs/results/finetune-tiny")
    p.add_argument("--variants", default=",".join(VARIANTS))
    p.add_argument("--epochs", type=int, default=None, help="fine-tuning epochs (default 4)")
    p.add_argument("--render", action="store_true",
                   help="also write each report's documents again from its report.json")
    args = p.parse_args(argv)
    results = [run_variant(v, args.data, args.out, args.epochs) for v in args.variants.split(",")]
    if args.render:  # the documents again from each report.json (after a change of wording)
        from eevact.analysis.report_render import write_outputs
        for v in args.variants.split(","):
            report_dir = args.out / v / "report"
            write_outputs(json.loads((report_dir / "report.json").read_text()), report_dir)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "targets.json").write_text(json.dumps(results, indent=2) + "\n")
    write_readme(results, args.out)
    print(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
