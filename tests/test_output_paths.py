"""Output flags given a path that cannot be written: one ``eevact: error:`` line naming the
flag and the path, exit code 2, nothing written (eevact/paths.py, every command)."""
import subprocess
import sys
from pathlib import Path

import pytest

from eevact.atomic import write_text
from eevact.cli import main
from eevact.errors import InputError
from eevact.paths import check_output_dir, check_output_file

# (command line before the output flag, the flag, what it names: "dir" or "file"). The
# inputs need not exist: every command checks its outputs before it reads anything.
FLAGS = [
    (["data", "synth"], "--out", "dir"),
    (["data", "inspect", "{tmp}/dataset"], "--json", "file"),
    (["data", "convert", "{tmp}/dataset"], "--out", "dir"),
    (["train", "--data", "{tmp}/dataset"], "--out", "dir"),
    (["study", "--config", "{tmp}/study.toml", "--data", "{tmp}/dataset"], "--out", "dir"),
    (["study", "--config", "{tmp}/study.toml", "--dry-run"], "--json", "file"),
    (["export-lava", "{tmp}/model.pt"], "--out", "file"),
    (["export-lava", "{tmp}/model.pt", "--out", "{tmp}/net.h5"], "--report-json", "file"),
    (["verify", "{tmp}/net.h5", "--data", "{tmp}/dataset", "--samples", "1", "--steps", "1"],
     "--json", "file"),
    (["simulate", "{tmp}/net.h5", "--data", "{tmp}/dataset", "--backend", "reference"],
     "--out", "file"),
    (["evaluate", "{tmp}/model.pt", "--data", "{tmp}/dataset"], "--out", "dir"),
    (["report", "{tmp}/model.pt", "--data", "{tmp}/dataset"], "--out", "dir"),
]
IDS = [" ".join([a for a in head[:2] if not a.startswith(("-", "{"))] + [flag])
       for head, flag, _ in FLAGS]


def _tree(root: Path) -> dict:
    """Every path under ``root`` with its bytes (None for a folder)."""
    return {p.relative_to(root).as_posix(): (None if p.is_dir() else p.read_bytes())
            for p in sorted(root.rglob("*"))}


def _fails_naming(argv, tmp_path, capsys, *names) -> None:
    before = _tree(tmp_path)
    assert main(argv) == 2
    captured = capsys.readouterr()
    err = captured.err
    assert err.startswith("eevact: error: ") and err.endswith("\n") and err.count("\n") == 1, err
    for name in names:
        assert str(name) in err, (name, err)
    assert "Traceback" not in err and captured.out == ""
    assert _tree(tmp_path) == before  # nothing written, nothing replaced


@pytest.mark.parametrize("head, flag, kind", FLAGS, ids=IDS)
def test_output_of_the_wrong_kind_is_refused(head, flag, kind, tmp_path, capsys):
    # an output folder flag given an existing file, an output file flag an existing folder
    target = tmp_path / "taken"
    if kind == "dir":
        target.write_text("a file the command must not replace\n")
        expected = "exists and is not a directory"
    else:
        (target / "inside").mkdir(parents=True)
        expected = "is a directory, expected a file path"
    argv = [a.format(tmp=tmp_path) for a in head] + [flag, str(target)]
    _fails_naming(argv, tmp_path, capsys, flag, target, expected)


@pytest.mark.parametrize("head, flag, kind", FLAGS, ids=IDS)
def test_output_below_a_file_is_refused(head, flag, kind, tmp_path, capsys):
    blocker = tmp_path / "plain-file"
    blocker.write_text("not a folder\n")
    target = blocker / "sub" / ("out" if kind == "dir" else "out.json")
    argv = [a.format(tmp=tmp_path) for a in head] + [flag, str(target)]
    _fails_naming(argv, tmp_path, capsys, flag, target, f"{blocker} is not a directory")


@pytest.mark.parametrize("argv, name", [
    (["evaluate", "{tmp}/model.pt", "--data", "{tmp}/dataset", "--out", "{tmp}/out"], "eval.json"),
    (["train", "--data", "{tmp}/dataset", "--out", "{tmp}/out"], "model.pt"),
    (["report", "{tmp}/model.pt", "--data", "{tmp}/dataset", "--out", "{tmp}/out"], "report.md"),
])
def test_a_folder_in_place_of_a_file_the_command_writes_is_refused(argv, name, tmp_path, capsys):
    (tmp_path / "out" / name).mkdir(parents=True)
    _fails_naming([a.format(tmp=tmp_path) for a in argv], tmp_path, capsys,
                  "--out", tmp_path / "out" / name, "is a directory, expected a file path")


