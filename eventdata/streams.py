"""Untrimmed streams: long recordings in which actions occur at random times, and their
segment lists (what happened when).

A *stream* is one event recording (:data:`~eevact.eventdata.events.EVENT_DTYPE`, ``t`` in
µs from 0) of any length; its *segments* tile ``[0, duration)`` without gaps or overlaps,
each ``(start_us, end_us, label, kind)``: ``kind`` is ``action`` (``label`` is the class
index), ``idle`` (only sensor noise) or ``background`` (motion that is no class: a small
object drifting slowly); ``label`` is −1 for the last two. The segment file is a CSV
beside the stream, ``<stream>.segments.csv``, with the header ``start_us,end_us,label,kind``
(docs/data-formats.md, "Streams").

:func:`generate_streams` writes the synthetic ones (``eevact data synth --streams``): per
subject of the synthetic benchmark (:mod:`eevact.eventdata.synth`; the same subjects, so
the same subject-disjoint split), streams of ``duration_s`` seconds in which gaps of
``gap_s`` seconds (idle or background, ``background`` the probability of the latter)
alternate with actions of random classes rendered exactly as the benchmark's recordings
are (each with its own repeat jitter), under the subject's sensor noise throughout.
"""
from __future__ import annotations

import csv
import json
import shutil
import uuid
from contextlib import contextmanager
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError
from eevact.eventdata.events import positive_int, sort_events
from eevact.eventdata.synth import (ACTIONS, CLASS_NAMES, DURATION_QUANTUM_US, NOISE_RATE_HZ, Scene,
                                    _check_args, _derive, _disc, _publish, _t, noise_events,
                                    render_events, subject_scene)

FORMAT = "eevact-streams/1"
META_FILE = "streams.json"
SEGMENT_SUFFIX = ".segments.csv"
SEGMENT_COLUMNS = ("start_us", "end_us", "label", "kind")
KINDS = ("action", "idle", "background")
#: Repeat indices of stream actions start here: never a repeat of the benchmark's recordings.
STREAM_REPEAT_BASE = 1000
#: Background drift speed, canvas pixels per second (an action moves 20–80).
DRIFT_PX_S = 6.0


@dataclass(frozen=True)
class Segment:
    """One stretch of a stream: ``[start_us, end_us)``, its class (−1: none) and kind."""
    start_us: int
    end_us: int
    label: int
    kind: str

    @property
    def is_action(self) -> bool:
        return self.kind == "action"


def segments_path(stream_path) -> Path:
    """``<stream without .npy>.segments.csv``, where a stream's segment list lives."""
    p = Path(stream_path)
    return p.with_name((p.name[:-4] if p.suffix == ".npy" else p.name) + SEGMENT_SUFFIX)


