"""Training windows cut from untrimmed streams (eventdata/stream_windows.py, issue 22 part 1).

A stream folder written by hand pins the arithmetic (window start, onset step, frames, the
per-step labels); synthetic streams check the structure over many windows: every action
window holds its onset after some idle or background, every rest window lies wholly in a
segment without an action, and the draws follow the seed and the epoch only.
"""
import json

import numpy as np
import pytest
import torch

from eevact.errors import InputError
from eevact.eventdata.events import Encoding, make_events
from eevact.eventdata.stream_windows import REST, StreamWindows, action_steps, collate_windows
from eevact.eventdata.streams import (FORMAT, Segment, generate_streams, read_segments,
                                      write_segments)

ENC = Encoding(sensor_size=(4, 4), crop_size=(4, 4), downsample=2, bin_us=2000, max_count=15)


@pytest.fixture
def hand_folder(tmp_path):
    """One train stream of 50 ms: idle [0, 10 ms), action of class 2 [10, 30 ms), idle
    [30, 50 ms); events at 10.5 ms (x=1, y=0, ON), 11 ms (x=3, y=3, OFF), 29.9 ms (x=0, y=0,
    ON) and, in the last idle, 40 ms (x=2, y=2, ON)."""
    root = tmp_path / "streams"
    (root / "streams").mkdir(parents=True)
    events = make_events([1, 3, 0, 2], [0, 3, 0, 2], [10_500, 11_000, 29_900, 40_000], [1, 0, 1, 1])
    np.save(root / "streams" / "a.npy", events)
    write_segments(root / "streams" / "a.segments.csv",
                   [Segment(0, 10_000, -1, "idle"), Segment(10_000, 30_000, 2, "action"),
                    Segment(30_000, 50_000, -1, "idle")])
    meta = {"format": FORMAT, "sensor_size": [4, 4], "class_names": ["a", "b", "c"],
            "encoding": ENC.to_dict(),
            "streams": [{"path": "streams/a.npy", "segments": "streams/a.segments.csv",
                         "subject": "s00", "split": "train", "duration_us": 50_000, "actions": 1}]}
    (root / "streams.json").write_text(json.dumps(meta))
    return root


