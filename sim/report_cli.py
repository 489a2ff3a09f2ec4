"""``eevact report``: the command line of the accuracy-vs-quantization report.

Only the parser and the flag parsing live here (no torch, numpy or matplotlib import, so
that ``eevact --help`` and ``eevact report --help`` stay fast); the work is
:func:`eevact.sim.report.run_report`. Every flag value is checked inside the command, so a
bad value is an :class:`~eevact.errors.InputError`: one line on stderr and exit code 2
(argparse's own errors print the usage too).
"""
from __future__ import annotations

import argparse
import math
from pathlib import Path

from eevact.errors import InputError
from eevact.paths import check_output_dir
from eevact.sim.evaluate_cli import READOUT_CHOICES
from eevact.eventdata.cli import FORMAT_CHOICES, FORMAT_HELP

#: The grid ``eevact report`` sweeps when no flag says otherwise.
DEFAULT_WEIGHT_BITS = "8,6,4"
DEFAULT_PERCENTILES = "100,99.9"
#: eevact.quantize.convert.WEIGHT_BITS_MIN and WEIGHT_BITS, spelled out so that the parser
#: imports no torch (tests/test_report.py checks that they agree).
WEIGHT_BITS_RANGE = (2, 8)

DESCRIPTION = (
    "Accuracy against quantization. Evaluates the float model (MODEL, a model.pt) and, for "
    "every pair (B, P) of --weight-bits x --percentiles, quantizes it in memory with B-bit "
    "weight mantissas (the P-th percentile |weight| of each layer mapped to 2^(B-1)-1, "
    "clipped to [-2^(B-1), 2^(B-1)-1], every synapse layer including the readout) and "
    "evaluates the bit-exact integer reference on the test split, from each recording's "
    "start, exactly as 'eevact evaluate --backend fixed' does. Writes OUT/report.json "
    "(every row: Top-1/3/5 at 0.3/0.6/1.0/1.5/2.0 s, final accuracy, weights clipped, "
    "relative weight error, warnings, SynOps), OUT/report.md (the same as a table), "
    "OUT/accuracy_vs_quantization.png and OUT/accuracy_over_time.png. Nothing is written "
    "before every row has been computed.")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report", help="accuracy-vs-quantization report (markdown + JSON + PNG)",
        description=DESCRIPTION)
    p.add_argument("model", metavar="MODEL", type=Path,
                   help="float checkpoint (model.pt written by 'eevact train'); an exported .h5 "
                        "is refused, it holds one quantization already")
    p.add_argument("--data", type=Path, required=True, metavar="DIR",
                   help="dataset root; its test split is evaluated (see --format)")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="output folder for report.json, report.md and the two PNG plots "
                        "(created; existing files of these names are replaced)")
    p.add_argument("--format", default="folder", metavar="F", help=FORMAT_HELP)
    p.add_argument("--weight-bits", default=DEFAULT_WEIGHT_BITS, metavar="B[,B...]",
                   help=f"comma-separated weight mantissa widths in bits, each "
                        f"{WEIGHT_BITS_RANGE[0]}..{WEIGHT_BITS_RANGE[1]} (default "
                        f"{DEFAULT_WEIGHT_BITS}; 8 is what export-lava writes by default)")
    p.add_argument("--percentiles", default=DEFAULT_PERCENTILES, metavar="P[,P...]",
                   help=f"comma-separated weight percentiles in (0, 100]: the P-th percentile "
                        f"|weight| of a layer maps to the largest mantissa, larger ones are "
                        f"clipped (default {DEFAULT_PERCENTILES}; 100 clips nothing)")
    p.add_argument("--readout", default="mean", metavar="{" + ",".join(READOUT_CHOICES) + "}",
                   help="mean: the running mean of the readout membrane (default); last: its "
                        "value at each step")
    p.add_argument("--batch-size", type=int, default=8, metavar="N",
                   help="recordings evaluated together (default 8); does not change any number")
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


def report(args: argparse.Namespace) -> int:
    from eevact.sim.report import OUTPUTS

    check_output_dir(args.out, "--out", files=OUTPUTS)
    if args.format not in FORMAT_CHOICES:
        raise InputError(f"unknown dataset format {args.format!r} "
                         f"(choose from {', '.join(FORMAT_CHOICES)})")
    if args.readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {args.readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be positive, got {args.batch_size}")
    bits = parse_weight_bits(args.weight_bits)
    percentiles = parse_percentiles(args.percentiles)
    from eevact.sim.report import REPORT_MD, run_report

    result = run_report(args.model, args.data, args.out, weight_bits=bits, percentiles=percentiles,
                        readout=args.readout, batch_size=args.batch_size, data_format=args.format)
    at = result["reference_time_s"]
    where = f"at {at:g} s" if at is not None else "at the end"
    cells = [f"{row['label']} {row['top1_at_reference']:.3f}" for row in result["rows"]]
    print(f"report: Top-1 {where}: {'; '.join(cells)} over {result['n_samples']} recordings "
          f"-> {args.out / REPORT_MD}")
    return 0
