"""``eevact data inspect`` / ``data convert`` and the --format plumbing, on tiny hand-made datasets."""
import json
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eevact.cli import build_parser, main
from eevact.eventdata.cli import FORMAT_CHOICES, convert_dataset, inspect_dataset
from eevact.eventdata.events import Encoding, make_events
from eevact.eventdata.formats import FORMATS, THU_ENCODING, open_dataset

ENC = Encoding((8, 8), (8, 8), 1, bin_us=1000)


def events(ts):
    n = len(ts)
    return make_events(np.arange(n) % 8, np.zeros(n), ts, np.ones(n, bool))


def write_folder(root):
    """Train: 3, 1, 2 events lasting 2, 0, 0.5 ms; test: 4, 2 events lasting 3, 1 ms."""
    root.mkdir(parents=True)
    recs = {"a": ([0, 1000, 2000], 0, "s1", "train"), "b": ([7], 1, "s1", "train"),
            "c": ([100, 600], 1, "s2", "train"), "d": ([0, 1000, 2000, 3000], 0, "s3", "test"),
            "e": ([500, 1500], 1, "s3", "test")}
    rows = []
    for name, (ts, label, subject, split) in recs.items():
        np.save(root / f"{name}.npy", events(ts))
        rows.append(f"{name}.npy,{label},{subject},{split}")
    (root / "index.csv").write_text("path,label,subject,split\n" + "\n".join(rows) + "\n")
    (root / "dataset.json").write_text(json.dumps({"sensor_size": [8, 8], "class_names": ["up", "down"],
                                                   "encoding": ENC.to_dict()}))
    return root


def test_inspect_folder_numbers_by_hand(tmp_path, capsys):
    root = write_folder(tmp_path / "ds")
    out = tmp_path / "report.json"
    assert main(["data", "inspect", str(root), "--json", str(out), "--no-progress"]) == 0
    report = json.loads(out.read_text())
    train, test = report["splits"]["train"], report["splits"]["test"]
    assert train["recordings"] == 3 and train["read"] == 3 and train["per_class"] == {"up": 1, "down": 2}
    assert train["events"] == {"min": 1, "median": 2, "max": 3} and train["events_total"] == 6
    assert train["duration_s"] == {"min": 0.0, "median": 0.0005, "max": 0.002}
    assert train["subjects"] == ["s1", "s2"]
    assert test["recordings"] == 2 and test["events"] == {"min": 2, "median": 3, "max": 4}
    assert test["duration_s"] == {"min": 0.001, "median": 0.002, "max": 0.003}
    assert report["problems"] == [] and report["problems_total"] == 0
    assert report["format"] == "folder" and report["sensor_size"] == [8, 8]
    assert report["fingerprint"] == open_dataset(root).fingerprint()
    text = capsys.readouterr().out
    assert "train: 3 recordings, 2 subject(s)" in text and "median 2" in text and "no problems found" in text


def write_thu(root, train, test):
    (root / "videos").mkdir(parents=True)
    for name in ("A3P12C1.csv", "A0P12C2.csv", "A1P5C0.csv", "A4P1C1.csv"):
        (root / "videos" / name).write_text("1,2,0,1,10\n1,3,0,-1,20\n2,2,0,0,25\n4,4,0,1,40\n5,5,0,1,50\n")
    (root / "videos" / "bad.csv").write_text("1,2,0,1,10\n1,2,0,1,oops\n")
    (root / "train.txt").write_text("\n".join(train) + "\n")
    (root / "test.txt").write_text("\n".join(test) + "\n")
    return root


def test_inspect_thu_keeps_going_past_problems(tmp_path, capsys):
    root = write_thu(tmp_path / "thu", train=["videos/A3P12C1.csv,3",      # line 1: fine
                                              "videos/A3P12C1.csv,3",      # line 2: duplicate
                                              "videos/gone.csv,1",         # line 3: missing
                                              "videos/bad.csv,2",          # line 4: malformed CSV
                                              "videos/A1P5C0.csv,99"],     # line 5: label out of range
                     test=["videos/A0P12C2.csv,0"])                        # subject P12 in both splits
    out = tmp_path / "r.json"
    assert main(["data", "inspect", str(root), "--format", "thu-eact-50", "--json", str(out),
                 "--no-progress"]) == 1
    report = json.loads(out.read_text())
    problems = report["problems"]
    assert report["problems_total"] == len(problems) == 7
    expected = [r"train\.txt line 3: recording .*gone\.csv not found",
                r"train\.txt line 5: label 99 outside 0\.\.49",
                r"train\.txt line 2: duplicate entry, .*A3P12C1\.csv is already listed at .*train\.txt line 1",
                r"subject\(s\) in both splits .*: P12$",
                r"the train split has no recording of 48 class\(es\): 0 \(Walking\), 1 \(Running\), 4 ",
                r"the test split has no recording of 49 class\(es\): 1 \(Running\)",
                r"bad\.csv line 2: field 5 is not an integer"]
    for pattern in expected:
        assert any(re.search(pattern, p) for p in problems), (pattern, problems)
    train = report["splits"]["train"]
    # Listed and well-formed: lines 1, 2, 4; read: lines 1 and 2 (4 events each: one polarity-0 row).
    assert train["recordings"] == 3 and train["read"] == 2 and train["events"] == {"min": 4, "median": 4, "max": 4}
    assert train["dropped_polarity_0"] == 2 and train["per_class"]["Running in circles"] == 2
    assert train["duration_s"] == {"min": 4e-05, "median": 4e-05, "max": 4e-05}
    assert report["splits"]["test"]["subjects"] == ["P12"] and report["sensor_size"] == [1280, 800]
    text = capsys.readouterr().out
    assert "7 problem(s):" in text and "bad.csv line 2" in text


