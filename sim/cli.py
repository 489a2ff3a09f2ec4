"""Commands of the ``sim`` stage: ``eevact verify`` and ``eevact simulate``.

Each command is one ``_register_*`` block adding a subparser whose ``func(args) -> int``
is the exit code (``eevact/cli.py``); torch, Lava and the dataset code are imported inside
the command functions so that ``eevact --help`` stays fast. Shared steps (loading the
artifact and the dataset, checking counts) are the ``_load_*`` / ``_positive`` helpers.
"""
from __future__ import annotations

import json

from eevact.errors import InputError
from eevact.paths import check_output_file
from eevact.eventdata.cli import add_format_argument

SPLITS = ("test", "train", "all")
#: ``--input-bias``'s help, shared by verify, simulate and evaluate.
INPUT_BIAS_HELP = ("feed each recording as lava-dl's netx tests feed a sample: its first frame "
                   "becomes the bias_mant of the network's input layer of neurons (integers, "
                   "13-bit; the input layer's (C, H, W)), and the network runs on zero counts "
                   "for the recording's steps; needs an input layer of neurons (an import-netx "
                   "of a file whose input layer has a neuron)")


def register(subparsers) -> None:
    """Adds the ``verify`` and ``simulate`` commands."""
    _register_verify(subparsers)
    _register_simulate(subparsers)


# --- shared helpers ------------------------------------------------------------------------

def _positive(value, flag: str) -> int:
    if value is None or int(value) < 1:
        raise InputError(f"{flag} must be a positive integer, got {value}")
    return int(value)


def _load_network(path):
    from eevact.deploy.artifact import read_artifact
    return read_artifact(path)


def _load_dataset(net, root, split: str, data_format: str = "folder"):
    """The ``split`` of the dataset at ``root`` (read as ``data_format``), encoded as the
    network expects."""
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding

    if not net.encoding:
        raise InputError("the artifact has no input encoding; cannot read a dataset for it")
    encoding = Encoding.from_dict(net.encoding)
    expected = tuple(net.nodes[net.input_name].shape)
    if tuple(encoding.frame_shape) != expected:
        raise InputError(f"the artifact's encoding gives frames {tuple(encoding.frame_shape)}, "
                         f"but its input layer takes {expected}")
    dataset = EventDataset(root, split, encoding, format=data_format)
    if len(dataset) == 0:
        raise InputError(f"split {split!r} of {root} has no recordings")
    return dataset


def _write_json(path, payload: dict) -> None:
    from eevact.atomic import write_text
    write_text(path, json.dumps(payload, indent=2) + "\n")


# --- verify ----------------------------------------------------------------------------------

def _add_input_arguments(p) -> None:
    """What verify and simulate both read: an artifact and recordings of a dataset split."""
    p.add_argument("file", metavar="FILE", help="export artifact (.h5) written by export-lava")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset root (see --format)")
    add_format_argument(p)
    p.add_argument("--split", default="test", choices=SPLITS, help="dataset split (default test)")
    p.add_argument("--input-bias", action="store_true", help=INPUT_BIAS_HELP)


def _register_verify(subparsers) -> None:
    p = subparsers.add_parser(
        "verify", help="run Lava and the integer reference on the same recordings and compare "
                       "every value",
        description="Runs the exported network on Lava's CPU simulator (fixed_pt) and on the "
                    "batched integer reference, on the first N recordings of a split, and "
                    "compares every state of every node at every step, and reports what every "
                    "node emitted. Exit code 0 when bit-exact and every spiking node fired, 1 "
                    "on any mismatch or a silent spiking node (see --allow-silent), 2 on bad "
                    "input.")
    _add_input_arguments(p)
    p.add_argument("--samples", required=True, type=int, metavar="N",
                   help="number of recordings to run (the first N of the split)")
    p.add_argument("--steps", required=True, type=int, metavar="T",
                   help="time steps per recording (truncated or zero-padded)")
    p.add_argument("--json", required=True, metavar="OUT", help="where to write the report")
    p.add_argument("--allow-silent", action="store_true",
                   help="do not fail when a spiking node (one with spikes s or events e) never "
                        "fires in the compared run (it is still listed in silent_nodes)")
    p.add_argument("--fast", action="store_true",
                   help="also run the reference without recording (the path evaluate and "
                        "report use) and compare its readout (v, S, early, mean) with Lava's")
    p.set_defaults(func=_verify)


