"""``make bench-stream``: the integer reference as a trigger on a long stream, at batch 1.

For every variant of the tiny family (the trained models committed in
``docs/results/integer-tiny/models``) and for the ``paper`` preset (untrained, made active
as in ``benchmarks/bench.py``; 100×100 frames), ``eevact stream``'s loop
(:func:`eevact.trigger.stream.stream_events`, the reference backend, 50-step windows) runs
over a synthetic stream of 1 minute and of 10 minutes (300,000 steps at 2 ms bins), each
in a fresh process so that its peak resident memory (``VmHWM``, ``bench.peak_rss_mib``) is
its own (the streams are written beforehand by the parent). Flat memory means the two peaks agree; real time at 2 ms bins is 500 steps/s. The trigger's levels
come from the membranes on the stream itself (they decide only which events are written,
not the work). Resident memory is also sampled every :data:`RSS_SAMPLE_S` while the loop
runs: its value at 10, 25, 50, 75 and 100 % of the loop and its range over the loop's second
half show whether it trends with the stream's length or only moves within a band (the peak
of a longer run meets the top of the band more often).

Also measured: the reference at batch 1 and batch 32 on the paper preset (per sample, the
same recording), the figure ``make bench`` reports as ``sample·steps/s``; and several
cameras served by one process (``cameras``, :data:`CAMERAS`: 1, 2, 4): ``ReferenceStream(net,
N)`` fed, window by window, the 50-step windows of N different 1-minute streams (each
binned as ``eevact stream`` bins its file, inside the timed loop), so that one pass of every
kernel serves all N; recorded are the steps/s per camera, the camera·steps/s in total
(N × that) and whether N cameras at 2 ms bins keep up (500 steps/s each: four need 2,000
camera·steps/s). What is not in it: the trigger's decisions and files, which
``eevact stream`` adds per camera (the trigger rule itself runs in the readout kernel, so
it is in). Batch item k of such a stream is stream k alone, bit for bit
(``tests/test_stream_batch.py``).

Expected before measuring (from throwaway timings on a quiet machine): tiny about
7,000–8,000 steps/s, paper about 1,000 steps/s at batch 1 (target 500, aim 2,000), the
batch-32 paper run about the same per sample as batch 1. Writes ``OUT/stream.json``.
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
MODELS = ROOT / "docs/results/integer-tiny/models"
TINY = {"plif": "e8d0f976", "plif+egu": "8df6dc83", "plif+egru": "ac179ecf",
        "adlif": "71dc10a5", "adlif+egu": "ee77e351", "adlif+egru": "c36712fc"}
MINUTES = (1, 10)
#: how many cameras one process serves in the ``cameras`` runs (1-minute streams each)
CAMERAS = (1, 2, 4)
BIN_US = 2000
#: how often the resident memory is sampled while a stream runs (seconds)
RSS_SAMPLE_S = 0.25


def _trigger_artifact(model: Path, out: Path) -> Path:
    """The model quantized as export-lava does, its readout a trigger with levels from the
    membranes of a short stream (so that it fires)."""
    import numpy as np

    from eevact.deploy.artifact import write_artifact
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.streams import render_stream
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.trigger.calibrate import apply_trigger
    from eevact.sim.reference import ReferenceStream
    from eevact.trigger.stream import frame_windows

    net, _ = quantize_checkpoint(model)
    enc = Encoding.from_dict(net.encoding)
    events, _ = render_stream(0, 11, 9, 20_000_000, enc.sensor_size)
    stream = ReferenceStream(net, 1, count_synops=False)
    top = np.concatenate([stream.feed(f[:, None]).readout["v"][:, 0].numpy().max(axis=1)
                          for f in frame_windows(iter([events]), enc, 500)])
    apply_trigger(net, {"vth_early": min((1 << 17) - 1, int(np.quantile(top, 0.9)) >> 6),
                        "vth_mean": int(np.quantile(top, 0.7)), "M_rest": 0,
                        "rule": {"rest_steps": 250, "top_k": 5}})
    return write_artifact(out, net, report=None)


def _rss_mib() -> float:
    """This process's resident memory now (not its peak)."""
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20


