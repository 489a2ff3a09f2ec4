"""`eevact data splice`: untrimmed streams spliced from a dataset's trimmed clips."""
import collections
import json
import shutil

import numpy as np
import pytest

from eevact.cli import main
from eevact.errors import InputError
from eevact.eventdata import splice as splice_module
from eevact.eventdata.formats import open_dataset
from eevact.eventdata.splice import splice
from eevact.eventdata.streams import read_segments, read_streams
from eevact.eventdata.synth import NOISE_RATE_HZ, generate, subject_scene

SENSOR = (346, 260)  # the CHL sensor, so that the same recordings can be written in its layout


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    """3 subjects (the last one test) × 12 classes × 1 repeat, with the subjects' noise."""
    return generate(tmp_path_factory.mktemp("data") / "synth", n_subjects=3, test_subjects=1,
                    repeats=1, sensor_size=SENSOR)


@pytest.fixture(scope="module")
def spliced(dataset, tmp_path_factory):
    return splice(dataset, "folder", tmp_path_factory.mktemp("out") / "streams", seed=0,
                  stream_seconds=30)


def stream_events(entry):
    return np.load(entry["path"], allow_pickle=False)


def test_every_clip_lands_once_in_a_stream_of_its_subject_and_split_exactly(dataset, spliced):
    source = open_dataset(dataset)
    by_name = {r.path.relative_to(dataset.resolve()).as_posix(): r for r in source.records}
    meta, entries = read_streams(spliced)
    assert meta["format"] == "eevact-streams/1" and meta["sensor_size"] == list(SENSOR)
    assert meta["class_names"] == source.class_names and meta["encoding"] == source.encoding.to_dict()
    seen = collections.Counter()
    for e in entries:
        events = stream_events(e)
        assert np.all(np.diff(events["t"]) >= 0) and events["t"][0] >= 0
        segments = read_segments(e["segments"], len(source.class_names))
        actions = [s for s in segments if s.is_action]
        assert e["actions"] == len(actions) == len(e["clips"]) and e["duration_us"] == segments[-1].end_us
        for seg, name in zip(actions, e["clips"]):
            record = by_name[name]
            assert (record.subject, record.split) == (e["subject"], e["split"]) and seg.label == record.label
            clip = source.load_events(record)
            expected = clip.copy()
            expected["t"] += seg.start_us - int(clip["t"][0])
            inside = events[(events["t"] >= seg.start_us) & (events["t"] < seg.end_us)]
            assert np.array_equal(inside, expected)
            assert seg.end_us - seg.start_us == int(clip["t"][-1]) - int(clip["t"][0]) + 1
            seen[name] += 1
    assert seen == collections.Counter(list(by_name))  # every clip exactly once
    assert {e["split"] for e in entries if e["subject"] == "s02"} == {"test"}
    assert {e["split"] for e in entries if e["subject"] != "s02"} == {"train"}


def test_segments_tile_each_stream_gap_then_clip(spliced):
    meta, entries = read_streams(spliced)
    lo, hi = meta["generator"]["gap_s"]
    for e in entries:
        segments = read_segments(e["segments"], 12)
        assert segments[0].start_us == 0
        assert all(a.end_us == b.start_us for a, b in zip(segments, segments[1:]))
        assert [s.kind for s in segments] == ["idle", "action"] * e["actions"]
        gaps = [s.end_us - s.start_us for s in segments if s.kind == "idle"]
        assert all(lo * 1e6 - 10_000 <= g <= hi * 1e6 + 10_000 for g in gaps)
        # packing: a stream ends past 30 s only when it holds a single clip
        assert e["duration_us"] <= 30_000_000 or e["actions"] == 1


def test_gap_noise_has_the_estimated_rate_and_the_estimate_the_sensor_noise(spliced):
    meta, entries = read_streams(spliced)
    noise = meta["generator"]["noise"]
    assert noise["blocks"] == 8 and noise["quantile"] == 0.1 and noise["spatial"] == "uniform"
    rates = noise["rate_hz"]
    assert set(rates) == {"train", "test"} and set(rates["train"]) == {"s00", "s01"}
    for subject in ("s00", "s01", "s02"):
        split = "test" if subject == "s02" else "train"
        rate = rates[split][subject]
        # The estimate against the synthetic truth: the documented bias is +2..11 % (motion
        # leaking into the quietest blocks). Each clip's estimate rests on blocks of 60–130
        # noise events (Poisson error 9–13 %); the median of 12 clips cuts that to ~4 %, so
        # (0.95, 1.2) is the bias ± about 2 σ. The data are seeded: this never flickers, it
        # guards the estimator against a regression (the quietest 100 ms bins here give 1.5× or more).
        true = NOISE_RATE_HZ * subject_scene(0, int(subject[1:]), 0, (2_100_000, 2_600_000))[0].noise \
            * SENSOR[0] * SENSOR[1] / min(SENSOR) ** 2
        assert 0.95 < rate / true < 1.2, (subject, rate, true)
        n, seconds, on = 0, 0.0, 0
        for e in entries:
            if e["subject"] != subject:
                continue
            events = stream_events(e)
            for s in read_segments(e["segments"], 12):
                if s.kind == "idle":
                    gap = events[(events["t"] >= s.start_us) & (events["t"] < s.end_us)]
                    assert gap["x"].max() < SENSOR[0] and gap["y"].max() < SENSOR[1]
                    n += gap.size
                    on += int(gap["p"].sum())
                    seconds += (s.end_us - s.start_us) * 1e-6
        # The gap counts are Poisson with mean rate × idle time (~60 s · 2000–6000 ev/s, so
        # ≥ 10⁵ events): 5 σ = 5 √mean is a false-failure chance below 10⁻⁶.
        mean = rate * seconds
        assert abs(n - mean) < 5 * np.sqrt(mean), (subject, n, mean)
        assert abs(on - n / 2) < 5 * np.sqrt(n / 4)  # polarity ½ ON


