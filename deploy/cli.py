"""``export-lava`` (also ``eevact export-lava``): quantize ``model.pt`` and write the artifact."""
from __future__ import annotations

import argparse
import json
import shlex
from datetime import datetime, timezone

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


WIDTH_FLAGS = (("--weight-bits", "weight_bits"), ("--weight-percentile", "weight_percentile"),
               ("--decay-bits", "decay_bits"), ("--threshold-bits", "threshold_bits"),
               ("--layer-bits", "layer_bits"), ("--state-bits", "state_bits"))


def add_width_arguments(parser: argparse.ArgumentParser, from_checkpoint: bool = False) -> None:
    """The integer widths (``eevact.quantize.widths``) as flags, each ``None`` when not given.
    ``from_checkpoint``: a fine-tuned model's own widths are the defaults."""
    own = (" (default: a fine-tuned model's own widths, else %s)" if from_checkpoint
           else " (default %s)")
    parser.add_argument("--weight-bits", type=int, default=None, metavar="B",
                        help="signed weight mantissa width of every synapse layer, readout "
                             "included, 2..8; B maps the P-th percentile |weight| of a layer to "
                             "2^(B-1)-1 and clips to [-2^(B-1), 2^(B-1)-1]"
                             + own % "8: Loihi 2's full mantissa")
    parser.add_argument("--weight-percentile", type=float, default=None, metavar="P",
                        help="the |weight| percentile mapped to the largest mantissa, in (0, 100]"
                             + own % "100: no weight clips")
    parser.add_argument("--decay-bits", type=int, default=None, metavar="D",
                        help="leading bits kept of every 12-bit decay (LIF/adLIF dv, adLIF dw, "
                             "readout dv), 2..12" + own % "12: all of them")
    parser.add_argument("--threshold-bits", type=int, default=None, metavar="T",
                        help="unsigned threshold mantissa width, 2..17: LIF/adLIF vth fits T bits "
                             "(the layer's scale is capped so it does), EGU/EGRU thresholds become "
                             "a T-bit mantissa times a power of two"
                             + own % "each unit's own width, 17 bits for vth")
    parser.add_argument("--state-bits", type=int, default=None, metavar="W",
                        help="state width, 12..24: every neuron's states saturate at "
                             "±(2^(W-1)-1), the LIF current wraps at 2^(W-1); below 24 no Loihi 2 "
                             "setting, a what-if that the reference and Lava (a narrowed stock "
                             "LIF model) run alike" + own % "24")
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
    for flag, key in WIDTH_FLAGS:
        value = getattr(args, key)
        if value is None:
            continue
        fields["layer_weight_bits" if key == "layer_bits" else key] = (
            parse_layer_bits(value, flag) if key == "layer_bits" else value)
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
    for flag, key in WIDTH_FLAGS:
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
