"""A study's runs as torchrun jobs: several at once over a node's devices, or one per call
for a scheduler's job array.

A job is one run of a study (the rows that share one training, :mod:`eevact.train.study`)
launched as ``torchrun [options] -m eevact study ... --row KEY``: torchrun (its launcher,
rendezvous and failure handling; nothing of ours) starts ``--nproc-per-node`` processes,
and ``eevact study --row`` in each trains the run (DistributedDataParallel over the job's
processes, :func:`eevact.train.training.train_model`) and, on rank 0, evaluates it into
``OUT/runs/KEY/``. The study process that launched the jobs stays the only writer of
``OUT/study.json``, the table and the figures (:func:`eevact.train.study.run_study`), so
jobs running at once never race for a file; a job's own files are those of its run
folder, written by rank 0 as a run in one process writes them.

Slots: the jobs running at once. On the CPU ``--parallel N`` gives N slots; with
``--devices 0,1,2,3`` and ``--nproc-per-node 2`` the devices are cut into slots of 2
(``cuda:0,1`` and ``cuda:2,3``), and each job sees only its slot's devices through
``CUDA_VISIBLE_DEVICES`` (mapped through the caller's own ``CUDA_VISIBLE_DEVICES``, as a
scheduler sets it), so that ``--device cuda`` is ``cuda:LOCAL_RANK`` of its slot. A
job's rendezvous is torchrun's ``--standalone`` (a free local port of its own, so jobs on
one node never meet), or, for a job over several nodes, the c10d rendezvous named by
``--rdzv-endpoint`` and ``--rdzv-id`` (one row per call: each node of the allocation runs
the same command, as a job array's task does).

Output: a job started among others writes its stdout and stderr to ``OUT/logs/KEY.log``
(appended; each attempt starts with the command line), a job that is the call's only one
to the caller's. A failed job is reported with its exit code, its log and, when the job
printed one, its one-line ``eevact: error:`` message; the other jobs go on.

Interruptions: each job runs in a session of its own, so a terminal's Ctrl-C reaches this
process only, and torchrun is not hit twice (torchrun starts its workers in sessions of
their own too). On Ctrl-C (SIGINT) or SIGTERM this process sends the same signal to every
running job's torchrun, which passes it on to its workers (they stop as ``eevact train``
does: the finished epochs stay, and the next call resumes them) and kills them after its
own grace period; after :data:`STOP_BOUND_S` what is left of a job is killed. Further
signals are ignored while the jobs stop, so that a second Ctrl-C cannot leave any behind.
"""
from __future__ import annotations

import contextlib
import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

from eevact.errors import InputError
from eevact.train.study import RUNS_DIR, Outcome, Run, finished_reports, run_finished

#: Folder of the jobs' logs, in the study's output folder.
LOGS_DIR = "logs"
#: Seconds between two looks at the running jobs.
POLL_S = 0.2
#: Seconds a stopping job is given before what is left of it is killed: beyond torchrun's
#: own 30 s between passing a signal on to its workers and killing them.
STOP_BOUND_S = 60.0
#: A job's own error line (:mod:`eevact.command`), found in its log.
ERROR_LINE = re.compile(r"^eevact(?: study)?: error: (.*)$")


@dataclass(frozen=True)
class Torchrun:
    """torchrun's options of a job: ``--nproc-per-node`` (a count or ``gpu``) and, for a job
    over several nodes, ``--nnodes`` with a c10d rendezvous (``--rdzv-*``); without an
    endpoint ``--standalone``."""
    nproc_per_node: str = "1"
    nnodes: str | None = None
    rdzv_endpoint: str | None = None
    rdzv_id: str | None = None
    rdzv_backend: str = "c10d"

    def argv(self) -> list[str]:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", self.nproc_per_node]
        if self.rdzv_endpoint is None:
            return cmd + ["--standalone"]
        cmd += ["--nnodes", self.nnodes or "1", "--rdzv-backend", self.rdzv_backend,
                "--rdzv-endpoint", self.rdzv_endpoint]
        return cmd + (["--rdzv-id", self.rdzv_id] if self.rdzv_id else [])


def parse_devices(text: str) -> list[int]:
    """``--devices``: CUDA device indices, ``0,1`` or ``cuda:0,cuda:1``, each once."""
    out = []
    for part in text.split(","):
        part = part.strip()
        digits = part[len("cuda:"):] if part.startswith("cuda:") else part
        if not digits.isdigit():
            raise InputError(f"--devices {text!r}: {part!r} is not a CUDA device (0, 1, ... or cuda:0, cuda:1, ...)")
        out.append(int(digits))
    if len(set(out)) != len(out):
        raise InputError(f"--devices {text!r} names a device twice")
    return out


def device_slots(devices: list[int], per_job: int, environ=os.environ) -> list[dict[str, str]]:
    """The environment of each slot: ``CUDA_VISIBLE_DEVICES`` holding ``per_job`` of
    ``devices`` (indices among the devices this process sees, mapped through its own
    ``CUDA_VISIBLE_DEVICES`` when that is set)."""
    import torch

    if not torch.cuda.is_available():
        raise InputError("--devices: CUDA is not available here (on the CPU, --parallel N runs N rows at once)")
    count = torch.cuda.device_count()
    bad = [d for d in devices if d >= count]
    if bad:
        raise InputError(f"--devices: no device {bad[0]} (this process sees {count} GPU(s))")
    if len(devices) % per_job:
        raise InputError(f"--devices: {len(devices)} device(s) do not divide into jobs of "
                         f"--nproc-per-node {per_job}")
    visible = environ.get("CUDA_VISIBLE_DEVICES")
    names = [v.strip() for v in visible.split(",")] if visible else [str(d) for d in range(count)]
    return [{"CUDA_VISIBLE_DEVICES": ",".join(names[d] for d in devices[i:i + per_job])}
            for i in range(0, len(devices), per_job)]


