"""Ctrl-C and SIGTERM during the long commands other than ``verify`` and ``stream``
(tests/test_verify.py, tests/test_stream.py): ``train``, ``finetune``, ``report`` and
``evaluate-streams``, each run as a user runs it (``python -m eevact ...`` in a session of
its own, SIGINT at its default as in a terminal's foreground job; a shell's background job
would inherit it ignored and prove nothing) and signalled as a terminal signals it (the
whole process group) once it is demonstrably mid-work: an event read from its stderr pipe
(a finished epoch's line, a progress bar's count), never a sleep. Then: exit 130 (SIGINT)
or 143 (SIGTERM); on stderr, besides the command's own progress bars and log lines,
exactly the one line ``eevact: interrupted``, last, and no traceback or warning; no
process of the group left; in the output folder only files that were complete before the
signal (or written whole on the way out), each readable, and no temporary file
(eevact/atomic.py's ``.NAME.XXXX.tmp``, a stream's ``.readout.bin``)."""
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_verify import _group  # noqa: E402  (live processes of a process group)

ROOT = Path(__file__).resolve().parents[1]
#: the committed tiny PLIF (dense fusion), trained on the synthetic benchmark's encoding
MODEL = next((ROOT / "docs/results/integer-tiny/models").glob("e8d0f976*/model.pt"))
#: a small network for `train` (its epochs take a second or so)
NETWORK = {"common": 2, "ventral": [4, 4, 6, 6], "dorsal": [2, 3, 3, 2], "fusion": 16}
#: levels calibrate-trigger chose for MODEL on this data (measured); the test does not
#: depend on them, only on the readout being a trigger
TRIGGER = {"vth_early": 490, "vth_mean": 33061, "M_rest": 0, "evidence_steps": 0,
           "rule": {"rest_steps": 250, "top_k": 5}}
#: safety bounds only (seconds): the work before the awaited event (start-up, a first epoch
#: or grid point) on a loaded machine, and the exit after the signal
EVENT_BOUND_S, EXIT_BOUND_S = 300.0, 120.0
INTERRUPTED = "eevact: interrupted"
#: a tqdm progress-bar state: "desc:  40%|####  | 2/5 [...]" or "desc: 150step [...]"
PROGRESS = re.compile(r".*?: +(\d+%\|[^|]*\| *\d+/\d+|\d+(\.\d+)?[a-z]*) \[[^\]]*\]")