def files(root):
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_the_same_seed_writes_the_same_bytes_another_seed_another_order(dataset, spliced, tmp_path):
    again = splice(dataset, "folder", tmp_path / "again", seed=0, stream_seconds=30)
    assert files(again) == files(spliced)
    other = splice(dataset, "folder", tmp_path / "other", seed=1, stream_seconds=30)
    clips = lambda root: [c for e in read_streams(root)[1] for c in e["clips"]]
    assert sorted(clips(other)) == sorted(clips(spliced)) and clips(other) != clips(spliced)
    assert not list(tmp_path.glob(".*tmp*"))


def write_chl_layout(dataset, root):
    """The folder dataset's recordings as a CHL download: N×4 [x, y, t, p] .npy files named
    A<label>P<subject>C0, list lines with the release's prefix, in index order."""
    source = open_dataset(dataset)
    (root / "npy").mkdir(parents=True)
    lists = {"train": [], "test": []}
    for r in source.records:
        ev = source.load_events(r)
        name = f"A{r.label}P{int(r.subject[1:])}C0-{r.path.stem}.npy"
        np.save(root / "npy" / name, np.stack([ev["x"], ev["y"], ev["t"], ev["p"]], axis=1).astype(np.int64))
        lists[r.split].append(f"../DVS-action-data-npy/npy/{name} {r.label}")
    for split, lines in lists.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    return root


def test_a_chl_layout_of_the_same_clips_gives_the_same_streams(dataset, spliced, tmp_path):
    chl = write_chl_layout(dataset, tmp_path / "chl")
    out = splice(chl, "thu-eact-50-chl", tmp_path / "chl_streams", seed=0, stream_seconds=30)
    meta, entries = read_streams(out)
    ref_meta, ref_entries = read_streams(spliced)
    assert meta["generator"]["source"]["format"] == "thu-eact-50-chl" and len(meta["class_names"]) == 50
    assert [e["subject"] for e in entries] == [f"P{int(e['subject'][1:])}" for e in ref_entries]
    for e, ref in zip(entries, ref_entries):  # same clips, same order, gaps and noise
        assert e["path"].read_bytes() == ref["path"].read_bytes()
        assert e["segments"].read_bytes() == ref["segments"].read_bytes()


def test_thu_csv_times_not_from_zero_start_at_their_segment(tmp_path):
    root = tmp_path / "thu"
    root.mkdir()
    rng = np.random.default_rng(0)
    lists = {"train": [], "test": []}
    for name, label, split, t0 in [("A3P1C0-a.csv", 3, "train", 5_000_000), ("A7P1C0-b.csv", 7, "train", 123),
                                   ("A3P2C0-c.csv", 3, "test", 40_000)]:
        t = np.sort(rng.integers(t0, t0 + 300_000, 500))
        rows = [f"{y},{x},0,{p},{tt}" for x, y, tt, p in
                zip(rng.integers(0, 1280, 500), rng.integers(0, 800, 500), t, rng.choice([-1, 1], 500))]
        (root / name).write_text("\n".join(rows) + "\n")
        lists[split].append(f"{name},{label}")
    for split, lines in lists.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    out = splice(root, "thu-eact-50", tmp_path / "s", seed=0, stream_seconds=60, gap_s=(0.5, 1.0))
    source = open_dataset(root, "thu-eact-50")
    meta, entries = read_streams(out)
    assert [(e["subject"], e["split"], e["actions"]) for e in entries] == [("P1", "train", 2), ("P2", "test", 1)]
    assert meta["sensor_size"] == [1280, 800]
    for e in entries:
        events = stream_events(e)
        for seg, name in zip([s for s in read_segments(e["segments"], 50) if s.is_action], e["clips"]):
            clip = source.load_events(next(r for r in source.records if r.path.name == name))
            inside = events[(events["t"] >= seg.start_us) & (events["t"] < seg.end_us)]
            assert inside["t"][0] == seg.start_us and inside["t"][-1] == seg.end_us - 1
            assert np.array_equal(inside["t"] - seg.start_us, clip["t"] - clip["t"][0])


