"""The synthetic benchmark: determinism, split, the structure of its hard cases, the CLI."""
import collections
import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eevact.cli import main
from eevact.errors import InputError
from eevact.eventdata import synth
from eevact.eventdata.dataset import load_events, read_index, read_meta
from eevact.eventdata.events import Encoding, encode

SMALL = dict(seed=3, n_subjects=3, test_subjects=1, repeats=1, duration_us=(300_000, 400_000))
N_CLASSES = len(synth.CLASS_NAMES)


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    return {
        "small": synth.generate(root / "small", **SMALL),
        "again": synth.generate(root / "again", **SMALL),
        "other": synth.generate(root / "other", **{**SMALL, "seed": 4}),
        "clean": synth.generate(root / "clean", **SMALL, noise=False),
        "big_clean": synth.generate(root / "big_clean", **SMALL, noise=False, sensor_size=(1280, 800)),
        "big": synth.generate(root / "big", **{**SMALL, "n_subjects": 2}, sensor_size=(1280, 800)),
    }


def files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def recording(root: Path, label: int, subject: str = "s00") -> np.ndarray:
    (rec,) = [r for r in read_index(root) if r.label == label and r.subject == subject]
    return load_events(rec.path)


def key(events: np.ndarray) -> np.ndarray:
    """One int64 per event, for multiset comparisons."""
    return (events["t"] << 24) | (events["y"].astype(np.int64) << 12) | (events["x"].astype(np.int64) << 1) \
        | events["p"]


def test_same_seed_same_bytes_other_seed_other_data(data):
    a, b, c = files(data["small"]), files(data["again"]), files(data["other"])
    assert a == b
    assert a.keys() == c.keys()
    assert sum(a[k] != c[k] for k in a if k.endswith(".npy")) == 3 * N_CLASSES


def test_index_split_is_subject_disjoint_with_every_class_in_both(data):
    records = read_index(data["small"])
    assert len(records) == 3 * 1 * N_CLASSES
    train = {r.subject for r in records if r.split == "train"}
    test = {r.subject for r in records if r.split == "test"}
    assert train == {"s00", "s01"} and test == {"s02"}     # the last subject is the test one
    for split in ("train", "test"):
        assert {r.label for r in records if r.split == split} == set(range(N_CLASSES))
    assert all(r.path.is_file() and r.path.suffix == ".npy" for r in records)
    with open(data["small"] / "index.csv", newline="") as f:
        assert next(csv.reader(f)) == ["path", "label", "subject", "split"]


def test_dataset_json_and_recordings(data):
    meta = read_meta(data["small"])
    assert meta["sensor_size"] == [128, 128] and len(meta["class_names"]) == N_CLASSES >= 10
    enc = Encoding.from_dict(meta["encoding"])
    assert (enc.crop_size, enc.downsample, enc.bin_us, enc.frame_shape) == ((128, 128), 4, 2000, (2, 32, 32))
    flips = meta["flip_labels"]
    assert [flips[f] for f in flips] == list(range(N_CLASSES))       # an involution
    names = meta["class_names"]
    assert names[flips[names.index("bar sweeps left to right")]] == "bar sweeps right to left"
    for r in read_index(data["small"]):
        ev = np.load(r.path, allow_pickle=False)
        assert ev.dtype.names == ("x", "y", "t", "p") and ev.size > 100
        assert np.all(np.diff(ev["t"]) >= 0) and ev["t"][0] >= 0 and ev["t"][-1] < 400_000
        assert ev["x"].min() >= 0 and ev["x"].max() < 128 and ev["y"].min() >= 0 and ev["y"].max() < 128


def test_noise_is_added_on_top_of_the_noise_free_objects(data):
    for label in range(N_CLASSES):
        clean, noisy = recording(data["clean"], label), recording(data["small"], label)
        missing = collections.Counter(key(clean).tolist()) - collections.Counter(key(noisy).tolist())
        assert not missing and noisy.size > clean.size