def read_segments(path, n_classes: int | None = None) -> list[Segment]:
    """The segments of a segment file, checked: columns, integers, ``kind``, a label in
    ``[0, n_classes)`` for actions (−1 otherwise), ``start < end``, sorted and tiling
    without overlap. Any problem is an :class:`InputError` naming the file and line."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise InputError(f"cannot read segment file {path}: {exc.strerror or exc}") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or tuple(c.strip() for c in rows[0]) != SEGMENT_COLUMNS:
        raise InputError(f"{path}:1: the header must be {','.join(SEGMENT_COLUMNS)}")
    out: list[Segment] = []
    for line, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != 4:
            raise InputError(f"{path}:{line}: expected 4 columns, got {len(row)}")
        try:
            start, end, label = (int(c) for c in row[:3])
        except ValueError:
            raise InputError(f"{path}:{line}: start_us, end_us and label must be integers") from None
        kind = row[3].strip()
        if kind not in KINDS:
            raise InputError(f"{path}:{line}: kind {kind!r} is not one of {', '.join(KINDS)}")
        if not 0 <= start < end:
            raise InputError(f"{path}:{line}: need 0 <= start_us < end_us, got {start}, {end}")
        if kind == "action":
            if label < 0 or (n_classes is not None and label >= n_classes):
                raise InputError(f"{path}:{line}: action label {label} is not a class index"
                                 + (f" (0..{n_classes - 1})" if n_classes else ""))
        elif label != -1:
            raise InputError(f"{path}:{line}: a {kind} segment has label -1, got {label}")
        if out and start < out[-1].end_us:
            raise InputError(f"{path}:{line}: segment starts at {start} µs, before the previous "
                             f"one ends ({out[-1].end_us} µs)")
        out.append(Segment(start, end, label, kind))
    return out


def write_segments(path, segments: list[Segment]) -> None:
    """Writes ``segments`` as a segment file (the header, then one row each; times µs)."""
    lines = [",".join(SEGMENT_COLUMNS)]
    lines += [f"{s.start_us},{s.end_us},{s.label},{s.kind}" for s in segments]
    write_text(path, "\n".join(lines) + "\n")


@contextmanager
def building(out: Path):
    """A stream folder under construction: yields a fresh temp folder beside ``out`` (with
    ``streams/``), renamed into place as ``out`` when the block completes; on any exception
    (Ctrl-C too) it is removed, so nothing half-written is left."""
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    (tmp / "streams").mkdir(parents=True)
    try:
        yield tmp
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def stream_entry(rel: str, segments: list[Segment], subject: str, split: str) -> dict:
    """The ``streams.json`` entry of the stream at ``rel`` (relative to the folder):
    ``duration_us`` is the end of its last segment (µs)."""
    return {"path": rel, "segments": str(segments_path(rel)), "subject": subject, "split": split,
            "duration_us": int(segments[-1].end_us), "actions": sum(s.is_action for s in segments)}


def write_meta(root: Path, sensor_size, class_names, encoding: dict, generator: dict,
               entries: list[dict]) -> None:
    """``root/streams.json`` (format :data:`FORMAT`; docs/data-formats.md, "Streams")."""
    meta = {"format": FORMAT, "sensor_size": list(sensor_size), "class_names": list(class_names),
            "encoding": encoding, "generator": generator, "streams": entries}
    write_text(root / META_FILE, json.dumps(meta, indent=2) + "\n")


def _drift(sc: Scene, t):
    """Background: a small disc drifting slowly along a circle (no class moves like it)."""
    angle = sc.phase + DRIFT_PX_S * _t(t) / 20.0
    return _disc(sc.cx + 20 * np.cos(angle), sc.cy + 20 * np.sin(angle), 5 * sc.size)


def check_gap_range(gap_s) -> tuple[float, float]:
    """``(lo, hi)`` seconds of a gap-length range, checked: ``0 < lo <= hi``."""
    try:
        lo, hi = (float(g) for g in gap_s)
    except (TypeError, ValueError):
        raise InputError(f"gap_s must be a range 0 < lo <= hi seconds, got {gap_s!r}") from None
    if not 0 < lo <= hi:
        raise InputError(f"gap_s must be a range 0 < lo <= hi seconds, got {gap_s!r}")
    return lo, hi


def draw_gap_us(rng, gap_s: tuple[float, float]) -> int:
    """A gap length in µs, uniform in ``gap_s`` seconds, rounded to a positive multiple of
    ``DURATION_QUANTUM_US`` (one draw from ``rng``)."""
    quanta = int(round(rng.uniform(*gap_s) * 1e6 / DURATION_QUANTUM_US))
    return max(1, quanta) * DURATION_QUANTUM_US


def render_stream(seed: int, subject: int, index: int, duration_us: int, sensor_size,
                  gap_s=(2.0, 8.0), background: float = 0.5, action_us=(2_100_000, 2_600_000),
                  noise_rate_hz: float = NOISE_RATE_HZ) -> tuple[np.ndarray, list[Segment]]:
    """One stream of subject ``subject`` (its ``index``-th): the sorted events and segments.
    The same arguments give the same events."""
    rng = np.random.default_rng([seed, 10, subject, index])
    parts: list[np.ndarray] = []
    segments: list[Segment] = []
    t, k = 0, 0
    while t < duration_us:
        gap = min(draw_gap_us(rng, gap_s), duration_us - t)
        kind = "background" if rng.random() < background else "idle"
        if kind == "background":
            scene, _ = subject_scene(seed, subject, STREAM_REPEAT_BASE + 10 * index + k, action_us)
            scene = replace(scene, duration_s=gap * 1e-6)
            ev = render_events(_drift, scene, gap, sensor_size,
                               np.random.default_rng([seed, 11, subject, index, k]))
            ev["t"] += t
            parts.append(ev)
        segments.append(Segment(t, t + gap, -1, kind))
        t += gap
        label = int(rng.integers(len(ACTIONS)))
        repeat = STREAM_REPEAT_BASE + 10 * index + k
        scene, d_us = subject_scene(seed, subject, repeat, action_us)
        if t + d_us > duration_us:
            break
        ev = _action_events(seed, subject, repeat, label, scene, d_us, sensor_size)
        ev["t"] += t
        parts.append(ev)
        segments.append(Segment(t, t + d_us, label, "action"))
        t += d_us
        k += 1
    if segments[-1].end_us < duration_us:  # the action that did not fit: the rest is idle
        last = segments[-1]
        if last.kind == "action":
            segments.append(Segment(last.end_us, duration_us, -1, "idle"))
        else:
            segments[-1] = Segment(last.start_us, duration_us, -1, last.kind)
    noise_scene, _ = subject_scene(seed, subject, 0, action_us)
    parts.append(noise_events(noise_scene, duration_us, sensor_size, noise_rate_hz,
                              np.random.default_rng([seed, 12, subject, index])))
    return sort_events(np.concatenate(parts)), segments


def _action_events(seed, subject, repeat, label, scene, d_us, sensor_size) -> np.ndarray:
    action = ACTIONS[label]
    if action.render is not None:
        return render_events(action.render, scene, d_us, sensor_size,
                             np.random.default_rng([seed, 2, subject, repeat, label]))
    base = ACTIONS[action.base]
    events = render_events(base.render, scene, d_us, sensor_size,
                           np.random.default_rng([seed, 2, subject, repeat, action.base]))
    return _derive(action, events, d_us)


def generate_streams(out_dir, *, seed: int = 0, sensor_size=(128, 128), n_subjects: int = 12,
                     test_subjects: int = 3, streams_per_subject: int = 1,
                     duration_s: float = 120.0, gap_s=(2.0, 8.0), background: float = 0.5,
                     noise_rate_hz: float = NOISE_RATE_HZ, frame_size: int = 32,
                     overwrite: bool = False, progress: bool = False) -> Path:
    """Writes synthetic streams into ``out_dir``; returns it.

    ``out_dir/streams/sSS_kK.npy`` (sorted events) and ``sSS_kK.segments.csv`` each, and
    ``streams.json``: ``format``, ``sensor_size``, ``class_names``, ``encoding`` (the
    benchmark's default for this sensor), the generator's parameters and ``streams``, one
    entry per stream (``path``, ``segments``, ``subject``, ``split``, ``duration_us``,
    ``actions``). Built beside ``out_dir`` and renamed into place when complete (as
    :func:`eevact.eventdata.synth.generate`).
    """
    from tqdm import tqdm

    out, sensor, encoding = _check_args(out_dir, seed, sensor_size, n_subjects, test_subjects, 1,
                                        (2 * DURATION_QUANTUM_US,) * 2, noise_rate_hz, None,
                                        frame_size, overwrite)
    streams_per_subject = positive_int("streams per subject", streams_per_subject)
    lo, hi = check_gap_range(gap_s)
    if not 0 <= background <= 1:
        raise InputError(f"background must be a probability in [0, 1], got {background!r}")
    duration_us = int(round(float(duration_s) * 1e6 / DURATION_QUANTUM_US)) * DURATION_QUANTUM_US
    if duration_us < 10_000_000:
        raise InputError(f"a stream must last at least 10 s, got {duration_s!r}")
    entries = []
    with building(out) as tmp:
        bar = tqdm(total=n_subjects * streams_per_subject, desc="streams", unit="stream",
                   disable=not progress)
        for subject in range(n_subjects):
            split = "test" if subject >= n_subjects - test_subjects else "train"
            for index in range(streams_per_subject):
                events, segments = render_stream(seed, subject, index, duration_us, sensor,
                                                 (lo, hi), background, noise_rate_hz=noise_rate_hz)
                rel = f"streams/s{subject:02d}_k{index}.npy"
                with atomic_path(tmp / rel) as path, open(path, "wb") as f:
                    np.save(f, events, allow_pickle=False)
                write_segments(segments_path(tmp / rel), segments)
                entries.append(stream_entry(rel, segments, f"s{subject:02d}", split))
                bar.update()
        bar.close()
        write_meta(tmp, sensor, CLASS_NAMES, encoding.to_dict(),
                   {"name": "eevact.eventdata.streams", "seed": int(seed),
                    "subjects": n_subjects, "test_subjects": test_subjects,
                    "streams_per_subject": streams_per_subject,
                    "duration_us": duration_us, "gap_s": [lo, hi],
                    "background": float(background),
                    "noise_rate_hz": float(noise_rate_hz)}, entries)
    return out


def read_streams(root) -> tuple[dict, list[dict]]:
    """``streams.json`` of a stream folder and its entries with absolute ``path`` and
    ``segments``; an :class:`InputError` when it is missing or malformed."""
    root = Path(root)
    meta_path = root / META_FILE
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except OSError:
        raise InputError(f"{root} is not a stream folder: no {META_FILE}") from None
    except json.JSONDecodeError as exc:
        raise InputError(f"{meta_path}: not valid JSON ({exc.msg}, line {exc.lineno})") from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT or not isinstance(meta.get("streams"), list):
        raise InputError(f"{meta_path}: not an {FORMAT} file")
    entries = []
    for i, e in enumerate(meta["streams"]):
        if not isinstance(e, dict) or not isinstance(e.get("path"), str):
            raise InputError(f"{meta_path}: streams[{i}] has no path")
        entries.append({**e, "path": root / e["path"],
                        "segments": root / e.get("segments", str(segments_path(e["path"])))})
    return meta, entries