def test_an_action_window_by_hand(hand_folder):
    """window 8 ms (T = 4), lead up to 6 ms. For the lead the generator draws, the window
    starts at 10 ms − lead; the onset is ⌈lead / 2 ms⌉; the event at 10.5 ms falls in step
    ⌊(10.5 ms − t0) / 2 ms⌋ at frame pixel (0, 0) of channel ON (x 1 // 2 = 0), the one at
    11 ms in the same step's OFF channel at (1, 1)."""
    ds = StreamWindows(hand_folder, "train", window_us=8000, max_lead_us=6000, rest_per_action=0)
    assert len(ds) == 1 and ds.steps == 4
    seen = set()
    for epoch in range(40):
        ds.set_epoch(epoch)
        rng = np.random.default_rng([0, epoch, 0])
        lead = int(rng.integers(0, 6001))            # the draw the docstring names
        t0 = 10_000 - lead
        frames, label, onset = ds[0]
        assert label == 2 and onset == -(-lead // 2000)
        expected = torch.zeros((4, 2, 2, 2), dtype=torch.uint8)
        expected[(10_500 - t0) // 2000, 1, 0, 0] += 1
        expected[(11_000 - t0) // 2000, 0, 1, 1] += 1
        assert torch.equal(frames, expected), (lead, frames.nonzero())
        steps = action_steps(read_segments(hand_folder / "streams" / "a.segments.csv"), t0, 4, 2000)
        assert steps[onset] == 2 and (onset == 0 or steps[onset - 1] == REST)
        seen.add(onset)
    # every phase up to 6 ms of idle first (0, the window starting on the onset, is 1 in 6001)
    assert {1, 2, 3} <= seen <= {0, 1, 2, 3}


def test_rest_windows_lie_in_idle_by_hand(hand_folder):
    """Rest windows of 8 ms fit in [0, 10 ms) (2,001 starts) and [30, 50 ms) (12,001 starts):
    the only event they can hold is the one at 40 ms; onset = T, label −1."""
    ds = StreamWindows(hand_folder, "train", window_us=8000, max_lead_us=0, rest_per_action=3)
    assert len(ds) == 4
    in_late = 0
    for epoch in range(30):
        ds.set_epoch(epoch)
        for i in (1, 2, 3):
            frames, label, onset = ds[i]
            assert label == REST and onset == 4
            assert int(frames.sum()) <= 1
            if frames.sum():
                assert frames[:, 1, 1, 1].sum() == 1   # (2, 2) ON: the 40 ms event
            k, t0, _, _ = ds.window(i, np.random.default_rng([0, epoch, i]))
            assert 0 <= t0 <= 2000 or 30_000 <= t0 <= 42_000
            in_late += t0 >= 30_000
    assert 67 <= in_late <= 87   # 12,001 of 14,002 starts: 77.1 of 90 expected, ±3 sd (3.3)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    return generate_streams(tmp_path_factory.mktemp("s") / "streams", n_subjects=3,
                            test_subjects=1, duration_s=40)


def test_synthetic_windows_hold_their_onset_and_rest_holds_no_action(synthetic):
    meta = json.loads((synthetic / "streams.json").read_text())
    train = [e for e in meta["streams"] if e["split"] == "train"]
    ds = StreamWindows(synthetic, "train", window_us=600_000, max_lead_us=300_000, rest_per_action=2)
    assert len(ds.streams) == len(train) == 2
    assert len(ds) == 3 * sum(e["actions"] for e in train) >= 12
    bin_us, T = ds.encoding.bin_us, ds.steps
    for epoch, i in [(e, i) for e in range(3) for i in range(len(ds))]:
        ds.set_epoch(epoch)
        k, t0, label, onset = ds.window(i, np.random.default_rng([0, epoch, i]))
        steps = action_steps(ds.segments[k], t0, T, bin_us)
        frames, got_label, got_onset = ds[i]
        assert (got_label, got_onset) == (label, onset) and frames.shape == (T, 2, 32, 32)
        if label == REST:
            assert (steps == REST).all() and onset == T
        else:
            assert steps[onset] == label and (steps[:onset] == REST).all()
            assert frames[onset:].sum() > 0
    batch = collate_windows([ds[0], ds[len(ds) - 1]])
    assert batch[0].shape == (T, 2, 2, 32, 32) and batch[1][1] == REST and batch[2][1] == T


def test_draws_follow_seed_and_epoch_only(synthetic):
    a = StreamWindows(synthetic, "all", window_us=400_000, max_lead_us=200_000, seed=3)
    b = StreamWindows(synthetic, "all", window_us=400_000, max_lead_us=200_000, seed=3)
    order = list(range(len(a)))
    first = [a[i] for i in order]
    second = [b[i] for i in reversed(order)][::-1]
    assert all(torch.equal(x[0], y[0]) and x[1:] == y[1:] for x, y in zip(first, second))
    a.set_epoch(1)
    assert any(not torch.equal(a[i][0], first[i][0]) for i in order)
    aug = StreamWindows(synthetic, "test", window_us=400_000, max_lead_us=200_000, augment=True)
    frames, label, _ = aug[0]
    assert label == aug.actions[0][1].label and frames.shape[0] == aug.steps


@pytest.mark.parametrize("kwargs, problem", [
    ({"window_us": 8000, "max_lead_us": 7000}, "max_lead_us <= window_us - bin_us"),
    ({"window_us": 1000, "max_lead_us": 0}, "window_us >= bin_us"),
    ({"window_us": 8000, "max_lead_us": 0, "rest_per_action": -1}, "rest_per_action"),
    ({"window_us": 22_000, "max_lead_us": 0}, "no idle or background segment"),
])
def test_bad_settings_are_named(hand_folder, kwargs, problem):
    with pytest.raises(InputError, match=problem):
        StreamWindows(hand_folder, "train", **kwargs)


def test_a_split_without_streams_is_named(hand_folder):
    with pytest.raises(InputError, match="no stream of split 'test'"):
        StreamWindows(hand_folder, "test", window_us=8000, max_lead_us=0)


def test_a_pickled_dataset_maps_its_streams_afresh(hand_folder):
    import pickle
    ds = StreamWindows(hand_folder, "train", window_us=8000, max_lead_us=6000, rest_per_action=0)
    first = ds[0]
    assert ds._events                                  # the stream is mapped now
    again = pickle.loads(pickle.dumps(ds))
    assert again._events == {}
    assert all(torch.equal(a, b) if isinstance(a, torch.Tensor) else a == b for a, b in zip(first, again[0]))