@dataclass
class Job:
    """A running or finished job: its run, slot, process and log (None: this process's output)."""
    run: Run
    slot: int
    proc: subprocess.Popen
    log: Path | None
    offset: int          # where this attempt's output starts in the log


@contextlib.contextmanager
def _signals_ignored():
    """SIGINT and SIGTERM ignored inside (main thread only), the old handlers after."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, handler)


def stop_jobs(jobs: list[Job], signum: int) -> None:
    """Sends ``signum`` to every job's torchrun, waits for them (at most :data:`STOP_BOUND_S`
    in all), then kills the process group of each that is still there."""
    with _signals_ignored():
        for job in jobs:
            with contextlib.suppress(ProcessLookupError):
                os.kill(job.proc.pid, signum)
        deadline = time.monotonic() + STOP_BOUND_S
        for job in jobs:
            try:
                job.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(job.proc.pid, signal.SIGKILL)  # not yet reaped: the group is its own
                job.proc.wait()


def run_jobs(todo: list[Run], command: Callable[[Run], list[str]], slots: list[dict[str, str]], *,
             logs: Path | None, say: Callable[[str], None]) -> Iterator[Job]:
    """Runs ``command(run)`` for every run of ``todo``, one job per slot at once (``slots``:
    each slot's environment overrides), in order; yields each :class:`Job` as it ends. ``logs``: the folder of the jobs' logs, or None for output to this process's
    own stdout and stderr. Ctrl-C or SIGTERM stops every running job (module docstring),
    and so does leaving the generator early."""
    from eevact.command import Terminated

    pending, running, free = list(todo), [], list(range(len(slots)))
    try:
        while pending or running:
            while pending and free:
                running.append(_start(pending.pop(0), free.pop(0), command, slots, logs, say))
            for job in [j for j in running if j.proc.poll() is not None]:
                running.remove(job)
                free.append(job.slot)
                yield job
            time.sleep(POLL_S)
    except KeyboardInterrupt as exc:  # Ctrl-C, or eevact.command's SIGTERM
        stop_jobs(running, signal.SIGTERM if isinstance(exc, Terminated) else signal.SIGINT)
        running = []
        raise
    finally:
        stop_jobs(running, signal.SIGTERM)


def _start(run: Run, slot: int, command, slots, logs: Path | None, say) -> Job:
    cmd, env = command(run), slots[slot]
    names = "; ".join(r.name for r in run.rows)
    shown = " ".join([*(f"{k}={v}" for k, v in env.items()), shlex.join(cmd)])
    if logs is None:
        say(f"run {run.key}: {names}: {shown}")
        out, log, offset = None, None, 0
    else:
        logs.mkdir(parents=True, exist_ok=True)
        log = logs / f"{run.key}.log"
        out = open(log, "ab")
        offset = out.tell()
        out.write(f"$ {shown}\n".encode())
        out.flush()
        say(f"run {run.key}: {names} (log {log})")
    try:
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT if out else None,
                                env={**os.environ, **env}, start_new_session=True)
    finally:
        if out is not None:
            out.close()  # the job holds its own descriptor
    return Job(run, slot, proc, log, offset)


def job_error(job: Job) -> str:
    """A failed job in one line: its exit code (or signal), its log, its own error message."""
    code = job.proc.returncode
    what = (f"job killed by {signal.Signals(-code).name}" if code < 0 else f"job exited with code {code}")
    if job.log is None:
        return what
    message = ""
    with contextlib.suppress(OSError):
        with open(job.log, "rb") as f:
            f.seek(job.offset)
            for line in f.read().decode(errors="replace").splitlines():
                if (found := ERROR_LINE.match(line.strip())):
                    message = found.group(1)
    return f"{what} (log {job.log})" + (f": {message}" if message else "")


def job_executor(out: Path, command: Callable[[Run], list[str]], slots: list[dict[str, str]], *,
                 logs: bool = True, say: Callable[[str], None] = lambda msg: None
                 ) -> Callable[[list[Run]], Iterator[tuple[Run, Outcome]]]:
    """:func:`eevact.train.study.run_study`'s executor for torchrun jobs: a job that ends
    with code 0 and its run finished gives the run's reports, any other end its
    :func:`job_error` line."""
    def execute(todo: list[Run]) -> Iterator[tuple[Run, Outcome]]:
        jobs = run_jobs(todo, command, slots, logs=out / LOGS_DIR if logs else None, say=say)
        with contextlib.closing(jobs):
            for job in jobs:
                run_dir = out / RUNS_DIR / job.run.key
                if job.proc.returncode != 0:
                    yield job.run, job_error(job)
                elif run_finished(run_dir, job.run.readouts):
                    yield job.run, finished_reports(run_dir, job.run.readouts)
                else:
                    yield job.run, f"job exited with code 0 but {run_dir} holds no finished run (log {job.log})"
    return execute
