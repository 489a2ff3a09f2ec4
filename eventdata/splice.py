"""Untrimmed streams spliced from a dataset's trimmed clips (``eevact data splice``).

For users whose dataset holds only trimmed clips (THU EACT-50): per split and per subject,
the subject's clips are put in a seeded random order, each preceded by an idle gap of
``gap_s`` seconds (uniform, a multiple of 20 ms) filled with noise events at the subject's
own noise level, and packed into streams of about ``stream_seconds`` each: a clip joins
the current stream unless the stream is non-empty and gap + clip would take it past
``stream_seconds`` (a clip longer than that gets a stream of its own). Each stream holds
one subject of one split, so the streams' split is the dataset's.

Clip times. A clip spans ``[t_first, t_last]`` of its recording (the first and last event,
µs, as loaded: THU times need not start at 0); its duration is ``t_last − t_first + 1`` µs
and its events are shifted by ``start − t_first`` so the clip begins at its segment's
``start`` µs. Gaps and clips alternate, so the stream is sorted by construction and its
segments (``idle`` gap, ``action`` clip, …) tile ``[0, end of the last clip)``: a stream
starts with a gap and ends with a clip.

Noise level (:func:`clip_noise_rate`, events/s over the whole sensor). Sensor noise is
spread over the whole sensor, motion is not: each clip's events are counted in an
``NOISE_BLOCKS × NOISE_BLOCKS`` grid of sensor blocks, the ``NOISE_QUANTILE`` quantile of the
block counts (a block the action does not reach) is corrected for its Poisson spread
(normal approximation, ``c_q = λ + z_q √λ`` solved for ``λ``) and scaled to the sensor and
the clip's duration; a subject's rate is the median over its clips, so clips whose motion
covers the whole frame do not count. On the synthetic benchmark it is 2–11 % above the
true noise rate (motion leaking into the quiet blocks). The gap noise is spatially
uniform over the sensor with random polarity (hot pixels are not reproduced). The rates
are recorded in ``streams.json`` (``generator.noise.rate_hz[split][subject]``).

The dataset is read twice, one clip at a time (a survey for durations and noise levels,
then the writing pass); each stream is written through a memory map, so memory holds one
clip and one gap at a time, never a split.
"""
from __future__ import annotations

import re
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from eevact.errors import InputError
from eevact.eventdata.events import EVENT_DTYPE, sort_events
from eevact.eventdata.formats import SPLITS, Record, open_dataset
from eevact.eventdata.streams import (Segment, building, check_gap_range, draw_gap_us, segments_path,
                                      stream_entry, write_meta, write_segments)
from eevact.eventdata.synth import check_output_folder, check_seed, uniform_events

#: Blocks per sensor side of the noise estimate's grid.
NOISE_BLOCKS = 8
#: Quantile of the block counts taken as noise only.
NOISE_QUANTILE = 0.1
#: Φ⁻¹(NOISE_QUANTILE): the standard normal quantile of the Poisson correction.
_Z = -1.2815515655446004


@dataclass(frozen=True)
class Clip:
    """One surveyed recording: its record, first / last event time (µs), events, noise
    rate (events/s over the sensor)."""
    record: Record
    t_first: int
    t_last: int
    events: int
    noise_hz: float

    @property
    def duration_us(self) -> int:
        return self.t_last - self.t_first + 1


@dataclass(frozen=True)
class Placed:
    """A clip in a stream: where the idle gap before it starts (µs), where the clip starts
    (µs, the gap's end), how many noise events the gap holds, and the seed key of their
    pixels, times and polarities."""
    clip: Clip
    gap_start_us: int
    start_us: int
    noise: int
    key: tuple


def clip_noise_rate(events: np.ndarray, sensor_size, duration_us: int) -> float:
    """The noise rate of one clip in events/s over the sensor (module docstring)."""
    w, h = sensor_size
    bx = events["x"].astype(np.int64) * NOISE_BLOCKS // w
    by = events["y"].astype(np.int64) * NOISE_BLOCKS // h
    counts = np.bincount(bx * NOISE_BLOCKS + by, minlength=NOISE_BLOCKS ** 2)
    c_q = float(np.quantile(counts, NOISE_QUANTILE))
    lam = ((-_Z + np.sqrt(_Z * _Z + 4 * c_q)) / 2) ** 2 if c_q > 0 else 0.0
    return lam * NOISE_BLOCKS ** 2 / (duration_us * 1e-6)


def survey(source, progress: bool = False) -> list[Clip]:
    """Every recording of ``source`` read once, one at a time: a :class:`Clip` each. An
    empty recording is an InputError naming it."""
    from tqdm import tqdm

    clips = []
    for record in tqdm(source.records, desc="survey", unit="clip", disable=not progress):
        events = source.load_events(record)
        if events.size == 0:
            raise InputError(f"{record.path}: no event lies on the sensor")
        t0, t1 = int(events["t"][0]), int(events["t"][-1])
        clips.append(Clip(record, t0, t1, int(events.size),
                          clip_noise_rate(events, source.sensor_size, t1 - t0 + 1)))
    return clips


def subject_rates(clips: list[Clip]) -> dict[str, dict[str, float]]:
    """``{split: {subject: noise rate}}``: the median of the clips' rates (events/s)."""
    rates = defaultdict(lambda: defaultdict(list))
    for c in clips:
        rates[c.record.split][c.record.subject].append(c.noise_hz)
    return {split: {s: round(float(np.median(v)), 3) for s, v in sorted(by.items())}
            for split, by in rates.items()}


