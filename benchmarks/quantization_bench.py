"""``make bench-report``: the wall time of ``eevact report``'s default grid on a tiny model, and
the cost of a fine-tuning step against a plain training step. Written to
``<out>/quantization.json``.

* ``report``: :func:`eevact.analysis.report.run_report` with the default grid (7 weight widths ×
  2 percentiles, 3 decay and 4 threshold widths, 2 state widths, 11 layers: 34 points, the
  baseline and the two state rows observed) on the committed tiny PLIF model and the
  synthetic benchmark's test split (72 recordings), one process. Target: under 5 minutes on
  2 cores.
* ``finetune_step``: seconds per step of the training loop's work (forward, CEM loss,
  backward) on one batch of 8 training crops of 1000 ms (500 steps), for the float model
  (``TwoStreamNet``, training mode) and for its fake-quantized view at 8-bit weights
  (:class:`eevact.analysis.fakequant.FakeQuantNet`: quantize, the recorded bit-exact reference,
  the float units' backward), per variant; the median of 5 steps after a warm-up. Target:
  ``ratio`` ≤ 2.

Expected before measuring (a tiny PLIF batch, throwaway timings): the float step is about
1.0 s; the fake-quant step runs the quantizer (0.03 s), a recorded reference pass (0.7 s
with the compiled recorded PLIF loop, 1.3 s before it) and the float backward (0.85 s), so
about 1.6x; adLIF nets record through their compiled loop already. Measured (committed
``quantization.json``, 2 cores): 1.40x (PLIF) to 1.66x (adLIF + EGRU); the report 216 s.
"""
from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODELS = ROOT / "docs/results/integer-tiny/models"
VARIANTS = {"plif": "e8d0f976", "plif+egu": "8df6dc83", "plif+egru": "ac179ecf",
            "adlif": "71dc10a5", "adlif+egu": "ee77e351", "adlif+egru": "c36712fc"}


def model_of(variant: str) -> Path:
    return next(MODELS.glob(f"{VARIANTS[variant]}*/model.pt"))


def time_report(data: Path, out: Path) -> dict:
    import shutil

    from eevact.analysis.report import run_report

    target = out / "report-bench"
    shutil.rmtree(target, ignore_errors=True)
    started = time.perf_counter()
    result = run_report(model_of("plif"), data, target, fresh=True, progress=False)
    seconds = time.perf_counter() - started
    shutil.rmtree(target, ignore_errors=True)
    return {"model": "plif (tiny)", "points": len(result["rows"]) - 1,
            "recordings": result["n_samples"], "seconds": round(seconds, 1),
            "target_seconds": 300, "within_target": seconds < 300}


def time_steps(data: Path, variant: str, steps: int = 5) -> dict:
    import torch
    from torch.utils.data import DataLoader

    from eevact.eventdata.dataset import EventDataset, collate_padded
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import open_dataset
    from eevact.quantize.widths import Widths
    from eevact.analysis.fakequant import FakeQuantNet
    from eevact.train.losses import cem_loss
    from eevact.train.network import load_checkpoint

    model, checkpoint = load_checkpoint(model_of(variant))
    dataset = EventDataset(open_dataset(data, "folder"), "train",
                           Encoding.from_dict(checkpoint["encoding"]), crop_us=1_000_000,
                           augment=True, seed=0)
    frames, labels, lengths = next(iter(DataLoader(dataset, batch_size=8, collate_fn=collate_padded)))
    model.train()
    fq = FakeQuantNet(model, Widths(), checkpoint["class_names"], checkpoint["encoding"])

    def step(forward):
        model.zero_grad(set_to_none=True)
        cem_loss(forward(frames.float()), labels, lengths).backward()

    out = {}
    for name, forward in (("float", model), ("fake_quant", fq)):
        step(forward)                       # warm-up (numba compiles, allocators)
        times = []
        for _ in range(steps):
            started = time.perf_counter()
            step(forward)
            times.append(time.perf_counter() - started)
        out[f"{name}_s"] = round(statistics.median(times), 3)
    out["ratio"] = round(out["fake_quant_s"] / out["float_s"], 2)
    out["within_target"] = out["ratio"] <= 2.0
    return out


def main(argv=None) -> int:
    import torch

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", type=Path, default=ROOT / "data/synth")
    p.add_argument("--out", type=Path, default=ROOT / "benchmarks/results")
    p.add_argument("--skip-report", action="store_true")
    args = p.parse_args(argv)
    if not args.data.is_dir():
        from eevact.eventdata.synth import generate
        generate(args.data, seed=0)
    torch.set_num_threads(2)
    result = {"machine": {"python": platform.python_version(), "torch": torch.__version__,
                          "cpu": platform.processor() or platform.machine(), "threads": 2},
              "finetune_step": {v: time_steps(args.data, v) for v in VARIANTS}}
    if not args.skip_report:
        result["report"] = time_report(args.data, args.out)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "quantization.json").write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
