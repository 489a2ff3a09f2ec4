"""The deployed network as a trigger on an untrimmed event stream, step by step.

:func:`stream_events` reads an event file in chunks (:mod:`eevact.eventdata.camera`), bins
it into count frames window by window (:func:`frame_windows`: the encoding of
:func:`eevact.eventdata.events.encode`, bins on the file's own clock from
``t0 = ⌊t_first / bin⌋·bin``), runs the integer network at batch 1 with every state carried
from one window to the next (the reference: :class:`eevact.sim.reference.ReferenceStream`;
Lava: :func:`eevact.sim.lava_runner.stream_lava`, fed through Lava's ``Injector``) and turns
the readout's two outputs into trigger events as they happen. Memory does not grow with
the stream: one window of frames, the network's state, and a decimated readout trace that
goes to a file.

Trigger events (:func:`trigger_events`; the readout's arming rule, ``LIReadout.rest_steps``,
decides *when*; this module only names them). A step ``k`` covers
``[t0 + k·bin, t0 + (k+1)·bin)``; an event at step ``k`` is reported at its end,
``t_us = t0 + (k+1)·bin``, in the file's clock:

* ``early``: some class's membrane crossed the early level for the first time since the
  readout was armed; ``classes`` is the Top-K set (the K classes with the highest membrane
  ``v`` at that step, highest first), ``over`` the classes above the level, ``v`` their
  membranes (state units; ``level`` = ``vth_early << 6``).
* ``final``: a class's running mean since the readout last rested crossed ``vth_mean``;
  ``class`` is that class (several at once: the one with the highest ``v``), ``v`` the
  membranes of the classes that crossed.

Outputs in ``OUT``: ``triggers.jsonl`` (one JSON object per event, flushed as it is
written, so an interrupted run leaves every line whole), ``readout.npz`` (every
``trace_every``-th step: ``t_us``, ``v`` ``(n, classes)``), ``readout.png`` (the readout
over time; segments shaded and triggers marked when a segment list is given) and
``stream.json`` (what ran, how fast, and whether it finished).
"""
from __future__ import annotations

import json
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from eevact.atomic import atomic_path, write_text
from eevact.errors import InputError
from eevact.eventdata.events import EVENT_DTYPE, Encoding, encode
from eevact.paths import recorded_path

TRIGGERS_FILE = "triggers.jsonl"
READOUT_FILE = "readout.npz"
PLOT_FILE = "readout.png"
SUMMARY_FILE = "stream.json"
#: every file ``stream`` writes into its output folder
OUTPUT_FILES = (TRIGGERS_FILE, READOUT_FILE, PLOT_FILE, SUMMARY_FILE)
#: Steps binned and run together by default: 100 ms of input at 2 ms bins.
WINDOW_STEPS = 50
#: Top-K of an early event unless the artifact's trigger metadata says otherwise.
TOP_K = 5


@dataclass
class WindowStats:
    """What binning left out: events before a window already run (a file not sorted in
    time), outside the crop, and in all."""
    events: int = 0
    late: int = 0
    outside_crop: int = 0
    clipped_events: int = 0