def test_reversed_pair_is_exactly_time_reversed(data):
    enc = Encoding.from_dict(read_meta(data["clean"])["encoding"])
    names = synth.CLASS_NAMES
    down = recording(data["clean"], names.index("bar down (sit down)"))
    up = recording(data["clean"], names.index("bar up (stand up)"))
    # up = down played over [0, D) backwards: t_up = D − 1 − t_down, so D = first_down + last_up + 1.
    d_us = int(down["t"][0] + up["t"][-1] + 1)
    assert d_us % synth.DURATION_QUANTUM_US == 0 and 300_000 <= d_us <= 400_000
    f_down, _ = encode(down, enc, duration_us=d_us, t0_us=0)
    f_up, _ = encode(up, enc, duration_us=d_us, t0_us=0)
    assert f_down.sum() > 1000 and not np.array_equal(f_down, f_up)
    np.testing.assert_array_equal(f_up, f_down[::-1, ::-1])     # time reversed, ON ↔ OFF
    # The physics, computed from the events: the bar moves down, ON at its lower (leading) edge.
    quarter = d_us // 4
    early, late = down["y"][down["t"] < quarter].mean(), down["y"][down["t"] >= 3 * quarter].mean()
    assert late > early + 5
    assert down["y"][down["p"]].mean() > down["y"][~down["p"]].mean() + 5
    assert up["y"][up["t"] >= 3 * quarter].mean() < up["y"][up["t"] < quarter].mean() - 5


def test_sequential_triplet_starts_as_its_first_action(data):
    enc = Encoding.from_dict(read_meta(data["clean"])["encoding"])
    names = synth.CLASS_NAMES
    down = recording(data["clean"], names.index("bar down (sit down)"))
    both = recording(data["clean"], names.index("bar down and up (sit and stand)"))
    d_us = int(both["t"][0] + both["t"][-1] + 1)    # symmetric about the turn
    f_down, _ = encode(down, enc, duration_us=d_us, t0_us=0)
    f_both, _ = encode(both, enc, duration_us=d_us, t0_us=0)
    half = d_us // 2 // enc.bin_us
    np.testing.assert_array_equal(f_both[:half], f_down[:half])
    assert not np.array_equal(f_both[half:], f_down[half:])
    np.testing.assert_array_equal(f_both, f_both[::-1, ::-1])  # "then back": the reverse of the first half


def test_1280x800_scales_coordinates_and_encodes_like_128(data):
    meta = read_meta(data["big_clean"])
    enc = Encoding.from_dict(meta["encoding"])
    assert meta["sensor_size"] == [1280, 800] and enc.frame_shape == (2, 32, 32)
    assert (enc.crop_size, enc.downsample) == ((800, 800), 25)
    small_enc = Encoding.from_dict(read_meta(data["clean"])["encoding"])
    for label in (0, 5, 8):
        big, small = recording(data["big_clean"], label), recording(data["clean"], label)
        assert big.size == small.size and big["x"].max() >= 240 + 128    # really scaled up
        d_us = 400_000
        f_big, _ = encode(big, enc, duration_us=d_us, t0_us=0)
        f_small, _ = encode(small, small_enc, duration_us=d_us, t0_us=0)
        # floor(floor((x + u)·6.25) / 25) = x // 4: the same frames on both sensors.
        np.testing.assert_array_equal(f_big, f_small)
    noisy = recording(data["big"], 3)
    assert noisy["x"].max() < 1280 and noisy["y"].max() < 800
    frames, stats = encode(noisy, enc)
    assert frames.shape[1:] == (2, 32, 32) and stats["outside_crop"] > 0   # noise beside the crop


def test_subjects_differ_more_than_repeats():
    a0, _ = synth.subject_scene(0, 0, 0, (2_100_000, 2_600_000))
    a1, d1 = synth.subject_scene(0, 0, 1, (2_100_000, 2_600_000))
    b0, _ = synth.subject_scene(0, 1, 0, (2_100_000, 2_600_000))
    assert abs(a0.cx - a1.cx) <= 6 and abs(a0.size / a1.size - 1) <= 0.11
    assert (a0.rate, a0.noise) == (a1.rate, a1.noise) and a0.rate != b0.rate
    assert d1 % synth.DURATION_QUANTUM_US == 0 and 2_100_000 <= d1 <= 2_600_000


