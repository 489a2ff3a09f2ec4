"""``eevact finetune``: the command line of quantization-aware fine-tuning
(:mod:`eevact.analysis.finetune`). ``torchrun --nproc_per_node=N -m eevact finetune ...`` runs it
with DistributedDataParallel over N CPU processes."""
from __future__ import annotations

import argparse
import sys

DESCRIPTION = (
    "Quantization-aware fine-tuning. Starts from a trained float MODEL (model.pt) and trains "
    "it through its own integer network: every batch's forward pass quantizes the current "
    "weights exactly as export-lava does at the given widths and runs the bit-exact integer "
    "reference (fake-quantized weights, decays, thresholds and gates, the pipeline's delays), "
    "and the gradient is the float units' (straight-through). Writes RUN/model.pt, "
    "RUN/train_log.json and RUN/train_state.pt; the model records its widths, and "
    "export-lava and 'eevact evaluate --backend fixed' use them unless told otherwise.")


def register(subparsers) -> None:
    from eevact.deploy.cli import add_width_arguments
    from eevact.eventdata.cli import FORMAT_HELP

    p = subparsers.add_parser("finetune", help="quantization-aware fine-tuning of a model.pt",
                              description=DESCRIPTION)
    p.add_argument("model", metavar="MODEL", help="trained float checkpoint (model.pt)")
    p.add_argument("--data", required=True, metavar="DIR", help="dataset folder (its train split)")
    p.add_argument("--out", required=True, metavar="RUN",
                   help="output folder for model.pt, train_log.json, train_state.pt")
    p.add_argument("--format", default="folder", metavar="F", help=FORMAT_HELP)
    add_width_arguments(p)
    p.add_argument("--epochs", type=int, default=None, help="epochs (default 4)")
    p.add_argument("--lr", type=float, default=None, help="Adam learning rate (default 1e-3)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="batch size per process (default: the model's training preset)")
    p.add_argument("--crop-ms", type=float, default=None,
                   help="training crop length in ms (default: the model's training preset)")
    p.add_argument("--loss", default="cem", metavar="{cem,tet,comb}", help="loss (default cem)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes (default 0)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads per process (default 2)")
    p.add_argument("--resume", action="store_true",
                   help="continue from RUN/train_state.pt after its last finished epoch")
    p.add_argument("--quiet", action="store_true", help="no progress bar or messages")
    p.set_defaults(func=run_finetune)


def run_finetune(args: argparse.Namespace) -> int:
    from eevact.deploy.cli import widths_from_args
    from eevact.paths import check_output_dir
    from eevact.eventdata.formats import dataset_inputs
    from eevact.analysis.finetune import finetune
    from eevact.train.training import LOG_FILE, MODEL_FILE, STATE_FILE

    check_output_dir(args.out, "--out", files=(MODEL_FILE, LOG_FILE, STATE_FILE),
                     inputs=[("MODEL", args.model), *dataset_inputs("--data", args.data)])
    widths = widths_from_args(args)

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    path = finetune(args.model, args.data, args.out, widths, epochs=args.epochs, lr=args.lr,
                    batch_size=args.batch_size, crop_ms=args.crop_ms, loss=args.loss,
                    seed=args.seed, threads=args.threads, workers=args.workers,
                    resume=args.resume, data_format=args.format, log=log,
                    progress=not args.quiet)
    print(path)
    return 0