def _phase(artifact: Path, events: Path) -> dict:
    """One stream file through stream_events; runs in its own process, so that its peak
    resident memory is the streaming's (the stream was written by the parent)."""
    import torch

    import bench

    torch.set_num_threads(2)
    from eevact.deploy.artifact import read_artifact
    from eevact.eventdata.camera import open_event_file
    from eevact.trigger.stream import stream_events

    net = read_artifact(artifact)
    samples: list[tuple[float, float]] = []   # (seconds since the start, resident MiB)
    stop = threading.Event()

    def sample(t0: float) -> None:
        while not stop.wait(RSS_SAMPLE_S):
            samples.append((time.perf_counter() - t0, _rss_mib()))

    with tempfile.TemporaryDirectory() as tmp:
        before = _rss_mib()
        t0 = time.perf_counter()
        sampler = threading.Thread(target=sample, args=(t0,), daemon=True)
        sampler.start()
        result = stream_events(net, open_event_file(events), Path(tmp) / "out")
        stop.set()
        sampler.join()

    loop = [(s, m) for s, m in samples if s <= result.seconds]  # readout.npz, plot: after

    def rss_at(fraction: float) -> float:
        """Resident memory (not its peak so far) when ``fraction`` of the loop had run."""
        t = fraction * result.seconds
        return round(([m for s, m in loop if s <= t] or [before])[-1], 1)

    second_half = [m for s, m in loop if s > result.seconds / 2] or [before]

    return {"steps": result.steps, "seconds": round(result.seconds, 2),
            "steps_per_s": round(result.steps_per_s, 1),
            "realtime_factor": round(result.steps_per_s * BIN_US * 1e-6, 2),
            "triggers": len(result.triggers), "rss_mib_before_stream": round(before, 1),
            "rss_mib_during_loop": {f"{int(f * 100)}%": rss_at(f) for f in (0.1, 0.25, 0.5, 0.75, 1.0)},
            "rss_mib_second_half": {"min": round(min(second_half), 1),
                                    "max": round(max(second_half), 1)},
            "peak_rss_mib": round(bench.peak_rss_mib(), 1)}


def _write_stream(path: Path, minutes: int, sensor_size, index: int = 0) -> Path:
    """Synthetic stream ``index`` of subject 10 (the cameras' streams: 0, 1, 2, …)."""
    import numpy as np

    from eevact.eventdata.streams import render_stream
    if not path.is_file():
        events, _ = render_stream(0, 10, index, minutes * 60_000_000, sensor_size)
        np.save(path, events)
    return path


def _cameras_phase(artifact: Path, events: list[Path]) -> dict:
    """``len(events)`` camera streams served by one ``ReferenceStream``: each window's
    frames of every stream stacked on the batch axis ``(t, N, 2, H, W)`` (the streams are
    equally long; a window is cut to the shortest of its N), binned inside the timed loop,
    which starts after the first window."""
    import numpy as np
    import torch

    torch.set_num_threads(2)
    from eevact.deploy.artifact import read_artifact
    from eevact.eventdata.events import Encoding
    from eevact.sim.reference import ReferenceStream
    from eevact.trigger.stream import frame_windows

    net = read_artifact(artifact)
    enc = Encoding.from_dict(net.encoding)
    recordings = [np.load(path) for path in events]
    stream = ReferenceStream(net, len(events), count_synops=False)
    t0, steps = None, 0
    for windows in zip(*(frame_windows(iter([r]), enc, 50) for r in recordings)):
        n = min(w.shape[0] for w in windows)
        stream.feed(np.stack([w[:n] for w in windows], axis=1))
        if t0 is None:   # the first window untimed: it loads the compiled kernels
            t0 = time.perf_counter()
        else:
            steps += n
    seconds = time.perf_counter() - t0
    return {"cameras": len(events), "steps": steps, "seconds": round(seconds, 2),
            "steps_per_s_per_camera": round(steps / seconds, 1),
            "camera_steps_per_s": round(len(events) * steps / seconds, 1),
            "realtime_at_2ms": steps / seconds * BIN_US * 1e-6 >= 1}


