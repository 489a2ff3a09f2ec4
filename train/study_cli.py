"""``eevact study``: train and evaluate a study's variants, write Table I and the figures.

``eevact study --config configs/study-paper.toml --data DIR --format thu-eact-50 --out OUT``
trains every row (rows that differ only in their readout share one run), evaluates it and
writes ``OUT/table.md``, ``OUT/table.json``, ``OUT/fig-*.png`` and ``OUT/study.json``; run it
again to resume. ``--dry-run --json FILE`` builds every row's network without training and
writes ``[{"name", "params"}]``. The study file format is in docs/study.md.

How the runs are executed (docs/study.md, "At scale"): by default one after another in
this process. ``--parallel N``, ``--devices LIST``, ``--nproc-per-node`` or ``--nnodes``
make every run a torchrun job (:mod:`eevact.train.study_jobs`), several at once. For a
job array: ``--list`` prints the runs, one a line (task ``i`` is line ``i``), ``--row
NAME`` or ``--index I`` does one run (in this process, or under torchrun as the jobs do:
that is the jobs' entry point), and ``--collect`` writes the table from the finished runs.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

#: What a call does besides running the study: at most one of these.
MODES = ("dry_run", "list", "row", "index", "collect")
#: The flags that make the runs torchrun jobs.
JOB_FLAGS = ("parallel", "devices", "nproc_per_node", "nnodes", "rdzv_endpoint", "rdzv_id", "rdzv_backend")


def _flag(dest: str) -> str:
    return "--" + dest.replace("_", "-")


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
    p.add_argument("--device", default=None,
                   help="torch device for training and evaluation (default cpu; with --devices cuda)")
    p.add_argument("--threads", type=int, default=2, help="CPU threads for torch (default 2)")
    p.add_argument("--eval-batch-size", type=int, default=8, help="recordings evaluated together (default 8)")
    p.add_argument("--max-runs", type=int, default=None, metavar="N",
                   help="train/evaluate at most N unfinished runs in this call (resume later)")
    p.add_argument("--quiet", action="store_true", help="no progress bars or messages")
    modes = p.add_argument_group("one step of a job array (at most one of these)")
    modes.add_argument("--list", action="store_true",
                       help="print the study's runs, one a line: run key, a tab, its rows (line i is --index i)")
    modes.add_argument("--row", default=None, metavar="NAME",
                       help="train and evaluate only the run of this row (a row name or a run key); "
                            "writes only OUT/runs/KEY/ (also the entry point of a row's torchrun job)")
    modes.add_argument("--index", type=int, default=None, metavar="I",
                       help="as --row, for the I-th line of --list (0-based: $SLURM_ARRAY_TASK_ID)")
    modes.add_argument("--collect", action="store_true",
                       help="train nothing: write the table, figures and study.json from the finished "
                            "runs (exit 1 when some are not finished)")
    jobs = p.add_argument_group("runs as torchrun jobs (docs/study.md)")
    jobs.add_argument("--parallel", type=int, default=None, metavar="N",
                      help="run N rows at once, each a torchrun job logging to OUT/logs/KEY.log")
    jobs.add_argument("--devices", default=None, metavar="LIST",
                      help="CUDA devices to spread the rows over (0,1,2,3 or cuda:0,cuda:1): each job "
                           "gets --nproc-per-node of them, so LIST/nproc rows run at once")
    jobs.add_argument("--nproc-per-node", default=None, metavar="N",
                      help="torchrun's --nproc-per-node of every row's job: a number, or gpu (default 1)")
    jobs.add_argument("--nnodes", default=None, metavar="N",
                      help="torchrun's --nnodes of the row's job (N or MIN:MAX); with --rdzv-endpoint and "
                           "--row or --index, every node running the same command")
    jobs.add_argument("--rdzv-endpoint", default=None, metavar="HOST:PORT", help="torchrun's c10d rendezvous")
    jobs.add_argument("--rdzv-id", default=None, metavar="ID", help="torchrun's --rdzv-id (e.g. $SLURM_JOB_ID)")
    jobs.add_argument("--rdzv-backend", default=None, metavar="NAME", help="torchrun's --rdzv-backend (default c10d)")
    p.set_defaults(func=run_study_command)


def _check_flags(args: argparse.Namespace):
    """``(mode, torchrun, slots)``: what the call does (one of :data:`MODES`, or
    ``"study"``), the torchrun options of its jobs (None: the runs run in this process) and
    the environment of each job slot (:func:`eevact.train.study_jobs.device_slots`); an
    InputError for flags that do not go together."""
    from eevact.errors import InputError
    from eevact.eventdata.events import positive_int
    from eevact.train.study_jobs import Torchrun, device_slots, parse_devices
    from eevact.train.training import torchrun_launch

    modes = [m for m in MODES if getattr(args, m) is not None and getattr(args, m) is not False]  # --index 0
    if len(modes) > 1:
        raise InputError(f"{_flag(modes[0])} and {_flag(modes[1])} exclude each other")
    mode = modes[0] if modes else "study"
    single = mode in ("row", "index")
    jobs = [f for f in JOB_FLAGS if getattr(args, f) is not None]
    if jobs and mode in ("dry_run", "list", "collect"):
        raise InputError(f"{_flag(jobs[0])} goes with a study or with --row/--index, not with {_flag(mode)}")
    if args.max_runs is not None and mode != "study":
        raise InputError(f"--max-runs goes with a study, not with {_flag(mode)}")
    if args.json is not None and mode != "dry_run":
        raise InputError("--json goes with --dry-run (a study writes OUT/table.json)")
    if mode == "dry_run":
        return mode, None, []
    if mode == "list" and args.data is None:
        raise InputError("--list needs --data DIR (the run keys hold the dataset's fingerprint)")
    if mode != "list" and (args.data is None or args.out is None):
        raise InputError("a study needs --data DIR and --out DIR (or --dry-run)")
    positive_int("--threads", args.threads)
    positive_int("--eval-batch-size", args.eval_batch_size)
    if args.max_runs is not None and args.max_runs < 0:
        raise InputError(f"--max-runs must be non-negative, got {args.max_runs}")
    if args.index is not None and args.index < 0:
        raise InputError(f"--index must be non-negative, got {args.index}")
    world = torchrun_launch().world
    if world > 1 and (not single or jobs):
        raise InputError(f"under torchrun ({world} processes) eevact study does one run: give --row or "
                         "--index and no job flags (eevact study --nproc-per-node N launches torchrun itself)")
    if args.devices is not None and args.parallel is not None:
        raise InputError("--parallel and --devices exclude each other: with --devices, the devices divided "
                         "by --nproc-per-node rows run at once")
    if args.devices is not None and args.device not in (None, "cuda"):
        raise InputError(f"--devices runs every job on its own CUDA devices: --device {args.device} contradicts it")
    if args.parallel is not None:
        positive_int("--parallel", args.parallel)
        if single and args.parallel > 1:
            raise InputError(f"--{mode} does one run: --parallel {args.parallel} has nothing to run at once")
    nproc = args.nproc_per_node or "1"
    if nproc != "gpu" and not (nproc.isdigit() and int(nproc) > 0):
        raise InputError(f"--nproc-per-node must be a positive integer or gpu, got {nproc!r}")
    if args.devices is not None and nproc == "gpu":
        raise InputError("--devices gives the devices: --nproc-per-node takes a number of them, not gpu")
    nodes = args.nnodes or "1"
    if not all(part.isdigit() and int(part) > 0 for part in nodes.split(":")) or nodes.count(":") > 1:
        raise InputError(f"--nnodes must be N or MIN:MAX, got {nodes!r}")
    if args.rdzv_endpoint is None and (args.rdzv_id or args.rdzv_backend):
        raise InputError(f"{'--rdzv-id' if args.rdzv_id else '--rdzv-backend'} goes with --rdzv-endpoint")
    if nodes not in ("1", "1:1"):
        if args.rdzv_endpoint is None:
            raise InputError(f"--nnodes {nodes} needs a rendezvous: --rdzv-endpoint HOST:PORT (and --rdzv-id)")
        if not single:
            raise InputError(f"--nnodes {nodes}: a job over several nodes runs one row per call: give --row or "
                             "--index (docs/study.md: a SLURM job array)")
    if not jobs:
        return mode, None, []
    slots = [{}] * (args.parallel or 1)
    if args.devices is not None:
        slots = device_slots(parse_devices(args.devices), int(nproc))
        if single and len(slots) > 1:
            raise InputError(f"--{mode} does one run: --devices {args.devices} makes {len(slots)} jobs of "
                             f"--nproc-per-node {nproc}")
    return mode, Torchrun(nproc, args.nnodes, args.rdzv_endpoint, args.rdzv_id, args.rdzv_backend or "c10d"), slots


def _job_command(args: argparse.Namespace, device: str, torchrun):
    """``command(run)``: the torchrun job of one run, ``eevact study --row KEY`` with this
    call's study, data, output and settings."""
    base = [*torchrun.argv(), "-m", "eevact", "study", "--config", str(args.config), "--data", str(args.data),
            "--format", args.format, "--out", str(args.out), "--device", device, "--threads", str(args.threads),
            "--eval-batch-size", str(args.eval_batch_size), *(["--preset", args.preset] if args.preset else []),
            *(["--quiet"] if args.quiet else [])]
    return lambda run: [*base, "--row", run.key]


