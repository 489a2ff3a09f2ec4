"""``eevact study``: train and evaluate a study's variants, write Table I and the figures.

``eevact study --config configs/study-paper.toml --data DIR --format thu-eact-50 --out OUT``
trains every row (rows that differ only in their readout share one run), evaluates it and
writes ``OUT/table.md``, ``OUT/table.json``, ``OUT/fig-*.png`` and ``OUT/study.json``; run it
again to resume. ``--dry-run --json FILE`` builds every row's network without training and
writes ``[{"name", "params"}]``. The study file format is in docs/study.md.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def register(subparsers) -> None:
    from eevact.eventdata.cli import add_format_argument

    p = subparsers.add_parser(
        "study", help="train + evaluate a list of variants: Table I (markdown, JSON) and figures",
        description="Trains and evaluates every row of a study file (docs/study.md) and writes the "
                    "paper's Table I layout (Network, Loss, Readout, Top-1 at 0.3/0.6/1.0/1.5/2.0 s, "
                    "Params, MACs, ACs at 2.0 s) as OUT/table.md and OUT/table.json, plus the "
                    "accuracy-over-time, accuracy-over-SynOps and Top-5 figures as OUT/fig-*.png. "
                    "Interrupted studies resume where they stopped; finished runs are never redone.")
    p.add_argument("--config", required=True, type=Path, metavar="TOML", help="study file")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="dataset root (needed unless --dry-run)")
    add_format_argument(p)
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="output folder (needed unless --dry-run)")
    p.add_argument("--preset", default=None, help="network/training preset for every row (overrides the study's)")
    p.add_argument("--dry-run", action="store_true", help="only build every row's network; no training")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="with --dry-run: write [{\"name\", \"params\"}] here")
    p.add_argument("--device", default="cpu", help="torch device for training (default cpu)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")
    p.add_argument("--eval-batch-size", type=int, default=8, help="recordings evaluated together (default 8)")
    p.add_argument("--max-runs", type=int, default=None, metavar="N",
                   help="train/evaluate at most N unfinished runs in this call (resume later)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages")
    p.set_defaults(func=run_study_command)


def run_study_command(args: argparse.Namespace) -> int:
    from eevact.atomic import write_text
    from eevact.errors import InputError
    from eevact.eventdata.events import positive_int
    from eevact.train.study import TABLE_MD, dry_run, load_study, run_study
    from eevact.paths import check_output_dir, check_output_file
    from eevact.eventdata.formats import dataset_inputs

    inputs = [("--config", args.config), *dataset_inputs("--data", args.data)]
    if args.json is not None:
        check_output_file(args.json, "--json", inputs=inputs)
    if args.out is not None:
        check_output_dir(args.out, "--out", files=(TABLE_MD,), inputs=inputs)
    study = load_study(args.config, preset=args.preset)
    if args.dry_run:
        entries = dry_run(study, args.data, args.format)
        text = json.dumps(entries, indent=2) + "\n"
        if args.json is not None:
            write_text(args.json, text)
        else:
            sys.stdout.write(text)
        return 0
    if args.json is not None:
        raise InputError("--json goes with --dry-run (a study writes OUT/table.json)")
    if args.data is None or args.out is None:
        raise InputError("a study needs --data DIR and --out DIR (or --dry-run)")
    positive_int("--threads", args.threads)
    positive_int("--eval-batch-size", args.eval_batch_size)
    if args.max_runs is not None and (args.max_runs < 0):
        raise InputError(f"--max-runs must be non-negative, got {args.max_runs}")

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr)

    state = run_study(study, args.data, args.out, data_format=args.format, device=args.device,
                      threads=args.threads, eval_batch_size=args.eval_batch_size, max_runs=args.max_runs,
                      progress=not args.quiet, log=log)
    statuses = [r["status"] for r in state["runs"].values()]
    failed = [f"{'; '.join(r['rows'])}: {r['error']}" for r in state["runs"].values() if r["status"] == "failed"]
    print(f"{statuses.count('done')}/{len(statuses)} runs done -> {args.out / TABLE_MD}")
    for line in failed:
        print(f"failed: {line}", file=sys.stderr)
    return 1 if failed else 0
