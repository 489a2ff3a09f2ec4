"""A study's runs as torchrun jobs (eevact.train.study_jobs) give the study of one process.

What equality holds, and what is checked:

* Rows trained in parallel processes (``--parallel 2``: each run a one-process torchrun
  job, two at once) are the same computation as the sequential study's (same settings,
  seed, thread count, code): every file the study writes is byte for byte the sequential
  one's (study.json, table.md, table.json, the figures' PNG, which matplotlib's Agg writes
  deterministically, and every run's spec.json and eval-<readout>.json), and every
  model.pt holds the same weights, config and metadata (its bytes differ: torch.save names
  the zip's entries after the temporary file eevact.atomic writes). train_log.json is
  equal but for its timings.
* A row over 2 ranks (``--nproc-per-node 2``) is not the one-process computation and is
  not expected to equal it: DDP doubles the global batch and keeps per-process batch-norm
  statistics (docs/training.md). What the project guarantees is that a torchrun training
  is the averaged-gradient computation of its shares (tests/test_distributed.py) and is
  deterministic at a fixed process count. So the study over 2 ranks is checked against
  that: its model.pt is, bit for bit, the one ``torchrun --nproc-per-node 2 -m eevact.train``
  writes for the row's settings; its rows and runs are the sequential study's (names,
  keys, parameters); and its table, figures and reports are, byte for byte, what the
  sequential study writes when it evaluates those same model.pt files in one process.
* A job array (``--list``, ``--index``, ``--row``, ``--collect``) writes the sequential
  study's files byte for byte.

Every study here runs from a folder of its own with ``--out out``: a report names the
model it evaluated by its path, so two studies' files compare byte for byte only when
they name the same path.
"""
import contextlib
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))
from test_interrupts import check_interrupted, check_whole, command  # noqa: E402
from test_study import MINI_STUDY, write_study  # noqa: E402

from eevact.cli import main  # noqa: E402
from eevact.train.network import load_checkpoint  # noqa: E402

#: files whose bytes are not the point: logs, zips named after their temporary file, timings
NOT_BYTES = ("model.pt", "train_state.pt", "train_log.json")
TIMINGS = ("seconds", "samples_per_s")
#: safety bound (seconds) of a subprocess here; none comes near it
BOUND_S = 600


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from eevact.eventdata.synth import generate

    root = tmp_path_factory.mktemp("jobs")
    data = generate(root / "data", seed=3, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(2_100_000, 2_500_000), frame_size=16)
    return root, data, write_study(root / "cfg", MINI_STUDY)


def study(setup, name: str, *flags: str, config: Path | None = None) -> tuple[int, Path]:
    """``eevact study`` on the mini study (one thread per process) from the folder
    ``root/name``; returns its exit code and ``root/name/out``."""
    root, data, study_file = setup
    folder = root / name
    folder.mkdir(exist_ok=True)
    with contextlib.chdir(folder):
        code = main(["study", "--config", str(config or study_file), "--data", str(data), "--out", "out",
                     "--threads", "1", *flags])
    return code, folder / "out"


def written(out: Path) -> dict[str, bytes]:
    """The bytes of every file the study wrote, but for logs and :data:`NOT_BYTES`."""
    return {p.relative_to(out).as_posix(): p.read_bytes() for p in sorted(out.rglob("*"))
            if p.is_file() and p.name not in NOT_BYTES and p.relative_to(out).parts[0] != "logs"}


def checkpoint(path: Path) -> dict:
    return load_checkpoint(path)[1]


def same_checkpoint(a: Path, b: Path) -> None:
    ca, cb = checkpoint(a), checkpoint(b)
    assert ca.keys() == cb.keys() and ca["state_dict"].keys() == cb["state_dict"].keys()
    for name, tensor in ca["state_dict"].items():
        assert torch.equal(tensor, cb["state_dict"][name]), (a, name)
    assert {k: v for k, v in ca.items() if k != "state_dict"} == {k: v for k, v in cb.items() if k != "state_dict"}


def train_log(run: Path) -> list[dict]:
    return [{k: v for k, v in e.items() if k not in TIMINGS} for e in json.loads((run / "train_log.json").read_text())]


def run_dirs(out: Path) -> list[Path]:
    return sorted((out / "runs").iterdir())


@pytest.fixture(scope="module")
def sequential(setup):
    code, out = study(setup, "sequential", "--quiet")
    assert code == 0
    return out


@pytest.fixture(scope="module")
def parallel(setup, sequential):
    root = setup[0]
    stderr = root / "parallel.err"
    with open(stderr, "w") as err, contextlib.redirect_stderr(err):
        code, out = study(setup, "parallel", "--parallel", "2")
    assert code == 0, stderr.read_text()
    return out, stderr.read_text()


