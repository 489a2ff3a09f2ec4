"""``eevact export-nir``: write the float network as a NIR graph (:mod:`eevact.deploy.nir_export`)."""
from __future__ import annotations

import argparse

DESCRIPTION = (
    "Write a trained float model (model.pt) as a NIR graph (the Neuromorphic Intermediate "
    "Representation, HDF5, read with nir.read): Conv2d with batch norm folded in, PLIF "
    "neurons as LIF (tau = dt/(1 - alpha), r = 1, v_leak = 0, v_threshold = theta; they spike"
    " at v >= theta and reset to 0), Flatten, the fusion layer as one Affine per stream "
    "feeding the fusion LIF (NIR sums a node's inputs), the readout as Affine + LI. dt, the "
    "bin time of the input encoding in seconds, and the encoding are in the graph's metadata:"
    " a simulator that integrates with forward Euler at that dt reproduces the model "
    "(docs/nir.md). adLIF neurons and EGU/EGRU fusion units have no NIR primitive and are "
    "refused, naming the layers. Only the float network is written: the integer one's shifts,"
    " saturation and per-synapse delays have no NIR primitive.")


def register(subparsers) -> None:
    parser = subparsers.add_parser("export-nir", help="write the float model.pt as a NIR graph (.nir)",
                                   description=DESCRIPTION)
    parser.add_argument("model", metavar="MODEL", help="trained checkpoint (model.pt) of a PLIF "
                                                       "network with a dense fusion layer")
    parser.add_argument("--out", required=True, metavar="FILE",
                        help="NIR file to write (HDF5, conventionally .nir); replaced if it exists")
    parser.set_defaults(func=export_nir)


def export_nir(args: argparse.Namespace) -> int:
    from eevact.deploy.nir_export import export_graph, notes, write_graph
    from eevact.paths import check_output_file
    from eevact.train.network import load_checkpoint

    check_output_file(args.out, "--out", inputs=[("MODEL", args.model)])
    model, checkpoint = load_checkpoint(args.model)
    graph = export_graph(model, checkpoint, source=args.model)
    write_graph(graph, args.out)
    kinds: dict[str, int] = {}
    for node in graph.nodes.values():
        kinds[type(node).__name__] = kinds.get(type(node).__name__, 0) + 1
    print(f"{len(graph.nodes)} nodes ({', '.join(f'{n} {k}' for k, n in kinds.items())}), "
          f"{len(graph.edges)} edges, {model.config.variant}, dt {graph.metadata['dt']:g} s")
    for line in notes(model, graph):
        print(f"note: {line}")
    print(f"wrote {args.out}")
    return 0
