"""How close the integer networks of a study come to their float models: per row, Top-1 of
the float model and of the bit-exact integer reference (8-bit weights, percentile 100, as
``export-lava`` quantizes) at every table time, and their agreement over every
(recording, step) pair, aligned by the pipeline latency.

Reads a finished (or partly finished) ``eevact study`` output: every row whose training run
is done is evaluated (``eevact evaluate --backend fixed``'s code, the row's readout), the
rest are listed as not run. The target (issue: every variant in integers): agreement
≥ 98 % and Top-1 within 3 points of float at every table time.

    .venv/bin/python benchmarks/integer_accuracy.py --config configs/study-tiny.toml \\
        --study out/study-tiny --data data/synth --out docs/results/integer-tiny
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

AGREEMENT_TARGET = 0.98
TOP1_GAP_TARGET = 0.03


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, required=True, help="the study file")
    parser.add_argument("--study", type=Path, required=True, help="the study's output folder")
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--format", default="folder")
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    from eevact.atomic import write_text
    from eevact.train.study import RUNS_DIR, eval_file, load_study, plan_runs, run_finished
    from eevact.eventdata.formats import open_dataset
    from eevact.sim.evaluate_cli import run_fixed_evaluation

    study = load_study(args.config)
    runs = plan_runs(study, open_dataset(args.data, args.format), args.format)
    rows = []
    for run in runs:
        run_dir = args.study / RUNS_DIR / run.key
        for row in run.rows:
            entry = {"row": row.name, "network": row.network_name, "readout": row.readout,
                     "loss": row.loss, "run": run.key}
            if not run_finished(run_dir, run.readouts):
                rows.append({**entry, "status": "not run"})
                continue
            float_report = json.loads((run_dir / eval_file(row.readout)).read_text())
            with tempfile.TemporaryDirectory() as tmp:
                fixed = run_fixed_evaluation(run_dir / "model.pt", args.data, Path(tmp), batch_size=8,
                                             progress=False, data_format=args.format,
                                             readout=row.readout)
            times = [t for t in float_report["table"] if t in fixed["table"]]
            gaps = {t: fixed["table"][t]["1"] - float_report["table"][t]["1"] for t in times}
            agreement = fixed["agreement"]["agreement"]
            rows.append({**entry, "status": "done",
                         "float_top1": {t: float_report["table"][t]["1"] for t in times},
                         "fixed_top1": {t: fixed["table"][t]["1"] for t in times},
                         "top1_gap": gaps, "max_abs_gap": max(abs(g) for g in gaps.values()),
                         "agreement": agreement, "pairs": fixed["agreement"]["pairs"],
                         "latency_steps": fixed["agreement"]["latency_steps"],
                         "meets_target": agreement >= AGREEMENT_TARGET
                         and all(abs(g) <= TOP1_GAP_TARGET + 1e-12 for g in gaps.values())})
            print(f"{row.name}: agreement {agreement:.4f}, max |Top-1 gap| "
                  f"{rows[-1]['max_abs_gap']:.3f}", flush=True)
    result = {"study": str(args.config), "data": str(args.data), "quantization": "8-bit weights, P100",
              "targets": {"agreement": AGREEMENT_TARGET, "top1_gap": TOP1_GAP_TARGET},
              "command": "python benchmarks/integer_accuracy.py " + " ".join(argv or sys.argv[1:]),
              "rows": rows}
    write_text(args.out / "table.json", json.dumps(result, indent=2) + "\n")
    write_text(args.out / "table.md", render(result))
    print(f"-> {args.out / 'table.md'}")
    return 0


def render(result: dict) -> str:
    done = [r for r in result["rows"] if r["status"] == "done"]
    times = list(done[0]["float_top1"]) if done else []
    lines = ["# Integer networks against their float models", "",
             f"Study `{result['study']}` on `{result['data']}`, {result['quantization']}; cells are "
             "Top-1 in % as float / integer at each observation time; agreement is the fraction "
             "of (recording, step) pairs with the same predicted class (the integer network "
             "aligned by its pipeline latency). Target: agreement ≥ "
             f"{100 * result['targets']['agreement']:.0f} % and |Top-1 gap| ≤ "
             f"{100 * result['targets']['top1_gap']:.0f} points at every time.", "",
             f"Made by `{result['command']}`.", "",
             "| row | readout | " + " | ".join(f"{t} s" for t in times) + " | agreement | max gap | target |",
             "|---|---|" + "---|" * (len(times) + 3)]
    for r in result["rows"]:
        if r["status"] != "done":
            lines.append(f"| {r['row']} | {r['readout']} | " + " | ".join("–" for _ in times)
                         + " | – | – | not run |")
            continue
        cells = [f"{100 * r['float_top1'][t]:.1f} / {100 * r['fixed_top1'][t]:.1f}" for t in times]
        lines.append(f"| {r['row']} | {r['readout']} | " + " | ".join(cells)
                     + f" | {100 * r['agreement']:.2f} % | {100 * r['max_abs_gap']:.1f} | "
                     + ("met" if r["meets_target"] else "**missed**") + " |")
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())