def test_evaluate_out_an_existing_file_exits_2_without_a_traceback(tmp_path):
    # the case, as a user runs it: the process's own stderr and exit code
    out = tmp_path / "results.txt"
    out.write_text("keep me\n")
    proc = subprocess.run([sys.executable, "-m", "eevact", "evaluate", str(tmp_path / "model.pt"),
                           "--data", str(tmp_path), "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stderr == f"eevact: error: --out {out} exists and is not a directory\n"
    assert out.read_text() == "keep me\n"


def test_check_helpers_accept_what_can_be_written(tmp_path):
    existing = tmp_path / "old.json"
    existing.write_text("{}")
    assert check_output_file(existing, "--json") == existing  # replaced later, atomically
    assert check_output_file(tmp_path / "new" / "deeper" / "x.json") == tmp_path / "new/deeper/x.json"
    assert check_output_dir(tmp_path, "--out") == tmp_path
    assert check_output_dir(str(tmp_path / "a" / "b"), "--out") == tmp_path / "a" / "b"
    assert _tree(tmp_path) == {"old.json": b"{}"}  # checking creates nothing


def test_atomic_write_refuses_a_folder_or_a_path_below_a_file(tmp_path):
    (tmp_path / "dir").mkdir()
    (tmp_path / "file").write_text("x")
    with pytest.raises(InputError, match="is a directory, expected a file path"):
        write_text(tmp_path / "dir", "text")
    with pytest.raises(InputError, match=f"{tmp_path / 'file'} is not a directory"):
        write_text(tmp_path / "file" / "a" / "b.json", "text")
    assert _tree(tmp_path) == {"dir": None, "file": b"x"}


# --- an output that would replace one of the command's inputs ----------------------------------
# (command line with {tmp} for the test's folder, the flag, the output path it names, the
# input's name in the message, the input's path). Every input here exists, with contents the
# test checks are left as they were. The artifact, model and netx inputs are stand-ins: every
# command refuses the output before it opens any input.
SAME_AS_INPUT = [
    # the case: calibrate-trigger's output is its own input
    (["calibrate-trigger", "{tmp}/trig.h5", "--data", "{tmp}/dataset", "--out", "{tmp}/trig.h5"],
     "--out", "{tmp}/trig.h5", "ARTIFACT", "{tmp}/trig.h5"),
    # ... or its plot lands on the dataset's index
    (["calibrate-trigger", "{tmp}/trig.h5", "--data", "{tmp}/dataset", "--out",
      "{tmp}/dataset/dataset.json"], "--out", "{tmp}/dataset/dataset.json", "--data",
     "{tmp}/dataset/dataset.json"),
    (["export-lava", "{tmp}/model.pt", "--out", "{tmp}/model.pt"], "--out", "{tmp}/model.pt",
     "MODEL", "{tmp}/model.pt"),
    (["export-lava", "{tmp}/model.pt", "--out", "{tmp}/net.h5", "--report-json", "{tmp}/net.h5"],
     "--report-json", "{tmp}/net.h5", "--out", "{tmp}/net.h5"),
    (["export-nir", "{tmp}/model.pt", "--out", "{tmp}/model.pt"], "--out", "{tmp}/model.pt",
     "MODEL", "{tmp}/model.pt"),
    (["import-netx", "{tmp}/net.net", "--out", "{tmp}/net.net"], "--out", "{tmp}/net.net",
     "NET", "{tmp}/net.net"),
    (["resources", "{tmp}/trig.h5", "--json", "{tmp}/trig.h5"], "--json", "{tmp}/trig.h5",
     "ARTIFACT", "{tmp}/trig.h5"),
    (["verify", "{tmp}/trig.h5", "--data", "{tmp}/dataset", "--samples", "1", "--steps", "1",
      "--json", "{tmp}/dataset/index.csv"], "--json", "{tmp}/dataset/index.csv", "--data",
     "{tmp}/dataset/index.csv"),
    (["simulate", "{tmp}/trig.h5", "--data", "{tmp}/dataset", "--backend", "reference", "--out",
      "{tmp}/trig.h5"],
     "--out", "{tmp}/trig.h5", "FILE", "{tmp}/trig.h5"),
    # a fine-tuned model written over the one it starts from
    (["finetune", "{tmp}/run/model.pt", "--data", "{tmp}/dataset", "--out", "{tmp}/run"],
     "--out", "{tmp}/run", "MODEL", "{tmp}/run/model.pt"),
    (["train", "--data", "{tmp}/dataset", "--config", "{tmp}/run/model.pt", "--out", "{tmp}/run"],
     "--out", "{tmp}/run", "--config", "{tmp}/run/model.pt"),
    (["evaluate", "{tmp}/run/eval.json", "--data", "{tmp}/dataset", "--out", "{tmp}/run"],
     "--out", "{tmp}/run", "MODEL", "{tmp}/run/eval.json"),
    (["report", "{tmp}/run/report.json", "--data", "{tmp}/dataset", "--out", "{tmp}/run"],
     "--out", "{tmp}/run", "MODEL", "{tmp}/run/report.json"),
    (["study", "--config", "{tmp}/study.toml", "--dry-run", "--json", "{tmp}/study.toml"],
     "--json", "{tmp}/study.toml", "--config", "{tmp}/study.toml"),
    # a stream folder's own index is named like evaluate-streams' summary
    (["evaluate-streams", "{tmp}/trig.h5", "--streams", "{tmp}/streams", "--out", "{tmp}/streams"],
     "--out", "{tmp}/streams", "--streams", "{tmp}/streams/streams.json"),
    (["stream", "{tmp}/trig.h5", "--events", "{tmp}/run/readout.npz", "--out", "{tmp}/run"],
     "--out", "{tmp}/run", "--events", "{tmp}/run/readout.npz"),
    # a folder read whole: nothing is written inside it
    (["data", "convert", "{tmp}/dataset", "--out", "{tmp}/dataset"], "--out", "{tmp}/dataset",
     "DIR", "{tmp}/dataset"),
    (["data", "convert", "{tmp}/dataset", "--out", "{tmp}/dataset/npy"], "--out",
     "{tmp}/dataset/npy", "DIR", "{tmp}/dataset"),
    (["data", "inspect", "{tmp}/dataset", "--json", "{tmp}/dataset/inspect.json"], "--json",
     "{tmp}/dataset/inspect.json", "DIR", "{tmp}/dataset"),
]
INPUT_FILES = ["trig.h5", "model.pt", "net.h5", "net.net", "study.toml", "dataset/index.csv",
               "dataset/dataset.json", "run/model.pt", "run/eval.json", "run/report.json",
               "run/readout.npz", "streams/streams.json"]


@pytest.mark.parametrize("argv, flag, out, name, source", SAME_AS_INPUT,
                         ids=[" ".join(a for a in c[0][:2] if not a.startswith("{")) + " " + c[1]
                              + " = " + c[3] + " " + c[4].split("}/")[1] for c in SAME_AS_INPUT])
def test_an_output_that_would_replace_an_input_is_refused(argv, flag, out, name, source,
                                                          tmp_path, capsys):
    for rel in INPUT_FILES:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(f"input {rel}\n")
    fill = lambda a: a.format(tmp=tmp_path)  # noqa: E731
    _fails_naming([fill(a) for a in argv], tmp_path, capsys, f"{flag} {fill(out)}",
                  f"the input {name} {fill(source)}", "write the output elsewhere")


def test_an_input_reached_through_a_link_is_the_same_file(tmp_path, capsys):
    (tmp_path / "trig.h5").write_text("input\n")
    (tmp_path / "alias.h5").symlink_to(tmp_path / "trig.h5")
    _fails_naming(["calibrate-trigger", str(tmp_path / "trig.h5"), "--data", str(tmp_path / "d"),
                   "--out", str(tmp_path / "alias.h5")], tmp_path, capsys,
                  f"--out {tmp_path / 'alias.h5'} would replace the input ARTIFACT")


def test_outputs_beside_or_below_an_input_are_allowed(tmp_path):
    # the common layouts: the export beside its model, a run folder inside the dataset
    (tmp_path / "run").mkdir()
    model = tmp_path / "run" / "model.pt"
    model.write_text("model\n")
    inputs = [("MODEL", model), ("--data", tmp_path / "data" / "index.csv")]
    assert check_output_file(tmp_path / "run" / "net.h5", "--out", inputs=inputs)
    assert check_output_dir(tmp_path / "data" / "run", "--out", files=("model.pt",), inputs=inputs)
    assert check_output_dir(tmp_path / "run" / "ft", "--out", files=("model.pt",), inputs=inputs)


def test_recorded_paths_are_relative_to_the_working_directory(tmp_path, monkeypatch):
    # what reports, models and study tables record: no machine's folder for what lies below
    # the working directory, the absolute path for what does not
    from eevact.paths import recorded_path
    (tmp_path / "work" / "data").mkdir(parents=True)
    monkeypatch.chdir(tmp_path / "work")
    assert recorded_path("data/synth") == "data/synth"
    assert recorded_path(tmp_path / "work" / "data" / "x.pt") == "data/x.pt"
    assert recorded_path(tmp_path / "elsewhere.h5") == str(tmp_path / "elsewhere.h5")
