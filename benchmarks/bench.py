"""``make bench``: throughput and peak memory of the integer reference, Lava and the float model.

All backends run the same network (a preset, initialised with a fixed seed and quantized
the way ``export-lava`` does) on the same input (one recording of the synthetic benchmark,
repeated to fill a batch): the ``tiny`` preset on 32×32 frames (the demo's graph), and the
``paper`` preset on 100×100 frames (the paper's graph, fewer steps: Lava is slow there). Each measurement runs in a fresh Python process so
that its peak resident memory (``ru_maxrss``) is its own; Lava's simulator processes are
children of that process and are reported separately (``RUSAGE_CHILDREN``).

Expected before measuring (ENVIRONMENT.md): stock Lava about 5 steps/s on a 4-layer conv
stack, batched torch about 1,000 steps/s for one recording; at batch 32 the reference should
then be far above the 1,000x target for ``reference_vs_lava``.

Throughput is ``sample·steps / s``. Writes ``<out>/<name>.json``.

``--variants`` measures every variant of the model family at ``tiny`` size instead
(:data:`VARIANTS`: PLIF/adLIF × dense/EGU/EGRU fusion, and the single-stream networks):
reference at batch 32 and Lava at batch 1 in sample·steps/s, and the wall time of one
``eevact verify``-style check (Lava and the recording reference on one recording of
:data:`VERIFY_STEPS` steps, every value compared). Writes ``<out>/variants.json``; the
target is the reference at ≥ 1000× Lava for every variant.
"""
from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: preset -> (frame size, reference/float steps, Lava steps); Lava's per-step cost does not
#: depend on T, so fewer Lava steps measure the same rate.
GRAPHS = {"tiny": (32, 500, 200), "paper": (100, 40, 10)}
SEED = 0
#: name -> NetworkConfig overrides: every variant the integer pipeline maps.
VARIANTS = {
    "plif": {},
    "plif+egu": {"fusion_unit": "egu"},
    "plif+egru": {"fusion_unit": "egru"},
    "adlif": {"neuron": "adlif"},
    "adlif+egu": {"neuron": "adlif", "fusion_unit": "egu"},
    "adlif+egru": {"neuron": "adlif", "fusion_unit": "egru"},
    "plif, ventral only": {"streams": ["ventral"]},
    "plif, dorsal only": {"streams": ["dorsal"]},
}
#: steps of the verify-style check in ``--variants``
VERIFY_STEPS = 60


def _setup(tmp: Path, preset: str, variant: str | None = None):
    import torch

    import eevact
    from eevact.quantize.convert import quantize_model
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.train.network import TwoStreamNet, preset_config
    from eevact.eventdata.synth import generate

    frame_size = GRAPHS[preset][0]
    data = generate(tmp / "data", seed=SEED, n_subjects=2, test_subjects=1, repeats=1,
                    frame_size=frame_size)
    meta = json.loads((data / "dataset.json").read_text())
    encoding = Encoding.from_dict(meta["encoding"])
    torch.manual_seed(SEED)
    config = preset_config(preset).replace(n_classes=len(meta["class_names"]),
                                           input_size=(frame_size, frame_size),
                                           **VARIANTS.get(variant or "plif", {}))
    model = TwoStreamNet(config).eval()
    net, _ = quantize_model(model, class_names=meta["class_names"], encoding=encoding.to_dict(),
                            dt_us=encoding.bin_us, provenance={"tool_version": eevact.__version__})
    frames, _ = EventDataset(data, "test", encoding)[0]
    return model, net, frames


