"""``eevact train``: trains a float model on a dataset and writes ``RUN/model.pt``.

Settings resolve in this order (later wins): the preset, the ``--config`` TOML file
(``name``, ``preset``, ``[network]``, ``[train]``, ``[eval]``, ``[encoding]``), the
command-line flags. ``python -m eevact.train`` (and ``torchrun -m eevact.train``) take the
same flags: :func:`add_train_arguments` builds both parsers.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

DESCRIPTION = ("Train a float two-stream SNN with the CEM, TET or Comb loss on a dataset's train "
               "split; writes RUN/model.pt, RUN/train_log.json and RUN/train_state.pt. Under "
               "torchrun (torchrun --nproc_per_node=N -m eevact.train ...) every process trains on "
               "its share of the data with DistributedDataParallel.")


#: The flags of a training run, which ``train`` and ``finetune`` share (one run loop,
#: :func:`eevact.train.training.train_model`): ``(flag, argparse keywords, help)``, with
#: ``{}`` in a help where each command says its own default (:func:`add_run_arguments`).
RUN_FLAGS = (
    ("--data", dict(required=True, metavar="DIR"), "dataset folder (its train split)"),
    ("--out", dict(required=True, metavar="RUN"),
     "output folder for model.pt, train_log.json, train_state.pt"),
    ("--seed", dict(type=int, default=0), "random seed (default 0)"),
    ("--epochs", dict(type=int), "number of epochs (default: {})"),
    ("--batch-size", dict(type=int), "batch size per process (default: {}); global = this x processes"),
    ("--lr", dict(type=float), "Adam learning rate (default: {})"),
    ("--crop-ms", dict(type=float), "training crop length in ms (default: {})"),
    ("--loss", dict(metavar="{cem,tet,comb}"),
     "cem: CE of the mean membrane; tet: mean CE of every n-th step; comb: their sum (default: {})"),
    ("--workers", dict(type=int), "DataLoader worker processes (default: {}; results do not depend on it)"),
    ("--threads", dict(type=int, default=2), "CPU threads for torch per process (default 2)"),
    ("--resume", dict(action="store_true"),
     "continue from RUN/train_state.pt after its last finished epoch"),
    ("--quiet", dict(action="store_true"), "no progress bar or messages"),
)


def add_run_arguments(p: argparse.ArgumentParser, defaults: dict[str, tuple],
                      data_required: bool = True) -> None:
    """:data:`RUN_FLAGS` and ``--format``, added to ``p``; ``defaults`` maps each flag whose
    help has a ``{}`` to ``(value, what --help says of it)``; ``data_required=False``: the
    command has another source of data (``train --streams``) and checks for one itself."""
    from eevact.eventdata.cli import add_format_argument

    for flag, keywords, text in RUN_FLAGS:
        if flag == "--data" and not data_required:
            keywords, text = {**keywords, "required": False}, text + " (or --streams)"
        if "{}" in text:
            value, said = defaults[flag]
            keywords, text = {**keywords, "default": value}, text.format(said)
        p.add_argument(flag, **keywords, help=text)
        if flag == "--out":
            add_format_argument(p)


def add_train_arguments(p: argparse.ArgumentParser) -> None:
    """The flags of ``eevact train``, added to ``p`` with ``func=run_train``."""
    add_run_arguments(p, {"--epochs": (None, "from preset"), "--batch-size": (None, "from preset"),
                          "--lr": (None, "from preset"), "--crop-ms": (None, "1000"),
                          "--loss": (None, "cem"), "--workers": (None, "0")}, data_required=False)
    s = p.add_argument_group(
        "training for the trigger (untrimmed streams; docs/design.md, 'Training for the trigger')")
    s.add_argument("--streams", default=None, metavar="STREAMS",
                   help="train on the train-split streams of this stream folder (eevact data synth "
                        "--streams, eevact data splice) instead of --data's clips: windows of "
                        "--crop-ms around each action's onset and in idle/background, the loss "
                        "from each onset plus the rest objective")
    # stream_objective.REST_OBJECTIVES, named here so that --help imports no torch (tested equal)
    s.add_argument("--rest", default=None, choices=("hinge", "background", "none"),
                   help="objective of the non-action steps: hinge (every class membrane <= 0), "
                        "background (an extra class, dropped when saved) or none (default hinge)")
    s.add_argument("--rest-weight", type=float, default=None, metavar="W",
                   help="weight of the hinge rest loss (default 1)")
    s.add_argument("--rest-per-action", type=float, default=None, metavar="R",
                   help="rest windows per action window (default 1)")
    s.add_argument("--max-lead-ms", type=float, default=None, metavar="MS",
                   help="most idle before the onset in an action window (default half of --crop-ms)")
    p.add_argument("--preset", default=None, help="network and training preset: tiny or paper (default: tiny)")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="TOML file with name, preset, [network], [train], [eval], [encoding]")
    p.add_argument("--tet-every", type=int, default=None, metavar="N",
                   help="TET samples steps N-1, 2N-1, ... (default 10 = 20 ms at 2 ms bins)")
    p.add_argument("--bin-ms", type=float, default=None,
                   help="time bin in ms (overrides the dataset's encoding bin_us)")
    p.add_argument("--device", default="auto", help="auto (CUDA when available), cpu, cuda or cuda:N")
    p.set_defaults(func=run_train)


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a float two-stream SNN, writes RUN/model.pt",
                              description=DESCRIPTION)
    add_train_arguments(p)


def build_parser(prog: str = "python -m eevact.train") -> argparse.ArgumentParser:
    """The stand-alone parser of ``python -m eevact.train``: the flags of ``eevact train``."""
    p = argparse.ArgumentParser(prog=prog, description=DESCRIPTION)
    add_train_arguments(p)
    return p


def _bin_us(ms: float) -> int:
    from eevact.errors import InputError
    us = ms * 1000
    if not us > 0 or abs(us - round(us)) > 1e-6:
        raise InputError(f"--bin-ms must be a positive whole number of µs, got {ms}")
    return int(round(us))


def run_train(args: argparse.Namespace) -> int:
    from eevact.paths import check_output_dir
    from eevact.eventdata.formats import dataset_inputs
    from eevact.train.training import LOG_FILE, MODEL_FILE, STATE_FILE, load_train_config, train_model

    from eevact.errors import InputError
    from eevact.eventdata.streams import META_FILE
    from eevact.train.stream_objective import STREAM_KEYS, StreamTraining

    if (args.data is None) == (args.streams is None):
        raise InputError("give the training data as --data DIR (clips) or --streams STREAMS "
                         "(untrimmed streams), one of them")
    data = dataset_inputs("--data", args.data) if args.streams is None else \
        [("--streams", Path(args.streams) / META_FILE)]
    check_output_dir(args.out, "--out", files=(MODEL_FILE, LOG_FILE, STATE_FILE),
                     inputs=[("--config", args.config), *data])

    empty = {"name": None, "preset": None, "network": {}, "train": {}, "eval": {}, "encoding": {},
             "streams": {}}
    file_cfg = load_train_config(args.config) if args.config else empty
    streams = None
    if args.streams is not None:
        options = dict(file_cfg["streams"])
        for key in STREAM_KEYS:
            if getattr(args, key) is not None:
                options[key] = getattr(args, key)
        streams = StreamTraining(**options)
    elif any(getattr(args, k) is not None for k in STREAM_KEYS):
        raise InputError("--rest, --rest-weight, --rest-per-action and --max-lead-ms need --streams")
    preset = args.preset or file_cfg["preset"] or "tiny"
    train_cfg = dict(file_cfg["train"])
    for key in ("epochs", "batch_size", "lr", "crop_ms", "loss", "tet_every", "workers"):
        value = getattr(args, key)
        if value is not None:
            train_cfg[key] = value
    encoding = dict(file_cfg["encoding"])
    if args.bin_ms is not None:
        encoding["bin_us"] = _bin_us(args.bin_ms)

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    path = train_model(args.data if streams is None else args.streams, preset=preset, out_dir=args.out, seed=args.seed,
                       network=file_cfg["network"], encoding=encoding, data_format=args.format,
                       device=args.device, threads=args.threads, resume=args.resume,
                       log=log, progress=not args.quiet, streams=streams, **train_cfg)
    print(path)
    return 0
