"""Event validation and the frame encoding, checked on hand-built recordings."""
import json

import numpy as np
import pytest

from eevact.errors import InputError
from eevact.eventdata.events import (EVENT_DTYPE, Encoding, default_encoding, encode, make_events,
                                 reverse_time, sort_events, validate_events)


def ev(*rows):
    """Events from (x, y, t, p) tuples."""
    return np.array(list(rows), dtype=EVENT_DTYPE)


# --- Encoding -------------------------------------------------------------------------

def test_encoding_geometry_and_json_round_trip():
    enc = Encoding((1280, 800), (600, 600), 6)
    assert enc.frame_shape == (2, 100, 100)
    assert enc.crop_origin == (340, 100)
    assert (enc.bin_us, enc.max_count) == (2000, 15)
    again = Encoding.from_dict(json.loads(json.dumps(enc.to_dict())))
    assert again == enc and isinstance(again.sensor_size, tuple)
    assert Encoding((128, 96), (64, 32), 4).frame_shape == (2, 8, 16)


@pytest.mark.parametrize("kwargs, field", [
    (dict(sensor_size=(0, 10), crop_size=(4, 4), downsample=1), "sensor_size"),
    (dict(sensor_size=(10, 10), crop_size=(4,), downsample=1), "crop_size"),
    (dict(sensor_size=(10, 10), crop_size=(12, 4), downsample=1), "crop_size"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=4), "downsample"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=0), "downsample"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=2, bin_us=0), "bin_us"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=2, max_count=0), "max_count"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=2, max_count=70000), "max_count"),
    (dict(sensor_size=(10, 10), crop_size=(6, 6), downsample=True), "downsample"),
])
def test_encoding_rejects_bad_fields(kwargs, field):
    with pytest.raises(InputError, match=field):
        Encoding(**kwargs)


def test_encoding_from_dict_errors():
    with pytest.raises(InputError, match="unknown field.*colour"):
        Encoding.from_dict({"sensor_size": [4, 4], "crop_size": [4, 4], "downsample": 1, "colour": 1})
    with pytest.raises(InputError, match="missing.*downsample"):
        Encoding.from_dict({"sensor_size": [4, 4], "crop_size": [4, 4]})


def test_default_encoding_gives_32_square_frames():
    assert default_encoding((128, 128)) == Encoding((128, 128), (128, 128), 4)
    big = default_encoding((1280, 800))
    assert (big.crop_size, big.downsample, big.crop_origin) == ((800, 800), 25, (240, 0))
    assert default_encoding((346, 260)).crop_size == (256, 256)
    assert default_encoding((20, 24)).frame_shape == (2, 20, 20)


# --- encode ---------------------------------------------------------------------------

def test_encode_crop_downsample_bins_and_polarity_by_hand():
    # Sensor 8×6, crop 4×4 → origin (2, 1); downsample 2 → 2×2 frames; bins of 10 µs.
    enc = Encoding((8, 6), (4, 4), 2, bin_us=10)
    events = ev(
        (2, 1, 100, True),    # crop (0,0) → out (0,0), bin 0, ON
        (3, 2, 105, True),    # crop (1,1) → out (0,0), bin 0, ON: same cell → count 2
        (5, 1, 109, False),   # crop (3,0) → out (0,1) [row 0, col 1], bin 0, OFF
        (4, 4, 110, False),   # crop (2,3) → out row 1, col 1, bin 1 (t − t0 = 10)
        (1, 2, 112, True),    # x < 2: outside the crop
        (6, 2, 113, True),    # x = 6 = x0 + cw: outside the crop
        (2, 5, 114, True),    # y = 5 = y0 + ch: outside the crop
        (2, 4, 129, True),    # crop (0,3) → out row 1, col 0, bin 2 (the last, t − t0 = 29)
    )
    frames, stats = encode(events, enc)
    expected = np.zeros((3, 2, 2, 2), np.uint8)   # T = ceil((129 − 100 + 1) / 10) = 3
    expected[0, 1, 0, 0] = 2
    expected[0, 0, 0, 1] = 1
    expected[1, 0, 1, 1] = 1
    expected[2, 1, 1, 0] = 1
    assert frames.dtype == np.uint8
    np.testing.assert_array_equal(frames, expected)
    assert stats["outside_crop"] == 3 and stats["outside_window"] == 0 and stats["bins"] == 3


def test_encode_bin_edges_t0_and_duration():
    enc = Encoding((4, 4), (4, 4), 1, bin_us=10)
    events = ev((0, 0, 50, True), (1, 0, 59, True), (2, 0, 60, True), (3, 0, 75, False))
    frames, _ = encode(events, enc)              # t0 = 50: bins [50,60) [60,70) [70,80)
    assert frames.shape == (3, 2, 4, 4)
    assert frames[0, 1, 0].tolist() == [1, 1, 0, 0]
    assert frames[1, 1, 0].tolist() == [0, 0, 1, 0]
    assert frames[2, 0, 0].tolist() == [0, 0, 0, 1]
    # t0 = 0 and 50 µs → bins [0, 50): every event (t ≥ 50) lies after the window.
    frames, stats = encode(events, enc, duration_us=50, t0_us=0)
    assert frames.shape[0] == 5 and frames.sum() == 0 and stats["outside_window"] == 4
    # t0 after the first event, duration 21 → T = 3 (ceil), the event at 59 is before t0.
    frames, stats = encode(events, enc, duration_us=21, t0_us=55)
    assert frames.shape[0] == 3 and stats["outside_window"] == 1
    assert frames[0, 1, 0].tolist() == [0, 1, 1, 0]    # 59 and 60 both in [55, 65)
    assert frames[2, 0, 0, 3] == 1                      # 75 in [75, 85)


