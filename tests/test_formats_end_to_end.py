"""`eevact train` and `eevact evaluate` straight from the THU EACT-50 and CHL layouts (--format)."""
import json

import numpy as np
import pytest
import torch

from eevact.cli import main
from eevact.eventdata.formats import thu_class_names

# A small network and a coarse encoding (600x600 crop / 20 -> 30x30 frames, 10 ms bins)
# so that one epoch on six recordings takes seconds; every other setting is the default.
CONFIG = """
[network]
common = 4
ventral = [4, 4]
dorsal = [4, 4]
fusion = 8
common_stride = 2
[train]
epochs = 1
batch_size = 2
crop_ms = 100
[encoding]
bin_us = 10000
"""


def random_events(rng, n, width, height, duration_us):
    """x, y inside the central 600x600 (THU) / 260x260 (CHL) window, sorted t, ±1 polarity."""
    x = rng.integers((width - min(width, 600)) // 2, (width + min(width, 600)) // 2, n)
    y = rng.integers((height - min(height, 600)) // 2, (height + min(height, 600)) // 2, n)
    t = np.sort(rng.integers(1000, 1000 + duration_us, n))
    p = rng.choice([-1, 1], n)
    return x, y, t, p


def write_thu(root, rng):
    """Four train and two test CSVs (row y, col x, adc, polarity, t) with 0-polarity rows mixed in."""
    (root / "csv").mkdir(parents=True)
    lists = {"train": [], "test": []}
    for i, (split, label) in enumerate([("train", 0), ("train", 1), ("train", 0), ("train", 1),
                                        ("test", 0), ("test", 1)]):
        x, y, t, p = random_events(rng, 3000, 1280, 800, 300_000)
        p[::7] = 0
        name = f"A{label}P{i + 1}C0-2021_11_0{i}.csv"
        rows = "\n".join(f"{yy},{xx},0,{pp},{tt}" for xx, yy, tt, pp in zip(x, y, t, p))
        (root / "csv" / name).write_text(rows + "\n")
        lists[split].append(f"csv/{name},{label}")
    for split, lines in lists.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    return 50, (30, 30), 1280


def write_chl(root, rng):
    """Four train and two test .npy arrays N×4 [x, y, t, p]; list lines carry the release's prefix."""
    (root / "npy").mkdir(parents=True)
    lists = {"train": [], "test": []}
    for i, (split, label) in enumerate([("train", 2), ("train", 3), ("train", 2), ("train", 3),
                                        ("test", 2), ("test", 3)]):
        x, y, t, p = random_events(rng, 3000, 346, 260, 300_000)
        np.save(root / "npy" / f"rec{i}.npy", np.stack([x, y, t, (p > 0).astype(np.int64)], axis=1))
        lists[split].append(f"DVS-action-data-npy/npy/rec{i}.npy {label}")
    for split, lines in lists.items():
        (root / f"{split}.txt").write_text("\n".join(lines) + "\n")
    # 260x260 crop / 20 is not an integer: this format's test uses / 13 -> 20x20
    return 50, (20, 20), 346


@pytest.mark.parametrize("fmt,writer,downsample", [("thu-eact-50", write_thu, 20),
                                                   ("thu-eact-50-chl", write_chl, 13)])
def test_train_and_evaluate_from_a_real_dataset_layout(tmp_path, fmt, writer, downsample, one_thread):
    rng = np.random.default_rng(0)
    data = tmp_path / "data"
    n_classes, frame_hw, sensor_w = writer(data, rng)
    config = tmp_path / "run.toml"
    config.write_text(CONFIG + f"downsample = {downsample}\n")
    run, ev = tmp_path / "run", tmp_path / "eval"
    assert main(["train", "--data", str(data), "--format", fmt, "--out", str(run), "--config", str(config),
                 "--threads", "1", "--quiet"]) == 0
    checkpoint = torch.load(run / "model.pt", weights_only=True)
    assert checkpoint["encoding"]["sensor_size"][0] == sensor_w
    assert checkpoint["encoding"]["downsample"] == downsample and checkpoint["encoding"]["bin_us"] == 10000
    assert checkpoint["config"]["input_size"] == list(frame_hw)
    assert checkpoint["config"]["n_classes"] == n_classes
    assert checkpoint["class_names"] == thu_class_names()
    assert checkpoint["metadata"]["train_samples"] == 4
    assert main(["evaluate", str(run / "model.pt"), "--data", str(data), "--format", fmt,
                 "--out", str(ev)]) == 0
    report = json.loads((ev / "eval.json").read_text())
    assert report["n_samples"] == 2 and set(report["topk"]) == {"1", "3", "5"}
    # the recordings span ~300 ms of 10 ms bins from their first event: 29-30 outputs
    assert 29 <= len(report["observation_times_s"]) <= 30
    # a folder of the wrong format is a one-line error, exit 2
    assert main(["evaluate", str(run / "model.pt"), "--data", str(data), "--out", str(ev)]) == 2
