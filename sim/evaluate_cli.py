"""``eevact evaluate``: early-recognition evaluation of the float model or its integer twin.

The metrics live in :mod:`eevact.early.evaluate` and take plain score tensors; this command
only chooses the scorer. ``--backend float`` runs the PyTorch model; ``--backend fixed``
runs the batched integer reference (:mod:`eevact.sim.reference`) on the quantized network,
quantizing ``model.pt`` in memory exactly as ``export-lava`` does, or reading an exported
``.h5`` artifact directly. The fixed backend's mean-membrane scores are the readout's
running sums ``S`` (same argmax as the mean membrane), its last-membrane scores the readout
membrane ``v``; both lag the float model by the pipeline's
latency (one step per synapse layer), as they would on the chip. :func:`score_network` is
the one loop that scores an integer network on a dataset; ``eevact report``
(:mod:`eevact.analysis.report`) calls it for every point of its quantization grid.
"""
from __future__ import annotations

import argparse
from pathlib import Path

from eevact.errors import InputError
from eevact.paths import check_output_dir
from eevact.eventdata.cli import add_format_argument
from eevact.sim.cli import INPUT_BIAS_HELP

#: eevact.early.evaluate.READOUTS, spelled out so that ``--help`` does not import torch
#: (tests/test_evaluate_cli.py checks that the two agree).
READOUT_CHOICES = ("mean", "last")

ARTIFACT_SUFFIXES = (".h5", ".hdf5")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "evaluate", help="early-recognition evaluation (Top-K over observation time, SynOps)",
        description="Evaluates a model on the test split from each recording's start: Top-1/3/5 "
                    "at every output update (mean- or last-membrane readout), a table at 0.3/0.6/1.0/1.5/2.0 s, an accuracy-over-"
                    "observation-time plot, parameters and effective SynOps. Writes OUT/eval.json "
                    "and OUT/accuracy_over_time.png.")
    p.add_argument("model", type=Path, help="model.pt (float checkpoint) or, for --backend fixed, "
                                            "also an exported .h5 artifact")
    p.add_argument("--data", type=Path, required=True,
                   help="dataset root (folder format: index.csv + dataset.json; see --format)")
    p.add_argument("--out", type=Path, required=True, help="output folder for eval.json and the plot")
    p.add_argument("--backend", choices=("float", "fixed"), default="float",
                   help="float: the PyTorch model; fixed: the bit-exact integer reference")
    p.add_argument("--batch-size", type=int, default=8, help="recordings evaluated together (default 8)")
    p.add_argument("--float-model", type=Path, metavar="MODEL_PT",
                   help="--backend fixed with an .h5: the float model.pt it came from, to report "
                        "the agreement of their predictions (with a model.pt it is that model)")
    p.add_argument("--readout", choices=READOUT_CHOICES, default="mean", help=READOUT_HELP)
    p.add_argument("--input-bias", action="store_true",
                   help="--backend fixed: " + INPUT_BIAS_HELP)
    add_device_argument(p)
    add_format_argument(p)
    p.set_defaults(func=evaluate)


#: ``--readout`` as every command that scores a network says it.
READOUT_HELP = ("mean: the running mean of the readout membrane (the paper's Avg. Mem., "
                "default); last: its value at each step (Last Mem.)")


def add_device_argument(p) -> None:
    """``--device`` as every command that runs the integer reference takes it."""
    p.add_argument("--device", default="cpu",
                   help="where the integer reference computes: cpu (default: its compiled "
                        "kernels) or cuda[:N] (every rule's torch step function, dense synapses "
                        "in float64: the same integers, tests/test_engines.py)")


def evaluate(args: argparse.Namespace) -> int:
    from eevact.early.evaluate import EVAL_JSON, EVAL_PNG
    from eevact.eventdata.formats import dataset_inputs

    check_output_dir(args.out, "--out", files=(EVAL_JSON, EVAL_PNG),
                     inputs=[("MODEL", args.model), *dataset_inputs("--data", args.data)])
    if args.batch_size < 1:
        raise InputError(f"--batch-size must be positive, got {args.batch_size}")
    if not args.model.is_file():
        raise InputError(f"model file not found: {args.model}")
    if args.backend == "float":
        if args.input_bias:
            raise InputError("--input-bias drives an integer network's input neurons: use it "
                             "with --backend fixed")
        if args.model.suffix in ARTIFACT_SUFFIXES:
            raise InputError(f"{args.model} is an exported integer network: evaluate it with "
                             "--backend fixed (--backend float needs the model.pt)")
        from eevact.train.float_eval import run_float_evaluation
        report = run_float_evaluation(args.model, args.data, args.out, args.batch_size,
                                      readout=args.readout, data_format=args.format)
    else:
        if args.float_model is not None and not args.float_model.is_file():
            raise InputError(f"--float-model {args.float_model} does not exist")
        report = run_fixed_evaluation(args.model, args.data, args.out, args.batch_size,
                                      data_format=args.format, readout=args.readout,
                                      float_model=args.float_model, device=args.device,
                                      input_bias=args.input_bias)
    row = report["table"]
    table = ", ".join(f"{t}s {v['1']:.3f}" for t, v in row.items())
    agreement = report.get("agreement")
    agree = ("" if not agreement else
             f"; agreement with float {agreement['agreement']:.4f} over {agreement['pairs']} steps")
    print(f"{args.backend}: Top-1 {table}; final {report['final']['1']:.3f} "
          f"over {report['n_samples']} recordings{agree} -> {args.out / 'eval.json'}")
    return 0


