"""The dataset folder format, recordings as torch samples, crops, augmentation and batching.

A dataset folder holds ``index.csv`` (``path,label,subject,split``; paths relative to the
folder; ``split`` is ``train`` or ``test``), ``dataset.json`` (``sensor_size [W, H]``,
``class_names``, ``encoding`` (:meth:`Encoding.to_dict`), optionally ``flip_labels``:
the label each class takes when mirrored left–right, identity if absent) and one ``.npy``
:data:`~eevact.train.events.EVENT_DTYPE` recording per row.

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

import csv
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from eevact.errors import InputError
from eevact.train.events import Encoding, encode, size_pair, validate_events

INDEX_FILE = "index.csv"
META_FILE = "dataset.json"
INDEX_COLUMNS = ("path", "label", "subject", "split")
SPLITS = ("train", "test")


@dataclass(frozen=True)
class Record:
    """One row of ``index.csv``: the recording's absolute path, label, subject, split."""
    path: Path
    label: int
    subject: str
    split: str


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


def read_meta(root) -> dict:
    """``dataset.json`` of a dataset folder, checked: ``sensor_size``, ``class_names``,
    ``encoding`` (for the same sensor) and, if present, ``flip_labels`` (a permutation)."""
    path = Path(root) / META_FILE
    if not path.is_file():
        raise InputError(f"{path} not found (is {root} a dataset folder?)")
    try:
        meta = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: cannot read JSON: {exc}") from None
    if not isinstance(meta, dict):
        raise InputError(f"{path}: expected a JSON object")
    for key in ("sensor_size", "class_names", "encoding"):
        if key not in meta:
            raise InputError(f"{path}: missing key {key!r}")
    try:
        sensor = size_pair("sensor_size", meta["sensor_size"])
        encoding = Encoding.from_dict(meta["encoding"])
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None
    if encoding.sensor_size != sensor:
        raise InputError(f"{path}: encoding sensor_size {list(encoding.sensor_size)} differs from "
                         f"sensor_size {list(sensor)}")
    names = meta["class_names"]
    if (not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names)
            or len(set(names)) != len(names)):
        raise InputError(f"{path}: class_names must be a non-empty list of distinct names")
    flips = meta.get("flip_labels", list(range(len(names))))
    if (not isinstance(flips, list) or not all(isinstance(f, int) and not isinstance(f, bool) for f in flips)
            or sorted(flips) != list(range(len(names)))):
        raise InputError(f"{path}: flip_labels must be a permutation of the {len(names)} labels")
    return meta


def read_index(root) -> list[Record]:
    """The rows of ``index.csv``, checked against ``dataset.json`` and the files on disk.

    Errors name ``index.csv``'s line number (the header is line 1).
    """
    root = Path(root)
    path = root / INDEX_FILE
    if not path.is_file():
        raise InputError(f"{path} not found (is {root} a dataset folder?)")
    n_classes = len(read_meta(root)["class_names"])
    records = []
    with open(path, newline="", encoding="utf-8") as f:
        reader = csv.DictReader(f)
        missing = [c for c in INDEX_COLUMNS if c not in (reader.fieldnames or ())]
        if missing:
            raise InputError(f"{path}: line 1 lacks column(s) {', '.join(missing)} "
                             f"(need {','.join(INDEX_COLUMNS)})")
        for row in reader:
            where = f"{path} line {reader.line_num}"
            if any(row.get(c) in (None, "") for c in INDEX_COLUMNS):
                raise InputError(f"{where}: every row needs {','.join(INDEX_COLUMNS)}")
            try:
                label = int(row["label"])
            except ValueError:
                raise InputError(f"{where}: label {row['label']!r} is not an integer") from None
            if not 0 <= label < n_classes:
                raise InputError(f"{where}: label {label} outside 0..{n_classes - 1}")
            if row["split"] not in SPLITS:
                raise InputError(f"{where}: split {row['split']!r} is not one of {', '.join(SPLITS)}")
            file = (root / row["path"]).resolve()
            if not file.is_file():
                raise InputError(f"{where}: recording {file} not found")
            records.append(Record(file, label, row["subject"], row["split"]))
    if not records:
        raise InputError(f"{path} lists no recordings")
    return records