@pytest.fixture(scope="module")
def inputs(tmp_path_factory):
    """A small synthetic dataset (12 training and 12 test recordings in MODEL's encoding),
    a stream folder with two test streams (``short``, 10 s, and ``long``, 120 s, taken from
    two generated folders), a trigger made of MODEL, and a TOML with a small network."""
    from eevact.deploy.artifact import write_artifact
    from eevact.eventdata.streams import generate_streams
    from eevact.eventdata.synth import generate
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.trigger.calibrate import apply_trigger

    root = tmp_path_factory.mktemp("interrupts")
    data = generate(root / "data", seed=3, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(400_000, 500_000))
    streams = root / "streams"
    (streams / "streams").mkdir(parents=True)
    entries = []
    for name, seconds in (("short", 10.0), ("long", 120.0)):
        made = generate_streams(root / f"made-{name}", seed=1, n_subjects=2, test_subjects=1,
                                duration_s=seconds)
        meta = json.loads((made / "streams.json").read_text())
        (test,) = [e for e in meta["streams"] if e["split"] == "test"]
        for key, suffix in (("path", ".npy"), ("segments", ".segments.csv")):
            shutil.copyfile(made / test[key], streams / "streams" / f"{name}{suffix}")
            test[key] = f"streams/{name}{suffix}"
        entries.append(test)
    meta = {k: v for k, v in meta.items() if k != "generator"}  # two generators' streams
    (streams / "streams.json").write_text(json.dumps({**meta, "streams": entries}))
    net, _ = quantize_checkpoint(MODEL)
    apply_trigger(net, TRIGGER)
    trigger = write_artifact(root / "trig.h5", net, report=None)
    config = root / "small.toml"
    config.write_text("[network]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in NETWORK.items()))
    return {"data": data, "streams": streams, "trigger": trigger, "config": config}


# --- running a command as a terminal does ------------------------------------------------------

class Command:
    """``python -m eevact ARGV`` in a session (process group) of its own with SIGINT at its
    default, its stderr read into :attr:`stderr` as it comes."""

    def __init__(self, argv: list[str]):
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "eevact", *argv], stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True,
            env={**os.environ, "OMP_NUM_THREADS": "1"},
            # a shell's background job inherits SIGINT ignored; a terminal's has it default
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self._err, self._closed = bytearray(), False
        self._changed = threading.Condition()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        while chunk := os.read(self.proc.stderr.fileno(), 65536):
            with self._changed:
                self._err += chunk
                self._changed.notify_all()
        with self._changed:
            self._closed = True  # every process holding the pipe has ended
            self._changed.notify_all()

    @property
    def stderr(self) -> str:
        with self._changed:
            return self._err.decode(errors="replace")

    def wait_for(self, seen, what: str) -> None:
        """Waits until ``seen(stderr)`` holds (the event), failing if the command ends first."""
        with self._changed:
            self._changed.wait_for(lambda: self._closed or seen(self._err.decode(errors="replace")),
                                   timeout=EVENT_BOUND_S)
        assert seen(self.stderr), f"{what} did not happen (exit {self.proc.poll()}):\n{self.stderr}"

    def interrupt(self, signum: int) -> tuple[int, set[int]]:
        """Sends ``signum`` to the group; returns the exit code and what is left of the group
        once it has emptied (or after the safety bound)."""
        os.killpg(self.proc.pid, signum)
        code = self.proc.wait(timeout=EXIT_BOUND_S)
        deadline = time.monotonic() + EXIT_BOUND_S
        while (left := _group(self.proc.pid)) and time.monotonic() < deadline:
            time.sleep(0.05)  # e.g. multiprocessing's resource tracker, ending after its pipe
        self._reader.join(timeout=EXIT_BOUND_S)
        return code, left

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait()
        self.proc.stderr.close()


@contextlib.contextmanager
def command(argv: list[str]):
    cmd = Command(argv)
    try:
        yield cmd
    finally:
        cmd.close()


def check_interrupted(code: int, left: set[int], stderr: str, signum: int, log_lines=()) -> None:
    """Exit 130/143, nothing of the group left, and on stderr only progress-bar states, the
    command's own log lines (regexes ``log_lines``) and, last and once, ``eevact:
    interrupted``."""
    assert code == 128 + signum, stderr
    assert left == set(), (left, stderr)
    lines = [part.strip() for part in re.split(r"[\r\n]", stderr)
             if part.strip() and not PROGRESS.fullmatch(part.strip())]
    assert lines and lines[-1] == INTERRUPTED, stderr
    others = [line for line in lines[:-1] if not any(re.fullmatch(p, line) for p in log_lines)]
    assert others == [], stderr  # no traceback, warning or second message


def files_under(folder: Path) -> dict[str, Path]:
    """Every file below ``folder`` (hidden ones included) by its relative path."""
    return {p.relative_to(folder).as_posix(): p for p in sorted(folder.rglob("*")) if p.is_file()}


def _is_temporary(name: str) -> bool:
    # eevact.atomic: ".<name>.<random>.tmp"; synth: ".<name>.tmp-<hex>"; stream: ".readout.bin"
    return name.endswith(".tmp") or ".tmp-" in name or name == ".readout.bin"


def check_whole(folder: Path) -> dict[str, Path]:
    """No temporary file below ``folder`` and every file there readable as what its name
    says (JSON, JSON lines, npz, torch, PNG); returns :func:`files_under`."""
    from PIL import Image

    files = files_under(folder)
    temporary = [name for name in files if _is_temporary(Path(name).name)]
    assert temporary == [], temporary
    for name, path in files.items():
        if name.endswith(".json"):
            json.loads(path.read_text())
        elif name.endswith(".jsonl"):
            for line in path.read_text().splitlines(keepends=True):
                assert line.endswith("\n"), (name, line)
                json.loads(line)
        elif name.endswith(".npz"):
            with np.load(path) as npz:
                for key in npz.files:
                    npz[key]
        elif name.endswith(".pt"):
            torch.load(path, weights_only=False)
        elif name.endswith(".png"):
            with Image.open(path) as image:
                image.load()
        else:
            raise AssertionError(f"unexpected file {name}")
    return files


