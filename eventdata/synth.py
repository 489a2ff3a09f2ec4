"""The synthetic action benchmark: moving bright shapes rendered as ON/OFF event streams.

Its difficulty has the structure of THU EACT-50's hard cases:

* a **reversed pair**: "bar up (stand up)" is exactly "bar down (sit down)" played
  backwards (:func:`eevact.eventdata.events.reverse_time`: ``t → D − 1 − t``, polarity flipped);
* a **sequential triplet**: "bar down and up (sit and stand)" is the first half of
  "bar down" followed by that half played backwards, so its first half *is* "bar down";
* a **periodic** action (a hand waving), **small-object** motion (a hand moving down)
  vs **whole-frame** motion (a band sweeping the whole frame), left/right sweeps,
  clockwise / counter-clockwise rotation, expansion (zoom), two objects moving apart;
* **subjects**: each subject is a fixed random position offset, object size, speed and
  event rate; each repeat jitters them a little. The last ``test_subjects`` subjects form
  the test split, so train and test share no subject.

Rendering. A scene lives on a ``CANVAS × CANVAS`` grid (canvas pixels) as a signed
distance ``d(x, y, t)`` (canvas pixels; < 0 inside the bright object), sampled every
``RENDER_DT_US`` µs at the pixel centres. A pixel whose sign flips between two samples
emits ``1 + Poisson(rate)`` events at the linearly interpolated crossing time
``t = t_k + RENDER_DT_US · d_k / (d_k − d_{k+1})`` plus a uniform ±``TIME_JITTER_US``
jitter: ON (``p`` True) where the object arrives (leading edge, brightness up), OFF where
it leaves (trailing edge). The canvas maps onto the sensor's centred square of side
``S = min(W, H)``: sensor ``x = (W − S) // 2 + floor((x_canvas + u) · S / CANVAS)`` with
``u ~ U[0, 1)``, so a larger sensor gets scaled coordinates but the same number of events.
Uniform background noise (random pixel of the whole sensor, time, polarity) is added at
``noise_rate_hz`` events per second per canvas area. Everything is vectorised per chunk
of rendered samples; no Python loop runs over events.

Each recording lasts ``D`` µs (drawn per subject and repeat, a multiple of
``DURATION_QUANTUM_US``); event times lie in ``[0, D)``.
"""
from __future__ import annotations

import csv
import io
import json
import os
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError
from eevact.eventdata.events import (EVENT_DTYPE, Encoding, default_encoding, positive_int, reverse_time,
                                 size_pair, sort_events)

CANVAS = 128                  #: canvas side in canvas pixels (= sensor pixels at 128×128)
RENDER_DT_US = 10_000         #: sampling step of the signed distance, µs
CHUNK = 32                    #: samples rendered per vectorised step (memory: CHUNK·CANVAS² floats)
TIME_JITTER_US = 500          #: half-width of the uniform jitter added to each event time
DURATION_QUANTUM_US = 20_000  #: durations are multiples of this, so halves fall on 2 ms bins
NOISE_RATE_HZ = 2000.0        #: background noise events per second over one canvas area
FORMAT = "eevact-dataset/1"

_CENTRE = CANVAS / 2
# Pixel centres, shaped to broadcast against (samples, 1, 1) trajectories.
_X = (np.arange(CANVAS, dtype=np.float32) + 0.5)[None, None, :]
_Y = (np.arange(CANVAS, dtype=np.float32) + 0.5)[None, :, None]


@dataclass(frozen=True)
class Scene:
    """One performance (subject + repeat): where, how big, how fast, how many events.

    ``cx, cy`` canvas pixels; ``size`` and ``speed`` unitless factors (1 = nominal);
    ``rate`` the Poisson mean of extra events per pixel crossing; ``noise`` a factor on
    the noise rate; ``phase`` radians; ``duration_s`` seconds.
    """
    cx: float
    cy: float
    size: float
    speed: float
    rate: float
    noise: float
    phase: float
    duration_s: float


