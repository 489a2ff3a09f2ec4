"""Dataset formats: THU E-ACT-50 CSVs, CHL .npy, the folder format, on tiny hand-written files."""
import hashlib
import json

import numpy as np
import pytest
import torch

from eevact.errors import InputError
from eevact.eventdata.dataset import EventDataset
from eevact.eventdata.events import EVENT_DTYPE, Encoding, make_events
from eevact.eventdata.formats import (CHL_ENCODING, FORMATS, THU_ENCODING, DatasetSource, Record, load_chl_npy,
                                  load_thu_csv, open_dataset, read_index, read_int_csv, scan_dataset,
                                  subject_of, thu_class_names)

# One THU recording, as the CeleX-V SDK writes it: row (y), col (x), adc, polarity, t (µs).
# Unsorted, not starting at 0, with polarity-0 rows, a tie at t = 5000, an off-sensor column
# (x = 1280), a blank line and CRLF endings.
THU_ROWS = [
    "10,20,300,1,7000",     # line 1
    "11,21,301,0,6500",     # line 2: polarity 0, dropped
    "12,22,302,-1,5000",    # line 3
    "",                     # line 4: blank
    "13,23,303,1,5000",     # line 5: same t as line 3, stays after it
    "14,1280,304,1,5500",   # line 6: x off the 1280-wide sensor, dropped
    "799,1279,305,-1,9000",  # line 7: the last pixel
]


def write_thu(root, rows=None, train=None, test=None):
    root.mkdir(parents=True, exist_ok=True)
    (root / "videos").mkdir(exist_ok=True)
    (root / "videos" / "A3P12C1-2021_11_05.csv").write_bytes(
        ("\r\n".join(THU_ROWS if rows is None else rows) + "\r\n").encode())
    (root / "videos" / "A0P40C2-2021_11_06.csv").write_text("5,6,0,1,100\n7,8,0,-1,300\n")
    (root / "train.txt").write_text("\n".join(train or ["videos/A3P12C1-2021_11_05.csv,3"]) + "\n")
    (root / "test.txt").write_text("\n".join(test or ["videos/A0P40C2-2021_11_06.csv,0"]) + "\n")
    return root


def fields(events):
    return [(int(e["x"]), int(e["y"]), int(e["t"]), bool(e["p"])) for e in events]


def test_thu_csv_fields_by_hand(tmp_path):
    root = write_thu(tmp_path / "thu")
    events, stats = load_thu_csv(root / "videos" / "A3P12C1-2021_11_05.csv")
    assert events.dtype == EVENT_DTYPE
    assert fields(events) == [(22, 12, 5000, False), (23, 13, 5000, True), (20, 10, 7000, True),
                              (1279, 799, 9000, False)]
    assert stats == {"rows": 6, "dropped_polarity_0": 1, "dropped_out_of_range": 1, "events": 4}


def test_thu_source(tmp_path):
    root = write_thu(tmp_path / "thu")
    source = open_dataset(root, "thu-eact-50")
    assert isinstance(source, DatasetSource) and source.format == "thu-eact-50" and source.root == root
    assert len(source.class_names) == 50 and source.class_names[0] == "Walking"
    assert source.class_names[49] == "Lifting chairs (two-players)" and source.class_names == thu_class_names()
    assert source.sensor_size == (1280, 800) and source.flip_labels == list(range(50))
    assert source.encoding == THU_ENCODING == Encoding((1280, 800), (600, 600), 6, bin_us=2000)
    assert source.encoding.frame_shape == (2, 100, 100)
    assert source.records == [
        Record((root / "videos/A3P12C1-2021_11_05.csv").resolve(), 3, "P12", "train"),
        Record((root / "videos/A0P40C2-2021_11_06.csv").resolve(), 0, "P40", "test")]
    assert fields(source.load_events(source.records[1])) == [(6, 5, 100, True), (8, 7, 300, False)]
    first = source.fingerprint()
    assert first == open_dataset(root, "thu-eact-50").fingerprint() and len(first) == 64
    (root / "test.txt").write_text("videos/A0P40C2-2021_11_06.csv,1\n")
    assert open_dataset(root, "thu-eact-50").fingerprint() != first


def test_subject_from_the_file_name():
    assert subject_of("x/A12P7C0-2021_11_05_14_02_50.csv") == "P7"
    assert subject_of("P3/A1P03C1.npy") == "P3"
    assert subject_of("recording.csv") == "unknown"


