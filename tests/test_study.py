"""Studies: the study file, shared runs, Table I (markdown + JSON), figures, resuming, dry runs."""
import json
import os
from pathlib import Path

import pytest

from eevact.errors import InputError
from eevact.train.study import format_number, load_study

REPO = Path(__file__).resolve().parents[1]
#: Table I's parameter counts (M) of the ten rows at `paper` size.
TABLE_I_PARAMS_M = (1.31, 2.49, 4.46, 1.32, 2.50, 4.47, 4.46, 4.46, 4.46, 4.46)

# A tiny network: the synthetic frames are 16x16, one epoch of 200 ms crops.
ROW_FILE = """
name = "Tiny PLIF"
[network]
common = 2
ventral = [4, 4, 6, 6]
dorsal = [2, 3, 3, 2]
fusion = 8
[train]
loss = "cem"
"""


def write_study(folder: Path, text: str, row_file: str = ROW_FILE) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "rows").mkdir(exist_ok=True)
    (folder / "rows" / "tiny.toml").write_text(row_file)
    path = folder / "study.toml"
    path.write_text(text)
    return path


MINI_STUDY = """
name = "mini"
title = "Mini study"
preset = "tiny"
[train]
epochs = 1
batch_size = 6
crop_ms = 200
[encoding]
bin_us = 20000          # 2.1-2.5 s recordings in ~110 steps: all five table times reached

[[row]]
config = "rows/tiny.toml"
[[row]]
config = "rows/tiny.toml"
[row.eval]
readout = "last"
[[row]]
config = "rows/tiny.toml"
name = "Tiny PLIF, TET"
[row.train]
loss = "tet"
tet_every = 5

[[figure]]
name = "readouts"
title = "Mean vs last"
rows = ["Tiny PLIF (CEM, Avg. Mem.)", "Tiny PLIF (CEM, Last Mem.)"]
k = 3
"""


# --- the study file ------------------------------------------------------------------------

def test_format_number():
    assert [format_number(v, 2) for v in (1.3178, 0.0013, 0.0, None)] == ["1.32", "0.0013", "0.00", "-"]
    assert [format_number(v, 3) for v in (0.0042, 0.23, 4.2e-5)] == ["0.004", "0.230", "4.2e-05"]
    assert format_number(87.66, 1) == "87.7"


def test_study_file_resolution_and_labels(tmp_path):
    study = load_study(write_study(tmp_path, MINI_STUDY))
    assert study.name == "mini" and study.title == "Mini study"
    names = [r.name for r in study.rows]
    # the two unnamed rows share the file's name: their loss and readout tell them apart
    assert names == ["Tiny PLIF (CEM, Avg. Mem.)", "Tiny PLIF (CEM, Last Mem.)", "Tiny PLIF, TET"]
    assert [r.network_name for r in study.rows] == ["Tiny PLIF", "Tiny PLIF", "Tiny PLIF, TET"]
    assert [r.readout for r in study.rows] == ["mean", "last", "mean"]
    first, _, third = study.rows
    assert first.preset == "tiny" and first.seed == 0
    assert first.train == {"epochs": 1, "batch_size": 6, "crop_ms": 200, "loss": "cem"}
    assert third.train == {"epochs": 1, "batch_size": 6, "crop_ms": 200, "loss": "tet", "tet_every": 5}
    assert first.encoding == {"bin_us": 20000} and first.network["fusion"] == 8
    assert study.figures[0].rows == tuple(names[:2]) and study.figures[0].k == 3
    assert load_study(tmp_path / "study.toml", preset="paper").rows[0].preset == "paper"


