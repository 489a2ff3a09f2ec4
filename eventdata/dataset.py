"""Recordings as torch samples, crops, augmentation and batching (formats: formats.py).

A dataset folder (the ``folder`` format of :mod:`eevact.eventdata.formats`, which also reads
THU E-ACT-50 and its CHL part as released) holds ``index.csv`` (``path,label,subject,split``; paths relative to the
folder; ``split`` is ``train`` or ``test``), ``dataset.json`` (``sensor_size [W, H]``,
``class_names``, ``encoding`` (:meth:`Encoding.to_dict`), optionally ``flip_labels``:
the label each class takes when mirrored left–right, identity if absent) and one ``.npy``
:data:`~eevact.eventdata.events.EVENT_DTYPE` recording per row.

Augmentation (training) acts on the events of the cropped window, before encoding, in
sensor pixel coordinates with pixel centres at ``x + 0.5``:

* horizontal flip (probability ``flip_p``): ``x → W − 1 − x``, label → ``flip_labels[label]``;
* zoom by ``s ~ U(zoom)`` about the sensor centre ``(W/2, H/2)`` and a shift by integer
  ``(δx, δy)``, each uniform in ``±max_shift · downsample`` sensor pixels (``max_shift``
  output pixels): ``x → floor(W/2 + (x + 0.5 − W/2) · s) + δx`` (same for y). Events
  pushed off the crop are dropped by the encoder.

The random choices of item ``i`` in epoch ``e`` come from a generator seeded with
``(seed, e, i)``, so they are the same for the same seed and epoch whatever the order in
which a loader asks for items, and differ between epochs (:meth:`EventDataset.set_epoch`).
"""
from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass

import numpy as np
import torch

from eevact.errors import InputError
from eevact.eventdata.events import Encoding, encode
# The torch-free parts (formats, index, metadata, loading) live in formats.py; re-exported here.
from eevact.eventdata.formats import (INDEX_COLUMNS, INDEX_FILE, META_FILE, SPLITS, DatasetSource,  # noqa: F401
                                  Record, load_events, open_dataset, read_index, read_meta)

#: Default bound of an EventDataset's in-memory event cache, bytes (per process).
DEFAULT_CACHE_BYTES = 2 * 1024 ** 3


@dataclass(frozen=True)
class Augmentation:
    """Training augmentation (module docstring). ``max_shift`` in output pixels."""
    max_shift: int = 3
    zoom: tuple[float, float] = (0.8, 1.2)
    flip_p: float = 0.5

    def __post_init__(self):
        if isinstance(self.max_shift, bool) or not isinstance(self.max_shift, int) or self.max_shift < 0:
            raise InputError(f"max_shift must be a non-negative integer, got {self.max_shift!r}")
        lo, hi = self.zoom
        if not 0 < lo <= hi:
            raise InputError(f"zoom must be a range 0 < lo ≤ hi, got {self.zoom!r}")
        if not 0 <= self.flip_p <= 1:
            raise InputError(f"flip_p must be a probability, got {self.flip_p!r}")


def augment_events(events: np.ndarray, sensor_size, flip: bool, zoom: float = 1.0,
                   shift: tuple[int, int] = (0, 0)) -> np.ndarray:
    """The flip / zoom / shift of the module docstring applied to a copy of ``events``."""
    w, h = sensor_size
    out = events.copy()
    x = out["x"].astype(np.float64)
    y = out["y"].astype(np.float64)
    if flip:
        x = (w - 1) - x
    x = np.floor(w / 2 + (x + 0.5 - w / 2) * zoom) + shift[0]
    y = np.floor(h / 2 + (y + 0.5 - h / 2) * zoom) + shift[1]
    # Off-sensor events are dropped here so that the int16 fields cannot wrap.
    keep = (x >= 0) & (x < w) & (y >= 0) & (y < h)
    out = out[keep]
    out["x"], out["y"] = x[keep], y[keep]
    return out


def augment_window(events: np.ndarray, label: int, rng: np.random.Generator, aug: Augmentation,
                   encoding: Encoding, flip_labels: list[int] | None) -> tuple[np.ndarray, int]:
    """One draw of ``aug`` from ``rng`` (flip, then zoom, then shift, in that order) applied
    to a window's events; a flip maps ``label`` through ``flip_labels`` (None: unchanged;
    a negative label, no class, is never mapped)."""
    flip = bool(rng.random() < aug.flip_p)
    zoom = float(rng.uniform(*aug.zoom))
    reach = aug.max_shift * encoding.downsample
    shift = tuple(int(v) for v in rng.integers(-reach, reach + 1, size=2))
    events = augment_events(events, encoding.sensor_size, flip, zoom, shift)
    if flip and flip_labels is not None and label >= 0:
        label = flip_labels[label]
    return events, label