def load_network(model: Path):
    """An IntNetwork from an exported artifact (``.h5``) or by quantizing a ``model.pt``."""
    if model.suffix in ARTIFACT_SUFFIXES:
        from eevact.deploy.artifact import read_artifact
        return read_artifact(model)
    from eevact.quantize.convert import quantize_checkpoint
    net, _ = quantize_checkpoint(model)
    return net


def network_parameters(net) -> int:
    """Integer parameters of a network: weights, biases and decays (what the chip stores;
    :meth:`eevact.quantize.ir.IntNetwork.parameter_count`)."""
    return int(net.parameter_count())


def open_test_split(net, data_dir: Path, data_format: str = "folder", source: str | Path | None = None,
                    split: str = "test"):
    """The test split (or ``split``) of the dataset at ``data_dir``, encoded as ``net`` expects.

    InputError when its classes are not the network's (``source`` names the network in the
    message) or when the split is empty.
    """
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import open_dataset

    data = open_dataset(data_dir, data_format)
    if list(data.class_names) != list(net.class_names):
        raise InputError(f"dataset {data_dir} has classes {data.class_names}, but "
                         f"{source if source is not None else 'the network'} "
                         f"was built for {net.class_names}")
    dataset = EventDataset(data, split, Encoding.from_dict(net.encoding))
    if len(dataset) == 0:
        raise InputError(f"the {split} split of {data_dir} holds no recordings")
    return dataset


def score_network(net, dataset, batch_size: int = 8, *, readout: str = "mean", progress: bool = True,
                  info: dict | None = None, float_scores=None, observe: bool = False,
                  device: str = "cpu", scores_out: dict | None = None,
                  input_bias: bool = False) -> dict:
    """Early-recognition report of an :class:`~eevact.quantize.ir.IntNetwork` on ``dataset``.

    Runs the batched integer reference (:func:`eevact.sim.reference.run_reference`) over
    whole recordings from their start, ``batch_size`` at a time, and scores it with
    :func:`eevact.early.evaluate.early_recognition_report` (``backend = "fixed"``):
    ``readout = "mean"`` scores the readout's running sums ``S`` (the mean membrane times
    ``t``, same argmax), ``"last"`` its membrane ``v`` (state units, ``v_int ≈ s·v_float``).
    ``params``: the network's integer parameters (:func:`network_parameters`); ``synops``:
    per-sample mean MACs and ACs counted by the reference over each batch's padded length.
    ``info`` is added to the report's provenance. ``float_scores``: the float model's
    scores ``(T, N, n)`` on the same recordings (same readout); with them the report gets
    ``agreement`` (:func:`eevact.early.evaluate.prediction_agreement`, aligned by the
    pipeline latency), else ``agreement`` is None. ``observe``: also count what happened
    inside (:class:`eevact.sim.observe.Observer`: saturations, wraps, event rates, SynOps per
    node) as ``observed`` (else None); the integers are the same, the run several times
    slower. ``device``: where the reference computes (:func:`eevact.sim.reference.run_reference`;
    the same integers). ``scores_out``: a dict that receives the scores ``(T, N, n)`` as
    ``"scores"``, for another row to be compared with. ``input_bias``: each recording's
    first frame drives the input neurons' bias, on zero counts
    (:func:`eevact.deploy.netx_import.recordings_as_input_bias`). Writes nothing; the one scoring loop of ``eevact evaluate --backend fixed`` and
    ``eevact report``.
    """
    import torch
    from torch.utils.data import DataLoader
    from tqdm import tqdm

    from eevact.sim.reference import run_reference, scores_mean
    from eevact.eventdata.dataset import collate_padded
    from eevact.early.evaluate import early_recognition_report, prediction_agreement

    if readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    if batch_size < 1:
        raise InputError(f"batch size must be positive, got {batch_size}")
    loader = DataLoader(dataset, batch_size=batch_size, shuffle=False, collate_fn=collate_padded)
    chunks, labels, lengths, macs, acs = [], [], [], 0.0, 0.0
    observer = None
    if observe:
        from eevact.sim.observe import Observer
        observer = Observer(net)
    for frames, y, n in tqdm(loader, desc="evaluate (fixed)", unit="batch", disable=not progress):
        bias = None
        if input_bias:
            from eevact.deploy.netx_import import recordings_as_input_bias

            frames, bias = recordings_as_input_bias(frames)
            frames = torch.from_numpy(frames)
        result = run_reference(net, frames, device=device, input_bias=bias,
                               observe=None if observer is None else observer.next_batch(n))
        chunks.append((scores_mean(result) if readout == "mean" else result.readout["v"]).double())
        labels.append(y)
        lengths.append(n)
        macs += float(sum(ops["macs"].sum() for ops in result.synops.values()))
        acs += float(sum(ops["acs"].sum() for ops in result.synops.values()))
    t_max = max(c.shape[0] for c in chunks)
    scores = torch.cat([torch.nn.functional.pad(c, (0, 0, 0, 0, 0, t_max - c.shape[0])) for c in chunks], 1)
    n_samples = scores.shape[1]
    latency = net.latency()[net.output_name]
    report = early_recognition_report(
        scores, torch.cat(labels), torch.cat(lengths), dt_s=net.dt_us * 1e-6,
        params=network_parameters(net), synops={"macs": macs / n_samples, "acs": acs / n_samples},
        backend="fixed", readout=readout, class_names=net.class_names,
        info={**(info or {}), "pipeline_latency_steps": latency,
              "synops_note": "counted by the integer reference over each batch's padded length"})
    report["agreement"] = (None if float_scores is None else
                           prediction_agreement(float_scores, scores, torch.cat(lengths), latency))
    report["observed"] = None if observer is None else observer.result()
    if scores_out is not None:
        scores_out["scores"] = scores
    return report