def load_events(path, sensor_size=None) -> np.ndarray:
    """One recording: ``np.load(allow_pickle=False)``, then
    :func:`~eevact.train.events.validate_events` (out-of-sensor events dropped when
    ``sensor_size`` is given). Errors name the path."""
    try:
        events = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise InputError(f"{path}: cannot load events: {exc}") from None
    try:
        return validate_events(events, sensor_size)[0]
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from None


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


class EventDataset(torch.utils.data.Dataset):
    """Recordings of one split as ``(frames torch.uint8 (T, 2, H', W'), label)``.

    ``crop_us=None``: the whole recording from its first event, ``T = ceil((t_last −
    t_first + 1) / bin_us)``. Otherwise a window of ``crop_us`` µs (``T = ceil(crop_us /
    bin_us)``) starting uniformly in ``[t_first, t_last + 1 − crop_us]`` (at ``t_first`` if
    the recording is shorter; then the window's end is empty). ``augment``: ``True`` for
    the default :class:`Augmentation`, or an :class:`Augmentation`. ``split`` is
    ``"train"``, ``"test"`` or ``"all"``; ``records`` (default: :func:`read_index`) is
    filtered by it. Loaded events are cached in memory per dataset object. Frames are
    uint8 as ``max_count < 256``; a larger ``max_count`` gives int32.
    """

    def __init__(self, root, split: str, encoding: Encoding | None, *, crop_us: int | None = None,
                 augment: bool | Augmentation = False, seed: int = 0, records: list[Record] | None = None):
        self.root = Path(root)
        self.meta = read_meta(self.root)
        if encoding is None:
            encoding = Encoding.from_dict(self.meta["encoding"])
        if not isinstance(encoding, Encoding):
            raise InputError(f"encoding must be an Encoding, got {type(encoding).__name__}")
        if list(encoding.sensor_size) != list(self.meta["sensor_size"]):
            raise InputError(f"encoding sensor_size {list(encoding.sensor_size)} differs from the "
                             f"dataset's {self.meta['sensor_size']} ({self.root / META_FILE})")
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
        self.encoding = encoding
        self.class_names = list(self.meta["class_names"])
        self.flip_labels = list(self.meta.get("flip_labels", range(len(self.class_names))))
        all_records = read_index(self.root) if records is None else list(records)
        self.records = [r for r in all_records if split == "all" or r.split == split]
        self.crop_us = crop_us
        self.augment = augment if isinstance(augment, Augmentation) else None
        self.seed = seed
        self.epoch = 0
        self._cache: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.records)

    @property
    def labels(self) -> list[int]:
        return [r.label for r in self.records]

    def set_epoch(self, epoch: int) -> None:
        """Selects the crops and augmentations of epoch ``epoch`` (call before each epoch)."""
        self.epoch = int(epoch)

    def events(self, i: int) -> np.ndarray:
        """Recording ``i``'s events (validated, off-sensor events dropped), cached."""
        if i not in self._cache:
            path = self.records[i].path
            events = load_events(path, self.encoding.sensor_size)
            if events.size == 0:
                raise InputError(f"{path}: no event lies on the {self.encoding.sensor_size} sensor")
            self._cache[i] = events
        return self._cache[i]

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
            window, label = self._augment(window, label, rng)
        frames, _ = encode(window, self.encoding, duration_us=duration, t0_us=t0)
        if frames.dtype != np.uint8:
            frames = frames.astype(np.int32)  # torch's uint16 lacks most operations
        return torch.from_numpy(frames), label

    def _augment(self, events: np.ndarray, label: int, rng: np.random.Generator):
        aug = self.augment
        flip = bool(rng.random() < aug.flip_p)
        zoom = float(rng.uniform(*aug.zoom))
        reach = aug.max_shift * self.encoding.downsample
        shift = tuple(int(v) for v in rng.integers(-reach, reach + 1, size=2))
        events = augment_events(events, self.encoding.sensor_size, flip, zoom, shift)
        return events, self.flip_labels[label] if flip else label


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