def _phase(preset: str, name: str, batch: int, variant: str | None = None) -> dict:
    """One measurement; runs inside its own process."""
    import torch
    torch.set_num_threads(2)
    with tempfile.TemporaryDirectory() as tmp:
        model, net, frames = _setup(Path(tmp), preset, variant)
    _, steps, lava_steps = GRAPHS[preset]
    if name == "verify":
        import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
        from eevact.sim.lava_runner import run_lava
        from eevact.sim.reference import run_reference
        from eevact.sim.verify import compare_traces
        t0 = time.perf_counter()
        x = frames[:VERIFY_STEPS]
        run = run_lava(net, x.numpy(), record=True)
        ref = run_reference(net, x.unsqueeze(1), record=True)
        report = compare_traces(ref.trace, run.trace, order=net.topological_order())
        wall = time.perf_counter() - t0
        result = {"steps": VERIFY_STEPS, "batch": 1, "seconds": wall, "wall_s": wall,
                  "sample_steps_per_s": VERIFY_STEPS / wall, "bit_exact": report["bit_exact"],
                  "values_compared": report["values_compared"]}
    elif name == "lava":
        import eevact.deploy  # noqa: F401  (Python 3.11 shim before lava)
        from eevact.sim.lava_runner import run_lava
        run = run_lava(net, frames.numpy()[:lava_steps], record=False)
        result = {"steps": run.steps, "batch": 1, "seconds": run.run_s, "wall_s": run.wall_s,
                  "sample_steps_per_s": run.steps_per_s}
    else:
        x = frames[:steps].unsqueeze(1).repeat(1, batch, 1, 1, 1)
        if name == "reference":
            from eevact.sim.reference import run_reference
            call = lambda: run_reference(net, x, count_synops=False)  # noqa: E731
        else:
            xf = x.float()
            call = lambda: model(xf)  # noqa: E731
        with torch.inference_mode():
            call()  # warm-up: allocator, kernels
            t0 = time.perf_counter()
            repeats = 0
            while True:
                call()
                repeats += 1
                elapsed = time.perf_counter() - t0
                if elapsed > 2.0 or repeats >= 5:
                    break
        result = {"steps": steps, "batch": batch, "seconds": elapsed / repeats,
                  "sample_steps_per_s": steps * batch * repeats / elapsed}
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["children_peak_rss_mib"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    return result


def _run_phase(preset: str, name: str, batch: int, variant: str | None = None) -> dict:
    cmd = [sys.executable, __file__, "--graph", preset, "--phase", name, "--batch", str(batch)]
    if variant is not None:
        cmd += ["--variant", variant]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1200)
    if done.returncode != 0:
        raise SystemExit(f"bench phase {preset}/{name} (batch {batch}) failed:\n{done.stderr[-4000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    parser.add_argument("--name", default="reference_vs_lava")
    parser.add_argument("--graphs", nargs="+", choices=sorted(GRAPHS), default=["tiny", "paper"])
    parser.add_argument("--graph", help=argparse.SUPPRESS)
    parser.add_argument("--phase", help=argparse.SUPPRESS)
    parser.add_argument("--batch", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--variant", help=argparse.SUPPRESS)
    parser.add_argument("--variants", action="store_true",
                        help="every variant of the model family at tiny size (variants.json)")
    args = parser.parse_args(argv)
    if args.phase:
        print(json.dumps(_phase(args.graph, args.phase, args.batch, args.variant)))
        return 0
    if args.variants:
        return _bench_variants(args.out)

    from eevact.atomic import write_text
    graphs = {}
    for preset in args.graphs:
        runs = {}
        for name, batch in (("lava", 1), ("reference", 1), ("reference", 32), ("float", 1), ("float", 32)):
            key = f"{name}_b{batch}"
            print(f"bench: {preset} {key} ...", flush=True)
            runs[key] = _run_phase(preset, name, batch)
            print(f"bench: {preset} {key}: {runs[key]['sample_steps_per_s']:,.1f} sample·steps/s, "
                  f"peak {runs[key]['peak_rss_mib']:.0f} MiB", flush=True)
        lava = runs["lava_b1"]["sample_steps_per_s"]
        graphs[preset] = {
            "network": f"{preset} preset, seed 0, {GRAPHS[preset][0]}x{GRAPHS[preset][0]} frames, "
                       "quantized like export-lava",
            "runs": runs,
            "reference_vs_lava": runs["reference_b32"]["sample_steps_per_s"] / lava,
            "reference_b1_vs_lava": runs["reference_b1"]["sample_steps_per_s"] / lava,
            "reference_vs_float_b1": runs["reference_b1"]["sample_steps_per_s"] / runs["float_b1"]["sample_steps_per_s"],
            "reference_vs_float_b32": runs["reference_b32"]["sample_steps_per_s"] / runs["float_b32"]["sample_steps_per_s"],
        }
    first = graphs[args.graphs[0]]
    result = {
        "name": args.name,
        "input": "synthetic benchmark recording (seed 0), 2 ms bins",
        "graphs": graphs,
        # the headline numbers are the first graph's (the demo's, tiny, by default)
        "reference_vs_lava": first["reference_vs_lava"],
        "reference_vs_float_b1": first["reference_vs_float_b1"],
        "reference_vs_float_b32": first["reference_vs_float_b32"],
        "target_reference_vs_lava": 1000,
        "machine": _machine(),
        "command": "make bench",
    }
    path = args.out / f"{args.name}.json"
    write_text(path, json.dumps(result, indent=2) + "\n")
    for preset, g in graphs.items():
        print(f"bench: {preset}: reference_vs_lava = {g['reference_vs_lava']:,.0f}x (target >= 1000)")
    print(f"bench: results -> {path}")
    return 0


def _machine() -> dict:
    import torch
    return {"python": platform.python_version(), "torch": torch.__version__,
            "cpu_count": __import__("os").cpu_count(), "platform": platform.platform()}


def _bench_variants(out: Path) -> int:
    from eevact.atomic import write_text
    variants = {}
    for variant in VARIANTS:
        runs = {}
        for name, batch in (("lava", 1), ("reference", 32), ("verify", 1)):
            key = f"{name}_b{batch}"
            print(f"bench: {variant} {key} ...", flush=True)
            runs[key] = _run_phase("tiny", name, batch, variant)
        ratio = runs["reference_b32"]["sample_steps_per_s"] / runs["lava_b1"]["sample_steps_per_s"]
        variants[variant] = {"config": VARIANTS[variant], "runs": runs, "reference_vs_lava": ratio,
                             "verify_wall_s": runs["verify_b1"]["wall_s"],
                             "verify_bit_exact": runs["verify_b1"]["bit_exact"]}
        print(f"bench: {variant}: reference {runs['reference_b32']['sample_steps_per_s']:,.0f}, "
              f"Lava {runs['lava_b1']['sample_steps_per_s']:.1f} sample·steps/s -> {ratio:,.0f}x; "
              f"verify {VERIFY_STEPS} steps {runs['verify_b1']['wall_s']:.1f} s "
              f"({'bit-exact' if runs['verify_b1']['bit_exact'] else 'MISMATCH'})", flush=True)
    result = {"name": "variants", "network": "tiny preset per variant, seed 0, 32x32 frames, "
                                             "quantized like export-lava (untrained)",
              "input": "synthetic benchmark recording (seed 0), 2 ms bins",
              "verify_steps": VERIFY_STEPS, "variants": variants,
              "min_reference_vs_lava": min(v["reference_vs_lava"] for v in variants.values()),
              "target_reference_vs_lava": 1000, "machine": _machine(),
              "command": "make bench-variants"}
    path = out / "variants.json"
    write_text(path, json.dumps(result, indent=2) + "\n")
    print(f"bench: results -> {path}")
    return 0 if all(v["verify_bit_exact"] for v in variants.values()) else 1


if __name__ == "__main__":
    sys.exit(main())
