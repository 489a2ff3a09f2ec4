"""Structured event arrays and the paper's frame encoding (crop, downsample, bin, count).

An event stream is a 1-D structured numpy array of :data:`EVENT_DTYPE` (tonic's
``events_struct`` layout): ``x``, ``y`` pixel coordinates (int16, 0 ≤ x < W, 0 ≤ y < H),
``t`` the timestamp in µs (int64, ≥ 0, sorted ascending) and ``p`` the polarity
(bool: ``True`` = ON, brightness increased; ``False`` = OFF).

The encoding turns a stream into integer count frames ``(T, 2, H', W')``:

* centre crop: the ``crop_size = (cw, ch)`` window starting at
  ``x0 = (W − cw) // 2``, ``y0 = (H − ch) // 2`` (for 1280×800 → 600×600: x0 = 340, y0 = 100);
* downsample by an integer factor ``d``: ``x' = (x − x0) // d``, ``y' = (y − y0) // d``;
* bin in time: ``k = (t − t0) // bin_us``; bins start at ``t0`` (the first event's time
  unless given, so evaluation starts at the recording's start) and there are
  ``T = ceil(duration / bin_us)`` of them, ``duration`` defaulting to ``t_last − t0 + 1``;
* count per polarity: channel 0 = OFF (``p`` False), channel 1 = ON (``p`` True);
  every cell's count is clipped to ``max_count``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from eevact.errors import InputError

#: tonic's ``events_struct`` layout: x, y in pixels, t in µs, p True = ON.
EVENT_DTYPE = np.dtype([("x", "<i2"), ("y", "<i2"), ("t", "<i8"), ("p", "?")])

#: Counts above this do not fit the uint16 frames.
MAX_COUNT_LIMIT = 65535

_FIELDS = ("x", "y", "t", "p")


def size_pair(name: str, value) -> tuple[int, int]:
    """Two positive ints (a ``(W, H)`` size, a range) from a tuple or a JSON list; else InputError."""
    if (not isinstance(value, (tuple, list)) or len(value) != 2
            or any(isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1 for v in value)):
        raise InputError(f"{name} must be a pair of positive integers, got {value!r}")
    return int(value[0]), int(value[1])


def positive_int(name: str, value) -> int:
    """``value`` as a positive int (bools refused); else InputError naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
        raise InputError(f"{name} must be a positive integer, got {value!r}")
    return int(value)


