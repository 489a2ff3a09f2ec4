"""``eevact import-netx`` and ``eevact export-netx``: lava-dl netx networks in and out."""
from __future__ import annotations

import argparse
import shlex
from datetime import datetime, timezone

DESCRIPTION = (
    "Read a lava-dl netx network (the HDF5 layout of lava.lib.dl.netx.hdf5.Network: an input "
    "layer, conv and dense layers of CUBA/LOIHI or SDNN sigma-delta neurons, synaptic delays, "
    "flatten) into "
    "eevact's integer network "
    "and write it as an export artifact, so that evaluate, simulate and verify run it. "
    "The integers are the ones netx gives Lava (bit-exact with netx on Lava's CPU simulator: "
    "tests/test_netx.py); an eevact decoder after the last layer counts its spikes as class "
    "scores. RF and other neurons, graded LIF spikes, recurrent and complex layers and "
    "the layer types netx does not implement are refused. See docs/netx.md.")


EXPORT_DESCRIPTION = (
    "Write the parts of an eevact artifact that lava-dl netx can express as netx networks "
    "(lava.lib.dl.netx.hdf5.Network reads them unchanged): every path from the input through "
    "conv/dense synapses into stock 24-bit LIF neurons, one file per stream of a two-stream "
    "network (OUT with the stream's name before the suffix), the whole chain for one stream of "
    "stock neurons. Lists what cannot go (the concatenation, adLIF, EGU/EGRU, the readout "
    "neuron) and what netx's semantics cost (biases at exponent 6, no initial membrane). "
    "See docs/netx.md.")


def register(subparsers) -> None:
    _register_export(subparsers)
    parser = subparsers.add_parser("import-netx", help="read a lava-dl netx network into an "
                                   "eevact artifact", description=DESCRIPTION)
    parser.add_argument("net", metavar="NET", help="netx network (.net / .h5)")
    parser.add_argument("--out", required=True, metavar="FILE", help="artifact to write (.h5)")
    parser.add_argument("--data", default=None, metavar="DIR",
                        help="an eevact dataset folder whose recordings the network reads: its "
                             "encoding (frame shape, bin time, max count) and class names go into "
                             "the artifact (needed by evaluate/simulate/verify on that data)")
    parser.add_argument("--max-count", type=int, default=None, metavar="K",
                        help="largest input count per step and pixel without --data (default 1: "
                             "binary spikes, netx's input_message_bits=0; K > 1 sends graded "
                             "messages; an SDNN input layer takes signed values in [-K, K], "
                             "default K = 2^23 - 1)")
    parser.add_argument("--dt-us", type=int, default=None, metavar="US",
                        help="bin time without --data (default: the file's simulation/Ts in ms, "
                             "else 1000)")
    parser.add_argument("--reset-interval", type=int, default=None, metavar="N",
                        help="netx's periodic reset, hdf5.Network(reset_interval=N): every netx "
                             "neuron layer's u and v are zeroed every N steps (one sample per N "
                             "steps, as lava-dl's tests feed them); the file holds no reset. "
                             "Default: none")
    parser.add_argument("--reset-offset", type=int, default=None, metavar="K",
                        help="with --reset-interval, hdf5.Network(reset_offset=K): the phase, "
                             "layer k reset at netx's offset K + k (default 0; lava-dl's "
                             "test_tinynet schedule is 0)")
    parser.add_argument("--num-layers", type=int, default=None, metavar="N",
                        help="hdf5.Network(num_layers=N): only the file's first N layers, the "
                             "input layer counted (default: all)")
    parser.add_argument("--skip-layers", type=int, default=None, metavar="K",
                        help="hdf5.Network(skip_layers=K): 1 leaves out the input layer of "
                             "neurons, so that the counts (spikes) go straight to the next "
                             "layer's synapse (default 0)")
    parser.add_argument("--spike-exp", type=int, default=None, metavar="E",
                        help="hdf5.Network(spike_exp=E): the fraction bits of an SDNN layer's "
                             "graded payload, 0..7 (default 6, netx's)")
    parser.add_argument("--reset-timing", choices=("lava", "loihi2"), default=None,
                        help="with --reset-interval, whose schedule netx's arguments give: lava "
                             "(default: Lava's CPU simulator, every N steps) or loihi2 (the chip: "
                             "every N + 1 steps, measured on lava-dl's chip traces, "
                             "docs/results/chip-traces)")
    parser.set_defaults(func=import_netx)


