"""``eevact report``: the command line of the accuracy-vs-quantization report.

Only the parser and the flag parsing live here (no torch, numpy or matplotlib import, so
that ``eevact --help`` and ``eevact report --help`` stay fast); the work is
:func:`eevact.analysis.report.run_report`. Every flag value is checked inside the command, so a
bad value is an :class:`~eevact.errors.InputError`: one line on stderr and exit code 2
(argparse's own errors print the usage too).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from eevact import width_flags as WF
from eevact.errors import InputError
from eevact.paths import check_output_dir
from eevact.sim.evaluate_cli import READOUT_CHOICES, READOUT_HELP, add_device_argument
from eevact.eventdata.cli import FORMAT_CHOICES, FORMAT_HELP

#: The grid ``eevact report`` sweeps when no flag says otherwise.
DEFAULT_WEIGHT_BITS = "8,7,6,5,4,3,2"
DEFAULT_PERCENTILES = "100,99.9"
DEFAULT_DECAY_BITS = "12,10,8,6"
DEFAULT_THRESHOLD_BITS = "12,10,8,6"
DEFAULT_STATE_BITS = "20,16"
DEFAULT_LAYER_BITS = "4"
#: The ranges of eevact.quantize.widths (eevact.width_flags: one table for every command).
WEIGHT_BITS_RANGE = WF.WEIGHT_BITS.bounds
DECAY_BITS_RANGE = WF.DECAY_BITS.bounds
THRESHOLD_BITS_RANGE = WF.THRESHOLD_BITS.bounds
STATE_BITS_RANGE = WF.STATE_BITS.bounds
OBSERVE_CHOICES = ("baseline", "all", "none")
#: eevact.analysis.noise_floor.DEFAULT_NOISE_SEEDS, spelled out for the same reason.
DEFAULT_NOISE_SEEDS = 2

DESCRIPTION = (
    "Accuracy against quantization: what each integer width and each layer costs. Evaluates "
    "the float model (MODEL, a model.pt) and, at every point of the grid, the bit-exact "
    "integer reference of the model quantized in memory at that point's widths (exactly as "
    "export-lava with the same flags), on the test split, every recording from its start. "
    "The grid is five sweeps around Loihi 2's widths (8-bit weights at percentile 100, "
    "12-bit decays, 17-bit thresholds, 24-bit states), each varying one thing: weight bits x "
    "percentiles, decay bits, threshold mantissa bits, state bits, and one layer at a time "
    "at --layer-bits. Writes OUT/report.json (every row: Top-1/3/5 at 0.3/0.6/1.0/1.5/2.0 s and "
    "at the end, agreement with the float model over all (recording, step) pairs, weights "
    "clipped, weight errors, warnings, SynOps; what was observed inside the network: "
    "saturations, wraps, spike rates, SynOps per layer float vs integer), OUT/report.md and a "
    "self-contained OUT/report.html (the tables and the plots), and the PNG plots. MODEL may "
    "also be an exported network (FILE.h5 from export-lava or import-netx) without its float "
    "model: then every row rounds the artifact's own integers to the row's widths (weight "
    "mantissas at each layer's own scale, decays, threshold mantissas, state widths), the "
    "artifact itself is the reference row, and agreement is with it. Every row quantized "
    "from the float model also gets its agreement's noise floor: the size of its weights' "
    "rounding per layer (relative RMS error eps), and the float model's agreement with "
    "copies of itself whose weights of each layer are multiplied by (1 + eps*N(0,1)), plus "
    "that floor at eps = 1e-4, 1e-3 and 4e-3 for every layer: disagreement down to the floor "
    "is what any perturbation of that size causes. Finished "
    "grid points are kept in OUT/.report-partial: an interrupted report resumes where it "
    "stopped. Nothing else is written before every row has been computed.")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="accuracy vs quantization: sweeps of widths, per-layer sensitivity, "
                       "before/after fine-tuning (markdown, HTML, JSON, PNG)",
        description=DESCRIPTION)
    p.add_argument("model", metavar="MODEL", type=Path,
                   help="float checkpoint (model.pt written by 'eevact train'), or an exported "
                        "integer network (FILE.h5 from export-lava or import-netx): its own "
                        "integers are narrowed (no --finetuned)")
    p.add_argument("--data", type=Path, required=True, metavar="DIR",
                   help="dataset root; its test split is evaluated (see --format)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output folder for report.json, report.md, report.html and the PNG "
                        "plots (created; existing files of these names are replaced; finished "
                        "grid points wait in DIR/.report-partial until the report is complete)")
    p.add_argument("--format", default="folder", metavar="F", help=FORMAT_HELP)
    p.add_argument("--weight-bits", default=DEFAULT_WEIGHT_BITS, metavar="B[,B...]",
                   help=f"weight sweep: {WF.WEIGHT_BITS.what}, each B {WF.WEIGHT_BITS.span} "
                        f"(default {DEFAULT_WEIGHT_BITS}; 8 is what export-lava writes by default)")
    p.add_argument("--percentiles", default=DEFAULT_PERCENTILES, metavar="P[,P...]",
                   help=f"with each weight width: {WF.WEIGHT_PERCENTILE.what} (default "
                        f"{DEFAULT_PERCENTILES}; 100 clips nothing)")
    for w, default, extra in (
            (WF.DECAY_BITS, DEFAULT_DECAY_BITS, ""),
            (WF.THRESHOLD_BITS, DEFAULT_THRESHOLD_BITS, ""),
            (WF.STATE_BITS, DEFAULT_STATE_BITS, "; 24 is Loihi 2's (the baseline), these rows "
                                                "are always observed")):
        p.add_argument(w.flag, default=default, metavar=f"{w.metavar}[,{w.metavar}...]",
                       help=f"{w.field.split('_')[0]} sweep: {w.what}, each {w.metavar} "
                            f"{w.span}{extra} (default {default}; 'none' skips it)")
    p.add_argument("--layer-bits", default=DEFAULT_LAYER_BITS, metavar="B",
                   help=f"per-layer sensitivity: each layer alone at B-bit weights, the rest "
                        f"at 8 (for an exported .h5: each synapse node, the rest as exported; "
                        f"default {DEFAULT_LAYER_BITS}; 'none' skips it)")
    p.add_argument("--observe", default="baseline", metavar="{" + ",".join(OBSERVE_CHOICES) + "}",
                   help="which integer rows also count saturations, wraps, spike rates and "
                        "SynOps per layer on the test split (a few times slower per row): "
                        "baseline (the 8-bit row, default), all, none")
    p.add_argument("--finetuned", action="append", default=[], metavar="FILE",
                   help="a model.pt written by 'eevact finetune' from MODEL (repeatable): the "
                        "report adds it at its widths beside MODEL at the same widths, and its "
                        "float network (before and after fine-tuning)")
    add_device_argument(p)
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="processes evaluating grid points (default 1); results are identical "
                        "for every N")
    p.add_argument("--fresh", action="store_true",
                   help="recompute every grid point, ignoring those an interrupted run kept")
    p.add_argument("--noise-seeds", default=str(DEFAULT_NOISE_SEEDS), metavar="K",
                   help=f"seeds of each noise floor (default {DEFAULT_NOISE_SEEDS}): per row "
                        f"quantized from the float model, K copies of the float model whose "
                        f"weights of each layer are multiplied by (1 + eps*N(0,1)), eps the "
                        f"relative RMS error the row's rounding put on that layer's weights, "
                        f"each scored for agreement with the float model (mean and min over "
                        f"the K); also at eps 1e-4, 1e-3, 4e-3 for every layer. Each seed "
                        f"costs one float run of the test split per row; 0 switches the floor "
                        f"off. An exported .h5 has no float model and no floor")
    p.add_argument("--seed", default="0", metavar="S",
                   help="the report's seed (default 0), from which the noise floors' noise is "
                        "drawn (per row, seed and layer: docs in eevact/analysis/noise_floor.py); "
                        "the same seed gives the same report")
    p.add_argument("--readout", default="mean", metavar="{" + ",".join(READOUT_CHOICES) + "}",
                   help=READOUT_HELP)
    p.add_argument("--batch-size", type=int, default=16, metavar="N",
                   help="recordings evaluated together (default 16); does not change any number")
    p.set_defaults(func=report)


def parse_list(text: str, flag: str, number: type, what: str, accept, bounds: str) -> tuple:
    """``"a,b,c"`` → the values as ``number`` (int or float), in order: InputError naming
    ``flag`` for an empty item, an item that is not ``what``, one that ``accept`` rejects
    (outside ``bounds``), or a value given twice."""
    items = [item.strip() for item in str(text).split(",")]
    if any(not item for item in items):
        raise InputError(f"{flag} must be a comma-separated list of values, got {text!r}")
    values = []
    for item in items:
        try:
            value = number(item)
        except ValueError:
            raise InputError(f"{flag}: {item!r} is not {what}") from None
        if not accept(value):
            raise InputError(f"{flag}: {item} is outside {bounds}")
        values.append(value)
    if len(set(values)) != len(values):
        raise InputError(f"{flag} lists a value twice: {','.join(str(v) for v in values)}")
    return tuple(values)


def parse_weight_bits(text: str) -> tuple[int, ...]:
    """``"8,6,4"`` → ``(8, 6, 4)``: integers in 2..8, each once, in the given order."""
    lo, hi = WEIGHT_BITS_RANGE
    return parse_list(text, "--weight-bits", int, "an integer", lambda b: lo <= b <= hi, f"{lo}..{hi}")


def parse_percentiles(text: str) -> tuple[float, ...]:
    """``"100,99.9"`` → ``(100.0, 99.9)``: finite numbers in (0, 100], each once, in order."""
    return parse_list(text, "--percentiles", float, "a number",
                      lambda p: math.isfinite(p) and 0.0 < p <= 100.0, "(0, 100]")


def parse_bits(text: str, flag: str, bounds: tuple[int, int]) -> tuple[int, ...]:
    """``"12,10,8"`` → ``(12, 10, 8)`` within ``bounds``; ``"none"`` → ``()``."""
    if str(text).strip().lower() == "none":
        return ()
    lo, hi = bounds
    return parse_list(text, flag, int, "an integer", lambda b: lo <= b <= hi, f"{lo}..{hi}")


def parse_count(text: str, flag: str) -> int:
    """``"2"`` → 2: an integer ≥ 0, else InputError naming ``flag``."""
    try:
        value = int(str(text).strip())
    except ValueError:
        raise InputError(f"{flag} must be an integer ≥ 0, got {text!r}") from None
    if value < 0:
        raise InputError(f"{flag} must be an integer ≥ 0, got {text!r}")
    return value


def floor_note(result: dict) -> str:
    """``"; baseline agreement 0.957, noise floor 0.962"`` where the baseline has a floor."""
    base = next((r for r in result["rows"] if "baseline" in r["sweeps"]), None)
    if base is None or not base.get("noise_floor") or base.get("agreement") is None:
        return ""
    return (f"; baseline agreement {base['agreement']:.4f}, noise floor "
            f"{base['noise_floor']['agreement_mean']:.4f}")


def report(args: argparse.Namespace) -> int:
    from eevact.analysis.report_render import OUTPUTS
    from eevact.eventdata.formats import dataset_inputs

    check_output_dir(args.out, "--out", files=OUTPUTS,
                     inputs=[("MODEL", args.model), *dataset_inputs("--data", args.data)])
    if args.format not in FORMAT_CHOICES:
        raise InputError(f"unknown dataset format {args.format!r} "
                         f"(choose from {', '.join(FORMAT_CHOICES)})")
    if args.readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {args.readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be positive, got {args.batch_size}")
    if args.jobs < 1:
        raise InputError(f"--jobs must be positive, got {args.jobs}")
    if args.observe not in OBSERVE_CHOICES:
        raise InputError(f"unknown --observe {args.observe!r} (choose from {', '.join(OBSERVE_CHOICES)})")
    noise_seeds = parse_count(args.noise_seeds, "--noise-seeds")
    seed = parse_count(args.seed, "--seed")
    layer_bits = parse_bits(args.layer_bits, "--layer-bits", WEIGHT_BITS_RANGE)
    if len(layer_bits) > 1:
        raise InputError(f"--layer-bits takes one width, got {args.layer_bits!r}")
    from eevact.analysis.report import Grid, run_report
    from eevact.analysis.report_render import REPORT_HTML

    grid = Grid(weight_bits=parse_weight_bits(args.weight_bits),
                percentiles=parse_percentiles(args.percentiles),
                decay_bits=parse_bits(args.decay_bits, "--decay-bits", DECAY_BITS_RANGE),
                threshold_bits=parse_bits(args.threshold_bits, "--threshold-bits",
                                          THRESHOLD_BITS_RANGE),
                state_bits=parse_bits(args.state_bits, "--state-bits", STATE_BITS_RANGE),
                layer_bits=layer_bits[0] if layer_bits else None)
    result = run_report(args.model, args.data, args.out, grid=grid, readout=args.readout,
                        batch_size=args.batch_size, data_format=args.format,
                        observe=args.observe, jobs=args.jobs, fresh=args.fresh,
                        finetuned=args.finetuned, device=args.device,
                        noise_seeds=noise_seeds, seed=seed)
    at = result["reference_time_s"]
    where = f"at {at:g} s" if at is not None else "at the end"
    cells = [f"{row['label']} {row['top1_at_reference']:.3f}" for row in result["rows"][:2]]
    reference = "the artifact" if result["mode"] == "artifact" else "float"
    print(f"report: {len(result['rows'])} rows over {result['n_samples']} recordings, Top-1 "
          f"{where}: {'; '.join(cells)}; narrowest within 1 point of {reference}: "
          + ", ".join(f"{k} {v if v is not None else '-'}" for k, v in result["narrowest"].items())
          + floor_note(result) + f" -> {args.out / REPORT_HTML}")
    return 0