def test_refuses_non_empty_output_and_replaces_with_overwrite(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    args = dict(n_subjects=2, test_subjects=1, repeats=1, duration_us=(40_000, 40_000), noise=False)
    with pytest.raises(InputError, match="not empty"):
        synth.generate(out, **args)
    assert (out / "mine.txt").read_text() == "keep"
    synth.generate(out, **args, overwrite=True)
    assert not (out / "mine.txt").exists() and (out / "index.csv").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ds"]       # no temp folder left
    (tmp_path / "empty").mkdir()
    synth.generate(tmp_path / "empty", **args)                          # an empty folder is fine
    assert (tmp_path / "empty" / "dataset.json").is_file()


@pytest.mark.parametrize("kwargs, message", [
    (dict(n_subjects=3, test_subjects=3), "fewer than subjects"),
    (dict(repeats=0), "repeats"),
    (dict(duration_us=(500_000, 400_000)), "duration_us"),
    (dict(sensor_size=(8, 128)), "too small"),
    (dict(seed=-1), "seed"),
    (dict(encoding=Encoding((64, 64), (64, 64), 2)), "encoding"),
])
def test_generate_rejects_bad_arguments(tmp_path, kwargs, message):
    with pytest.raises(InputError, match=message):
        synth.generate(tmp_path / "x", **kwargs)
    assert not (tmp_path / "x").exists()


def test_encoding_override_is_written(tmp_path):
    enc = Encoding((128, 128), (96, 96), 3, bin_us=1000)
    out = synth.generate(tmp_path / "o", n_subjects=2, test_subjects=1, repeats=1,
                         duration_us=(40_000, 40_000), encoding=enc)
    assert Encoding.from_dict(json.loads((out / "dataset.json").read_text())["encoding"]) == enc


# --- CLI ------------------------------------------------------------------------------

def test_cli_main_writes_and_summarises(tmp_path, capsys):
    out = tmp_path / "cli"
    assert main(["data", "synth", "--out", str(out), "--subjects", "2", "--test-subjects", "1",
                 "--repeats", "1", "--seed", "5", "--no-noise"]) == 0
    line = capsys.readouterr().out.strip()
    assert line == f"wrote {2 * N_CLASSES} recordings of {N_CLASSES} classes ({N_CLASSES} train, {N_CLASSES} test) to {out}"
    assert read_meta(out)["generator"]["seed"] == 5 and read_meta(out)["generator"]["noise"] is False
    assert len(read_index(out)) == 2 * N_CLASSES
    assert main(["data", "synth", "--out", str(out), "--subjects", "2", "--test-subjects", "1"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert main(["data", "synth", "--out", str(tmp_path / "bad"), "--subjects", "2",
                 "--test-subjects", "2"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("eevact: error: ") and err.count("\n") == 1


def test_cli_help_lists_the_options(capsys):
    with pytest.raises(SystemExit) as exit_:
        main(["data", "synth", "--help"])
    assert exit_.value.code == 0
    text = capsys.readouterr().out
    for option in ("--out", "--seed", "--sensor-size", "--subjects", "--test-subjects", "--repeats",
                   "--no-noise", "--force"):
        assert option in text


def test_cli_subprocess_exit_codes(tmp_path):
    exe = Path(sys.executable).with_name("eevact")
    out = tmp_path / "sub"
    cmd = [str(exe), "data", "synth", "--out", str(out), "--subjects", "2", "--test-subjects", "1",
           "--repeats", "1", "--sensor-size", "1280", "800"]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert f"to {out}" in done.stdout and read_meta(out)["sensor_size"] == [1280, 800]
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert again.returncode == 2 and again.stderr.startswith("eevact: error: ")
    assert "Traceback" not in again.stderr
    forced = subprocess.run(cmd + ["--force"], capture_output=True, text=True, timeout=120)
    assert forced.returncode == 0, forced.stderr