def _dataset_encoding(root):
    """``(Encoding, class names)`` of a dataset folder (its ``dataset.json``)."""
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import read_meta

    meta = read_meta(root)
    encoding = Encoding.from_dict(meta["encoding"])
    return encoding, [str(c) for c in meta["class_names"]]


def import_netx(args: argparse.Namespace) -> int:
    from eevact import __version__
    from eevact.deploy.artifact import write_artifact
    from eevact.deploy.netx_import import read_netx
    from eevact.errors import InputError
    from eevact.quantize.ir import Dense
    from eevact.paths import check_output_file
    from eevact.eventdata.formats import dataset_inputs

    check_output_file(args.out, "--out", inputs=[("NET", args.net), *dataset_inputs("--data", args.data)])
    if args.max_count is not None and args.max_count < 1:
        raise InputError(f"--max-count must be at least 1, got {args.max_count}")
    if args.dt_us is not None and args.dt_us < 1:
        raise InputError(f"--dt-us must be at least 1, got {args.dt_us}")
    if args.reset_interval is not None and args.reset_interval < 1:
        raise InputError(f"--reset-interval must be at least 1, got {args.reset_interval}")
    if args.reset_offset is not None and args.reset_interval is None:
        raise InputError("--reset-offset needs --reset-interval")
    if args.reset_timing is not None and args.reset_interval is None:
        raise InputError("--reset-timing needs --reset-interval")
    kwargs = {"max_count": args.max_count, "dt_us": args.dt_us}
    encoding = None
    if args.data is not None:
        if args.max_count is not None or args.dt_us is not None:
            raise InputError("--data sets the max count and the bin time: drop --max-count/--dt-us")
        encoding, names = _dataset_encoding(args.data)
        kwargs = {"max_count": encoding.max_count, "dt_us": encoding.bin_us,
                  "class_names": names, "encoding": encoding.to_dict()}
    net = read_netx(args.net, **kwargs, reset_interval=args.reset_interval,
                    reset_offset=args.reset_offset or 0, reset_timing=args.reset_timing or "lava",
                    num_layers=args.num_layers, skip_layers=args.skip_layers or 0,
                    **({} if args.spike_exp is None else {"spike_exp": args.spike_exp}))
    if encoding is not None and tuple(net.nodes[net.input_name].shape) != tuple(encoding.frame_shape):
        raise InputError(f"{args.net}: the input layer takes {tuple(net.nodes[net.input_name].shape)}, "
                         f"but {args.data} gives frames {tuple(encoding.frame_shape)}")
    argv = ["import-netx", str(args.net), "--out", str(args.out)]
    for flag, value in (("--data", args.data), ("--max-count", args.max_count),
                        ("--dt-us", args.dt_us), ("--reset-interval", args.reset_interval),
                        ("--reset-offset", args.reset_offset), ("--reset-timing", args.reset_timing),
                        ("--num-layers", args.num_layers), ("--skip-layers", args.skip_layers),
                        ("--spike-exp", args.spike_exp)):
        if value is not None:
            argv += [flag, str(value)]
    net.metadata["provenance"] = {
        "command": shlex.join(argv),
        "created_at": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "created_by": f"eevact {__version__} import-netx"}
    write_artifact(args.out, net, report=None)
    layers = net.metadata["netx"]["layers"]
    inp = net.nodes[net.input_name]
    values = (f"values in [{inp.min_count}, {inp.max_count}]" if int(inp.min_count) < 0
              else f"max count {inp.max_count}")
    kinds = sorted({type(net.nodes[n]).__name__ for n in layers})
    print(f"{len(layers)} netx neuron layers ({', '.join(layers)}: {', '.join(kinds)}) + decoder "
          f"({len(net.class_names)} outputs), input {tuple(inp.shape)} {values}, dt {net.dt_us} "
          f"us, {net.parameter_count():,} integer parameters"
          + (f", spike_exp {net.metadata['netx']['spike_exp']}"
             if "spike_exp" in net.metadata["netx"] else ""))
    reset = net.metadata["netx"].get("reset")
    if reset:
        print(f"periodic reset every {reset['period']} steps ({reset['timing']} timing of netx "
              f"reset_interval {reset['interval']}, reset_offset {reset['offset']}): " + ", ".join(
                  f"{n} after steps t mod {reset['period']} = {net.nodes[n].reset_offset}"
                  for n in layers))
    delayed = {n: node.max_delay() for n, node in net.nodes.items()
               if isinstance(node, Dense) and node.max_delay()}
    if delayed:
        clamped = net.metadata["netx"].get("clamped_delays", [])
        print("synaptic delays (netx's DelayDense): " + ", ".join(
            f"{n} up to {d} steps" for n, d in delayed.items())
              + (f"; clamped to 62 as netx does: {', '.join(clamped)}" if clamped else ""))
    print(f"wrote {args.out}")
    return 0