def test_data_splice_command_and_force(dataset, tmp_path, capsys):
    out = tmp_path / "s"
    args = ["data", "splice", str(dataset), "--out", str(out), "--stream-seconds", "40",
            "--gap-s", "1", "3", "--no-progress"]
    assert main(args) == 0
    captured = capsys.readouterr()
    assert "streams (" in captured.out and "of 36 clips" in captured.out and captured.err == ""
    meta = json.loads((out / "streams.json").read_text())
    assert meta["generator"]["name"] == "splice" and meta["generator"]["gap_s"] == [1.0, 3.0]
    assert meta["generator"]["stream_us"] == 40_000_000
    assert main(args) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "not empty (--force replaces it)" in err
    assert main(args + ["--force", "--seed", "3"]) == 0
    assert json.loads((out / "streams.json").read_text())["generator"]["seed"] == 3


def only_train(dataset, root):
    shutil.copytree(dataset, root)
    index = (root / "index.csv").read_text().splitlines()
    (root / "index.csv").write_text("\n".join(l for l in index if not l.endswith(",test")) + "\n")
    return root


@pytest.mark.parametrize("extra, message", [
    (["--gap-s", "5", "2"], "gap_s must be a range 0 < lo <= hi"),
    (["--gap-s", "0", "2"], "gap_s must be a range 0 < lo <= hi"),
    (["--stream-seconds", "0"], "stream_seconds must be positive"),
    (["--seed", "-1"], "seed must be a non-negative integer"),
])
def test_bad_arguments_exit_2_with_one_line(dataset, tmp_path, capsys, extra, message):
    assert main(["data", "splice", str(dataset), "--out", str(tmp_path / "s"), "--no-progress", *extra]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err and not (tmp_path / "s").exists()


def test_bad_datasets_exit_2_with_one_line(dataset, tmp_path, capsys):
    inside = ["--out", str(dataset / "streams")]  # --out later on the line wins
    cases = [([str(tmp_path / "nowhere")], "does not exist"),
             ([str(dataset), "--force", *inside], "is inside the input DIR"),
             ([str(only_train(dataset, tmp_path / "train_only"))], "the test split of"),
             ([str(dataset), "--format", "thu-eact-50"], "train.txt not found")]
    for argv, message in cases:
        assert main(["data", "splice", "--out", str(tmp_path / "s"), "--no-progress", *argv]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and message in err, err
    assert not (dataset / "streams").exists() and not (tmp_path / "s").exists()
    with pytest.raises(SystemExit) as exc:  # argparse: usage line and the error
        main(["data", "splice", str(dataset), "--format", "aedat", "--out", str(tmp_path / "s")])
    assert exc.value.code == 2 and "invalid choice: 'aedat'" in capsys.readouterr().err
    with pytest.raises(InputError, match="unknown dataset format 'aedat'"):
        splice(dataset, "aedat", tmp_path / "s")
    assert not (tmp_path / "s").exists()


def test_an_interrupt_leaves_nothing_behind(dataset, tmp_path, monkeypatch):
    calls = []
    real = splice_module.write_stream

    def interrupted(path, placed, source):
        real(path, placed, source)
        calls.append(path)
        if len(calls) == 2:
            raise KeyboardInterrupt

    monkeypatch.setattr(splice_module, "write_stream", interrupted)
    with pytest.raises(KeyboardInterrupt):
        splice(dataset, "folder", tmp_path / "s", stream_seconds=30)
    assert len(calls) == 2 and list(tmp_path.iterdir()) == []


def test_calibrate_trigger_idle_and_evaluate_streams_read_spliced_streams(active_tiny_model, tmp_path, capsys):
    """The spliced folder goes, unchanged, where a synthetic one goes: the rest floor of
    ``calibrate-trigger --idle`` and ``evaluate-streams`` (the tiny model's own dataset:
    12 clips of 0.4–0.5 s per subject)."""
    from eevact.cli import export_lava_main
    from eevact.deploy.artifact import read_artifact
    from eevact.trigger.calibrate import rest_floor_from_streams

    _, data, model_path, _, _ = active_tiny_model
    streams = splice(data, "folder", tmp_path / "streams", stream_seconds=6, gap_s=(0.5, 1.0))
    plain = tmp_path / "net.h5"
    assert export_lava_main([str(model_path), "--out", str(plain)]) == 0
    trig = tmp_path / "trig.h5"
    assert main(["calibrate-trigger", str(plain), "--data", str(data), "--out", str(trig),
                 "--idle", str(streams), "--rest-steps", "40"]) == 0
    floor = rest_floor_from_streams(read_artifact(plain), streams, progress=False)
    assert floor["source"] == "idle segments of the train streams" and floor["steps"] > 100
    assert read_artifact(trig).metadata["trigger"]["rest_floor"] == floor
    assert main(["evaluate-streams", str(trig), "--streams", str(streams), "--out",
                 str(tmp_path / "eval"), "--limit", "1"]) == 0
    summary = json.loads((tmp_path / "eval" / "streams.json").read_text())
    _, entries = read_streams(streams)
    first_test = next(e for e in entries if e["split"] == "test")
    assert summary["actions"] == first_test["actions"]