@pytest.mark.parametrize("rows, message", [
    (["1,2,3,1,10", "1,2,3,1,abc"], r"bad\.csv line 2: field 5 is not an integer"),
    (["1,2,3,1,10", "", "1,2,3,2,11"], r"bad\.csv line 3: polarity 2 is not -1, 0 or 1"),
    (["1,2,3,1"], r"bad\.csv line 1: has 4 field\(s\), need at least 5"),
    (["1,2,3,1,10", "1,2,3,1,11,7"], r"bad\.csv line 2: has 6 fields, the first data line has 5"),
    (["1,2,3,1,10", "1,2,3,1,-4"], r"bad\.csv line 2: negative timestamp -4"),
    (["1,2,3,1,10.5"], r"bad\.csv line 1: field 5 is not an integer \(it has a fraction\)"),
    (["1,2,3,1,99999999999999999999"], r"bad\.csv line 1: field 5 does not fit int64"),
    (["1,2,3,0,10", "1,2,3,0,11"], r"bad\.csv: no events: all 2 rows have polarity 0"),
    (["", "  "], r"bad\.csv: empty file"),
])
def test_thu_csv_errors_name_path_and_line(tmp_path, rows, message):
    path = tmp_path / "bad.csv"
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(InputError, match=message):
        load_thu_csv(path)


def test_csv_reader_details(tmp_path):
    path = tmp_path / "x.csv"
    path.write_text(" 1 , 2.0 ,junk, -3 ,+4\n\n5,6,,7,8")             # no newline at the end
    values, lines = read_int_csv(path, (4, 0, 1, 3))          # field 2 is not read, so not checked
    assert values.tolist() == [[4, 1, 2, -3], [8, 5, 6, 7]] and lines.tolist() == [1, 3]
    with pytest.raises(InputError, match=r"missing\.csv: cannot read"):
        read_int_csv(tmp_path / "missing.csv", (0,))


@pytest.mark.parametrize("train, message", [
    (["videos/A3P12C1-2021_11_05.csv,50"], r"train\.txt line 1: label 50 outside 0\.\.49"),
    (["videos/A3P12C1-2021_11_05.csv,3", "videos/A3P12C1-2021_11_05.csv"],
     r"train\.txt line 2: expected 'relative_path,label'"),
    (["videos/A3P12C1-2021_11_05.csv,three"], r"train\.txt line 1: label 'three' is not an integer"),
    (["", "videos/gone.csv,1"], r"train\.txt line 2: recording .*gone\.csv not found"),
])
def test_thu_list_errors_name_path_and_line(tmp_path, train, message):
    root = write_thu(tmp_path / "thu", train=train)
    with pytest.raises(InputError, match=message):
        open_dataset(root, "thu-eact-50")


def test_missing_lists_and_bad_arguments(tmp_path):
    root = write_thu(tmp_path / "thu")
    (root / "test.txt").unlink()
    with pytest.raises(InputError, match=r"test\.txt not found"):
        open_dataset(root, "thu-eact-50")
    source, problems = scan_dataset(root, "thu-eact-50")      # the train list still reads
    assert len(source.records) == 1 and len(problems) == 1
    with pytest.raises(InputError, match="unknown dataset format 'thu'"):
        open_dataset(root, "thu")
    with pytest.raises(InputError, match="does not exist"):
        open_dataset(tmp_path / "nowhere", "thu-eact-50")
    assert FORMATS == ("folder", "thu-eact-50", "thu-eact-50-chl")


def write_chl(root):
    root.mkdir(parents=True, exist_ok=True)
    # [x, y, t, p] rows, float as in the release, unsorted, x = 346 off the sensor, p = -1/+1.
    np.save(root / "A1P2C0-2021_11_06.npy", np.array(
        [[5, 6, 300, 1], [7, 8, 100, -1], [346, 1, 200, 1], [345, 259, 100, 1]], dtype=np.float64))
    # p = 0/1, int.
    np.save(root / "A7P9C3-2021_11_06.npy", np.array([[1, 2, 10, 0], [3, 4, 20, 1]], dtype=np.int64))
    (root / "train.txt").write_text("../DVS-action-data-npy/A1P2C0-2021_11_06.npy 1\n")
    (root / "test.txt").write_text("A7P9C3-2021_11_06.npy   7\r\n")
    return root


def test_chl_source_and_events(tmp_path):
    root = write_chl(tmp_path / "chl")
    source = open_dataset(root, "thu-eact-50-chl")
    assert source.sensor_size == (346, 260) and source.encoding == CHL_ENCODING
    assert source.encoding.frame_shape == (2, 130, 130) and len(source.class_names) == 50
    assert source.records == [Record((root / "A1P2C0-2021_11_06.npy").resolve(), 1, "P2", "train"),
                              Record((root / "A7P9C3-2021_11_06.npy").resolve(), 7, "P9", "test")]
    assert fields(source.load_events(source.records[0])) == [(7, 8, 100, False), (345, 259, 100, True),
                                                             (5, 6, 300, True)]
    assert fields(source.load_events(source.records[1])) == [(1, 2, 10, False), (3, 4, 20, True)]
    _, stats = load_chl_npy(root / "A1P2C0-2021_11_06.npy")
    assert stats["dropped_out_of_range"] == 1 and stats["events"] == 3


