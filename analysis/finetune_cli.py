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
    from eevact.train.cli import add_run_arguments

    p = subparsers.add_parser("finetune", help="quantization-aware fine-tuning of a model.pt",
                              description=DESCRIPTION)
    p.add_argument("model", metavar="MODEL", help="trained float checkpoint (model.pt)")
    add_run_arguments(p, {"--epochs": (None, "4"), "--batch-size": (None, "the model's training preset"),
                          "--lr": (None, "1e-3"), "--crop-ms": (None, "the model's training preset"),
                          "--loss": ("cem", "cem"), "--workers": (0, "0")})
    add_width_arguments(p)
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