def plan_streams(clips: list[Clip], rate_hz: float, seed: int, key: tuple, stream_us: int,
                 gap_s: tuple[float, float]) -> list[list[Placed]]:
    """One subject's clips in a seeded order with their gaps and noise counts, packed into
    streams of about ``stream_us`` µs (module docstring). ``key`` seeds this subject."""
    rng = np.random.default_rng([seed, 30, *key])
    streams: list[list[Placed]] = []
    t = 0
    for k, i in enumerate(rng.permutation(len(clips))):
        clip = clips[int(i)]
        gap = draw_gap_us(rng, gap_s)
        noise = int(rng.poisson(rate_hz * gap * 1e-6))
        if not streams or t + gap + clip.duration_us > stream_us:
            streams.append([])
            t = 0
        streams[-1].append(Placed(clip, t, t + gap, noise, (seed, 31, *key, k)))
        t += gap + clip.duration_us
    return streams


def stream_segments(placed: list[Placed]) -> list[Segment]:
    """The segments of a planned stream: an ``idle`` gap, then the ``action`` clip, each."""
    out = []
    for p in placed:
        out.append(Segment(p.gap_start_us, p.start_us, -1, "idle"))
        out.append(Segment(p.start_us, p.start_us + p.clip.duration_us, p.clip.record.label, "action"))
    return out


def write_stream(path: Path, placed: list[Placed], source) -> None:
    """Writes one planned stream as a sorted EVENT_DTYPE ``.npy`` at ``path`` through a
    memory map, one gap's noise and one clip at a time."""
    total = sum(p.noise + p.clip.events for p in placed)
    out = np.lib.format.open_memmap(path, mode="w+", dtype=EVENT_DTYPE, shape=(total,))
    i = 0
    for p in placed:
        noise = sort_events(uniform_events(p.noise, p.start_us - p.gap_start_us, source.sensor_size,
                                           np.random.default_rng(list(p.key))))
        noise["t"] += p.gap_start_us
        out[i:i + noise.size] = noise
        i += noise.size
        events = source.load_events(p.clip.record)
        if events.size != p.clip.events:
            raise InputError(f"{p.clip.record.path}: changed while being read "
                             f"({events.size} events, {p.clip.events} before)")
        events["t"] += p.start_us - p.clip.t_first
        out[i:i + events.size] = events
        i += events.size
    out.flush()
    del out


def _safe(name: str) -> str:
    """``name`` usable in a file name: anything but letters, digits, ``-`` becomes ``_``."""
    return re.sub(r"[^A-Za-z0-9-]", "_", name) or "_"


def _clip_name(record: Record, root) -> str:
    """A clip's path relative to the dataset root (absolute when outside it), POSIX style."""
    path, root = Path(record.path), Path(root).resolve()
    return path.relative_to(root).as_posix() if path.is_relative_to(root) else path.as_posix()


def check_args(seed, stream_seconds, gap_s) -> tuple[int, int, tuple[float, float]]:
    """``(seed, stream length µs, (lo, hi) gap seconds)``, checked."""
    seed = check_seed(seed)
    if not float(stream_seconds) > 0:
        raise InputError(f"stream_seconds must be positive, got {stream_seconds!r}")
    return seed, int(round(float(stream_seconds) * 1e6)), check_gap_range(gap_s)


def splice(root, format: str = "folder", out=None, *, seed: int = 0, stream_seconds: float = 120.0,
           gap_s=(2.0, 8.0), overwrite: bool = False, progress: bool = False) -> Path:
    """Writes the dataset at ``root`` (``format``) spliced into a stream folder ``out``
    (module docstring; docs/data-formats.md, "Streams"); returns ``out``. Streams are
    ``streams/<split>_<subject>_k<K>.npy`` with their segment files. The same seed and
    dataset write the same bytes; built beside ``out`` and renamed into place. Each
    ``streams.json`` entry also lists its ``clips`` (paths relative to ``root``, in stream
    order: the n-th ``action`` segment is the n-th clip)."""
    from tqdm import tqdm

    from eevact.paths import recorded_path

    seed, stream_us, gaps = check_args(seed, stream_seconds, gap_s)
    out = check_output_folder(out, overwrite)
    source = open_dataset(root, format)
    for split in SPLITS:
        if not any(r.split == split for r in source.records):
            raise InputError(f"the {split} split of {root} has no recordings")
    clips = survey(source, progress)
    rates = subject_rates(clips)
    plans = []
    for si, split in enumerate(SPLITS):
        for gi, subject in enumerate(rates[split]):
            group = [c for c in clips if c.record.split == split and c.record.subject == subject]
            for k, placed in enumerate(plan_streams(group, rates[split][subject], seed, (si, gi),
                                                    stream_us, gaps)):
                plans.append((f"streams/{split}_{_safe(subject)}_k{k}.npy", subject, split, placed))
    entries = []
    with building(out) as tmp:
        for rel, subject, split, placed in tqdm(plans, desc="splice", unit="stream",
                                                disable=not progress):
            write_stream(tmp / rel, placed, source)
            segments = stream_segments(placed)
            write_segments(segments_path(tmp / rel), segments)
            entries.append({**stream_entry(rel, segments, subject, split),
                            "clips": [_clip_name(p.clip.record, source.root) for p in placed]})
        write_meta(tmp, source.sensor_size, source.class_names, source.encoding.to_dict(),
                   {"name": "splice", "source": {"root": recorded_path(root), "format": source.format,
                                                 "fingerprint": source.fingerprint()},
                    "seed": seed, "stream_us": stream_us, "gap_s": list(gaps),
                    "noise": {"estimator": "median over clips of the Poisson-corrected "
                                           f"{NOISE_QUANTILE} quantile of {NOISE_BLOCKS}x"
                                           f"{NOISE_BLOCKS} sensor-block counts",
                              "blocks": NOISE_BLOCKS, "quantile": NOISE_QUANTILE,
                              "spatial": "uniform", "rate_hz": rates}}, entries)
    return out
