"""The dataset folder format, crops, augmentation and batching, on hand-made folders."""
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from eevact.errors import InputError
from eevact.eventdata.dataset import (Augmentation, EventDataset, Record, augment_events, collate_padded,
                                  load_events, read_index, read_meta)
from eevact.eventdata.events import EVENT_DTYPE, Encoding, make_events

# Sensor 16×16, no crop, downsample 2 → 8×8 frames, 1 ms bins.
ENC = Encoding((16, 16), (16, 16), 2, bin_us=1000)


def line_recording():
    """One ON event per ms, at t = 500 + 1000·k, x = k, y = 3 (k = 0..15)."""
    k = np.arange(16)
    return make_events(k, np.full(16, 3), 500 + 1000 * k, np.ones(16, bool))


def dot_recording():
    """Ten ON events at pixel (3, 5), one per ms from t = 0."""
    return make_events(np.full(10, 3), np.full(10, 5), 1000 * np.arange(10), np.ones(10, bool))


def write_dataset(root: Path, recordings=None, rows=None, meta=None) -> Path:
    root.mkdir(parents=True, exist_ok=True)
    recordings = recordings or {"line.npy": line_recording(), "dot.npy": dot_recording(),
                                "other.npy": dot_recording()}
    for name, events in recordings.items():
        np.save(root / name, events)
    rows = rows or ["line.npy,0,a,train", "dot.npy,1,b,train", "other.npy,2,c,test"]
    (root / "index.csv").write_text("path,label,subject,split\n" + "\n".join(rows) + "\n")
    meta = {"sensor_size": [16, 16], "class_names": ["zero", "one", "two"],
            "encoding": ENC.to_dict(), "flip_labels": [0, 2, 1], **(meta or {})}
    (root / "dataset.json").write_text(json.dumps(meta))
    return root


@pytest.fixture
def root(tmp_path):
    return write_dataset(tmp_path / "ds")


def test_read_index_and_meta(root):
    records = read_index(root)
    assert records == [Record((root / "line.npy").resolve(), 0, "a", "train"),
                       Record((root / "dot.npy").resolve(), 1, "b", "train"),
                       Record((root / "other.npy").resolve(), 2, "c", "test")]
    assert all(r.path.is_absolute() for r in records)
    assert read_meta(root)["class_names"] == ["zero", "one", "two"]


