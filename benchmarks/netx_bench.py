"""``make bench-netx``: published netx networks on netx-on-Lava against eevact's reference.

Two networks of lava-dl 0.6.0's wheel (``tests/lava/lib/dl/netx/gts/``), each imported by
``eevact import-netx`` (:func:`eevact.deploy.netx_import.read_netx`) and run on the same
seeded input by lava-dl's own ``netx.hdf5.Network`` on ``Loihi2SimCfg(select_tag="fixed_pt")``
(:func:`eevact.sim.netx_lava.run_netx`, stepping time only, :data:`LAVA_STEPS` steps) and by
the batched integer reference at batch 1 and batch 32 (:data:`REF_STEPS` steps; batch 32
per sample·step); every variable of every layer (each node type's ``TRACE``) is compared
over the Lava steps (the run is also a bit-exactness check; it fails loudly otherwise):

* ``pilotnet_lif``: PilotNet LIF (input ``3×66×200`` of LIF neurons, five conv and four
  dense LIF layers), random counts up to ``MAX_COUNT``. Expected before measuring: Lava ~3
  steps/s (a throwaway run: 3.3), the reference a few hundred steps/s at batch 1 (PilotNet
  is ~2× the paper preset's first layers), two to three orders of magnitude.
* ``pilotnet_sdnn``: PilotNet SDNN (input ``3×33×100`` of Delta neurons, four conv and three
  dense SigmaDelta layers, a Sigma output), driven by a seeded video: lava-dl's frame
  ``input.npy`` plus a random walk of ±``SDNN_NOISE`` per pixel and step (a sigma-delta
  network sends only what changes, so a still frame would leave it idle after a few
  steps). Expected before measuring: Lava ~2 steps/s (lava-dl's test: 9 steps in about 7 s
  with the build), the reference's sigma-delta rule is about ten element-wise torch
  operations per step on ~43,000 neurons plus the float convs, so a few hundred steps/s at
  batch 1: about 100×, more at batch 32. Measured (2026-12-24, 2 cores, quiet): netx on Lava
  6.6 steps/s, the reference 608 steps/s at batch 1 (92×) and 589 at batch 32 (89×): the
  random walk changes most pixels every step, so the input layer's payloads are dense
  (85 % of its neurons send each step) and the first convs run dense at any batch.

Writes ``OUT/netx.json``: one entry per network, and the machine.
"""
from __future__ import annotations

import argparse
import importlib.util
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
#: where lava-dl's wheel keeps the ground truths, relative to site-packages
GTS = Path("tests/lava/lib/dl/netx/gts")
MAX_COUNT = 60
SDNN_NOISE = 3
LAVA_STEPS = 16
REF_STEPS = 200
BATCH = 32
SEED = 0


def _lif_input(net, rng):
    import numpy as np

    shape = tuple(net.nodes[net.input_name].shape)
    return rng.integers(0, MAX_COUNT + 1, size=(REF_STEPS, BATCH) + shape, dtype=np.uint8)


def _sdnn_input(net, rng, site: Path):
    """``input.npy`` (Lava's ``(W, H, C, 1)``) as ``(C, H, W)`` plus a per-recording random
    walk of ±``SDNN_NOISE`` per step, clipped to the pixel range of the frame."""
    import numpy as np

    frame = np.load(site / GTS / "pilotnet_sdnn" / "input.npy")[..., 0].transpose(2, 1, 0)
    steps = rng.integers(-SDNN_NOISE, SDNN_NOISE + 1, size=(REF_STEPS, BATCH) + frame.shape)
    video = frame.astype(np.int64) + np.cumsum(steps, axis=0)
    return np.clip(video, int(frame.min()), int(frame.max())).astype(np.int32)


def bench_network(label: str, path: Path, net, frames) -> dict:
    """netx on Lava and the reference on ``frames (REF_STEPS, BATCH, C, H, W)``."""
    import torch

    from eevact.sim.netx_lava import run_netx
    from eevact.sim.reference import run_reference

    lava = run_netx(path, net, frames[:LAVA_STEPS, 0])
    ref = run_reference(net, torch.from_numpy(frames[:LAVA_STEPS, :1]), record=True)
    layers = net.metadata["netx"]["layers"]
    compared = 0
    for name in layers:
        for var, values in lava.trace[name].items():
            if not torch.equal(values, ref.trace[name][var]):
                raise SystemExit(f"{label}: netx and the reference differ at {name}.{var}")
            compared += values.numel()
    events = {name: int((lava.trace[name]["s"] != 0).sum()) for name in layers}

    def rate(batch: int) -> float:
        x = torch.from_numpy(frames[:, :batch])
        run_reference(net, x[:20])  # warm-up: numba compiles its kernels once
        t0 = time.perf_counter()
        run_reference(net, x)
        return REF_STEPS * batch / (time.perf_counter() - t0)

    b1, b32 = rate(1), rate(BATCH)
    return {
        "network": str(Path(*path.parts[-8:])), "input_shape": list(frames.shape[2:]),
        "layers": layers, "node_types": {n: type(net.nodes[n]).__name__ for n in layers},
        "events_per_layer_lava_steps": events, "bit_exact_lava_steps": LAVA_STEPS,
        "values_compared": compared,
        "netx_lava": {"steps": LAVA_STEPS, "steps_per_s": round(lava.steps_per_s, 3),
                      "wall_s": round(lava.wall_s, 1)},
        "reference": {"steps": REF_STEPS, "batch1_steps_per_s": round(b1, 1),
                      f"batch{BATCH}_sample_steps_per_s": round(b32, 1)},
        "speedup_batch1": round(b1 / lava.steps_per_s, 1),
        f"speedup_batch{BATCH}": round(b32 / lava.steps_per_s, 1),
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", required=True, type=Path, help="folder for netx.json")
    args = parser.parse_args(argv)

    import numpy as np
    import torch

    import bench
    from eevact.atomic import write_text
    from eevact.deploy.netx_import import read_netx

    torch.set_num_threads(2)
    site = Path(importlib.util.find_spec("lava.lib.dl.netx").origin).parents[4]
    lif_path = site / GTS / "pilotnet_lif" / "network.net"
    lif = read_netx(lif_path, max_count=MAX_COUNT)
    sdnn_path = site / GTS / "pilotnet_sdnn" / "network.net"
    sdnn = read_netx(sdnn_path)
    payload = {
        "source": "lava-dl 0.6.0 wheel",
        "pilotnet_lif": {"max_count": MAX_COUNT, **bench_network(
            "pilotnet_lif", lif_path, lif, _lif_input(lif, np.random.default_rng(SEED)))},
        "pilotnet_sdnn": {"spike_exp": sdnn.metadata["netx"]["spike_exp"],
                          "input": f"input.npy plus a random walk of +-{SDNN_NOISE} per step",
                          **bench_network("pilotnet_sdnn", sdnn_path, sdnn, _sdnn_input(
                              sdnn, np.random.default_rng(SEED), site))},
        "machine": bench._machine(),
    }
    args.out.mkdir(parents=True, exist_ok=True)
    write_text(args.out / "netx.json", json.dumps(payload, indent=1) + "\n")
    print(json.dumps(payload, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