def _run_one(args: argparse.Namespace, study, device: str, torchrun, slots, log) -> int:
    """``--row`` / ``--index``: the one run, in this process (every rank of it, under
    torchrun) or as a torchrun job of its own with this process's output."""
    from eevact.train.study import RUNS_DIR, execute_run, run_finished, select_run, study_runs
    from eevact.train.study_jobs import job_error, run_jobs
    from eevact.train.training import torchrun_launch

    run = select_run(study_runs(study, args.data, args.format), row=args.row, index=args.index)
    run_dir, names = args.out / RUNS_DIR / run.key, "; ".join(r.name for r in run.rows)
    if run_finished(run_dir, run.readouts):
        log(f"run {run.key} ({names}) is finished: nothing to do")
    elif torchrun is not None:
        (job,) = run_jobs([run], _job_command(args, device, torchrun), slots, logs=None, say=log)
        if job.proc.returncode != 0:
            print(f"failed: {names}: {job_error(job)}", file=sys.stderr)
            return 1
        return 0  # the job said where its run is
    else:
        log(f"run {run.key}: {names}")
        execute_run(run, run_dir, args.data, args.format, device=device, threads=args.threads,
                    eval_batch_size=args.eval_batch_size, progress=not args.quiet, log=log)
    if torchrun_launch().main:
        print(f"{run.key}: {names} -> {run_dir}")
    return 0