def _register_export(subparsers) -> None:
    parser = subparsers.add_parser("export-netx", help="write the netx-expressible parts of an "
                                   "artifact as lava-dl netx networks",
                                   description=EXPORT_DESCRIPTION)
    parser.add_argument("artifact", metavar="FILE", help="export artifact (.h5)")
    parser.add_argument("--out", required=True, metavar="OUT.net",
                        help="netx file to write; with several parts, one per part named "
                             "OUT.<part>.net")
    parser.add_argument("--as-artifact", default=None, metavar="FILE.h5",
                        help="also write the eevact artifact that computes what the netx files "
                             "compute (biases at exponent 6, no initial membrane): evaluate it "
                             "to measure what netx's semantics cost")
    parser.set_defaults(func=export_netx)


def part_path(out, name: str | None):
    """``OUT`` for the only part, else ``OUT`` with ``.<name>`` before its suffix."""
    from pathlib import Path

    out = Path(out)
    return out if name is None else out.with_name(f"{out.stem}.{name}{out.suffix or '.net'}")


def export_netx(args: argparse.Namespace) -> int:
    from eevact.deploy.artifact import read_artifact, write_artifact
    from eevact.deploy.graph import message_bits
    from eevact.deploy.netx_export import netx_parts, netx_reset, netx_semantics, write_netx
    from eevact.errors import InputError
    from eevact.paths import check_output_file

    net = read_artifact(args.artifact)
    parts, skipped = netx_parts(net)
    if not parts:
        raise InputError(f"{args.artifact}: no part is expressible in netx (" + "; ".join(
            f"{n}: {r}" for n, r in list(skipped.items())[:3]) + ")")
    paths = [part_path(args.out, p.name) for p in parts]
    for path in paths:
        check_output_file(path, "--out", inputs=[("ARTIFACT", args.artifact)])
    if args.as_artifact:
        check_output_file(args.as_artifact, "--as-artifact",
                          inputs=[("ARTIFACT", args.artifact), *(("--out", p) for p in paths)])
    netx_net, costs = netx_semantics(net, parts)
    inp = net.nodes[net.input_name]
    bits = 0 if int(inp.max_count) <= 1 else message_bits(inp.max_count)
    for part, path in zip(parts, paths):
        write_netx(netx_net, part, path)
        reset = netx_reset(netx_net, part)
        extra = "" if reset is None else f", reset_interval={reset[0]}, reset_offset={reset[1]}"
        print(f"wrote {path}: {len(part.neurons)} neuron layers ({', '.join(part.neurons)}); "
              f"load with netx.hdf5.Network({str(path)!r}, input_message_bits={bits}{extra})")
    for cost in costs:
        changes = ([f"bias changed by up to {cost.bias_error} state units per step"]
                   if cost.bias_error else []) + \
                  (["initial membrane (start-up cancellation) dropped"] if cost.v_init_dropped else []) \
                  + cost.notes
        if changes:
            print(f"netx semantics: {cost.node}: {'; '.join(changes)}")
    for name, reason in skipped.items():
        print(f"not exported: {name}: {reason}")
    if args.as_artifact:
        netx_net.metadata = dict(netx_net.metadata, netx_semantics={
            "source": str(args.artifact), "parts": [p.nodes for p in parts]})
        write_artifact(args.as_artifact, netx_net, report=None)
        print(f"wrote {args.as_artifact} (the network as the netx files compute it)")
    return 0