def frame_windows(chunks: Iterable[np.ndarray], encoding: Encoding, window_steps: int,
                  stats: WindowStats | None = None, t0_us: int | None = None,
                  steps: int | None = None) -> Iterator[np.ndarray]:
    """Count frames ``(n, 2, H', W')`` of consecutive windows of ``window_steps`` bins, the
    last one shorter; bins start at ``t0_us`` (default: the first event's time rounded
    down to the bin). ``steps``: stop after that many bins (zero frames pad the end when
    the events stop earlier); default: up to the bin of the last event. Events earlier
    than the window being filled (out of order across chunks) are dropped and counted in
    ``stats.late``; within a chunk any order is fine (it is sorted by time, stably)."""
    stats = WindowStats() if stats is None else stats
    bin_us, n_window = encoding.bin_us, int(window_steps)
    buf = np.zeros(0, dtype=EVENT_DTYPE)   # events not yet binned, sorted by t
    start = None if t0_us is None else int(t0_us)
    done = 0

    def emit(n: int) -> np.ndarray:
        """The next ``n`` bins from ``buf`` (a sorted prefix of it)."""
        nonlocal buf, start, done
        end = start + n * bin_us
        cut = int(np.searchsorted(buf["t"], end))
        frames, s = encode(buf[:cut], encoding, duration_us=n * bin_us, t0_us=start)
        stats.outside_crop += s["outside_crop"]
        stats.clipped_events += s["clipped_events"]
        buf, start, done = buf[cut:], end, done + n
        return frames

    def bins_left(n: int) -> int:
        return n if steps is None else min(n, int(steps) - done)

    for chunk in chunks:
        if chunk.size == 0:
            continue
        stats.events += int(chunk.size)
        if start is None:
            start = int(chunk["t"][0]) // bin_us * bin_us
        if chunk.size > 1 and np.any(chunk["t"][1:] < chunk["t"][:-1]):
            chunk = chunk[np.argsort(chunk["t"], kind="stable")]
        late = int(np.searchsorted(chunk["t"], start))
        if late:
            stats.late += late
            chunk = chunk[late:]
        buf = np.concatenate([buf, chunk]) if buf.size else chunk
        # every window that the events so far complete (a later chunk cannot add to it)
        while buf.size and int(buf["t"][-1]) >= start + n_window * bin_us:
            n = bins_left(n_window)
            if n <= 0:
                return
            yield emit(n)
    if start is None:
        raise InputError("the event stream holds no events")
    # the rest: up to the last event's bin, or to `steps`
    while True:
        if steps is not None:
            n = bins_left(n_window)
        else:
            last = int(buf["t"][-1]) if buf.size else start - 1
            n = min(n_window, max(0, (last - start) // bin_us + 1))
        if n <= 0:
            return
        yield emit(n)


def noting_first_bin(chunks: Iterable[np.ndarray], bin_us: int, holder: list) -> Iterator[np.ndarray]:
    """``chunks`` passed on unchanged; as the first event passes, its bin's start
    ``⌊t_first / bin⌋·bin`` (µs, where :func:`frame_windows` starts its bins by default) is
    appended to ``holder``."""
    for c in chunks:
        if not holder and c.size:
            holder.append(int(c["t"][0]) // bin_us * bin_us)
        yield c


def trigger_events(readout: dict, step0: int, t0_us: int, bin_us: int, class_names,
                   top_k: int, level: int) -> list[dict]:
    """The trigger events in one window of the readout (``v``, ``early``, ``mean`` int64
    ``(n, 1, classes)``) whose first step is ``step0``, in time order (an early event before
    a final one at the same step)."""
    early = readout["early"][:, 0].numpy()
    mean = readout["mean"][:, 0].numpy()
    v = readout["v"][:, 0].numpy()
    out = []
    for t in np.flatnonzero(early.any(axis=1) | mean.any(axis=1)):
        step = int(step0 + t)
        stamp = {"t_us": int(t0_us + (step + 1) * bin_us), "step": step}
        if early[t].any():
            top = np.argsort(-v[t], kind="stable")[:top_k]
            over = np.flatnonzero(early[t])
            out.append({**stamp, "kind": "early", "classes": [int(c) for c in top],
                        "names": [class_names[c] for c in top],
                        "over": [int(c) for c in over], "v": [int(v[t, c]) for c in top],
                        "level": int(level)})
        if mean[t].any():
            fired = np.flatnonzero(mean[t])
            best = int(fired[np.argmax(v[t, fired])])
            out.append({**stamp, "kind": "final", "class": best, "name": class_names[best],
                        "crossed": [int(c) for c in fired],
                        "v": [int(v[t, c]) for c in fired]})
    return out


@dataclass
class StreamResult:
    """What :func:`stream_events` did: steps run, seconds, the events, whether it finished."""
    steps: int = 0
    seconds: float = 0.0
    triggers: list[dict] = field(default_factory=list)
    finished: bool = False
    stats: WindowStats = field(default_factory=WindowStats)
    t0_us: int | None = None   #: where step 0's bin starts, in the file's clock

    @property
    def steps_per_s(self) -> float:
        return self.steps / self.seconds if self.seconds > 0 else 0.0


class _TraceWriter:
    """Every ``every``-th step's ``v`` appended to a raw file as it comes (flat memory);
    :meth:`finish` turns it into ``readout.npz``."""

    def __init__(self, out: Path, n_classes: int, every: int):
        self.path = out / ".readout.bin"
        self.f = open(self.path, "wb")
        self.n, self.every = n_classes, max(1, int(every))

    def add(self, v: np.ndarray, step0: int, t0_us: int, bin_us: int) -> None:
        first = (-step0) % self.every
        rows = v[first::self.every]
        steps = step0 + first + self.every * np.arange(rows.shape[0])
        block = np.empty((rows.shape[0], 1 + self.n), dtype=np.int64)
        block[:, 0] = t0_us + (steps + 1) * bin_us
        block[:, 1:] = rows
        self.f.write(block.tobytes())

    def finish(self, target: Path) -> tuple[np.ndarray, np.ndarray]:
        self.f.close()
        data = np.fromfile(self.path, dtype=np.int64).reshape(-1, 1 + self.n)
        with atomic_path(target) as tmp, open(tmp, "wb") as f:
            np.savez_compressed(f, t_us=data[:, 0], v=data[:, 1:])
        self.path.unlink()
        return data[:, 0], data[:, 1:]


def stream_events(net, event_file, out: Path, *, backend: str = "reference",
                  window_steps: int = WINDOW_STEPS, top_k: int | None = None,
                  segments=None, trace_every: int = 10, progress: bool = False,
                  on_event=None, on_readout=None, device: str = "cpu") -> StreamResult:
    """Runs ``net`` (an :class:`~eevact.quantize.ir.IntNetwork` whose readout is a trigger)
    over the events of ``event_file`` (an :class:`~eevact.eventdata.camera.EventFile`) and
    writes ``out/`` (module docstring). ``segments``: the stream's
    :class:`~eevact.eventdata.streams.Segment` list, for the plot. ``device``: where the
    reference computes (``backend="reference"``). ``on_event(event)``: called
    for every trigger event as it is written; ``on_readout(v, step0)``: for every window's
    readout membranes (int64 ``(n, classes)``, every step; ``step0`` its first step), a view
    valid only during the call (``evaluate-streams`` keeps copies for its per-step mAP).
    Ctrl-C stops the run cleanly: what was written stays, the plot and ``stream.json``
    (``"finished": false``) are written, and the KeyboardInterrupt goes on to the caller."""
    from tqdm import tqdm

    from eevact.quantize.ir import LIReadout, VTH_SHIFT

    encoding = Encoding.from_dict(net.encoding)
    if event_file.sensor_size is not None and tuple(event_file.sensor_size) != encoding.sensor_size:
        raise InputError(f"{event_file.path}: the sensor is {event_file.sensor_size[0]}x"
                         f"{event_file.sensor_size[1]}, the network was trained on "
                         f"{encoding.sensor_size[0]}x{encoding.sensor_size[1]} recordings")
    readout_node = net.nodes[net.output_name]
    if not isinstance(readout_node, LIReadout):
        raise InputError("the network's output is not an LIReadout")
    if int(readout_node.rest_steps) == 0:
        raise InputError("the network's readout is not a trigger (rest_steps = 0): calibrate "
                         "it first (eevact calibrate-trigger)")
    trigger_meta = net.metadata.get("trigger", {})
    top_k = int(top_k or trigger_meta.get("top_k", TOP_K))
    level = int(readout_node.vth_early) << VTH_SHIFT
    bin_us = encoding.bin_us
    out.mkdir(parents=True, exist_ok=True)
    result = StreamResult()
    t0_holder: list[int] = []
    steps = None
    if backend == "lava":
        first, last = event_file.time_range()
        t0 = first // bin_us * bin_us
        t0_holder.append(t0)
        steps = (last - t0) // bin_us + 1

    windows = frame_windows(noting_first_bin(event_file.chunks(), bin_us, t0_holder), encoding,
                            window_steps, result.stats,
                            t0_us=t0_holder[0] if t0_holder else None, steps=steps)
    trace = _TraceWriter(out, int(readout_node.n_classes), trace_every)
    bar = tqdm(total=steps, unit="step", desc=f"stream ({backend})", disable=not progress)
    started = time.perf_counter()
    with open(out / TRIGGERS_FILE, "w", encoding="utf-8") as log:
        def consume(readout: dict) -> None:
            n, step0, t0 = readout["v"].shape[0], result.steps, t0_holder[0]
            result.t0_us = t0
            v = readout["v"][:, 0].numpy()
            trace.add(v, step0, t0, bin_us)
            if on_readout is not None:
                on_readout(v, step0)
            result.steps += n
            bar.update(n)
            for e in trigger_events(readout, step0, t0, bin_us, net.class_names, top_k, level):
                log.write(json.dumps(e) + "\n")
                log.flush()
                result.triggers.append(e)
                if on_event is not None:
                    on_event(e)

        try:
            if backend == "reference":
                from eevact.sim.reference import ReferenceStream
                stream = ReferenceStream(net, 1, count_synops=False, device=device)
                for frames in windows:
                    consume(stream.feed(frames[:, None]).readout)
            elif backend == "lava":
                from eevact.sim.lava_runner import stream_lava
                stream_lava(net, windows, steps, consume)
            else:
                raise InputError(f"unknown backend {backend!r} (reference or lava)")
            result.finished = True
        finally:  # an interruption (KeyboardInterrupt) still leaves a whole output
            result.seconds = time.perf_counter() - started
            bar.close()
            t_us, v = trace.finish(out / READOUT_FILE)
            if result.steps:
                plot_stream(out / PLOT_FILE, t_us, v, level, result.triggers, segments,
                            net.class_names)
            summary = {"events_file": recorded_path(event_file.path), "format": event_file.format,
                       "backend": backend, "device": str(device), "finished": result.finished,
                       "steps": result.steps, "bin_us": bin_us,
                       "t0_us": t0_holder[0] if t0_holder else None,
                       "seconds": round(result.seconds, 3),
                       "steps_per_s": round(result.steps_per_s, 1),
                       "realtime_factor": round(result.steps_per_s * bin_us * 1e-6, 3),
                       "window_steps": int(window_steps), "top_k": top_k,
                       "early": sum(e["kind"] == "early" for e in result.triggers),
                       "final": sum(e["kind"] == "final" for e in result.triggers),
                       "events": vars(result.stats)}
            write_text(out / SUMMARY_FILE, json.dumps(summary, indent=1) + "\n")
    return result


def plot_stream(path: Path, t_us: np.ndarray, v: np.ndarray, level: int, triggers: list[dict],
                segments, class_names) -> Path:
    """The readout's membranes over time in units of the early level, the level itself, the
    segments (actions coloured and named, background hatched, idle blank) and the trigger
    events (early: triangles; final: lines, green when the class is the segment's)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_s = t_us * 1e-6
    width = float(np.clip((t_s[-1] - t_s[0]) / 4.0, 10, 40)) if t_s.size > 1 else 10
    fig, ax = plt.subplots(figsize=(width, 4.2))
    cmap = plt.get_cmap("tab20")
    for c in range(v.shape[1]):
        ax.plot(t_s, v[:, c] / max(level, 1), lw=0.7, color=cmap(c % 20))
    ax.axhline(1.0, color="k", lw=0.8, ls="--", label="early level")
    lo, hi = (float(t_s[0]), float(t_s[-1])) if t_s.size else (0.0, 0.0)
    for seg in segments or []:
        # only what the run covers: a list that goes on past the trace (a stream stopped
        # early, or cut) would put the names of later actions outside the axes
        a, b = max(seg.start_us * 1e-6, lo), min(seg.end_us * 1e-6, hi)
        if a >= b:
            continue
        if seg.kind == "action":
            ax.axvspan(a, b, color=cmap(seg.label % 20), alpha=0.18, lw=0)
            ax.text((a + b) / 2, 1.02, class_names[seg.label], transform=ax.get_xaxis_transform(),
                    ha="center", va="bottom", fontsize=6, rotation=20)
        elif seg.kind == "background":
            ax.axvspan(a, b, facecolor="none", hatch="///", edgecolor="0.8", lw=0)
    truth = _label_at(segments)
    for e in triggers:
        t = e["t_us"] * 1e-6
        if e["kind"] == "early":
            ax.plot([t], [1.0], marker="v", color="tab:orange", ms=6, zorder=5)
        else:
            y = truth(e["t_us"])
            ax.axvline(t, color="tab:green" if y == e["class"] else
                       ("tab:red" if y is not None else "tab:blue"), lw=1.2)
    ax.set_xlabel("stream time (s)")
    ax.set_ylabel("membrane / early level")
    ax.set_xlim(t_s[0], t_s[-1])
    ax.set_title("readout over the stream: ▼ early trigger, | final trigger "
                 "(green right class, red wrong, blue outside an action)", fontsize=8, pad=30)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110)
    plt.close(fig)
    return path


def _label_at(segments, grace_us: int = 0):
    """``t_us → label`` of the action segment holding ``t_us`` (None outside actions)."""
    actions = [s for s in (segments or []) if s.kind == "action"]
    starts = np.array([s.start_us for s in actions], dtype=np.int64)

    def label(t_us: int):
        i = int(np.searchsorted(starts, t_us, side="right")) - 1
        if i >= 0 and t_us < actions[i].end_us + grace_us:
            return actions[i].label
        return None
    return label