def run_study_command(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from eevact.atomic import write_text
    from eevact.train.study import TABLE_MD, dry_run, load_study, run_study, study_runs
    from eevact.train.study_jobs import job_executor
    from eevact.train.training import torchrun_launch
    from eevact.paths import check_output_dir, check_output_file
    from eevact.eventdata.formats import dataset_inputs

    inputs = [("--config", args.config), *dataset_inputs("--data", args.data)]
    if args.json is not None:
        check_output_file(args.json, "--json", inputs=inputs)
    if args.out is not None:
        check_output_dir(args.out, "--out", files=(TABLE_MD,), inputs=inputs)
    mode, torchrun, slots = _check_flags(args)
    study = load_study(args.config, preset=args.preset)
    if mode == "dry_run":
        entries = dry_run(study, args.data, args.format)
        text = json.dumps(entries, indent=2) + "\n"
        if args.json is not None:
            write_text(args.json, text)
        else:
            sys.stdout.write(text)
        return 0
    main = torchrun_launch().main

    def log(msg: str) -> None:
        if not args.quiet and main:
            tqdm.write(msg, file=sys.stderr)  # above the progress bars, not glued to one

    device = args.device or ("cuda" if args.devices else "cpu")
    if mode == "list":
        for run in study_runs(study, args.data, args.format):
            print(f"{run.key}\t{'; '.join(r.name for r in run.rows)}")
        return 0
    if mode in ("row", "index"):
        return _run_one(args, study, device, torchrun, slots, log)
    execute = None
    if torchrun is not None:
        execute = job_executor(args.out, _job_command(args, device, torchrun), slots, say=log)
    state = run_study(study, args.data, args.out, data_format=args.format, device=device,
                      threads=args.threads, eval_batch_size=args.eval_batch_size,
                      max_runs=0 if mode == "collect" else args.max_runs, progress=not args.quiet, log=log,
                      execute=execute)
    statuses = [r["status"] for r in state["runs"].values()]
    failed = [f"{'; '.join(r['rows'])}: {r['error']}" for r in state["runs"].values() if r["status"] == "failed"]
    print(f"{statuses.count('done')}/{len(statuses)} runs done -> {args.out / TABLE_MD}")
    for line in failed:
        print(f"failed: {line}", file=sys.stderr)
    if mode == "collect":
        unfinished = ["; ".join(r["rows"]) for r in state["runs"].values() if r["status"] != "done"]
        for names in unfinished:
            print(f"not finished: {names}", file=sys.stderr)
        return 1 if unfinished else 0
    return 1 if failed else 0