SIGNALS = pytest.mark.parametrize("signum", [signal.SIGINT], ids=["SIGINT"])
BOTH_SIGNALS = pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM],
                                       ids=["SIGINT", "SIGTERM"])


# --- train and finetune: interrupted after their first epoch ------------------------------------

#: train_model's log lines (train/training.py)
TRAIN_LOG = (r"(training|fine-tuning) .* on 12 recordings, 100000 epochs",
             r"epoch \d+/100000: loss .*")


def _first_epoch_done(stderr: str) -> bool:
    # the whole line: print() writes the text and its newline separately, and a signal
    # between the two would glue "eevact: interrupted" to the line
    return re.search(r"(^|[\r\n])epoch 1/100000: loss [^\r\n]*\n", stderr) is not None


def check_training_folder(run: Path) -> None:
    """train_state.pt and train_log.json of the finished epochs, both whole and consistent
    (the state is written first, then the log: at most one epoch apart), no model.pt."""
    files = check_whole(run)
    assert sorted(files) == ["train_log.json", "train_state.pt"]
    log = json.loads(files["train_log.json"].read_text())
    state = torch.load(files["train_state.pt"], weights_only=False)
    assert [e["epoch"] for e in log] == list(range(1, len(log) + 1)) and log
    assert state["epoch"] == len(state["history"]) in (len(log), len(log) + 1)
    assert state["history"][:len(log)] == log


@SIGNALS
def test_interrupted_train_keeps_its_finished_epochs_only(inputs, tmp_path, signum):
    run = tmp_path / "run"
    with command(["train", "--data", str(inputs["data"]), "--out", str(run),
                  "--config", str(inputs["config"]), "--epochs", "100000", "--crop-ms", "100",
                  "--batch-size", "4", "--threads", "1"]) as cmd:
        cmd.wait_for(_first_epoch_done, "train's first epoch")
        code, left = cmd.interrupt(signum)
        check_interrupted(code, left, cmd.stderr, signum, TRAIN_LOG)
    check_training_folder(run)


@BOTH_SIGNALS
def test_interrupted_finetune_keeps_its_finished_epochs_only(inputs, tmp_path, signum):
    run = tmp_path / "ft"
    with command(["finetune", str(MODEL), "--data", str(inputs["data"]), "--out", str(run),
                  "--weight-bits", "6", "--epochs", "100000", "--crop-ms", "100",
                  "--batch-size", "4", "--threads", "1"]) as cmd:
        cmd.wait_for(_first_epoch_done, "finetune's first epoch")
        code, left = cmd.interrupt(signum)
        check_interrupted(code, left, cmd.stderr, signum, TRAIN_LOG)
    check_training_folder(run)


# --- report: interrupted after its float row and a first grid point ------------------------------

def _points_done(stderr: str) -> tuple[int, int]:
    """(finished, total) of the report's progress bar's last state, (0, 0) before it."""
    found = re.findall(r"report: +\d+%\|[^|]*\| *(\d+)/(\d+) ", stderr)
    return tuple(map(int, found[-1])) if found else (0, 0)


def report_argv(inputs, out: Path, jobs: int) -> list[str]:
    # the default grid: dozens of points over 12 recordings, a minute or more of work
    return ["report", str(MODEL), "--data", str(inputs["data"]), "--out", str(out),
            "--jobs", str(jobs)]


def check_report_folder(out: Path) -> None:
    """Only the partial results of the finished points: the manifest, the float scores and
    one JSON row per finished point (the float row among them), every one whole; none of
    report.json/.md/.html or the plots."""
    files = check_whole(out)
    names = sorted(files)
    points = [n for n in names if re.fullmatch(r"\.report-partial/[0-9a-f]{20}\.json", n)]
    assert sorted(points + [".report-partial/float_scores.pt", ".report-partial/manifest.json"]) \
        == names, names
    assert len(points) >= 2, names  # the float row and at least the first point
    for name in points:
        assert "topk" in json.loads(files[name].read_text())  # a row, whole