@dataclass(frozen=True)
class Encoding:
    """How events become count frames (see the module docstring for the equations).

    ``sensor_size`` and ``crop_size`` are ``(W, H)`` in sensor pixels; ``downsample`` is
    the integer pooling factor (both crop sides must be divisible by it); ``bin_us`` the
    time bin in µs; ``max_count`` the largest count one (bin, polarity, pixel) cell holds.
    """
    sensor_size: tuple[int, int]
    crop_size: tuple[int, int]
    downsample: int
    bin_us: int = 2000
    max_count: int = 15

    def __post_init__(self):
        sensor = size_pair("sensor_size", self.sensor_size)
        crop = size_pair("crop_size", self.crop_size)
        downsample = positive_int("downsample", self.downsample)
        bin_us = positive_int("bin_us", self.bin_us)
        max_count = positive_int("max_count", self.max_count)
        if crop[0] > sensor[0] or crop[1] > sensor[1]:
            raise InputError(f"crop_size {crop} does not fit in sensor_size {sensor}")
        if crop[0] % downsample or crop[1] % downsample:
            raise InputError(f"crop_size {crop} is not divisible by downsample {downsample}")
        if max_count > MAX_COUNT_LIMIT:
            raise InputError(f"max_count must be at most {MAX_COUNT_LIMIT}, got {max_count}")
        # Normalise JSON lists / numpy ints so that equal encodings compare and hash equal.
        for name, value in (("sensor_size", sensor), ("crop_size", crop), ("downsample", downsample),
                            ("bin_us", bin_us), ("max_count", max_count)):
            object.__setattr__(self, name, value)

    @property
    def frame_shape(self) -> tuple[int, int, int]:
        """``(2, H', W')``: polarity channels (0 = OFF, 1 = ON), then downsampled rows, columns."""
        return (2, self.crop_size[1] // self.downsample, self.crop_size[0] // self.downsample)

    @property
    def crop_origin(self) -> tuple[int, int]:
        """``(x0, y0)``: the sensor pixel that becomes crop pixel (0, 0)."""
        return ((self.sensor_size[0] - self.crop_size[0]) // 2,
                (self.sensor_size[1] - self.crop_size[1]) // 2)

    @property
    def frame_dtype(self) -> np.dtype:
        return np.dtype(np.uint8) if self.max_count < 256 else np.dtype(np.uint16)

    def n_bins(self, duration_us: int) -> int:
        """``T = ceil(duration_us / bin_us)``."""
        return -(-int(duration_us) // self.bin_us)

    def to_dict(self) -> dict:
        return {"sensor_size": list(self.sensor_size), "crop_size": list(self.crop_size),
                "downsample": self.downsample, "bin_us": self.bin_us, "max_count": self.max_count}

    @classmethod
    def from_dict(cls, data) -> "Encoding":
        if not isinstance(data, dict):
            raise InputError(f"encoding must be a JSON object, got {type(data).__name__}")
        known = {"sensor_size", "crop_size", "downsample", "bin_us", "max_count"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise InputError(f"encoding has unknown field(s) {', '.join(unknown)}")
        missing = [k for k in ("sensor_size", "crop_size", "downsample") if k not in data]
        if missing:
            raise InputError(f"encoding is missing field(s) {', '.join(missing)}")
        return cls(**data)


def default_encoding(sensor_size, frame_size: int = 32, bin_us: int = 2000,
                     max_count: int = 15) -> Encoding:
    """A centred square crop that downsamples to exactly ``frame_size × frame_size``.

    ``d = min(W, H) // frame_size`` and the crop side is ``frame_size · d``: 128×128 → crop
    128, d = 4; 1280×800 → crop 800×800, d = 25; 346×260 → crop 256, d = 8. A sensor
    smaller than ``frame_size`` keeps its short side at d = 1.
    """
    w, h = size_pair("sensor_size", sensor_size)
    frame_size = positive_int("frame_size", frame_size)
    d = max(1, min(w, h) // frame_size)
    side = frame_size * d if min(w, h) >= frame_size else min(w, h)
    return Encoding((w, h), (side, side), d, bin_us, max_count)


def _field_as_int(events: np.ndarray, name: str) -> np.ndarray:
    """One field as int64, refusing anything a cast would silently change (NaN, fractions)."""
    col = events[name]
    kind = col.dtype.kind
    if kind == "b":
        return col.astype(np.int64)
    if kind in "iu":
        if kind == "u" and col.dtype.itemsize == 8 and col.size and col.max() > np.iinfo(np.int64).max:
            raise InputError(f"field {name} holds values beyond int64")
        return col.astype(np.int64)
    if kind == "f":
        bad = ~np.isfinite(col)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise InputError(f"field {name} holds a non-finite value ({col[i]}) at event {i}")
        frac = col != np.floor(col)
        if frac.any():
            i = int(np.flatnonzero(frac)[0])
            raise InputError(f"field {name} holds a non-integer value ({col[i]}) at event {i}")
        if np.abs(col).max() >= 2.0 ** 62:
            raise InputError(f"field {name} holds values beyond int64")
        return col.astype(np.int64)
    raise InputError(f"field {name} has unsupported dtype {col.dtype}")


def validate_events(events, sensor_size=None) -> tuple[np.ndarray, dict]:
    """Checks a recording and returns it as a contiguous :data:`EVENT_DTYPE` array.

    Accepts any 1-D structured array with fields ``x, y, t, p`` whose values convert
    exactly (integer or integral float fields; ``p`` as bool, 0/1 or −1/+1). Raises
    :class:`InputError` for a non-structured array, a missing field, no events, a NaN,
    a negative or unsorted timestamp. With ``sensor_size = (W, H)``, events outside
    ``0 ≤ x < W, 0 ≤ y < H`` are dropped (not an error: real recordings have a few);
    the stats dict ``{"events": n_in, "dropped_out_of_range": n}`` reports how many.
    """
    if not isinstance(events, np.ndarray) or events.dtype.names is None:
        what = f"dtype {events.dtype}" if isinstance(events, np.ndarray) else type(events).__name__
        raise InputError(f"events must be a structured array with fields x, y, t, p, got {what}")
    missing = [f for f in _FIELDS if f not in events.dtype.names]
    if missing:
        raise InputError(f"events lack field(s) {', '.join(missing)} (have {', '.join(events.dtype.names)})")
    if events.ndim != 1:
        raise InputError(f"events must be a 1-D array, got shape {events.shape}")
    if events.size == 0:
        raise InputError("recording holds no events")
    x, y, t, p = (_field_as_int(events, f) for f in _FIELDS)
    if (t < 0).any():
        i = int(np.flatnonzero(t < 0)[0])
        raise InputError(f"negative timestamp t={t[i]} µs at event {i}")
    back = np.flatnonzero(t[1:] < t[:-1])
    if back.size:
        i = int(back[0]) + 1
        raise InputError(f"timestamps not sorted: event {i} has t={t[i]} µs after t={t[i - 1]} µs")
    if events["p"].dtype.kind != "b":
        if not np.isin(p, (-1, 0, 1)).all():
            i = int(np.flatnonzero(~np.isin(p, (-1, 0, 1)))[0])
            raise InputError(f"polarity must be 0/1 or -1/+1, got {p[i]} at event {i}")
    stats = {"events": int(events.size), "dropped_out_of_range": 0}
    if sensor_size is not None:
        w, h = size_pair("sensor_size", sensor_size)
        # Decided on the exact int64 values, before the int16 cast could wrap them into range.
        keep = (x >= 0) & (x < w) & (y >= 0) & (y < h)
        stats["dropped_out_of_range"] = int(events.size - keep.sum())
        if not keep.all():
            x, y, t, p = x[keep], y[keep], t[keep], p[keep]
    elif (x < np.iinfo(np.int16).min).any() or (x > np.iinfo(np.int16).max).any() \
            or (y < np.iinfo(np.int16).min).any() or (y > np.iinfo(np.int16).max).any():
        raise InputError("coordinates do not fit int16; give the sensor size to drop them")
    out = np.empty(x.size, dtype=EVENT_DTYPE)
    out["x"], out["y"], out["t"], out["p"] = x, y, t, p > 0
    return out, stats


def make_events(x, y, t, p) -> np.ndarray:
    """An :data:`EVENT_DTYPE` array from four equally long sequences (no sorting, no checks)."""
    x = np.asarray(x)
    out = np.empty(x.shape[0], dtype=EVENT_DTYPE)
    out["x"], out["y"], out["t"], out["p"] = x, y, t, p
    return out


def encode(events: np.ndarray, encoding: Encoding, duration_us: int | None = None,
           t0_us: int | None = None) -> tuple[np.ndarray, dict]:
    """Count frames ``(T, 2, H', W')`` of one recording (equations in the module docstring).

    ``t0_us`` (default: the first event's time) is where bin 0 starts; ``duration_us``
    (default ``t_last − t0 + 1``) sets ``T = ceil(duration_us / bin_us)``. Events before
    ``t0``, after the last bin or outside the crop are left out. Frames are uint8 when
    ``max_count < 256``, else uint16; each count is clipped to ``max_count``.

    Stats: ``events`` (input), ``outside_crop``, ``outside_window``, ``clipped_events``
    (events lost to clipping), ``clipped_cells`` (cells that hit ``max_count``), ``bins``,
    and ``dropped_out_of_range`` when a non-:data:`EVENT_DTYPE` array had to be validated.
    """
    stats = {}
    if not isinstance(events, np.ndarray) or events.dtype != EVENT_DTYPE:
        events, vstats = validate_events(events, encoding.sensor_size)
        stats["dropped_out_of_range"] = vstats["dropped_out_of_range"]
    if t0_us is None:
        if events.size == 0:
            raise InputError("cannot encode an empty recording without t0_us and duration_us")
        t0_us = int(events["t"].min())
    if duration_us is None:
        if events.size == 0:
            raise InputError("cannot encode an empty recording without duration_us")
        duration_us = int(events["t"].max()) - int(t0_us) + 1
    if duration_us < 1:
        raise InputError(f"duration_us must be positive, got {duration_us}")
    n_bins = encoding.n_bins(duration_us)
    _, fh, fw = encoding.frame_shape
    x0, y0 = encoding.crop_origin
    cw, ch = encoding.crop_size
    d = encoding.downsample

    xc = events["x"].astype(np.int64) - x0
    yc = events["y"].astype(np.int64) - y0
    dt = events["t"] - np.int64(t0_us)
    in_crop = (xc >= 0) & (xc < cw) & (yc >= 0) & (yc < ch)
    in_window = (dt >= 0) & (dt < n_bins * encoding.bin_us)
    keep = in_crop & in_window
    # Flattened index of (bin, polarity, row, column) in C order of the output array.
    flat = (((dt[keep] // encoding.bin_us) * 2 + events["p"][keep]) * fh + yc[keep] // d) * fw + xc[keep] // d
    cells, counts = np.unique(flat, return_counts=True)
    over = counts > encoding.max_count
    frames = np.zeros((n_bins, 2, fh, fw), dtype=encoding.frame_dtype)
    frames.reshape(-1)[cells] = np.minimum(counts, encoding.max_count)
    stats.update({
        "events": int(events.size),
        "outside_crop": int((~in_crop).sum()),
        "outside_window": int((in_crop & ~in_window).sum()),
        "clipped_events": int((counts[over] - encoding.max_count).sum()),
        "clipped_cells": int(over.sum()),
        "bins": n_bins,
    })
    return frames, stats


def reverse_time(events: np.ndarray, duration_us: int) -> np.ndarray:
    """The recording played backwards over ``[0, duration_us)``: ``t → duration_us − 1 − t``.

    Under time reversal a brightness increase becomes a decrease, so every polarity flips
    too. With ``duration_us`` a multiple of the bin, bin ``k`` of the result is bin
    ``T − 1 − k`` of the input with its channels swapped.
    """
    out = events[::-1].copy()
    out["t"] = np.int64(duration_us) - 1 - out["t"]
    out["p"] = ~out["p"]
    return out


def sort_events(events: np.ndarray) -> np.ndarray:
    """Sorted by ``(t, y, x, p)``: a canonical order, so equal sets give equal bytes."""
    order = np.lexsort((events["p"], events["x"], events["y"], events["t"]))
    return events[order]

