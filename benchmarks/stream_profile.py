"""Where a batch-1 stream step of the paper preset spends its time (issue 22, part 4).

``python benchmarks/stream_profile.py``: the paper-preset network of ``make bench-stream``
(untrained, made active by ``bench.prepare``; 100×100 frames) fed as ``eevact stream`` feeds
it (:class:`eevact.sim.reference.ReferenceStream`, batch 1, 50-step windows of a synthetic
stream), 20 windows to warm up, then two blocks of 80 windows timed without a profiler (steps/s:
the reference's timing probes choose between the event-driven and the dense conv as the
run goes, so the blocks differ) and 160 under cProfile (the split by function: the event-driven conv ``kernels.scatter_conv``,
torch's dense ``conv2d``, the PLIF kernel ``kernels.plif_chunk``, copies). Two threads, as
the bench. It prints; nothing is written.

``--baseline OTHER/sim/kernels.py``: an A/B of this checkout's compiled kernels against
another's, in one process, for a machine whose load cannot be controlled: two streams on the
same windows, one built and fed with the other file's kernels swapped into
``eevact.sim.kernels`` (the reference imports them from there when it builds an operator or
runs a node), blocks of :data:`AB_WINDOWS` windows alternating baseline, this, baseline,
this, … (``--pairs``, 3 by default), each block's steps/s and the 1-minute load average, the
ratio of each pair and their median; the two streams' readouts are checked equal (the
kernels must give the same integers). Every synapse operator runs event-driven in both
(``force``: the reference's timing probes, noisy under load, would otherwise choose
differently in the two streams; at these firing rates they choose the events anyway). No
profile then.

**Expected gain of a channels-last scatter** (written before changing the kernel, from the
shapes and firing rates of this run: the inputs of the nine convolutions, captured over 30
windows, are 0.06–0.5 % non-zero). ``scatter_conv`` is 55 % of a step. Per item (one step) its
work is three passes: scanning the input for non-zero values (``C·H·W`` values, 326 KiB over
the nine layers), zeroing the output (``C'·H'·W'``: 464,000 values), and about 176,000
multiply-adds for the events, each a strided write (``H'·W'`` apart). Writing the output
``(N, H', W', C')`` makes the multiply-add loop contiguous (eight float32 lanes of AVX2, one
cache line per tap instead of ``C'``): a 2–4× faster scatter at best. But what follows reads
``(N, C', H', W')`` (the PLIF's neuron order, the recorded traces), so the output must be
transposed back: one strided pass over all 464,000 output values, more than the 176,000 strided
writes it saves, and the first conv (16 × 100 × 100 outputs, 13 events per step) pays the whole
pass for almost no events. Expected: the kernel about as fast as now (0.7–1.3× per layer,
faster only on the wide layers, 128 and 256 channels), so no gain in steps/s; kept
channels-last through the network (no transpose) it could save at most the scatter's share,
a third of the kernel (about 18 % of a step, 1.2× steps/s), at the price of changing every
node's layout. A cheaper lever the shapes show: ``_any_nonzero`` reads a row by 64-bit words
only when its length is a multiple of 8 values, and none of the paper preset's rows is (100,
50, 25, 13 wide), so the scan compares byte by byte; scanning each item as one flat run of
words would make the scan about 8× cheaper. In a single-threaded throwaway timing of the
kernel alone the scan was a third of it, so expect the kernel about 1.5× faster and a step
about 20 % faster (1.2× steps/s). (Not a blind forecast: before writing this, throwaway
drafts of both were timed on the captured inputs, kernel alone, one thread, machine under
load: channels-last with the transpose 0.97× the current kernel's time, the flat scan 0.35×,
the flat scan with a channels-last buffer written back only where events landed 0.40×; the
measured step-level A/B is in docs/design.md.)
"""
from __future__ import annotations

import argparse
import contextlib
import cProfile
import importlib.util
import os
import pstats
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))


#: windows (of 50 steps) per timed block of the A/B
AB_WINDOWS = 20


@contextlib.contextmanager
def _kernels_of(path: Path | None):
    """``eevact.sim.kernels`` with the compiled functions of the file ``path`` swapped in
    (None: as it is), restored on exit."""
    from eevact.sim import kernels
    if path is None:
        yield
        return
    spec = importlib.util.spec_from_file_location("baseline_kernels", path)
    other = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = other   # numba's cache looks the module up by name
    spec.loader.exec_module(other)
    names = [n for n in vars(kernels) if hasattr(vars(kernels)[n], "py_func") and hasattr(other, n)]
    saved = {n: getattr(kernels, n) for n in names}
    try:
        for n in names:
            setattr(kernels, n, getattr(other, n))
        yield
    finally:
        for n, f in saved.items():
            setattr(kernels, n, f)


def _timed_block(stream, windows) -> tuple[float, list]:
    """Steps/s of feeding ``windows`` to ``stream``, and their readouts."""
    t0 = time.perf_counter()
    readouts = [stream.feed(frames[:, None]).readout for frames in windows]
    return sum(int(f.shape[0]) for f in windows) / (time.perf_counter() - t0), readouts


def _ab(net, windows, baseline: Path, pairs: int) -> None:
    import torch

    from eevact.sim.reference import ReferenceStream
    streams = {}
    for way, path in (("baseline", baseline), ("this", None)):
        with _kernels_of(path):
            streams[way] = ReferenceStream(net, 1, count_synops=False)
            for op in streams[way].program.ops.values():
                if hasattr(op, "force"):
                    op.force = "events"
            for frames in windows[:20]:   # warm-up: compiles, and the engine's first choices
                streams[way].feed(frames[:, None])
    ratios, lo = [], 20
    for pair in range(pairs):
        block = [windows[(lo + i) % len(windows)] for i in range(AB_WINDOWS)]
        lo += AB_WINDOWS
        rates, readouts = {}, {}
        for way, path in (("baseline", baseline), ("this", None)):
            with _kernels_of(path):
                rates[way], readouts[way] = _timed_block(streams[way], block)
            print(f"pair {pair + 1} {way:8}: {rates[way]:7.0f} steps/s  (load average "
                  f"{os.getloadavg()[0]:.2f})", flush=True)
        assert all(torch.equal(a[k], b[k]) for a, b in zip(*readouts.values()) for k in a), \
            "the two kernels' readouts differ"
        ratios.append(rates["this"] / rates["baseline"])
        print(f"pair {pair + 1}: this / baseline = {ratios[-1]:.2f}", flush=True)
    print(f"median ratio over {pairs} pairs: {statistics.median(ratios):.2f} "
          f"(readouts identical)")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", type=Path, help="another checkout's sim/kernels.py: A/B")
    parser.add_argument("--pairs", type=int, default=3)
    args = parser.parse_args(argv)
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
    if args.baseline is not None:
        _ab(net, windows, args.baseline, args.pairs)
        return 0
    stream = ReferenceStream(net, 1, count_synops=False)
    for frames in windows[:20]:
        stream.feed(frames[:, None])
    for lo, hi in ((20, 100), (100, 180)):   # two blocks: the engine's choices settle
        rate, _ = _timed_block(stream, windows[lo:hi])
        print(f"windows {lo}-{hi}: {rate:.0f} steps/s (batch 1, no profiler)")
    profile = cProfile.Profile()
    profile.enable()
    for frames in windows[:160]:
        stream.feed(frames[:, None])
    profile.disable()
    pstats.Stats(profile).sort_stats("tottime").print_stats(10)
    return 0


if __name__ == "__main__":
    sys.exit(main())
