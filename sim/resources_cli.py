"""``eevact resources``: the Loihi 2 resources of an exported integer network.

The parser only (no numpy or torch at import, so that ``eevact --help`` stays fast); the
counting and the allocation are :func:`eevact.deploy.resources.estimate`, the measured
SynOps :func:`eevact.sim.evaluate_cli.measured_synops` (a run of the reference: the command
lives in ``sim/`` because of it, the estimate itself in ``deploy/``).
"""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from eevact.eventdata.cli import add_format_argument
from eevact.sim.evaluate_cli import add_device_argument

DESCRIPTION = (
    "Loihi 2 resources of an exported integer network (FILE.h5, written by export-lava): per "
    "layer (a neuron node with the synapses that drive it) and in total, the neurons and their "
    "24-bit state words, the synapses as stored (a Dense out x in, a Conv its kernel) beside "
    "the expanded conv connections, the synaptic memory at the exported weight width, the "
    "fan-in and output axons and the fan-out per neuron, and the neuro-cores and chips the "
    "layers need under per-core limits taken from public Loihi 2 and Lava sources "
    "(docs/resources.md cites each). With --data, also the SynOps per step of the integer "
    "reference on the test split (the first --samples recordings). An estimate: the Loihi 2 "
    "compiler is not public.")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "resources", help="Loihi 2 resources of an exported network: neurons, synapses, memory, "
                          "axons, neuro-cores, chips, measured SynOps per step",
        description=DESCRIPTION)
    p.add_argument("artifact", metavar="FILE.h5", type=Path, help="exported integer network")
    p.add_argument("--json", type=Path, default=None, metavar="OUT",
                   help="also write the report as JSON (limits with their sources, every layer, "
                        "totals, SynOps)")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="dataset root: measure SynOps per step on its test split (see --format)")
    p.add_argument("--samples", type=int, default=None, metavar="N",
                   help="with --data: only the first N recordings of the test split (default all)")
    p.add_argument("--batch-size", type=int, default=8, help="with --data: recordings run "
                                                              "together (default 8)")
    add_format_argument(p)
    add_device_argument(p)
    p.set_defaults(func=resources)


def resources(args: argparse.Namespace) -> int:
    from eevact.errors import InputError
    from eevact.paths import check_output_file
    from eevact.eventdata.formats import dataset_inputs

    if args.json is not None:
        check_output_file(args.json, "--json",
                          inputs=[("ARTIFACT", args.artifact), *dataset_inputs("--data", args.data)])
    if args.data is None and args.samples is not None:
        raise InputError("--samples needs --data")
    if args.samples is not None and args.samples < 1:
        raise InputError(f"--samples must be at least 1, got {args.samples}")
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be positive, got {args.batch_size}")
    if args.data is not None and not args.data.is_dir():
        raise InputError(f"--data {args.data} is not a directory")

    from eevact.atomic import write_text
    from eevact.deploy.artifact import read_artifact
    from eevact.deploy.resources import estimate, format_table
    from eevact.sim.evaluate_cli import measured_synops

    net = read_artifact(args.artifact)
    synops = None
    if args.data is not None:
        synops = measured_synops(net, args.data, samples=args.samples, data_format=args.format,
                                 batch_size=args.batch_size, device=args.device, progress=True)
    report = estimate(net, synops=synops)
    print(format_table(report))
    if args.json is not None:
        write_text(args.json, json.dumps({"artifact": str(args.artifact), **report.to_dict()},
                                         indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0