def _t(t: np.ndarray) -> np.ndarray:
    return t.astype(np.float32)[:, None, None]


def _box(cx, cy, hx, hy):
    """Signed (Chebyshev) distance to an axis-aligned box of half sizes ``hx, hy``."""
    return np.maximum(np.abs(_X - cx) - hx, np.abs(_Y - cy) - hy)


def _disc(cx, cy, r):
    return np.sqrt((_X - cx) ** 2 + (_Y - cy) ** 2) - r


def _bar(cx, cy, angle, half_len, half_thick):
    """Distance to a bar through ``(cx, cy)`` along direction ``angle`` (radians, y down)."""
    c, s = np.cos(angle), np.sin(angle)
    along = (_X - cx) * c + (_Y - cy) * s
    across = (_Y - cy) * c - (_X - cx) * s
    return np.maximum(np.abs(along) - half_len, np.abs(across) - half_thick)


def _since_mid(sc: Scene, t):
    return _t(t) - np.float32(sc.duration_s / 2)


def _bar_down(sc: Scene, t):
    return _box(sc.cx, sc.cy + 40 * sc.speed * _since_mid(sc, t), 30 * sc.size, 7 * sc.size)


def _hand_wave(sc: Scene, t):
    x = sc.cx + 20 * sc.size * np.sin(2 * np.pi * 1.5 * sc.speed * _t(t) + sc.phase)
    return _disc(x, sc.cy - 20, 8 * sc.size)


def _hand_down(sc: Scene, t):
    return _disc(sc.cx + 16 * sc.size, sc.cy + 36 * sc.speed * _since_mid(sc, t), 8 * sc.size)


def _band_sweep_down(sc: Scene, t):
    return _box(sc.cx, sc.cy + 80 * sc.speed * _since_mid(sc, t), 2 * CANVAS, 20 * sc.size)


def _sweep(direction: int):
    def render(sc: Scene, t):
        return _box(sc.cx + direction * 60 * sc.speed * _since_mid(sc, t), sc.cy,
                    8 * sc.size, 40 * sc.size)
    return render


def _rotate(direction: int):
    def render(sc: Scene, t):
        angle = sc.phase + direction * 0.9 * np.pi * sc.speed * _t(t)
        return _bar(sc.cx, sc.cy, angle, 32 * sc.size, 4 * sc.size)
    return render


def _zoom_in(sc: Scene, t):
    r = (6 + 22 * sc.speed * _t(t)) * sc.size
    return np.abs(_disc(sc.cx, sc.cy, r)) - 3 * sc.size


def _hands_apart(sc: Scene, t):
    dx = (8 + 18 * sc.speed * _t(t)) * sc.size
    y = sc.cy + 4
    return np.minimum(_disc(sc.cx - dx, y, 6 * sc.size), _disc(sc.cx + dx, y, 6 * sc.size))


@dataclass(frozen=True)
class Action:
    """A class: rendered from a signed distance, or derived from another class's events.

    ``derive`` is ``"reverse"`` (the base played backwards) or ``"there_and_back"`` (the
    base's first half, then that half backwards); ``flip`` the class a horizontal mirror
    turns this one into.
    """
    name: str
    flip: int
    render: Callable | None = None
    base: int | None = None
    derive: str | None = None


ACTIONS: tuple[Action, ...] = (
    Action("bar down (sit down)", 0, render=_bar_down),
    Action("bar up (stand up)", 1, base=0, derive="reverse"),
    Action("bar down and up (sit and stand)", 2, base=0, derive="there_and_back"),
    Action("hand wave (periodic)", 3, render=_hand_wave),
    Action("hand down (small object)", 4, render=_hand_down),
    Action("band sweeps down (whole frame)", 5, render=_band_sweep_down),
    Action("bar sweeps left to right", 7, render=_sweep(+1)),
    Action("bar sweeps right to left", 6, render=_sweep(-1)),
    Action("bar rotates clockwise", 9, render=_rotate(+1)),
    Action("bar rotates counter-clockwise", 8, render=_rotate(-1)),
    Action("ring expands (zoom in)", 10, render=_zoom_in),
    Action("two hands move apart (two objects)", 11, render=_hands_apart),
)
CLASS_NAMES = tuple(a.name for a in ACTIONS)
FLIP_LABELS = tuple(a.flip for a in ACTIONS)