@pytest.fixture(scope="module")
def ranks(setup, sequential):
    code, out = study(setup, "ranks", "--parallel", "2", "--nproc-per-node", "2", "--quiet")
    assert code == 0, [p.read_text()[-3000:] for p in (out / "logs").iterdir()]
    return out


def test_rows_in_parallel_processes_write_the_sequential_study(sequential, parallel):
    out, stderr = parallel
    assert written(out) == written(sequential)
    assert [p.name for p in run_dirs(out)] == [p.name for p in run_dirs(sequential)]
    for run, alone in zip(run_dirs(out), run_dirs(sequential)):
        same_checkpoint(run / "model.pt", alone / "model.pt")
        assert train_log(run) == train_log(alone)
    # two jobs at once: both started before the first ended, each a torchrun job with its log
    events = re.findall(r"run (\w+): .*\(log out/logs/\1\.log\)|run (\w+) \(.*\) done", stderr)
    assert [bool(started) for started, _ in events] == [True, True, False, False], stderr
    for run in run_dirs(out):
        header = (out / "logs" / f"{run.name}.log").read_text().splitlines()[0]
        assert "torch.distributed.run --nproc-per-node 1 --standalone -m eevact study" in header
        assert header.endswith(f"--row {run.name}")


def bounded(cmd: list[str], **kwargs) -> subprocess.CompletedProcess:
    """``cmd`` in a session of its own, killed whole (and the test failed) after BOUND_S."""
    with subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                          start_new_session=True, **kwargs) as proc:
        try:
            output, _ = proc.communicate(timeout=BOUND_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            pytest.fail(f"{cmd} still running after {BOUND_S} s:\n{proc.communicate()[0]}")
    return subprocess.CompletedProcess(cmd, proc.returncode, output)


def test_a_row_over_two_ranks_is_the_torchrun_training_of_that_row(setup, sequential, ranks):
    root, data, study_file = setup
    tables = [json.loads((out / "table.json").read_text())["rows"] for out in (sequential, ranks)]
    same = ("name", "network", "loss", "readout", "config", "run", "status", "params_m")
    assert [{k: r[k] for k in same} for r in tables[1]] == [{k: r[k] for k in same} for r in tables[0]]
    assert (ranks / "study.json").read_bytes() == (sequential / "study.json").read_bytes()
    for run in run_dirs(ranks):
        metadata = checkpoint(run / "model.pt")["metadata"]
        assert (metadata["world_size"], metadata["global_batch_size"]) == (2, 12)
        assert [e["samples_per_rank"] for e in train_log(run)] == [[6, 6]]
    # the CEM run is `eevact train` of the row's settings over 2 ranks, bit for bit
    cem = next(r["run"] for r in tables[1] if r["loss"] == "CEM")
    spec = json.loads((ranks / "runs" / cem / "spec.json").read_text())
    assert spec["train"] == {"loss": "cem", "epochs": 1, "batch_size": 6, "lr": 0.01, "crop_ms": 200}
    assert spec["encoding"]["bin_us"] == 20000 and (spec["preset"], spec["seed"]) == ("tiny", 0)
    done = bounded([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--standalone",
                    "-m", "eevact.train", "--data", str(data), "--out", str(root / "train2"),
                    "--config", str(study_file.parent / "rows" / "tiny.toml"), "--preset", "tiny", "--seed", "0",
                    "--loss", "cem", "--epochs", "1", "--batch-size", "6", "--lr", "0.01", "--crop-ms", "200",
                    "--bin-ms", "20", "--device", "cpu", "--threads", "1", "--quiet"])
    assert done.returncode == 0, done.stdout
    same_checkpoint(ranks / "runs" / cem / "model.pt", root / "train2" / "model.pt")


def test_a_study_over_two_ranks_writes_the_evaluation_of_its_models(setup, ranks):
    # the sequential study, given the same model.pt files without their reports, evaluates
    # them in this process and writes the same reports, table and figures
    again = setup[0] / "evaluated" / "out"
    shutil.copytree(ranks / "runs", again / "runs")
    for report in again.glob("runs/*/eval-*.json"):
        report.unlink()
    trained = {p: p.stat().st_mtime_ns for p in again.rglob("*") if p.name in NOT_BYTES}
    code, out = study(setup, "evaluated", "--quiet")
    assert code == 0 and out == again
    assert written(out) == written(ranks)
    assert {p: p.stat().st_mtime_ns for p in trained} == trained        # nothing trained again


def test_a_job_array_writes_the_sequential_study(setup, sequential, capsys):
    keys = [r["run"] for r in json.loads((sequential / "table.json").read_text())["rows"]]
    keys = list(dict.fromkeys(keys))
    capsys.readouterr()
    assert study(setup, "array", "--list")[0] == 0
    assert capsys.readouterr().out.splitlines() == [
        f"{keys[0]}\tTiny PLIF (CEM, Avg. Mem.); Tiny PLIF (CEM, Last Mem.)", f"{keys[1]}\tTiny PLIF, TET"]
    # task 0 in this process: it writes its run folder and nothing else
    code, out = study(setup, "array", "--index", "0", "--quiet")
    assert code == 0 and sorted(p.name for p in out.iterdir()) == ["runs"]
    assert capsys.readouterr().out == f"{keys[0]}: Tiny PLIF (CEM, Avg. Mem.); Tiny PLIF (CEM, Last Mem.) -> out/runs/{keys[0]}\n"
    # collecting before the last task: the table so far, exit 1 naming the unfinished row
    assert study(setup, "array", "--collect", "--quiet")[0] == 1
    assert "not finished: Tiny PLIF, TET" in capsys.readouterr().err
    assert [r["status"] for r in json.loads((out / "table.json").read_text())["rows"]] == ["done", "done", "pending"]
    # task 1 by row name, as a torchrun job of its own in the foreground
    assert study(setup, "array", "--row", "Tiny PLIF, TET", "--nproc-per-node", "1", "--quiet")[0] == 0
    assert not (out / "logs").exists()
    assert study(setup, "array", "--collect", "--quiet")[0] == 0
    assert written(out) == written(sequential)
    for run, alone in zip(run_dirs(out), run_dirs(sequential)):
        same_checkpoint(run / "model.pt", alone / "model.pt")
    # a finished run is not done again
    assert study(setup, "array", "--index", "1")[0] == 0
    assert f"run {keys[1]} (Tiny PLIF, TET) is finished: nothing to do" in capsys.readouterr().err


@pytest.mark.parametrize("flags, message", [
    (["--row", "nope"], "no row or run key 'nope' in the study (rows: Tiny PLIF (CEM, Avg. Mem.); "),
    (["--index", "2"], "run index 2 is out of range: the study has 2 run(s), numbered 0 to 1"),
    (["--index", "-1"], "--index must be non-negative, got -1"),
    (["--row", "Tiny PLIF, TET", "--index", "0"], "--row and --index exclude each other"),
    (["--list", "--collect"], "--list and --collect exclude each other"),
    (["--collect", "--parallel", "2"], "--parallel goes with a study or with --row/--index, not with --collect"),
    (["--collect", "--max-runs", "1"], "--max-runs goes with a study, not with --collect"),
    (["--row", "Tiny PLIF, TET", "--parallel", "2"], "--row does one run: --parallel 2 has nothing to run at once"),
    (["--parallel", "0"], "--parallel must be a positive integer"),
    (["--parallel", "2", "--devices", "0,1"], "--parallel and --devices exclude each other"),
    (["--devices", "0,1", "--device", "cpu"], "--device cpu contradicts it"),
    (["--devices", "0,gpu1"], "'gpu1' is not a CUDA device"),
    (["--devices", "0,cuda:0"], "names a device twice"),
    (["--nproc-per-node", "two"], "--nproc-per-node must be a positive integer or gpu, got 'two'"),
    (["--nnodes", "2", "--index", "0"], "--nnodes 2 needs a rendezvous: --rdzv-endpoint HOST:PORT"),
    (["--nnodes", "2", "--rdzv-endpoint", "head:29500"], "a job over several nodes runs one row per call"),
    (["--rdzv-id", "7", "--index", "0"], "--rdzv-id goes with --rdzv-endpoint"),
])
def test_bad_flags_are_one_line_exit_2_and_write_nothing(setup, capsys, flags, message):
    capsys.readouterr()
    code, out = study(setup, "bad", *flags)
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("eevact: error: ") and err.count("\n") == 1, err
    assert message in err
    assert not out.exists()


def test_a_failed_job_is_named_with_its_exit_code_and_log_and_the_other_rows_stay(setup, parallel, capsys):
    root, _, study_file = setup
    shutil.copytree(parallel[0], root / "failing" / "out")
    broken = study_file.parent / "broken.toml"
    broken.write_text(MINI_STUDY + '[[row]]\nconfig = "rows/tiny.toml"\nname = "Broken"\n[row.train]\nlr = -1.0\n')
    before = {p: p.read_bytes() for p in (root / "failing" / "out" / "runs").rglob("*") if p.is_file()}
    capsys.readouterr()
    code, out = study(setup, "failing", "--parallel", "2", "--quiet", config=broken)
    err = capsys.readouterr().err
    state = json.loads((out / "study.json").read_text())
    (key,) = [k for k, r in state["runs"].items() if r["rows"] == ["Broken"]]
    line = (f"job exited with code 1 (log out/logs/{key}.log): learning rate must be a positive number, "
            "got -1.0")
    assert code == 1 and f"failed: Broken: {line}\n" in err, err
    assert state["runs"][key] == {"rows": ["Broken"], "readouts": ["mean"], "status": "failed", "error": line}
    assert {p: p.read_bytes() for p in before} == before
    rows = json.loads((out / "table.json").read_text())["rows"]
    assert [r["status"] for r in rows] == ["done", "done", "done", "pending"]
    assert "Pending rows: Broken." in (out / "table.md").read_text()


def _live(needle: str) -> set[int]:
    """Live (not zombie) processes whose command line holds ``needle``."""
    out = set()
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
            state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if needle in cmdline and state != "Z":
            out.add(int(pid))
    return out


def test_ctrl_c_stops_every_job_and_leaves_whole_run_folders(setup, tmp_path):
    _, data, study_file = setup
    long = study_file.parent / "long.toml"
    long.write_text(MINI_STUDY.replace("epochs = 1\n", "epochs = 100000\n"))
    out = tmp_path / "out"
    argv = ["study", "--config", str(long), "--data", str(data), "--out", str(out), "--threads", "1",
            "--parallel", "2", "--nproc-per-node", "2"]
    with command(argv) as cmd:
        cmd.wait_for(lambda err: err.count("(log ") == 2, "the two jobs' start")
        logs = [out / "logs" / name for name in re.findall(r"\(log .*/logs/(\w+\.log)\)", cmd.stderr)]
        deadline = time.monotonic() + BOUND_S
        # the event: both jobs have finished an epoch (their logs say so); a safety bound only
        while not all(re.search(r"epoch 1/100000: loss [^\r\n]*\n", p.read_text(errors="replace")) for p in logs):
            assert time.monotonic() < deadline and cmd.proc.poll() is None, cmd.stderr
            time.sleep(0.2)
        assert len(_live(str(out))) == 1 + 2 * 3        # this study, 2 x (torchrun + 2 ranks)
        code, left = cmd.interrupt(signal.SIGINT)
        check_interrupted(code, left, cmd.stderr, signal.SIGINT, [r"run \w+: .* \(log .*\)"])
    assert _live(str(out)) == set()
    for run in run_dirs(out):
        files = check_whole(run)
        assert sorted(files) == ["spec.json", "train_log.json", "train_state.pt"]
        assert json.loads(files["train_log.json"].read_text())[0]["epoch"] == 1
    for log in logs:
        assert "eevact: interrupted" in log.read_text()     # the ranks stopped as train stops


def test_device_slots_and_torchrun_options(monkeypatch):
    """The GPU side without a GPU: slots of --nproc-per-node devices, mapped through the
    caller's CUDA_VISIBLE_DEVICES, and the torchrun options a job gets."""
    from eevact.errors import InputError
    from eevact.train.study_jobs import Torchrun, device_slots, parse_devices

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 4)
    devices = parse_devices("cuda:1,2,3,cuda:0")
    assert devices == [1, 2, 3, 0]
    assert device_slots(devices, 2, environ={}) == [{"CUDA_VISIBLE_DEVICES": "1,2"}, {"CUDA_VISIBLE_DEVICES": "3,0"}]
    # a scheduler's CUDA_VISIBLE_DEVICES: the indices are among the devices it leaves visible
    assert device_slots(devices, 1, environ={"CUDA_VISIBLE_DEVICES": "4,5,6,7"}) == [
        {"CUDA_VISIBLE_DEVICES": d} for d in ("5", "6", "7", "4")]
    with pytest.raises(InputError, match="do not divide into jobs of --nproc-per-node 3"):
        device_slots(devices, 3, environ={})
    with pytest.raises(InputError, match="no device 4"):
        device_slots([4], 1, environ={})
    head = [sys.executable, "-m", "torch.distributed.run", "--nproc-per-node"]
    assert Torchrun().argv() == [*head, "1", "--standalone"]
    assert Torchrun("gpu", "2", "head:29500", "42").argv() == [
        *head, "gpu", "--nnodes", "2", "--rdzv-backend", "c10d", "--rdzv-endpoint", "head:29500", "--rdzv-id", "42"]
