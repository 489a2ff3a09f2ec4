"""One ``eevact verify`` at the paper's size: the ``paper`` preset (100×100 input, 50
classes) of a variant, one synthetic recording, Lava against the recording reference,
every value of every node compared, with the activity of every node.

The network is untrained (seeded) and made active by ``bench.make_active`` (BN gain ×3 and
BN bias 0.85·θ in every conv layer, fusion weights ×10 and bias 0.8·θ), so that the deepest
layer fires within the run. Lava's CPU simulator runs this graph at about 1.5 steps/s, so
the run is short: ``--steps`` (default 40) covers the pipeline latency (7 steps) and
enough integration for the deepest conv layers to fire. Writes
``benchmarks/results/paper_verify.json`` (``--variant`` picks the model-family variant).

    .venv/bin/python benchmarks/paper_verify.py --variant plif --steps 40
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))
from bench import VARIANTS, make_active  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variant", choices=sorted(VARIANTS), default="plif")
    parser.add_argument("--steps", type=int, default=40)
    parser.add_argument("--out", type=Path, default=Path("benchmarks/results/paper_verify.json"))
    args = parser.parse_args(argv)

    import torch

    import eevact
    from eevact.atomic import write_text
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.synth import generate
    from eevact.quantize.convert import quantize_model
    from eevact.sim.lava_runner import run_lava
    from eevact.sim.reference import run_reference
    from eevact.sim.verify import compare_traces, silent_nodes, trace_activity
    from eevact.train.network import TwoStreamNet, network_config

    with tempfile.TemporaryDirectory() as tmp:
        data = generate(Path(tmp) / "data", seed=0, n_subjects=2, test_subjects=1, repeats=1,
                        frame_size=100)
        meta = json.loads((data / "dataset.json").read_text())
        encoding = Encoding.from_dict(meta["encoding"])
        frames, _ = EventDataset(data, "test", encoding)[0]
    torch.manual_seed(0)
    config = network_config("paper", {**VARIANTS[args.variant], "n_classes": len(meta["class_names"]),
                                      "input_size": [100, 100]})
    model = TwoStreamNet(config).eval()
    make_active(model)
    net, _ = quantize_model(model, class_names=meta["class_names"], encoding=encoding.to_dict(),
                            dt_us=encoding.bin_us, provenance={"tool_version": eevact.__version__})
    x = frames[:args.steps].to(torch.int64)
    t0 = time.perf_counter()
    lava = run_lava(net, x.numpy(), record=True)
    ref = run_reference(net, x.unsqueeze(1), record=True)
    order = net.topological_order()
    comparison = compare_traces(ref.trace, lava.trace, order=order)
    activity = trace_activity(ref.trace, order, inputs=[net.input_name])
    silent = silent_nodes(activity)
    result = {
        "variant": args.variant, "config": VARIANTS[args.variant], "preset": "paper",
        "params_int": net.parameter_count(), "nodes": len(net.nodes), "steps": args.steps,
        "bit_exact": comparison["bit_exact"], "values_compared": comparison["values_compared"],
        "mismatches": comparison["mismatches"], "first_divergence": comparison["first_divergence"],
        "silent_nodes": silent,
        "activity": {n: {k: a[k] for k in ("events", "active_step_fraction")} for n, a in activity.items()},
        "lava_steps_per_s": lava.steps_per_s, "lava_wall_s": lava.wall_s,
        "wall_s": time.perf_counter() - t0,
        "command": f"python benchmarks/paper_verify.py --variant {args.variant} --steps {args.steps}",
    }
    out = args.out
    runs = json.loads(out.read_text()) if out.is_file() else {}
    runs[args.variant] = result
    write_text(out, json.dumps(runs, indent=2) + "\n")
    print(f"paper {args.variant}: {'bit-exact' if result['bit_exact'] else 'MISMATCH'} over "
          f"{result['values_compared']:,} values, {args.steps} steps, silent: {silent or 'none'}; "
          f"Lava {lava.steps_per_s:.2f} steps/s -> {out}")
    return 0 if result["bit_exact"] and not silent else 1


if __name__ == "__main__":
    sys.exit(main())