def measured_synops(net, data_dir, *, samples: int | None = None, data_format: str = "folder",
                    batch_size: int = 8, device: str = "cpu", progress: bool = False):
    """SynOps per synapse node of the integer reference on the first ``samples`` recordings
    (all when None) of ``data_dir``'s test split, every recording from its start: the observed
    run of :func:`score_network`, as the
    :class:`~eevact.deploy.resources.SynOpsMeasure` that ``eevact resources --data`` adds to
    its estimate. InputError for a dataset that does not fit the network or a ``samples``
    below 1."""
    import numpy as np
    from torch.utils.data import Subset

    from eevact.deploy.resources import SynOpsMeasure

    dataset = open_test_split(net, Path(data_dir), data_format)
    if samples is not None:
        if samples < 1:
            raise InputError(f"--samples must be at least 1, got {samples}")
        dataset = Subset(dataset, range(min(int(samples), len(dataset))))
    observed = score_network(net, dataset, batch_size, progress=progress, observe=True,
                             device=device)["observed"]
    # the input's events are counted over (valid steps × pixels): its steps give the valid steps
    pixels = int(np.prod(net.nodes[net.input_name].shape))
    steps = observed[net.input_name]["steps"] // pixels
    counts = {name: int(c["synops"]) for name, c in observed.items() if "synops" in c}
    return SynOpsMeasure(recordings=len(dataset), steps=int(steps), synops=counts,
                         data=str(data_dir))


def run_fixed_evaluation(model: Path, data_dir: Path, out_dir: Path, batch_size: int = 8,
                         progress: bool = True, data_format: str = "folder", readout: str = "mean",
                         float_model: Path | None = None, device: str = "cpu",
                         input_bias: bool = False) -> dict:
    """The whole fixed evaluation: ``model.pt`` (quantized in memory at 8 bits, percentile 100,
    as ``export-lava`` does) or an exported ``.h5`` + dataset → ``eval.json`` + PNG in
    ``out_dir``: :func:`load_network`, :func:`open_test_split`, :func:`score_network`,
    :func:`eevact.early.evaluate.write_report`. The float model (``model.pt`` itself, or
    ``float_model`` for an ``.h5``) also runs, for the report's ``agreement``."""
    from eevact.early.evaluate import write_report

    if readout not in READOUT_CHOICES:
        raise InputError(f"unknown readout {readout!r} (choose from {', '.join(READOUT_CHOICES)})")
    net = load_network(model)
    if input_bias:
        from eevact.deploy.netx_import import input_neurons
        input_neurons(net)  # the network has an input layer to drive, before any run
    dataset = open_test_split(net, data_dir, data_format, source=model)
    float_model = model if model.suffix not in ARTIFACT_SUFFIXES else float_model
    reference = None
    if float_model is not None:
        from eevact.train.float_eval import float_scores as run_float
        from eevact.train.network import load_checkpoint

        float_net, checkpoint = load_checkpoint(float_model)
        if list(checkpoint["class_names"]) != list(net.class_names):
            raise InputError(f"float model {float_model} has classes {checkpoint['class_names']}, "
                             f"the integer network {net.class_names}")
        reference = run_float(float_net, dataset, batch_size, readout=readout, progress=progress)[0]
    report = score_network(net, dataset, batch_size, readout=readout, progress=progress,
                           info={"model": str(model), "data": str(data_dir), "format": data_format,
                                 "split": "test",
                                 "float_model": None if float_model is None else str(float_model),
                                 "device": str(device), "input_bias": input_bias},
                           float_scores=reference, device=device, input_bias=input_bias)
    write_report(report, out_dir)
    return report
