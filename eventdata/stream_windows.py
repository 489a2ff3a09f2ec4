"""Training windows cut from untrimmed streams: what a trigger's network learns from (issue 22).

A stream folder (``eevact data synth --streams``, :mod:`eevact.eventdata.streams`) holds long
recordings and their segment lists. :class:`StreamWindows` cuts them into fixed-length
windows of ``window_us`` µs (``T = ceil(window_us / bin_us)`` steps) of two kinds:

* an **action window** per action segment, at a random phase around its onset: the window
  starts ``lead`` µs before the action's first µs, ``lead`` uniform in
  ``[0, max_lead_us]`` (clamped so the window starts at or after 0), so it holds the idle or
  background before the onset, then the action. Its ``onset = ⌈lead / bin_us⌉`` is the
  first step that starts at or after the action's first µs (the first step
  :func:`action_steps` labels with the class; ``max_lead_us ≤ window_us − bin_us`` keeps it
  inside the window); ``label`` is the class;
* ``rest_per_action`` **rest windows** per action segment, each lying wholly inside one idle
  or background segment long enough to hold it (drawn per item: a segment with probability
  proportional to the room it leaves, then a uniform start in it), ``label`` −1 and
  ``onset = T`` (no step of an action).

Item ``i`` is ``(frames (T, 2, H', W'), label, onset)``; items ``0 … A−1`` are the action
windows in stream order, the rest follow. The random choices of item ``i`` in epoch ``e``
come from a generator seeded with ``(seed, e, i)``, as :class:`~eevact.eventdata.dataset.
EventDataset`'s do, so they depend neither on the loader's order nor on its workers.
Events are read from each stream's ``.npy`` memory-mapped and sliced by time, so a window
touches only its own events. :func:`collate_windows` batches items time-major.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from eevact.errors import InputError
from eevact.eventdata.dataset import Augmentation, augment_window
from eevact.eventdata.events import Encoding, encode
from eevact.eventdata.streams import Segment, read_segments, read_streams

#: The label of a rest window (no class: every class membrane should stay at rest).
REST = -1


class StreamWindows(torch.utils.data.Dataset):
    """Action and rest windows of the streams of one split (module docstring).

    ``root``: a stream folder; ``split``: ``"train"``, ``"test"`` or ``"all"``;
    ``encoding`` (default: the folder's); ``window_us`` and ``max_lead_us`` in µs
    (``0 ≤ max_lead_us ≤ window_us − bin_us``: an action window always holds its onset step);
    ``rest_per_action`` ≥ 0 rest windows per action window; ``augment`` as
    EventDataset's (flips keep a class's label: a stream folder has no ``flip_labels``)."""

    def __init__(self, root, split: str, encoding: Encoding | None = None, *, window_us: int,
                 max_lead_us: int, rest_per_action: float = 1.0,
                 augment: bool | Augmentation = False, seed: int = 0):
        meta, entries = read_streams(root)
        if split not in ("train", "test", "all"):
            raise InputError(f"split must be train, test or all, got {split!r}")
        self.encoding = Encoding.from_dict(meta["encoding"]) if encoding is None else encoding
        self.class_names = list(meta["class_names"])
        self.window_us, self.max_lead_us = int(window_us), int(max_lead_us)
        bin_us = self.encoding.bin_us
        if self.window_us < bin_us or not 0 <= self.max_lead_us <= self.window_us - bin_us:
            raise InputError(f"need window_us >= bin_us ({bin_us}) and 0 <= max_lead_us <= "
                             f"window_us - bin_us, got {window_us}, {max_lead_us}")
        if not rest_per_action >= 0:
            raise InputError(f"rest_per_action must be >= 0, got {rest_per_action!r}")
        self.augment = Augmentation() if augment is True else (augment or None)
        self.seed, self.epoch = int(seed), 0
        self.streams = [e for e in entries if split == "all" or e.get("split") == split]
        if not self.streams:
            raise InputError(f"{Path(root)}: no stream of split {split!r}")
        self.segments = [read_segments(e["segments"], len(self.class_names)) for e in self.streams]
        self.actions = [(k, s) for k, segs in enumerate(self.segments) for s in segs if s.is_action]
        #: per stream, the idle/background segments a whole window fits in
        self.rests = [[s for s in segs if not s.is_action and s.end_us - s.start_us >= self.window_us]
                      for segs in self.segments]
        self.n_rest = int(round(rest_per_action * len(self.actions)))
        if self.n_rest and not any(self.rests):
            raise InputError(f"{Path(root)}: no idle or background segment of split {split!r} "
                             f"holds a {self.window_us} µs window")
        self._events: dict[int, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self.actions) + self.n_rest

    @property
    def steps(self) -> int:
        """``T``: the steps of every window."""
        return self.encoding.n_bins(self.window_us)

    def set_epoch(self, epoch: int) -> None:
        """Selects the phases and rest windows of epoch ``epoch`` (call before each epoch)."""
        self.epoch = int(epoch)

    def __getstate__(self):
        # DataLoader workers map the streams themselves: a memory map pickles as a copy
        return {**self.__dict__, "_events": {}}

    def stream_events(self, k: int) -> np.ndarray:
        """Stream ``k``'s events, memory-mapped (read as windows slice them)."""
        if k not in self._events:
            self._events[k] = np.load(self.streams[k]["path"], mmap_mode="r", allow_pickle=False)
        return self._events[k]

    def window(self, i: int, rng: np.random.Generator) -> tuple[int, int, int, int]:
        """Item ``i``'s ``(stream, t0_us, label, onset)`` for the generator ``rng``."""
        if i < len(self.actions):
            k, action = self.actions[i]
            lead = min(int(rng.integers(0, self.max_lead_us + 1)), action.start_us)
            t0 = action.start_us - lead
            return k, t0, action.label, -(-lead // self.encoding.bin_us)
        pool = [(k, s) for k, segs in enumerate(self.rests) for s in segs]
        room = np.array([s.end_us - s.start_us - self.window_us + 1 for _, s in pool], dtype=np.float64)
        k, seg = pool[int(rng.choice(len(pool), p=room / room.sum()))]
        t0 = seg.start_us + int(rng.integers(0, seg.end_us - seg.start_us - self.window_us + 1))
        return k, t0, REST, self.steps

    def __getitem__(self, i: int):
        if not 0 <= i < len(self):
            raise IndexError(i)
        rng = np.random.default_rng([self.seed, self.epoch, i])
        k, t0, label, onset = self.window(i, rng)
        events = self.stream_events(k)
        lo, hi = np.searchsorted(events["t"], [t0, t0 + self.window_us])
        window = np.array(events[lo:hi])
        if self.augment is not None:
            window, label = augment_window(window, label, rng, self.augment, self.encoding,
                                           flip_labels=None)
        frames, _ = encode(window, self.encoding, duration_us=self.window_us, t0_us=t0)
        if frames.dtype != np.uint8:
            frames = frames.astype(np.int32)
        return torch.from_numpy(frames), label, onset


def action_steps(segments: list[Segment], t0_us: int, steps: int, bin_us: int) -> np.ndarray:
    """Per step of a window starting at ``t0_us``, the class of the action whose segment
    holds the step's first µs (−1 where none): the per-step labels a window's loss can use."""
    out = np.full(steps, REST, dtype=np.int64)
    starts = t0_us + bin_us * np.arange(steps)
    for s in segments:
        if s.is_action:
            out[(starts >= s.start_us) & (starts < s.end_us)] = s.label
    return out


def collate_windows(items):
    """``(frames (T, B, 2, H', W'), labels (B,), onsets (B,))`` from equal-length items."""
    frames = torch.stack([f for f, _, _ in items], dim=1)
    labels = torch.tensor([int(label) for _, label, _ in items], dtype=torch.int64)
    onsets = torch.tensor([int(o) for _, _, o in items], dtype=torch.int64)
    return frames, labels, onsets