def subject_scene(seed: int, subject: int, repeat: int, duration_us: tuple[int, int]) -> tuple[Scene, int]:
    """The scene of one subject's repeat and its duration in µs (a multiple of the quantum).

    A subject fixes offset (±10 canvas px), size (0.8–1.2), speed (0.8–1.25), event rate
    (0.4–1.2) and noise factor (0.5–1.5); a repeat jitters offset (±3 px), size (±5 %),
    speed (±8 %) and draws the phase and the duration.
    """
    rs = np.random.default_rng([seed, 0, subject])
    dx, dy = rs.uniform(-10, 10, 2)
    size, speed = rs.uniform(0.8, 1.2), rs.uniform(0.8, 1.25)
    rate, noise = rs.uniform(0.4, 1.2), rs.uniform(0.5, 1.5)
    rr = np.random.default_rng([seed, 1, subject, repeat])
    jx, jy = rr.uniform(-3, 3, 2)
    size *= rr.uniform(0.95, 1.05)
    speed *= rr.uniform(0.92, 1.08)
    phase = rr.uniform(0, 2 * np.pi)
    quanta = int(round(rr.uniform(*duration_us) / DURATION_QUANTUM_US))
    d_us = max(1, quanta) * DURATION_QUANTUM_US
    return Scene(_CENTRE + dx + jx, _CENTRE + dy + jy, size, speed, rate, noise, phase, d_us * 1e-6), d_us


def render_events(render: Callable, scene: Scene, duration_us: int, sensor_size: tuple[int, int],
                  rng: np.random.Generator) -> np.ndarray:
    """Object events of one scene on the sensor, unsorted (module docstring: the model)."""
    samples = np.arange(0, duration_us + RENDER_DT_US, RENDER_DT_US, dtype=np.int64)
    prev = render(scene, samples[:1] * 1e-6)[0]
    xs, ys, ts, ps = [], [], [], []
    for start in range(1, samples.size, CHUNK):
        cur = render(scene, samples[start:start + CHUNK] * 1e-6)
        dist = np.concatenate([prev[None], cur])
        inside = dist < 0
        k, y, x = np.nonzero(inside[1:] != inside[:-1])
        d0, d1 = dist[k, y, x], dist[k + 1, y, x]
        ts.append(samples[start - 1 + k] + RENDER_DT_US * (d0 / (d0 - d1)).astype(np.float64))
        xs.append(x)
        ys.append(y)
        ps.append(inside[k + 1, y, x])
        prev = cur[-1]
    x, y, t, p = (np.concatenate(v) for v in (xs, ys, ts, ps))
    per_crossing = 1 + rng.poisson(scene.rate, size=t.size)
    x, y, t, p = (np.repeat(v, per_crossing) for v in (x, y, t, p))
    t = np.floor(t + rng.uniform(-TIME_JITTER_US, TIME_JITTER_US, size=t.size)).astype(np.int64)
    w, h = sensor_size
    side = min(w, h)
    scale = side / CANVAS
    sx = (w - side) // 2 + np.floor((x + rng.random(x.size)) * scale).astype(np.int64)
    sy = (h - side) // 2 + np.floor((y + rng.random(y.size)) * scale).astype(np.int64)
    keep = (t >= 0) & (t < duration_us)
    out = np.empty(int(keep.sum()), dtype=EVENT_DTYPE)
    out["x"], out["y"], out["t"], out["p"] = sx[keep], sy[keep], t[keep], p[keep]
    return out