@pytest.mark.parametrize("text, message", [
    ('name = "x"\nepochs = 3\n[[row]]\nconfig = "rows/tiny.toml"\n', r"unknown key\(s\) epochs"),
    ('[[row]]\nconfig = "rows/tiny.toml"\ncolour = "red"\n', r"row 1: unknown key\(s\) colour"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[row.train]\nepoch = 3\n', r"row 1 \[train\]: unknown key\(s\) epoch"),
    ('[train]\nepochs = 2\n', "at least one"),
    ('[[row]]\nname = "a"\n', "needs config"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[[row]]\nconfig = "rows/tiny.toml"\n', "used twice"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[row.eval]\nreadout = "max"\n', "readout 'max'"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[[figure]]\nname = "f"\nrows = ["nope"]\n', "unknown row 'nope'"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[[figure]]\nname = "f"\nk = 2\n', "k must be one of 1, 3, 5"),
    ('[[row]]\nconfig = "rows/tiny.toml"\n[[figure]]\nname = "a/b"\n', "may hold only"),
    ('[[row\n', "not valid TOML"),
])
def test_study_file_errors(tmp_path, text, message):
    path = write_study(tmp_path, text)
    with pytest.raises(InputError, match=message) as info:
        load_study(path)
    assert str(path) in str(info.value)


def test_missing_row_file_names_its_path(tmp_path):
    path = write_study(tmp_path, '[[row]]\nconfig = "rows/nowhere.toml"\n')
    with pytest.raises(InputError, match="does not exist") as info:
        load_study(path)
    assert str((tmp_path / "rows" / "nowhere.toml").resolve()) in str(info.value)
    with pytest.raises(InputError, match="does not exist"):
        load_study(tmp_path / "none.toml")
    bad_row = write_study(tmp_path / "b", '[[row]]\nconfig = "rows/tiny.toml"\n', row_file="[eval]\nwhat = 1\n")
    with pytest.raises(InputError, match="tiny.toml"):
        load_study(bad_row)


# --- dry run of the paper study ----------------------------------------------------------

def test_dry_run_of_paper_study_matches_table_i_params(tmp_path):
    from eevact.cli import main

    out = tmp_path / "params.json"
    assert main(["study", "--config", str(REPO / "configs" / "study-paper.toml"), "--dry-run",
                 "--json", str(out)]) == 0
    entries = json.loads(out.read_text())
    assert len(entries) == 10 and all(set(e) == {"name", "params"} for e in entries)
    assert len({e["name"] for e in entries}) == 10
    for entry, expected in zip(entries, TABLE_I_PARAMS_M):
        assert entry["params"] / 1e6 == pytest.approx(expected, rel=0.15), entry


def test_paper_studies_parse():
    for name in ("study-paper", "study-tiny", "study-time-bin", "study-time-bin-tiny", "study-arch"):
        study = load_study(REPO / "configs" / f"{name}.toml")
        assert study.rows and all(f.rows for f in study.figures)
    tiny = load_study(REPO / "configs" / "study-tiny.toml")
    assert len(tiny.rows) == 10 and {r.preset for r in tiny.rows} == {"tiny"}
    for name, preset in (("study-time-bin", "paper"), ("study-time-bin-tiny", "tiny")):
        rows = load_study(REPO / "configs" / f"{name}.toml").rows
        assert [r.encoding["bin_us"] for r in rows] == [1000, 2000, 5000, 10000, 20000]
        assert {r.preset for r in rows} == {preset}


# --- a real mini study --------------------------------------------------------------------

@pytest.fixture(scope="module")
def mini_data(tmp_path_factory):
    from eevact.eventdata.synth import generate
    root = tmp_path_factory.mktemp("study")
    return generate(root / "data", seed=3, n_subjects=2, test_subjects=1, repeats=1,
                    duration_us=(2_100_000, 2_500_000), frame_size=16)


def files_of(folder: Path) -> dict:
    return {p.name: (p.stat().st_mtime_ns, p.read_bytes()) for p in sorted(folder.iterdir()) if p.is_file()}


def test_mini_study_shares_runs_writes_table_and_resumes(tmp_path, mini_data):
    import torch

    from eevact.cli import main

    torch.set_num_threads(1)
    config = write_study(tmp_path / "cfg", MINI_STUDY)
    out = tmp_path / "out"
    common = ["study", "--config", str(config), "--data", str(mini_data), "--out", str(out),
              "--threads", "1", "--quiet"]
    # first call stops after one run: rows 1 and 2 (one model, two readouts) are done
    assert main(common + ["--max-runs", "1"]) == 0
    state = json.loads((out / "study.json").read_text())
    statuses = {tuple(r["rows"]): r["status"] for r in state["runs"].values()}
    assert statuses == {("Tiny PLIF (CEM, Avg. Mem.)", "Tiny PLIF (CEM, Last Mem.)"): "done",
                        ("Tiny PLIF, TET",): "pending"}
    runs = sorted((out / "runs").iterdir())
    assert len(runs) == 1
    first = runs[0]
    assert {"model.pt", "eval-mean.json", "eval-last.json", "spec.json"} <= set(os.listdir(first))
    partial = json.loads((out / "table.json").read_text())
    assert [r["status"] for r in partial["rows"]] == ["done", "done", "pending"]
    assert "Pending rows: Tiny PLIF, TET." in (out / "table.md").read_text()
    before = files_of(first)

    assert main(common) == 0
    assert files_of(first) == before          # the finished run was not touched
    assert len(list((out / "runs").iterdir())) == 2
    table = json.loads((out / "table.json").read_text())
    assert table["times_s"] == [0.3, 0.6, 1.0, 1.5, 2.0]
    rows = table["rows"]
    assert [r["status"] for r in rows] == ["done"] * 3
    assert rows[0]["run"] == rows[1]["run"] != rows[2]["run"]
    assert [(r["network"], r["loss"], r["readout"]) for r in rows] == [
        ("Tiny PLIF", "CEM", "Avg. Mem."), ("Tiny PLIF", "CEM", "Last Mem."), ("Tiny PLIF, TET", "TET", "Avg. Mem.")]
    md = (out / "table.md").read_text().splitlines()
    assert md[2] == ("| Network | Loss | Readout | 0.3s | 0.6s | 1.0s | 1.5s | 2.0s | Params (M) | MACs (G) "
                     "| ACs (G) |")
    body = [line for line in md if line.startswith("| Tiny")]
    assert len(body) == 3
    for row, line in zip(rows, body):
        report = json.loads((out / "runs" / row["run"] / f"eval-{'mean' if 'Avg' in row['readout'] else 'last'}.json")
                            .read_text())
        assert report["readout"] == ("mean" if "Avg" in row["readout"] else "last")
        for t in ("0.3", "0.6", "1.0", "1.5", "2.0"):
            assert row["top1"][t] == pytest.approx(100 * report["table"][t]["1"])
        assert row["params_m"] == pytest.approx(report["params"] / 1e6)
        assert report["synops_at"]["time_s"] == 2.0 and report["synops_at"]["note"] == ""
        step = round(2.0 / report["dt_s"]) - 1
        assert row["macs_g"] == pytest.approx(report["synops_over_time"]["macs"][step] / 1e9)
        assert row["acs_g"] == pytest.approx(report["synops_over_time"]["acs"][step] / 1e9)
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[3:8] == [f"{row['top1'][t]:.1f}" for t in ("0.3", "0.6", "1.0", "1.5", "2.0")]
        assert cells[8:] == [format_number(row["params_m"], 2), format_number(row["macs_g"], 3),
                             format_number(row["acs_g"], 3)]
        assert float(cells[8]) == pytest.approx(row["params_m"], rel=5e-3)
    mean, last = (json.loads((out / "runs" / rows[0]["run"] / f"eval-{r}.json").read_text()) for r in ("mean", "last"))
    assert mean["synops_over_time"] == last["synops_over_time"]     # one model, one forward pass
    assert rows[0]["acs_g"] > 0
    pngs = sorted(p.name for p in out.glob("fig-*.png"))
    assert pngs == ["fig-accuracy-over-synops.png", "fig-readouts.png", "fig-top5.png"]
    assert all((out / p).read_bytes()[:4] == b"\x89PNG" for p in pngs)
    # a third call finds everything done and changes no run
    second = files_of(out / "runs" / rows[2]["run"])
    assert main(common) == 0
    assert files_of(first) == before and files_of(out / "runs" / rows[2]["run"]) == second


def test_failed_run_is_one_line_and_the_study_goes_on(tmp_path, mini_data, capsys):
    from eevact.cli import main

    config = write_study(tmp_path / "cfg", MINI_STUDY.split("[[row]]")[0]
                         + '[[row]]\nconfig = "rows/tiny.toml"\n[row.train]\nlr = -1.0\n')
    out = tmp_path / "out"
    assert main(["study", "--config", str(config), "--data", str(mini_data), "--out", str(out), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "failed: Tiny PLIF: learning rate must be a positive number, got -1.0" in err
    state = json.loads((out / "study.json").read_text())
    (run,) = state["runs"].values()
    assert run["status"] == "failed" and "learning rate" in run["error"]
    assert json.loads((out / "table.json").read_text())["rows"][0]["status"] == "pending"


def test_changing_a_row_changes_only_its_run_key(tmp_path, mini_data):
    from eevact.eventdata.formats import open_dataset
    from eevact.train.study import plan_runs

    source = open_dataset(mini_data)
    keys = [run.key for run in plan_runs(load_study(write_study(tmp_path / "a", MINI_STUDY)), source, "folder")]
    changed = MINI_STUDY.replace("tet_every = 5", "tet_every = 4")
    again = [run.key for run in plan_runs(load_study(write_study(tmp_path / "b", changed)), source, "folder")]
    assert len(keys) == 2 and keys[0] == again[0] and keys[1] != again[1]
    # spelling out a default (loss = "cem", the preset's lr) or naming workers keeps the key
    same = MINI_STUDY.replace('[[row]]\nconfig = "rows/tiny.toml"\n[row.eval]',
                              '[[row]]\nconfig = "rows/tiny.toml"\n[row.train]\nlr = 1e-2\nworkers = 1\n[row.eval]')
    runs = plan_runs(load_study(write_study(tmp_path / "c", same)), source, "folder")
    assert [run.key for run in runs] == keys and [len(run.rows) for run in runs] == [2, 1]
    # tet_every: the default (10) spelled out or not is the same run; for CEM it does not matter
    default = MINI_STUDY.replace('[row.eval]\nreadout = "last"', '[row.train]\ntet_every = 3\n[row.eval]\nreadout = "last"')
    runs = plan_runs(load_study(write_study(tmp_path / "d", default)), source, "folder")
    assert [run.key for run in runs] == keys
    spelled = plan_runs(load_study(write_study(tmp_path / "e", changed.replace("tet_every = 4", "tet_every = 10"))),
                        source, "folder")
    dropped = plan_runs(load_study(write_study(tmp_path / "f", changed.replace("tet_every = 4\n", ""))),
                        source, "folder")
    assert spelled[1].key == dropped[1].key != keys[1]
    assert runs[0].readouts == ("mean", "last")