def test_whole_recording_from_its_first_event(root):
    ds = EventDataset(root, "train", ENC)
    assert len(ds) == 2 and ds.labels == [0, 1]
    frames, label = ds[0]
    # t0 = 500, last = 15500 → T = ceil(15001 / 1000) = 16; event k in bin k at column k // 2.
    assert frames.dtype == torch.uint8 and frames.shape == (16, 2, 8, 8) and label == 0
    expected = torch.zeros(16, 2, 8, 8, dtype=torch.uint8)
    for k in range(16):
        expected[k, 1, 1, k // 2] = 1
    assert torch.equal(frames, expected)
    assert len(EventDataset(root, "test", None)) == 1 and len(EventDataset(root, "all", ENC)) == 3


def test_random_crops_have_the_length_and_lie_inside_the_recording(root):
    ds = EventDataset(root, "train", ENC, crop_us=5000, seed=1)
    starts = set()
    for epoch in range(12):
        ds.set_epoch(epoch)
        frames, _ = ds[0]
        assert frames.shape == (5, 2, 8, 8)
        # One event per ms: a 5 ms window inside the recording holds exactly one per bin.
        assert frames.sum(dim=(1, 2, 3)).tolist() == [1] * 5
        cols = frames[:, 1, 1].argmax(dim=1)          # column k // 2 of the event in each bin
        assert torch.all(cols[1:] >= cols[:-1])
        starts.add(tuple(frames.flatten().nonzero().flatten().tolist()))
        again, _ = ds[0]
        assert torch.equal(frames, again)             # same seed and epoch → same crop
    assert len(starts) > 3                            # epochs move the window
    long = EventDataset(root, "train", ENC, crop_us=30_000)
    frames, _ = long[0]                               # longer than the recording: from its start
    assert frames.shape[0] == 30 and frames.sum() == 16 and frames[0, 1, 1, 0] == 1


def test_flip_mirrors_the_pixel_and_the_label(root):
    flip = EventDataset(root, "train", ENC, augment=Augmentation(max_shift=0, zoom=(1, 1), flip_p=1.0))
    frames, label = flip[1]
    # x = 3 → 16 − 1 − 3 = 12 → column 6; y = 5 → row 2; class "one" mirrors to "two".
    assert label == 2 and frames[:, 1, 2, 6].tolist() == [1] * 10 and frames.sum() == 10
    plain = EventDataset(root, "train", ENC, augment=Augmentation(max_shift=0, zoom=(1, 1), flip_p=0.0))
    frames, label = plain[1]
    assert label == 1 and frames[:, 1, 2, 1].tolist() == [1] * 10


def test_zoom_about_the_centre_by_hand():
    events = make_events([3], [5], [0], [True])
    # x' = floor(8 + (3.5 − 8)·1.5) = floor(1.25) = 1, y' = floor(8 + (5.5 − 8)·1.5) = 4.
    out = augment_events(events, (16, 16), flip=False, zoom=1.5)
    assert (out["x"][0], out["y"][0]) == (1, 4)
    out = augment_events(events, (16, 16), flip=False, zoom=0.5)      # floor(5.75), floor(6.75)
    assert (out["x"][0], out["y"][0]) == (5, 6)
    out = augment_events(events, (16, 16), flip=True, zoom=1.0, shift=(2, -1))
    assert (out["x"][0], out["y"][0]) == (14, 4)
    assert augment_events(events, (16, 16), flip=False, shift=(-4, 0)).size == 0   # pushed off


def test_shift_stays_within_its_reach_and_is_seeded(root):
    def columns(seed):
        ds = EventDataset(root, "train", ENC, augment=Augmentation(max_shift=1, zoom=(1, 1), flip_p=0),
                          seed=seed)
        out = []
        for epoch in range(10):
            ds.set_epoch(epoch)
            frames, _ = ds[1]
            assert frames.sum() == 10                  # x = 3 ± 2 stays on the sensor
            out.append(int(frames[0, 1].sum(dim=0).argmax()))
        return out
    a = columns(0)
    assert set(a) <= {0, 1, 2} and len(set(a)) > 1    # x ∈ [1, 5] → column x // 2
    assert columns(0) == a and columns(7) != a


def test_default_augmentation_keeps_shape_and_label_set(root):
    ds = EventDataset(root, "train", ENC, crop_us=4000, augment=True, seed=3)
    for epoch in range(4):
        ds.set_epoch(epoch)
        frames, label = ds[1]
        assert frames.shape == (4, 2, 8, 8) and label in (1, 2)
    assert ds.events(0) is ds.events(0)              # cached per dataset object


def test_collate_pads_with_zeros_at_the_end():
    a = torch.full((3, 2, 8, 8), 7, dtype=torch.uint8)
    b = torch.arange(5 * 2 * 8 * 8, dtype=torch.int64).reshape(5, 2, 8, 8).remainder(200).to(torch.uint8)
    frames, labels, lengths = collate_padded([(a, 4), (b, 1)])
    assert frames.shape == (5, 2, 2, 8, 8) and frames.dtype == torch.uint8
    assert torch.equal(frames[:3, 0], a) and frames[3:, 0].sum() == 0 and torch.equal(frames[:, 1], b)
    assert labels.dtype == torch.int64 and labels.tolist() == [4, 1]
    assert lengths.dtype == torch.int64 and lengths.tolist() == [3, 5]
    with pytest.raises(ValueError, match="frame shapes"):
        collate_padded([(a, 0), (torch.zeros(2, 2, 4, 4, dtype=torch.uint8), 1)])


# --- broken folders -------------------------------------------------------------------

@pytest.mark.parametrize("rows, message", [
    (["line.npy,0,a,train", "gone.npy,1,b,train"], r"index.csv line 3: recording .*gone\.npy not found"),
    (["line.npy,zero,a,train"], r"index.csv line 2: label 'zero' is not an integer"),
    (["line.npy,0,a,train", "dot.npy,0,b,train", "dot.npy,3,b,test"], r"line 4: label 3 outside 0\.\.2"),
    (["line.npy,0,a,validation"], r"line 2: split 'validation'"),
    (["line.npy,0,,train"], r"line 2: every row needs"),
])
def test_broken_index_names_path_and_line(tmp_path, rows, message):
    root = write_dataset(tmp_path / "ds", rows=rows)
    with pytest.raises(InputError, match=message):
        read_index(root)


def test_broken_folder_errors(tmp_path, root):
    with pytest.raises(InputError, match="index.csv not found"):
        read_index(tmp_path)
    (tmp_path / "index.csv").write_text("path,label,subject,split\n")
    with pytest.raises(InputError, match="dataset.json not found"):
        read_index(tmp_path)
    (root / "index.csv").write_text("file,label,subject,split\nline.npy,0,a,train\n")
    with pytest.raises(InputError, match="line 1 lacks column.*path"):
        read_index(root)
    (root / "index.csv").write_text("path,label,subject,split\n")
    with pytest.raises(InputError, match="lists no recordings"):
        read_index(root)


@pytest.mark.parametrize("meta, message", [
    ({"sensor_size": [32, 16]}, "encoding sensor_size .* differs"),
    ({"class_names": []}, "class_names"),
    ({"flip_labels": [0, 1, 1]}, "flip_labels"),
    ({"encoding": {"sensor_size": [16, 16], "crop_size": [15, 16], "downsample": 2}}, "divisible"),
])
def test_broken_meta(tmp_path, meta, message):
    root = write_dataset(tmp_path / "ds", meta=meta)
    with pytest.raises(InputError, match=message):
        read_meta(root)


def test_load_events_errors_name_the_path(tmp_path):
    text = tmp_path / "text.npy"
    text.write_text("not numpy")
    with pytest.raises(InputError, match=r"text\.npy: cannot load"):
        load_events(text)
    objects = tmp_path / "objects.npy"
    np.save(objects, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(InputError, match=r"objects\.npy: cannot load"):
        load_events(objects)
    unsorted = tmp_path / "unsorted.npy"
    np.save(unsorted, make_events([0, 0], [0, 0], [5, 2], [True, True]))
    with pytest.raises(InputError, match=r"unsorted\.npy: timestamps not sorted"):
        load_events(unsorted)
    plain = tmp_path / "plain.npy"
    np.save(plain, np.zeros(4))
    with pytest.raises(InputError, match=r"plain\.npy: events must be a structured array"):
        load_events(plain)
    wide = tmp_path / "wide.npy"
    np.save(wide, make_events([1, 40], [1, 1], [0, 1], [True, False]))
    assert load_events(wide, (16, 16)).dtype == EVENT_DTYPE and load_events(wide, (16, 16)).size == 1


def test_dataset_argument_errors(root):
    with pytest.raises(InputError, match="sensor_size"):
        EventDataset(root, "train", Encoding((32, 32), (32, 32), 2))
    with pytest.raises(InputError, match="split"):
        EventDataset(root, "val", ENC)
    with pytest.raises(InputError, match="crop_us"):
        EventDataset(root, "train", ENC, crop_us=0)