def _batch_phase(artifact: Path, data: Path, batch: int) -> dict:
    import torch

    torch.set_num_threads(2)
    from eevact.deploy.artifact import read_artifact
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.sim.reference import run_reference

    net = read_artifact(artifact)
    frames, _ = EventDataset(data, "test", Encoding.from_dict(net.encoding))[0]
    x = frames[:400].unsqueeze(1).repeat(1, batch, 1, 1, 1)
    run_reference(net, x[:20], count_synops=False)
    t0, repeats = time.perf_counter(), 0
    while True:
        run_reference(net, x, count_synops=False)
        repeats += 1
        if time.perf_counter() - t0 > 5.0 or repeats >= 3:
            break
    elapsed = time.perf_counter() - t0
    return {"batch": batch, "steps": int(x.shape[0]),
            "sample_steps_per_s": round(x.shape[0] * batch * repeats / elapsed, 1)}


def _run(*args) -> dict:
    done = subprocess.run([sys.executable, __file__, *map(str, args)], capture_output=True,
                          text=True, timeout=3600)
    if done.returncode != 0:
        raise SystemExit(f"stream bench phase {args} failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks/results")
    parser.add_argument("--variants", nargs="+", default=[*TINY, "paper"])
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    parser.add_argument("--artifact", type=Path, help=argparse.SUPPRESS)
    parser.add_argument("--events", type=Path, nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--data", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.phase == "stream":
        print(json.dumps(_phase(args.artifact, args.events[0])))
        return 0
    if args.phase == "cameras":
        print(json.dumps(_cameras_phase(args.artifact, args.events)))
        return 0
    if args.phase == "batch":
        print(json.dumps(_batch_phase(args.artifact, args.data, args.batch)))
        return 0

    import bench

    from eevact.atomic import write_text
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for variant in args.variants:
            if variant == "paper":
                model, data = bench.prepare(tmp / "paper", "paper")
            else:
                model, data = next(MODELS.glob(f"{TINY[variant]}*/model.pt")), None
            artifact = _trigger_artifact(model, tmp / f"{variant}.h5")
            from eevact.deploy.artifact import read_artifact
            sensor = tuple(read_artifact(artifact).encoding["sensor_size"])
            runs = {}
            for minutes in MINUTES:
                events = _write_stream(tmp / f"stream-{minutes}min-{sensor[0]}x{sensor[1]}.npy",
                                       minutes, sensor)
                print(f"stream bench: {variant}, {minutes} min ...", flush=True)
                runs[f"{minutes}min"] = {"minutes": minutes, **_run(
                    "--phase", "stream", "--artifact", artifact, "--events", events)}
                print(f"stream bench: {variant}, {minutes} min: {runs[f'{minutes}min']}", flush=True)
            entry = {"model": "untrained, made active (bench.make_active), 100x100 frames"
                     if variant == "paper" else str(model.relative_to(ROOT)), "runs": runs,
                     "memory_growth_mib": round(runs["10min"]["peak_rss_mib"] - runs["1min"]["peak_rss_mib"], 1),
                     "realtime_at_2ms": runs["10min"]["steps_per_s"] >= 500}
            if variant == "paper":
                entry["batch"] = {f"b{b}": _run("--phase", "batch", "--artifact", artifact, "--data", data,
                                                "--batch", b) for b in (1, 32)}
                print(f"stream bench: paper batches: {entry['batch']}", flush=True)
                streams = [_write_stream(tmp / f"camera-{k}-1min-{sensor[0]}x{sensor[1]}.npy", 1,
                                         sensor, index=k) for k in range(max(CAMERAS))]
                entry["cameras"] = {f"n{n}": _run("--phase", "cameras", "--artifact", artifact,
                                                  "--events", *streams[:n]) for n in CAMERAS}
                entry["four_cameras_at_2ms"] = entry["cameras"]["n4"]["realtime_at_2ms"]
                print(f"stream bench: paper cameras: {entry['cameras']}", flush=True)
            results[variant] = entry
    payload = {"name": "stream", "command": "make bench-stream", "bin_us": BIN_US,
               "window_steps": 50, "backend": "reference", "targets": {
                   "paper_b1_steps_per_s": 500, "paper_b1_aim": 2000,
                   "paper_b32_per_sample_faster_than_b1": True, "memory": "flat",
                   "paper_cameras_aim": "4 cameras at 2 ms bins in one process: 2000 camera-steps/s"},
               "variants": results, "machine": bench._machine()}
    path = args.out / "stream.json"
    write_text(path, json.dumps(payload, indent=1) + "\n")
    print(f"stream bench: -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
