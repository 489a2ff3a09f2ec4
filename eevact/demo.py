"""``make demo``: the whole pipeline on the synthetic benchmark, then a short summary.

synth data -> train tiny -> evaluate float -> export-lava -> evaluate fixed -> verify on
Lava -> summary (float vs fixed Top-1 at each table time, bit-exact or not, file paths).
Each step is the same CLI command a user would type; a step that fails stops the demo
with its exit code.
"""
from __future__ import annotations

import argparse
import json
import shlex
import sys
import time
from pathlib import Path

from eevact.atomic import write_text
from eevact.cli import export_lava_main, main as eevact_main


def _step(title: str, entry, argv: list[str], ok_codes: tuple[int, ...] = (0,)) -> None:
    name = "export-lava" if entry is export_lava_main else "eevact"
    print(f"\n=== {title}\n$ {name} {shlex.join(argv)}", flush=True)
    start = time.perf_counter()
    code = entry(argv)
    if code not in ok_codes:
        print(f"demo: step '{title}' failed with exit code {code}", file=sys.stderr)
        raise SystemExit(code)
    print(f"--- {title}: {time.perf_counter() - start:.1f} s", flush=True)


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = 0
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be a positive whole number, got {text!r}")
    return value


def summarize(out: Path) -> str:
    float_eval = json.loads((out / "eval-float" / "eval.json").read_text())
    fixed_eval = json.loads((out / "eval-fixed" / "eval.json").read_text())
    verify = json.loads((out / "verify.json").read_text())
    lines = ["# eevact demo summary", "",
             "| observation time (s) | float Top-1 | fixed Top-1 | float Top-5 | fixed Top-5 |",
             "|---|---|---|---|---|"]
    for t, row in float_eval["table"].items():
        fixed_row = fixed_eval["table"].get(t, {})
        lines.append(f"| {t} | {row['1']:.3f} | {fixed_row.get('1', float('nan')):.3f} "
                     f"| {row['5']:.3f} | {fixed_row.get('5', float('nan')):.3f} |")
    verdict = "bit-exact" if verify["bit_exact"] else f"NOT bit-exact ({verify['mismatches']} mismatches)"
    silent = verify.get("silent_nodes", [])
    activity = (f"silent nodes (never fired): {', '.join(silent)}" if silent
                else "every spiking node fired")
    lines += ["",
              f"Lava vs reference: {verdict}, {activity}, over {verify['values_compared']:,} values "
              f"({verify['samples']} recordings x {verify['steps']} steps); "
              f"Lava {verify['lava_steps_per_s']:.1f} steps/s, "
              f"reference {verify['reference_steps_per_s']:.1f} steps/s.",
              f"Parameters: {float_eval['params']:,}; SynOps per sample (float): "
              f"{float_eval['synops']['macs']:,.0f} MACs, {float_eval['synops']['acs']:,.0f} ACs.",
              "", "Files:",
              f"- data: {out / 'data'}", f"- model: {out / 'run' / 'model.pt'}",
              f"- float evaluation: {out / 'eval-float'}", f"- fixed evaluation: {out / 'eval-fixed'}",
              f"- Lava artifact: {out / 'net.h5'}", f"- verification: {out / 'verify.json'}"]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m eevact.demo", description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("out/demo"), help="output folder (default out/demo)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--verify-steps", type=_positive, default=120,
                        help="Lava steps per verified recording (the stock simulator is slow)")
    smaller = parser.add_argument_group(
        "a smaller demo", "defaults: what make demo runs (the synthetic benchmark's and the tiny "
                          "preset's own)")
    smaller.add_argument("--epochs", type=_positive, default=None, metavar="N",
                         help="training epochs (default: the tiny preset's)")
    smaller.add_argument("--subjects", type=_positive, default=None, metavar="N",
                         help="subjects of the synthetic benchmark (default: data synth's)")
    smaller.add_argument("--test-subjects", type=_positive, default=None, metavar="N",
                         help="of which the test split (default: data synth's)")
    smaller.add_argument("--repeats", type=_positive, default=None, metavar="N",
                         help="recordings per subject and class (default: data synth's)")
    args = parser.parse_args(argv)
    out: Path = args.out
    seed = str(args.seed)
    data, run = out / "data", out / "run"
    synth = [f for flag, value in (("--subjects", args.subjects), ("--test-subjects", args.test_subjects),
                                   ("--repeats", args.repeats)) if value is not None
             for f in (flag, str(value))]
    epochs = [] if args.epochs is None else ["--epochs", str(args.epochs)]
    start = time.perf_counter()
    _step("synthetic benchmark", eevact_main, ["data", "synth", "--out", str(data), "--seed", seed, "--force",
                                               *synth])
    _step("train tiny", eevact_main, ["train", "--data", str(data), "--preset", "tiny", "--out", str(run),
                                      "--seed", seed, *epochs])
    _step("evaluate float", eevact_main, ["evaluate", str(run / "model.pt"), "--data", str(data),
                                          "--out", str(out / "eval-float"), "--backend", "float"])
    _step("export to Lava", export_lava_main, [str(run / "model.pt"), "--out", str(out / "net.h5")])
    _step("evaluate fixed point", eevact_main, ["evaluate", str(run / "model.pt"), "--data", str(data),
                                                "--out", str(out / "eval-fixed"), "--backend", "fixed"])
    _step("verify on Lava", eevact_main, ["verify", str(out / "net.h5"), "--data", str(data), "--samples", "2",
                                          "--steps", str(args.verify_steps), "--json", str(out / "verify.json")],
          ok_codes=(0, 1))  # 1 = mismatch or silent node: still summarised, and reported
    summary = summarize(out)
    write_text(out / "summary.md", summary)
    print("\n" + summary + f"(demo took {time.perf_counter() - start:.0f} s; summary in {out / 'summary.md'})")
    return 0 if json.loads((out / "verify.json").read_text())["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