def _verdict(report: dict) -> str:
    where = f"{report['samples']} recording(s) × {report['steps']} steps"
    speed = (f"Lava {report['lava_steps_per_s']:.1f} steps/s, "
             f"reference {report['reference_steps_per_s']:.0f} steps/s")
    lines = []
    if report["bit_exact"]:
        lines.append(f"bit-exact: {report['values_compared']} values equal over {where} ({speed})")
    else:
        lines.append(_mismatch_line(report, where))
    fast = report.get("fast")
    if fast is not None:
        if fast["bit_exact"]:
            lines.append(f"fast path: {fast['values_compared']} readout values equal")
        else:
            d = fast["first_divergence"] or {}
            lines.append(f"fast path MISMATCH: {fast['mismatches']} of {fast['values_compared']} "
                         f"readout values differ; first at sample {d.get('sample')}, var "
                         f"{d.get('var')!r} step {d.get('step')}")
    activity = report.get("activity") or {}
    spiking = [n for n, a in activity.items() if a["spiking"]]
    if activity:
        triggers = {k: sum(a.get("triggers", {}).get(k, 0) for a in activity.values())
                    for k in ("early", "mean")}
        lines.append(f"activity: {len(spiking) - len(report.get('silent_nodes') or [])} of "
                     f"{len(spiking)} spiking node(s) fired; readout triggers: early "
                     f"{triggers['early']}, mean {triggers['mean']}")
    silent = report.get("silent_nodes")
    if silent:
        verdict = "allowed (--allow-silent)" if not report.get("silent_failed") else "FAILED"
        lines.append(f"SILENT: {len(silent)} spiking node(s) never fired: "
                     f"{', '.join(silent)} -> {verdict}")
    return "\n".join(lines)


def _mismatch_line(report: dict, where: str) -> str:
    d = report["first_divergence"]
    first = f"first at sample {d['sample']}, node {d['node']!r} var {d['var']!r}"
    if d.get("reason"):
        first += f": {d['reason']}"
    else:
        first += (f" step {d['step']} index {d['index']}: reference {d['reference']}, "
                  f"Lava {d['lava']}")
    return (f"MISMATCH: {report['mismatches']} of {report['values_compared']} values differ "
            f"over {where}; {first}")


def _verify(args) -> int:
    from eevact.eventdata.formats import dataset_inputs
    check_output_file(args.json, "--json", inputs=[("FILE", args.file), *dataset_inputs("--data", args.data)])
    samples = _positive(args.samples, "--samples")
    steps = _positive(args.steps, "--steps")
    net = _load_network(args.file)
    dataset = _load_dataset(net, args.data, args.split, args.format)
    from eevact.sim.verify import verify_artifact

    report = verify_artifact(net, dataset, samples, steps, progress=True, fast=args.fast,
                             allow_silent=args.allow_silent, input_bias=args.input_bias)
    report = {"artifact": str(args.file), "data": str(args.data), "format": args.format,
              "split": args.split, "input_bias": args.input_bias, **report}
    _write_json(args.json, report)
    print(_verdict(report))
    return 0 if report["passed"] else 1


# --- simulate --------------------------------------------------------------------------------

def _register_simulate(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="fixed-point simulation: predictions and readout trigger events",
        description="Runs the exported network on recordings with the integer reference or "
                    "Lava and writes, per recording, the predicted class at every step "
                    "(argmax of the readout's running sum S), the final prediction and the "
                    "early and mean trigger events.")
    _add_input_arguments(p)
    p.add_argument("--backend", required=True, choices=("reference", "lava"),
                   help="integer reference (batched torch) or Lava's CPU simulator")
    p.add_argument("--samples", type=int, metavar="N", help="only the first N recordings")
    p.add_argument("--steps", type=int, metavar="T",
                   help="time steps per recording (default: each recording's length)")
    p.add_argument("--out", required=True, metavar="OUT.json", help="where to write the results")
    p.set_defaults(func=_simulate)


