"""``eevact train``: trains a float model on a dataset folder and writes ``RUN/model.pt``.

Settings resolve in this order (later wins): the preset, the ``--config`` TOML file
(``preset``, ``[network]``, ``[train]``), the command-line flags.
"""
from __future__ import annotations

import argparse
import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "train", help="train a float two-stream SNN, writes RUN/model.pt",
        description="Train the float PLIF two-stream network with the CEM loss on a dataset "
                    "folder's train split; writes RUN/model.pt and RUN/train_log.json.")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (index.csv, dataset.json)")
    p.add_argument("--out", required=True, metavar="RUN", help="output folder for model.pt and train_log.json")
    p.add_argument("--preset", default=None, help="network and training preset: tiny or paper (default: tiny)")
    p.add_argument("--config", default=None, metavar="TOML",
                   help="TOML file with preset, [network] and [train] overrides")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--epochs", type=int, default=None, help="number of epochs (default: from preset)")
    p.add_argument("--batch-size", type=int, default=None, help="batch size (default: from preset)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default: from preset)")
    p.add_argument("--crop-ms", type=float, default=None, help="training crop length in ms (default 1000)")
    p.add_argument("--device", default="cpu", help="torch device (default cpu)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.set_defaults(func=run_train)


def run_train(args: argparse.Namespace) -> int:
    from eevact.train.training import load_train_config, train_model

    file_cfg = load_train_config(args.config) if args.config else {"preset": None, "network": {}, "train": {}}
    preset = args.preset or file_cfg["preset"] or "tiny"
    train_cfg = dict(file_cfg["train"])
    for key in ("epochs", "batch_size", "lr", "crop_ms"):
        value = getattr(args, key)
        if value is not None:
            train_cfg[key] = value

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    path = train_model(args.data, preset=preset, out_dir=args.out, seed=args.seed,
                       network=file_cfg["network"], device=args.device, threads=args.threads,
                       log=log, progress=not args.quiet, **train_cfg)
    print(path)
    return 0