def noise_events(scene: Scene, duration_us: int, sensor_size: tuple[int, int], rate_hz: float,
                 rng: np.random.Generator) -> np.ndarray:
    """Uniform background noise over the whole sensor, ``rate_hz`` per canvas-sized area."""
    w, h = sensor_size
    side = min(w, h)
    mean = rate_hz * scene.noise * duration_us * 1e-6 * (w * h) / (side * side)
    return uniform_events(int(rng.poisson(mean)), duration_us, sensor_size, rng)


def uniform_events(n: int, duration_us: int, sensor_size: tuple[int, int],
                   rng: np.random.Generator) -> np.ndarray:
    """``n`` events (unsorted) at uniformly random pixels of the ``(W, H)`` sensor, times
    uniform in ``[0, duration_us)`` µs, polarity ON or OFF with probability ½ each."""
    w, h = sensor_size
    out = np.empty(n, dtype=EVENT_DTYPE)
    out["x"] = rng.integers(0, w, n)
    out["y"] = rng.integers(0, h, n)
    out["t"] = rng.integers(0, duration_us, n)
    out["p"] = rng.random(n) < 0.5
    return out


def _derive(action: Action, base: np.ndarray, duration_us: int) -> np.ndarray:
    if action.derive == "reverse":
        return reverse_time(base, duration_us)
    half = base[base["t"] < duration_us // 2]
    return np.concatenate([half, reverse_time(half, duration_us)])


def check_output_folder(out_dir, overwrite: bool) -> Path:
    """``out_dir`` as a Path: InputError when it is a file, or a non-empty folder and not
    ``overwrite`` (``--force``)."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise InputError(f"output {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise InputError(f"output folder {out} is not empty (--force replaces it)")
    return out


def check_seed(seed) -> int:
    """``seed`` when it is a non-negative integer, else an InputError."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise InputError(f"seed must be a non-negative integer, got {seed!r}")
    return int(seed)


def _check_args(out_dir, seed, sensor_size, n_subjects, test_subjects, repeats, duration_us,
                noise_rate_hz, encoding, frame_size, overwrite) -> tuple[Path, tuple[int, int], Encoding]:
    out = check_output_folder(out_dir, overwrite)
    check_seed(seed)
    sensor = size_pair("sensor_size", sensor_size)
    if min(sensor) < 16:
        raise InputError(f"sensor_size {sensor} is too small (each side must be at least 16)")
    n_subjects = positive_int("subjects", n_subjects)
    test_subjects = positive_int("test subjects", test_subjects)
    positive_int("repeats", repeats)
    if n_subjects < 2 or test_subjects >= n_subjects:
        raise InputError(f"test subjects ({test_subjects}) must be fewer than subjects ({n_subjects}), "
                         "so that both splits hold subjects")
    lo, hi = size_pair("duration_us", duration_us)
    if lo > hi or lo < 2 * DURATION_QUANTUM_US:
        raise InputError(f"duration_us must be a range lo ≤ hi with lo ≥ {2 * DURATION_QUANTUM_US}, "
                         f"got {duration_us!r}")
    if not noise_rate_hz >= 0:
        raise InputError(f"noise_rate_hz must be non-negative, got {noise_rate_hz!r}")
    if encoding is None:
        encoding = default_encoding(sensor, frame_size)
    elif not isinstance(encoding, Encoding) or encoding.sensor_size != sensor:
        raise InputError(f"encoding must be an Encoding for sensor_size {sensor}, got {encoding!r}")
    return out, sensor, encoding


def _index_csv(rows: list[tuple[str, int, str, str]]) -> str:
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(("path", "label", "subject", "split"))
    writer.writerows(rows)
    return buf.getvalue()


def _publish(tmp: Path, out: Path) -> None:
    """Puts the finished folder at ``out``; a replaced old one is removed only afterwards."""
    if out.is_dir() and any(out.iterdir()):
        old = out.with_name(f".{out.name}.old-{uuid.uuid4().hex[:8]}")
        os.rename(out, old)
        os.rename(tmp, out)
        shutil.rmtree(old)
    else:
        os.replace(tmp, out)  # onto a missing or empty folder


def generate(out_dir, *, seed: int = 0, sensor_size=(128, 128), n_subjects: int = 12,
             test_subjects: int = 3, repeats: int = 2, duration_us=(2_100_000, 2_600_000),
             noise: bool = True, noise_rate_hz: float = NOISE_RATE_HZ, encoding: Encoding | None = None,
             frame_size: int = 32, overwrite: bool = False, progress: bool = False) -> Path:
    """Writes the benchmark into ``out_dir`` (the folder format of docs/design.md); returns it.

    ``out_dir/recordings/cLL_sSS_rR.npy`` (one :data:`EVENT_DTYPE` recording each, sorted),
    ``index.csv`` (``path,label,subject,split``; subjects ``s00``…), ``dataset.json``
    (``sensor_size``, ``class_names``, ``encoding``, plus ``flip_labels``: the class each
    class becomes under a horizontal flip, and the generator's parameters). The encoding
    defaults to :func:`eevact.eventdata.events.default_encoding` (``frame_size²`` frames:
    128×128 → crop 128, /4; 1280×800 → crop 800×800, /25). ``noise=False`` leaves out the
    background noise (exact tests). The same arguments give the same bytes. The folder is
    built beside ``out_dir`` and renamed into place when complete, so an interrupted run
    never leaves a complete-looking dataset; a non-empty ``out_dir`` is refused unless
    ``overwrite``.
    """
    from tqdm import tqdm

    out, sensor, encoding = _check_args(out_dir, seed, sensor_size, n_subjects, test_subjects, repeats,
                                        duration_us, noise_rate_hz, encoding, frame_size, overwrite)
    duration_us = size_pair("duration_us", duration_us)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp-{uuid.uuid4().hex[:8]}")
    tmp.mkdir()
    try:
        (tmp / "recordings").mkdir()
        rows = []
        bar = tqdm(total=n_subjects * repeats * len(ACTIONS), desc="synth", unit="rec", disable=not progress)
        for subject in range(n_subjects):
            split = "test" if subject >= n_subjects - test_subjects else "train"
            for repeat in range(repeats):
                scene, d_us = subject_scene(seed, subject, repeat, duration_us)
                objects: list[np.ndarray] = []
                for label, action in enumerate(ACTIONS):
                    if action.render is not None:
                        rng = np.random.default_rng([seed, 2, subject, repeat, label])
                        objects.append(render_events(action.render, scene, d_us, sensor, rng))
                    else:
                        objects.append(_derive(action, objects[action.base], d_us))
                    events = objects[-1]
                    if noise:
                        rng = np.random.default_rng([seed, 3, subject, repeat, label])
                        events = np.concatenate([events, noise_events(scene, d_us, sensor, noise_rate_hz, rng)])
                    rel = f"recordings/c{label:02d}_s{subject:02d}_r{repeat}.npy"
                    with atomic_path(tmp / rel) as path, open(path, "wb") as f:
                        np.save(f, sort_events(events), allow_pickle=False)
                    rows.append((rel, label, f"s{subject:02d}", split))
                    bar.update()
        bar.close()
        meta = {
            "format": FORMAT,
            "sensor_size": list(sensor),
            "class_names": list(CLASS_NAMES),
            "encoding": encoding.to_dict(),
            "flip_labels": list(FLIP_LABELS),
            "generator": {"name": "eevact.eventdata.synth", "seed": int(seed), "subjects": n_subjects,
                          "test_subjects": test_subjects, "repeats": repeats,
                          "duration_us": list(duration_us), "noise": bool(noise),
                          "noise_rate_hz": float(noise_rate_hz) if noise else 0.0},
        }
        write_text(tmp / "dataset.json", json.dumps(meta, indent=2) + "\n")
        write_text(tmp / "index.csv", _index_csv(rows))
        _publish(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