@BOTH_SIGNALS
@pytest.mark.parametrize("jobs", [1, 2], ids=["one process", "two processes"])
def test_interrupted_report_keeps_its_finished_points_only(inputs, tmp_path, signum, jobs):
    """In one process, or over ``--jobs 2`` (a spawn ProcessPoolExecutor). Before
    analysis/report.py's workers ignored SIGINT and SIGTERM and its main process cancelled the
    points not started and killed them on any exception, SIGTERM killed the workers first
    and multiprocessing's resource tracker printed a "leaked semaphore objects" warning
    after "eevact: interrupted" (the two-process case failed), and on Ctrl-C the workers
    evaluated the whole remaining grid before the command exited (71 s against 17 s: not
    asserted, there is no speed-free way)."""
    out = tmp_path / "report"
    with command(report_argv(inputs, out, jobs=jobs)) as cmd:
        cmd.wait_for(lambda err: _points_done(err)[0] >= 2, "the report's first grid point")
        done, total = _points_done(cmd.stderr)
        assert done < total
        code, left = cmd.interrupt(signum)
        check_interrupted(code, left, cmd.stderr, signum)
    check_report_folder(out)


# --- evaluate-streams: interrupted in its second stream --------------------------------------------

def _second_stream_stepping(stderr: str) -> bool:
    """The second stream's progress bar (each starts at 0 steps) shows steps done."""
    counts = [int(n) for n in re.findall(r"stream \(reference\): (\d+)step", stderr)]
    starts = [i for i, n in enumerate(counts) if n == 0]
    return len(starts) >= 2 and any(n > 0 for n in counts[starts[1]:])


@BOTH_SIGNALS
def test_interrupted_evaluate_streams_leaves_whole_stream_outputs_and_no_summary(inputs, tmp_path,
                                                                                 signum):
    out = tmp_path / "eval"
    with command(["evaluate-streams", str(inputs["trigger"]), "--streams", str(inputs["streams"]),
                  "--out", str(out)]) as cmd:
        cmd.wait_for(_second_stream_stepping, "the second stream's first steps")
        code, left = cmd.interrupt(signum)
        check_interrupted(code, left, cmd.stderr, signum)
    files = check_whole(out)
    # each stream's own output (the interrupted one's written whole on the way out, as
    # `eevact stream` does); no streams.json / streams.md / latency.png
    assert sorted(files) == [f"{s}/{f}" for s in ("long", "short")
                             for f in ("readout.npz", "readout.png", "stream.json", "triggers.jsonl")]
    short = json.loads(files["short/stream.json"].read_text())
    long = json.loads(files["long/stream.json"].read_text())
    assert short["finished"] is True and short["steps"] == 5_000     # 10 s at 2 ms
    assert long["finished"] is False and 0 < long["steps"] < 60_000  # of 120 s
    with np.load(files["long/readout.npz"]) as npz:
        assert len(npz["t_us"]) == len(npz["v"]) == -(-long["steps"] // 10)  # every 10th step




def test_an_interrupt_before_a_bar_is_closed_still_gets_its_own_line(capsys):
    """The race the finetune test above met once in a full run: the signal arrived after a
    tqdm bar was drawn but before its ``with`` block could close it, so ``eevact:
    interrupted`` was written after the bar on the same line. The open bar is closed first."""
    import argparse

    from tqdm import tqdm

    from eevact.command import run

    def interrupted_while_a_bar_is_open(args):
        bar = tqdm(total=3, desc="epoch 2/9")  # drawn; the traceback keeps it (and it open)
        raise KeyboardInterrupt(bar)

    parser = argparse.ArgumentParser(prog="eevact")
    parser.set_defaults(func=interrupted_while_a_bar_is_open)
    assert run(parser, []) == 130
    err = capsys.readouterr().err
    assert "epoch 2/9" in err and err.endswith("\neevact: interrupted\n"), repr(err)