class EventDataset(torch.utils.data.Dataset):
    """Recordings of one split as ``(frames torch.uint8 (T, 2, H', W'), label)``.

    ``root`` is a dataset path read in ``format`` (:data:`eevact.eventdata.formats.FORMATS`)
    or an opened :class:`~eevact.eventdata.formats.DatasetSource`; ``encoding=None`` takes
    the format's default (folder: ``dataset.json``'s). ``crop_us=None``: the whole
    recording from its first event, ``T = ceil((t_last − t_first + 1) / bin_us)``.
    Otherwise a window of ``crop_us`` µs (``T = ceil(crop_us / bin_us)``) starting
    uniformly in ``[t_first, t_last + 1 − crop_us]`` (at ``t_first`` if the recording is
    shorter; then the window's end is empty). ``augment``: ``True`` for the default
    :class:`Augmentation`, or an :class:`Augmentation`. ``split`` is ``"train"``,
    ``"test"`` or ``"all"``; ``records`` (default: the source's) is filtered by it.
    Loaded events are cached in memory per dataset object (so per DataLoader worker),
    least recently used first out once they exceed ``cache_bytes`` (0: no cache). Frames
    are uint8 as ``max_count < 256``; a larger ``max_count`` gives int32.
    """

    def __init__(self, root, split: str, encoding: Encoding | None, *, crop_us: int | None = None,
                 augment: bool | Augmentation = False, seed: int = 0, records: list[Record] | None = None,
                 format: str = "folder", cache_bytes: int = DEFAULT_CACHE_BYTES):
        source = root if isinstance(root, DatasetSource) else open_dataset(root, format)
        self.source = source
        self.root = source.root
        self.meta = source.meta
        if encoding is None:
            encoding = source.encoding
        if not isinstance(encoding, Encoding):
            raise InputError(f"encoding must be an Encoding, got {type(encoding).__name__}")
        if tuple(encoding.sensor_size) != tuple(source.sensor_size):
            where = self.root / META_FILE if source.format == "folder" else f"{self.root}, {source.format}"
            raise InputError(f"encoding sensor_size {list(encoding.sensor_size)} differs from the "
                             f"dataset's {list(source.sensor_size)} ({where})")
        if split not in SPLITS + ("all",):
            raise InputError(f"split must be train, test or all, got {split!r}")
        if crop_us is not None and (isinstance(crop_us, bool) or not isinstance(crop_us, int) or crop_us < 1):
            raise InputError(f"crop_us must be a positive integer (µs) or None, got {crop_us!r}")
        if augment is True:
            augment = Augmentation()
        elif augment is not False and not isinstance(augment, Augmentation):
            raise InputError(f"augment must be a bool or an Augmentation, got {augment!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise InputError(f"seed must be a non-negative integer, got {seed!r}")
        if isinstance(cache_bytes, bool) or not isinstance(cache_bytes, int) or cache_bytes < 0:
            raise InputError(f"cache_bytes must be a non-negative integer, got {cache_bytes!r}")
        self.encoding = encoding
        self.class_names = list(source.class_names)
        self.flip_labels = list(source.flip_labels)
        all_records = source.records if records is None else list(records)
        self.records = [r for r in all_records if split == "all" or r.split == split]
        self.crop_us = crop_us
        self.augment = augment if isinstance(augment, Augmentation) else None
        self.seed = seed
        self.epoch = 0
        self.cache_bytes = cache_bytes
        self._cache: OrderedDict[int, np.ndarray] = OrderedDict()
        self._cached = 0

    def __len__(self) -> int:
        return len(self.records)

    @property
    def labels(self) -> list[int]:
        return [r.label for r in self.records]

    @property
    def cached_bytes(self) -> int:
        """Bytes of events held by the cache now (at most ``cache_bytes``)."""
        return self._cached

    def set_epoch(self, epoch: int) -> None:
        """Selects the crops and augmentations of epoch ``epoch`` (call before each epoch)."""
        self.epoch = int(epoch)

    def events(self, i: int) -> np.ndarray:
        """Recording ``i``'s events (validated, sorted, off-sensor events dropped), cached."""
        hit = self._cache.get(i)
        if hit is not None:
            self._cache.move_to_end(i)
            return hit
        record = self.records[i]
        events = self.source.load_events(record)
        if events.size == 0:
            raise InputError(f"{record.path}: no event lies on the {self.encoding.sensor_size} sensor")
        if events.nbytes <= self.cache_bytes:
            self._cache[i] = events
            self._cached += events.nbytes
            while self._cached > self.cache_bytes:
                _, old = self._cache.popitem(last=False)
                self._cached -= old.nbytes
        return events

    def __getitem__(self, i: int):
        if not 0 <= i < len(self.records):
            raise IndexError(i)
        events = self.events(i)
        label = self.records[i].label
        rng = np.random.default_rng([self.seed, self.epoch, i])
        first, last = int(events["t"][0]), int(events["t"][-1])
        if self.crop_us is None:
            t0, duration = first, last - first + 1
        else:
            duration = self.crop_us
            t0 = first + int(rng.integers(0, max(last + 1 - self.crop_us - first, 0) + 1))
        # Events are sorted: slice the window before augmenting to touch only what is used.
        lo, hi = np.searchsorted(events["t"], [t0, t0 + duration])
        window = events[lo:hi]
        if self.augment is not None:
            window, label = augment_window(window, label, rng, self.augment, self.encoding,
                                           self.flip_labels)
        frames, _ = encode(window, self.encoding, duration_us=duration, t0_us=t0)
        if frames.dtype != np.uint8:
            frames = frames.astype(np.int32)  # torch's uint16 lacks most operations
        return torch.from_numpy(frames), label

def collate_padded(items):
    """Batches ``(frames (T_i, 2, H', W'), label)`` items, time-major, zero frames at the end.

    Returns ``(frames (T_max, B, 2, H', W'), labels (B,) int64, lengths (B,) int64)`` with
    ``lengths[b] = T_b``; ``frames[t, b]`` is zero for ``t ≥ T_b``.
    """
    if not items:
        raise ValueError("collate_padded needs at least one item")
    shapes = {tuple(f.shape[1:]) for f, _ in items}
    if len(shapes) != 1:
        raise ValueError(f"items have different frame shapes {sorted(shapes)}")
    lengths = torch.tensor([f.shape[0] for f, _ in items], dtype=torch.int64)
    frames = torch.zeros((int(lengths.max()), len(items), *shapes.pop()), dtype=items[0][0].dtype)
    for b, (f, _) in enumerate(items):
        frames[: f.shape[0], b] = f
    labels = torch.tensor([int(label) for _, label in items], dtype=torch.int64)
    return frames, labels, lengths
