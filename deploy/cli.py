"""``export-lava`` (also ``eevact export-lava``): quantize ``model.pt`` and write the artifact."""
from __future__ import annotations

import argparse
import json
import shlex
from datetime import datetime, timezone

from eevact.width_flags import WIDTH_FLAGS

DESCRIPTION = ("Quantize a trained float model (model.pt) to Loihi 2 style integers and write "
               "the HDF5 export artifact that the Lava graph builder and the integer reference "
               "read (format: docs/artifact-format.md).")


def _add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("model", metavar="MODEL", help="trained checkpoint (model.pt)")
    parser.add_argument("--out", required=True, metavar="FILE", help="artifact to write (.h5)")
    parser.add_argument("--early-threshold", type=float, default=None, metavar="X",
                        help="early-recognition trigger level on the readout membrane, in float "
                             "membrane units (default: off, the largest representable level)")
    parser.add_argument("--mean-threshold", type=float, default=None, metavar="Y",
                        help="trigger level on the running mean of the readout membrane, in float "
                             "membrane units (default: off)")
    add_width_arguments(parser, from_checkpoint=True)
    parser.add_argument("--report-json", default=None, metavar="PATH",
                        help="also write the per-layer quantization report as JSON")
    parser.set_defaults(func=export_lava)


def add_width_arguments(parser: argparse.ArgumentParser, from_checkpoint: bool = False) -> None:
    """The integer widths (``eevact.quantize.widths``) as flags, each ``None`` when not given,
    described by :data:`eevact.width_flags.WIDTH_FLAGS`, and ``--layer-bits``.
    ``from_checkpoint``: a fine-tuned model's own widths are the defaults."""
    own = (" (default: a fine-tuned model's own widths, else %s)" if from_checkpoint
           else " (default %s)")
    for w in WIDTH_FLAGS:
        parser.add_argument(w.flag, type=int if w.bounds else float, default=None,
                            metavar=w.metavar, dest=w.field,
                            help=w.what + (f", {w.span}" if w.bounds else "") + own % w.loihi2)
    parser.add_argument("--layer-bits", default=None, metavar="LAYER=B[,...]",
                        help="weight mantissa widths of single layers, overriding --weight-bits "
                             "for them, e.g. 'fusion=4,readout=6' (layers: common, ventral.0, ..., "
                             "dorsal.0, ..., fusion, readout)")


def widths_from_args(args: argparse.Namespace, base=None):
    """The :class:`~eevact.quantize.widths.Widths` the flags ask for: each flag given replaces
    that field of ``base`` (default: Loihi 2's widths); ``--layer-bits`` replaces all of
    ``base``'s per-layer widths."""
    from eevact.quantize.widths import Widths, parse_layer_bits

    fields = (base or Widths()).to_dict()
    for w in WIDTH_FLAGS:
        if getattr(args, w.field) is not None:
            fields[w.field] = getattr(args, w.field)
    if args.layer_bits is not None:
        fields["layer_weight_bits"] = parse_layer_bits(args.layer_bits, "--layer-bits")
    return Widths.of(**fields)


def register(subparsers) -> None:
    parser = subparsers.add_parser("export-lava", help="quantize model.pt and write the Lava export artifact",
                                   description=DESCRIPTION)
    _add_arguments(parser)


def build_export_parser(prog: str = "export-lava") -> argparse.ArgumentParser:
    """The parser of the stand-alone ``export-lava`` console script (``func`` set)."""
    parser = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    _add_arguments(parser)
    return parser


def _command(args: argparse.Namespace) -> str:
    argv = ["export-lava", str(args.model), "--out", str(args.out)]
    for flag, value in (("--early-threshold", args.early_threshold),
                        ("--mean-threshold", args.mean_threshold), ("--report-json", args.report_json)):
        if value is not None:
            argv += [flag, str(value)]
    flags = [(w.flag, w.field) for w in WIDTH_FLAGS]
    flags.insert(4, ("--layer-bits", "layer_bits"))  # the order provenance has always had
    for flag, key in flags:
        if getattr(args, key) is not None:
            argv += [flag, str(getattr(args, key))]
    return shlex.join(argv)


def summary(net, report, out) -> str:
    """A few lines: nodes, integer parameters, saturations and warnings, output path."""
    import numpy as np

    from eevact.quantize.ir import parameter_fields
    from eevact.quantize.widths import Widths

    def count(role):
        return sum(int(np.size(getattr(n, k))) for n in net.nodes.values()
                   for k, m in parameter_fields(n).items() if m["role"] == role)

    weights, biases = count("weight"), count("bias")
    lines = [f"{len(net.nodes)} nodes, {len(net.edges)} edges, {weights:,} integer weights, "
             f"{biases:,} biases, {len(net.class_names)} classes, dt {net.dt_us} us",
             f"weights clipped: {report.weights_clipped}, biases saturated: {report.biases_saturated}"
             + ("" if report.widths == Widths() else f"; {report.widths.label()}")]
    lines += [f"warning: {w}" for w in report.warnings]
    lines.append(f"wrote {out}")
    return "\n".join(lines)


def export_lava(args: argparse.Namespace) -> int:
    from eevact import __version__
    from eevact.atomic import write_text
    from eevact.deploy.artifact import write_artifact
    from eevact.paths import check_output_file
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.quantize.widths import checkpoint_widths
    from eevact.train.network import load_checkpoint

    for flag, target in (("--out", args.out), ("--report-json", args.report_json)):
        if target is not None:
            check_output_file(target, flag, inputs=[("MODEL", args.model)])
    if args.report_json is not None:
        check_output_file(args.report_json, "--report-json", inputs=[("--out", args.out)])
    provenance = {"command": _command(args),
                  "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
                  "created_by": f"eevact {__version__} export-lava"}
    widths = widths_from_args(args, checkpoint_widths(load_checkpoint(args.model)[1]))
    net, report = quantize_checkpoint(args.model, early_threshold=args.early_threshold,
                                      mean_threshold=args.mean_threshold, widths=widths,
                                      provenance=provenance)
    report_dict = report.to_dict()
    write_artifact(args.out, net, report=report_dict)
    if args.report_json:
        write_text(args.report_json, json.dumps(report_dict, indent=2) + "\n")
    print(summary(net, report, args.out))
    return 0