def test_inspect_caps_the_problem_list(tmp_path, capsys):
    root = write_thu(tmp_path / "thu", train=[f"videos/gone{i}.csv,1" for i in range(25)],
                     test=["videos/A0P12C2.csv,0"])
    report = inspect_dataset(root, "thu-eact-50", progress=False)
    assert len(report["problems"]) == 20 and report["problems_total"] == 26     # + the absent classes
    assert main(["data", "inspect", str(root), "--format", "thu-eact-50", "--no-progress"]) == 1
    assert "... and 6 more" in capsys.readouterr().out


def test_inspect_limit_and_workers(tmp_path):
    root = write_thu(tmp_path / "thu", train=["videos/A3P12C1.csv,3", "videos/A1P5C0.csv,1"],
                     test=["videos/A4P1C1.csv,0"])
    one = inspect_dataset(root, "thu-eact-50", limit=1, progress=False)
    assert one["splits"]["train"]["recordings"] == 2 and one["splits"]["train"]["read"] == 1
    both = inspect_dataset(root, "thu-eact-50", workers=2, progress=False)
    assert both["splits"]["train"]["read"] == 2 and both["splits"]["train"]["events_total"] == 8


def test_inspect_usage_errors_exit_2(tmp_path, capsys):
    assert main(["data", "inspect", str(tmp_path / "nowhere")]) == 2
    assert "does not exist" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:
        main(["data", "inspect", str(tmp_path), "--format", "aedat"])
    assert exit_.value.code == 2
    assert main(["data", "inspect", str(tmp_path), "--workers", "0"]) == 2
    assert main(["data", "inspect", str(tmp_path), "--no-progress"]) == 1    # no dataset.json
    with pytest.raises(SystemExit):
        main(["data", "inspect", "--help"])
    assert "Exit code: 0 when no problem was found, 1 when problems" in " ".join(capsys.readouterr().out.split())


def test_inspect_subprocess_progress_on_stderr(tmp_path):
    root = write_folder(tmp_path / "ds")
    exe = Path(sys.executable).with_name("eevact")
    done = subprocess.run([str(exe), "data", "inspect", str(root)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    assert "inspect" in done.stderr and "no problems found" in done.stdout


def test_convert_thu_to_folder_and_resume(tmp_path, capsys):
    root = write_thu(tmp_path / "thu", train=["videos/A3P12C1.csv,3"], test=["videos/A4P1C1.csv,0"])
    out = tmp_path / "npy"
    assert main(["data", "convert", str(root), "--format", "thu-eact-50", "--out", str(out),
                 "--no-progress"]) == 0
    assert "converted 2 recordings (0 already there)" in capsys.readouterr().out
    source, converted = open_dataset(root, "thu-eact-50"), open_dataset(out)
    assert converted.encoding == THU_ENCODING and converted.class_names == source.class_names
    assert [(r.label, r.subject, r.split) for r in converted.records] == [(3, "P12", "train"), (0, "P1", "test")]
    for a, b in zip(source.records, converted.records):
        assert np.array_equal(source.load_events(a), converted.load_events(b))
    assert converted.records[0].path == (out / "recordings/train/A3P12C1.npy").resolve()
    meta = json.loads((out / "dataset.json").read_text())
    assert meta["source"]["format"] == "thu-eact-50" and meta["source"]["fingerprint"] == source.fingerprint()
    again = convert_dataset(root, "thu-eact-50", out, progress=False)
    assert again["converted"] == 2 and again["kept"] == 2 and again["skipped"] == []


def test_convert_bad_recordings(tmp_path, capsys):
    root = write_thu(tmp_path / "thu", train=["videos/A3P12C1.csv,3", "videos/bad.csv,1"],
                     test=["videos/A4P1C1.csv,0"])
    out = tmp_path / "npy"
    assert main(["data", "convert", str(root), "--format", "thu-eact-50", "--out", str(out),
                 "--no-progress"]) == 2
    assert "bad.csv line 2" in capsys.readouterr().err and not (out / "index.csv").exists()
    assert main(["data", "convert", str(root), "--format", "thu-eact-50", "--out", str(out),
                 "--no-progress", "--skip-bad"]) == 1
    assert "left out 1" in capsys.readouterr().out and len(open_dataset(out).records) == 2
    assert main(["data", "convert", str(root), "--format", "thu-eact-50", "--out", str(root)]) == 2


def test_format_flag_on_every_dataset_command():
    assert FORMAT_CHOICES == FORMATS
    parser = build_parser()
    for argv in (["evaluate", "m.pt", "--data", "d", "--out", "o"],
                 ["verify", "a.h5", "--data", "d", "--samples", "1", "--steps", "1", "--json", "o.json"],
                 ["simulate", "a.h5", "--data", "d", "--backend", "reference", "--out", "o.json"],
                 ["data", "inspect", "d"], ["data", "convert", "d", "--out", "o"]):
        assert parser.parse_args(argv).format == "folder"
        assert parser.parse_args(argv + ["--format", "thu-eact-50-chl"]).format == "thu-eact-50-chl"


def test_a_thu_download_read_as_folder_hints_at_format(tmp_path):
    root = write_thu(tmp_path / "thu", train=["videos/A3P12C1.csv,3"], test=["videos/A4P1C1.csv,0"])
    report = inspect_dataset(root, progress=False)
    assert report["splits"] == {} and report["problems_total"] == 1
    assert "dataset.json not found" in report["problems"][0] and "try --format thu-eact-50" in report["problems"][0]