def test_encode_paper_geometry_1280x800_to_100x100():
    enc = Encoding((1280, 800), (600, 600), 6)
    events = ev((340, 100, 0, True), (939, 699, 1, False), (346, 106, 2, True),
                (339, 100, 3, True), (940, 400, 4, True), (600, 99, 5, True), (600, 700, 6, True))
    frames, stats = encode(events, enc)
    assert frames.shape == (1, 2, 100, 100)
    assert frames[0, 1, 0, 0] == 1 and frames[0, 0, 99, 99] == 1 and frames[0, 1, 1, 1] == 1
    assert frames.sum() == 3 and stats["outside_crop"] == 4


def test_encode_clips_counts_and_reports_them():
    enc = Encoding((4, 4), (4, 4), 1, bin_us=100)
    events = make_events([1] * 20 + [2] * 3, [1] * 23, np.arange(23), [True] * 23)
    frames, stats = encode(events, enc)
    assert frames[0, 1, 1, 1] == 15 and frames[0, 1, 1, 2] == 3
    assert stats["clipped_events"] == 5 and stats["clipped_cells"] == 1
    wide = Encoding((4, 4), (4, 4), 1, bin_us=100, max_count=300)
    frames, stats = encode(events, wide)
    assert frames.dtype == np.uint16 and frames[0, 1, 1, 1] == 20 and stats["clipped_events"] == 0


def test_encode_validates_foreign_arrays_and_empty_input():
    enc = Encoding((4, 4), (4, 4), 1, bin_us=10)
    foreign = np.array([(1.0, 2.0, 0.0, 1), (9.0, 0.0, 3.0, -1)],
                       dtype=[("t", "f8"), ("x", "f4"), ("y", "f4"), ("p", "i1")])
    # Field order differs: this is t=1, x=2, y=0 ... and t=9 (x=0, y=3).
    frames, stats = encode(foreign, enc)
    assert frames.shape[0] == 1 and frames[0, 1, 0, 2] == 1 and frames[0, 0, 3, 0] == 1
    assert stats["dropped_out_of_range"] == 0
    with pytest.raises(InputError, match="empty"):
        encode(np.empty(0, EVENT_DTYPE), enc)
    frames, _ = encode(np.empty(0, EVENT_DTYPE), enc, duration_us=25, t0_us=0)
    assert frames.shape == (3, 2, 4, 4) and frames.sum() == 0


def test_reverse_time_mirrors_bins_and_swaps_polarity():
    enc = Encoding((4, 4), (4, 4), 1, bin_us=10)
    events = ev((0, 0, 0, True), (1, 2, 13, False), (3, 3, 29, True))
    back = sort_events(reverse_time(events, 30))
    assert back["t"].tolist() == [0, 16, 29] and back["p"].tolist() == [False, True, False]
    a, _ = encode(events, enc, duration_us=30, t0_us=0)
    b, _ = encode(back, enc, duration_us=30, t0_us=0)
    np.testing.assert_array_equal(b, a[::-1, ::-1])


# --- validate_events ------------------------------------------------------------------

def test_validate_drops_and_counts_out_of_range():
    events = ev((0, 0, 0, True), (4, 0, 1, True), (0, 3, 2, False), (-1, 1, 3, True), (3, 2, 4, False))
    out, stats = validate_events(events, (4, 3))
    assert out.dtype == EVENT_DTYPE
    assert out["t"].tolist() == [0, 4] and stats == {"events": 5, "dropped_out_of_range": 3}


def test_validate_does_not_wrap_wide_coordinates_into_range():
    wide = np.array([(65536 + 5, 1, 0, 1), (2, 1, 1, 0)],
                    dtype=[("x", "<i4"), ("y", "<i4"), ("t", "<i8"), ("p", "u1")])
    out, stats = validate_events(wide, (10, 10))
    assert out["x"].tolist() == [2] and stats["dropped_out_of_range"] == 1
    with pytest.raises(InputError, match="int16"):
        validate_events(wide)


def test_validate_converts_tonic_style_and_float_fields():
    arr = np.array([(3, 1, 10.0, -1), (2, 0, 20.0, 1)],
                   dtype=[("x", "<u2"), ("y", "<u2"), ("t", "<f8"), ("p", "<i2")])
    out, _ = validate_events(arr, (4, 4))
    assert out.tolist() == [(3, 1, 10, False), (2, 0, 20, True)]


@pytest.mark.parametrize("events, message", [
    (np.zeros((3, 4)), "structured"),
    ([(0, 0, 0, True)], "structured"),
    (np.zeros(2, dtype=[("x", "i2"), ("y", "i2"), ("t", "i8")]), "lack.*p"),
    (np.empty(0, EVENT_DTYPE), "no events"),
    (ev((0, 0, 5, True), (0, 0, 9, True), (0, 0, 7, True)), "not sorted: event 2 has t=7"),
    (ev((0, 0, -3, True), (0, 0, 9, True)), "negative timestamp t=-3"),
    (np.array([(0.0, 0.0, 1.0, 1), (np.nan, 0.0, 2.0, 1)],
              dtype=[("x", "f4"), ("y", "f4"), ("t", "f8"), ("p", "i1")]), "field x.*non-finite.*event 1"),
    (np.array([(0, 0, 1.5, 1)], dtype=[("x", "i2"), ("y", "i2"), ("t", "f8"), ("p", "i1")]),
     "field t.*non-integer"),
    (np.array([(0, 0, 1, 2)], dtype=[("x", "i2"), ("y", "i2"), ("t", "i8"), ("p", "i1")]), "polarity"),
    (np.zeros((2, 2), EVENT_DTYPE), "1-D"),
])
def test_validate_rejects_bad_recordings(events, message):
    with pytest.raises(InputError, match=message):
        validate_events(events, (4, 4))