def trigger_events(fired, dt_us: int) -> list[dict]:
    """Onsets of a trigger output: ``fired`` int ``(T, n)`` (1 where the class's event is
    sent that step) -> ``[{"class", "step", "time_s"}]`` for each step at which a class's
    event switches on, sorted by step then class. ``time_s`` is the end of that step,
    ``(step + 1) · dt_us`` µs after the recording's start."""
    import numpy as np

    fired = np.asarray(fired) != 0
    onset = fired & ~np.vstack([np.zeros((1, fired.shape[1]), dtype=bool), fired[:-1]])
    steps, classes = np.nonzero(onset)
    return [{"class": int(c), "step": int(t), "time_s": (int(t) + 1) * dt_us / 1e6}
            for t, c in zip(steps, classes)]


def summarize_readout(readout: dict, length: int, label: int, net) -> dict:
    """One recording's results from its readout ``{"S", "early", "mean": (T, n)}``, using
    its first ``length`` steps."""
    S = readout["S"][:length]
    predicted = S.argmax(dim=1).tolist()
    return {"label": int(label), "class_name": net.class_names[int(label)], "steps": length,
            "predicted": predicted, "final": predicted[-1],
            "correct": predicted[-1] == int(label),
            "early_events": trigger_events(readout["early"][:length], net.dt_us),
            "mean_events": trigger_events(readout["mean"][:length], net.dt_us)}


def _simulate(args) -> int:
    from eevact.eventdata.formats import dataset_inputs
    check_output_file(args.out, "--out", inputs=[("FILE", args.file), *dataset_inputs("--data", args.data)])
    count = None if args.samples is None else _positive(args.samples, "--samples")
    steps = None if args.steps is None else _positive(args.steps, "--steps")
    net = _load_network(args.file)
    dataset = _load_dataset(net, args.data, args.split, args.format)
    import numpy as np
    import torch
    from tqdm import tqdm

    from eevact.deploy.netx_import import input_neurons, recordings_as_input_bias, with_input_bias
    from eevact.sim.lava_runner import fit_steps

    if args.input_bias:
        input_neurons(net)  # the network has an input layer to drive, before any run

    n = len(dataset) if count is None else min(count, len(dataset))
    items = [dataset[i] for i in range(n)]
    frames = [np.asarray(f) if steps is None else fit_steps(np.asarray(f), steps)
              for f, _ in items]
    lengths = [f.shape[0] for f in frames]
    recordings = []
    if args.backend == "reference":
        from eevact.sim.reference import run_reference

        batch = np.zeros((max(lengths), n) + frames[0].shape[1:], dtype=np.int64)
        for b, f in enumerate(frames):
            batch[:f.shape[0], b] = f  # zero frames after the end: later steps are dropped
        bias = None
        if args.input_bias:
            batch, bias = recordings_as_input_bias(batch)
        result = run_reference(net, torch.from_numpy(batch), record=False, progress=True,
                               input_bias=bias)
        for b, (_, label) in enumerate(items):
            readout = {k: v[:, b] for k, v in result.readout.items()}
            recordings.append(summarize_readout(readout, lengths[b], label, net))
    else:
        from eevact.sim.lava_runner import run_lava

        for b in tqdm(range(n), desc="lava", unit="recording"):
            one = net
            if args.input_bias:
                zeros, bias = recordings_as_input_bias(frames[b][:, None])
                one, frames[b] = with_input_bias(net, bias[0]), zeros[:, 0]
            run = run_lava(one, frames[b], record=False)
            readout = {k: v[:, 0] for k, v in run.readout.items()}
            recordings.append(summarize_readout(readout, lengths[b], items[b][1], net))
    accuracy = sum(r["correct"] for r in recordings) / len(recordings)
    _write_json(args.out, {"artifact": str(args.file), "data": str(args.data),
                           "format": args.format, "split": args.split, "backend": args.backend,
                           "input_bias": args.input_bias,
                           "dt_us": net.dt_us, "class_names": list(net.class_names), "final_accuracy": accuracy,
                           "recordings": recordings})
    print(f"simulate: {n} recording(s) on {args.backend}, final accuracy {accuracy:.3f} "
          f"-> {args.out}")
    return 0
