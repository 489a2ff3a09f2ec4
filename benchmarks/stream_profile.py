"""Where a batch-1 stream step of the paper preset spends its time (issue 22, part 4).

``python benchmarks/stream_profile.py``: the paper-preset network of ``make bench-stream``
(untrained, made active by ``bench.prepare``; 100×100 frames) fed as ``eevact stream`` feeds
it (:class:`eevact.sim.reference.ReferenceStream`, batch 1, 50-step windows of a synthetic
stream), 20 windows to warm up, then two blocks of 80 windows timed without a profiler (steps/s:
the reference's timing probes choose between the event-driven and the dense conv as the
run goes, so the blocks differ) and 160 under cProfile (the split by function: the event-driven conv ``kernels.scatter_conv``,
torch's dense ``conv2d``, the PLIF kernel ``kernels.plif_chunk``, copies). Two threads, as
the bench. It prints; nothing is written.
"""
from __future__ import annotations

import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


def main() -> int:
    import torch

    import bench
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.streams import render_stream
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.sim.reference import ReferenceStream
    from eevact.trigger.stream import frame_windows

    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        model, _ = bench.prepare(Path(tmp), "paper")
        net, _ = quantize_checkpoint(model)
    enc = Encoding.from_dict(net.encoding)
    events, _ = render_stream(0, 11, 9, 20_000_000, enc.sensor_size)
    windows = list(frame_windows(iter([events]), enc, 50))
    stream = ReferenceStream(net, 1, count_synops=False)
    for frames in windows[:20]:
        stream.feed(frames[:, None])
    for lo, hi in ((20, 100), (100, 180)):   # two blocks: the engine's choices settle
        t0 = time.perf_counter()
        for frames in windows[lo:hi]:
            stream.feed(frames[:, None])
        seconds = time.perf_counter() - t0
        steps = sum(int(f.shape[0]) for f in windows[lo:hi])
        print(f"windows {lo}-{hi}: {steps} steps in {seconds:.2f} s: {steps / seconds:.0f} steps/s "
              f"(batch 1, no profiler)")
    profile = cProfile.Profile()
    profile.enable()
    for frames in windows[:160]:
        stream.feed(frames[:, None])
    profile.disable()
    pstats.Stats(profile).sort_stats("tottime").print_stats(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