def test_chl_errors_name_the_path(tmp_path):
    bad = tmp_path / "flat.npy"
    np.save(bad, np.zeros((3, 3)))
    with pytest.raises(InputError, match=r"flat\.npy: expected a numeric N×4 array"):
        load_chl_npy(bad)
    frac = tmp_path / "frac.npy"
    np.save(frac, np.array([[1.5, 2, 3, 1]]))
    with pytest.raises(InputError, match=r"frac\.npy: field x holds a non-integer"):
        load_chl_npy(frac)
    empty = tmp_path / "empty.npy"
    np.save(empty, np.zeros((0, 4)))
    with pytest.raises(InputError, match=r"empty\.npy: recording holds no events"):
        load_chl_npy(empty)
    text = tmp_path / "text.npy"
    text.write_text("not numpy")
    with pytest.raises(InputError, match=r"text\.npy: cannot load"):
        load_chl_npy(text)
    structured = tmp_path / "s.npy"
    np.save(structured, make_events([3, 1], [1, 1], [9, 2], [True, False]))
    assert fields(load_chl_npy(structured)[0]) == [(1, 1, 2, False), (3, 1, 9, True)]
    root = write_chl(tmp_path / "chl")
    (root / "train.txt").write_text("only-a-path.npy\n")
    with pytest.raises(InputError, match=r"train\.txt line 1: expected 'path label'"):
        open_dataset(root, "thu-eact-50-chl")


def write_folder(root):
    root.mkdir(parents=True, exist_ok=True)
    np.save(root / "a.npy", make_events([1, 2], [1, 1], [0, 1000], [True, False]))
    np.save(root / "b.npy", make_events([3], [3], [50], [True]))
    (root / "index.csv").write_text("path,label,subject,split\na.npy,0,s1,train\nb.npy,1,s2,test\n")
    enc = Encoding((4, 4), (4, 4), 1, bin_us=1000)
    (root / "dataset.json").write_text(json.dumps({"sensor_size": [4, 4], "class_names": ["a", "b"],
                                                   "encoding": enc.to_dict(), "flip_labels": [1, 0]}))
    return root, enc


def test_folder_source_matches_the_index_and_the_old_fingerprint(tmp_path):
    root, enc = write_folder(tmp_path / "f")
    source = open_dataset(root)
    assert source.format == "folder" and source.records == read_index(root)
    assert source.class_names == ["a", "b"] and source.flip_labels == [1, 0] and source.encoding == enc
    assert fields(source.load_events(source.records[0])) == [(1, 1, 0, True), (2, 1, 1000, False)]
    h = hashlib.sha256()
    for name in ("index.csv", "dataset.json"):
        h.update(name.encode())
        h.update((root / name).read_bytes())
    assert source.fingerprint() == h.hexdigest()


def test_event_dataset_reads_every_format(tmp_path):
    root = write_thu(tmp_path / "thu")
    ds = EventDataset(root, "train", None, format="thu-eact-50")
    assert ds.encoding == THU_ENCODING and ds.class_names[3] == "Running in circles" and ds.labels == [3]
    frames, label = ds[0]
    # The default crop starts at x0 = 340, y0 = 100: every event lies outside it; T = ceil(4001 / 2000).
    assert frames.shape == (3, 2, 100, 100) and label == 3 and frames.sum() == 0
    plain = Encoding((1280, 800), (1280, 800), 1, bin_us=1000)
    source = open_dataset(root, "thu-eact-50")
    frames, _ = EventDataset(source, "train", plain)[0]
    # t0 = 5000, last 9000 → T = ceil(4001 / 1000) = 5 bins.
    assert frames.shape == (5, 2, 800, 1280) and int(frames.sum()) == 4
    assert frames[0, 0, 12, 22] == 1 and frames[0, 1, 13, 23] == 1 and frames[2, 1, 10, 20] == 1
    assert frames[4, 0, 799, 1279] == 1
    chl = EventDataset(write_chl(tmp_path / "chl"), "test", None, format="thu-eact-50-chl")
    assert chl[0][0].shape == (1, 2, 130, 130) and chl[0][1] == 7
    with pytest.raises(InputError, match=r"sensor_size \[4, 4\] differs from the dataset's \[1280, 800\]"):
        EventDataset(source, "train", Encoding((4, 4), (4, 4), 1))


def test_event_cache_is_bounded_least_recently_used_first(tmp_path):
    root, enc = write_folder(tmp_path / "f")
    (root / "index.csv").write_text("path,label,subject,split\na.npy,0,s1,train\nb.npy,1,s2,train\n")
    size_a, size_b = 2 * EVENT_DTYPE.itemsize, EVENT_DTYPE.itemsize
    ds = EventDataset(root, "train", enc, cache_bytes=size_a)
    a = ds.events(0)
    assert ds.events(0) is a and ds.cached_bytes == size_a
    ds.events(1)                                      # a goes out to make room for b
    assert ds.cached_bytes == size_b and ds.events(0) is not a
    ds = EventDataset(root, "train", enc, cache_bytes=0)
    assert ds.events(0) is not ds.events(0) and ds.cached_bytes == 0
    ds = EventDataset(root, "train", enc)
    assert ds.cache_bytes == 2 * 1024 ** 3 and ds.events(1) is ds.events(1)
    with pytest.raises(InputError, match="cache_bytes"):
        EventDataset(root, "train", enc, cache_bytes=-1)
    frames, _ = ds[0]
    assert isinstance(frames, torch.Tensor)
