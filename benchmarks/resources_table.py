"""Loihi 2 resources of every variant, tiny and paper size (``make resources-table``).

For every variant of :data:`bench.VARIANTS` at two sizes, the integer network is quantized as
``export-lava`` does, written as an artifact and read back (what ``eevact resources``
reads), its resources estimated (:func:`eevact.deploy.resources.estimate`, the limits of
``docs/resources.md``) and its SynOps per step measured by the integer reference's observed
run on synthetic recordings (:func:`eevact.sim.evaluate_cli.measured_synops`):

* ``tiny`` (32×32 input): the trained model committed in ``docs/results/integer-tiny/models``
  for the variant (its run with the default loss); the single-stream variants have none
  there and are untrained, seeded and made active (``bench.make_active``) instead;
* ``paper`` (100×100 input, the paper's widths): untrained, seeded and made active, as
  ``benchmarks/bench.py`` makes it.

SynOps: the first :data:`SAMPLES` test recordings (classes 0 to 3, whole) of the synthetic
benchmark at the size's frames (seed 0, two subjects, test subject s01, 2.1-2.6 s each).

Writes ``OUT/resources.json`` (every network's full report, paths relative to the
repository) and ``OUT/README.md`` (the table). About 10 minutes on 2 cores.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from bench import SEED, VARIANTS, make_active  # noqa: E402

MODELS = ROOT / "docs/results/integer-tiny/models"
SAMPLES = 4
SIZES = {"tiny": 32, "paper": 100}


def committed_model(overrides: dict) -> Path | None:
    """The committed tiny model of a variant (default loss ``cem``), None if there is none."""
    want = {"neuron": "plif", "fusion_unit": "dense", "streams": ["ventral", "dorsal"], **overrides}
    for spec_path in sorted(MODELS.glob("*/spec.json")):
        spec = json.loads(spec_path.read_text())
        network = spec["network"]
        if spec["train"].get("loss") == "cem" and all(network.get(k) == v for k, v in want.items()):
            return spec_path.parent / "model.pt"
    return None


def synthetic(tmp: Path, size: str) -> tuple[Path, str]:
    """The recordings SynOps are measured on, and how to say which they are."""
    from eevact.eventdata.synth import generate

    data = generate(tmp / f"data-{size}", seed=SEED, n_subjects=2, test_subjects=1, repeats=1,
                    frame_size=SIZES[size])
    side = SIZES[size]
    what = (f"synthetic benchmark (eevact.eventdata.synth, seed {SEED}, {side}x{side} frames, "
            f"2 subjects, test subject s01): the first {SAMPLES} test recordings, whole")
    return data, what


def network(variant: str, size: str, data: Path):
    """``(IntNetwork, how it was made)`` of one variant at one size (module docstring)."""
    import torch

    from eevact.eventdata.dataset import read_meta
    from eevact.quantize.convert import quantize_checkpoint, quantize_model
    from eevact.train.network import TwoStreamNet, network_config

    overrides = VARIANTS[variant]
    path = committed_model(overrides) if size == "tiny" else None
    if path is not None:
        net, _ = quantize_checkpoint(path)
        return net, f"trained, {path.relative_to(ROOT)}"
    meta = read_meta(data)
    torch.manual_seed(SEED)
    config = network_config(size, {**overrides, "n_classes": len(meta["class_names"]),
                                   "input_size": [SIZES[size], SIZES[size]]})
    model = TwoStreamNet(config).eval()
    make_active(model)
    net, _ = quantize_model(model, class_names=list(meta["class_names"]), encoding=meta["encoding"],
                            dt_us=int(meta["encoding"]["bin_us"]),
                            provenance={"created_by": "benchmarks/resources_table.py"})
    return net, "untrained, made active (bench.make_active)"


def measure(variant: str, size: str, data: Path, what: str, tmp: Path) -> dict:
    from eevact.deploy.artifact import read_artifact, write_artifact
    from eevact.deploy.resources import estimate, format_table
    from eevact.sim.evaluate_cli import measured_synops

    t0 = time.perf_counter()
    made, how = network(variant, size, data)
    artifact = write_artifact(tmp / f"{size}-{variant.replace(' ', '_').replace(',', '')}.h5",
                              made, report=None)
    net = read_artifact(artifact)
    synops = dataclasses.replace(measured_synops(net, data, samples=SAMPLES, batch_size=SAMPLES),
                                 data=what)
    report = estimate(net, synops=synops)
    table = format_table(report)
    print(f"\n== {variant}, {size} ({how}; {time.perf_counter() - t0:.0f} s)\n{table}", flush=True)
    return {"variant": variant, "size": size, "network": how, "report": report.to_dict()}, table


def _row(entry: dict) -> str:
    totals = entry["report"]["totals"]
    over = sorted({p.split(":")[0] for p in entry["report"]["problems"]})
    return (f"| {entry['variant']} | {entry['size']} | {totals['neurons']:,} | "
            f"{totals['synapses_stored']:,} | {totals['memory_bits'] / 8192:,.1f} | "
            f"{totals['cores']} | {totals['chips']} | {totals['synops_per_step']:,.0f} | "
            f"{', '.join(over) or '-'} |")


def render(entries: list[dict], limits: dict, tables: dict) -> str:
    """README.md: the table of totals, the paper PLIF network per layer, the limits."""
    rows = "\n".join(_row(e) for e in entries)
    over = "\n".join(f"* {e['variant']}, {e['size']}: {p}" for e in entries
                      for p in e["report"]["problems"])
    over = ("Layers over a per-core limit: the estimate places them, but a real placement needs "
            "what it does not model (docs/resources.md, \"Where the real compiler may "
            f"differ\").\n\n{over}" if over else "No layer is over a per-core limit.")
    limit_rows = "\n".join(f"| `{k}` | {v['value']:,} {v['unit']} | {v['status']} |"
                           for k, v in limits.items() if isinstance(v, dict))
    return f"""# Loihi 2 resources of every variant, tiny and paper size

`resources.json`: every network's report as `eevact resources --json` writes it (every layer,
totals, the measured SynOps; the limits, with their sources, once at the top); the table
below is their totals. Estimates under the per-core limits of
[docs/resources.md](../../resources.md), where each limit is cited and the counting and
allocation rules are given: the Loihi 2 compiler is not public, and several limits are
derived from public compiler logs or assumed (the last table).

* neurons: every unit of every neuron node (the input is fed by the host);
* synapses stored: a Dense `out × in`, a Conv its kernel (`out · in · kh · kw`, shared by
  every position; the expanded connection counts are in `resources.json`);
* synaptic memory: stored weights × the exported weight width (8 bits), without a synapse
  encoding's index and header bits;
* cores: each layer on neuro-cores of its own, whole neurons a core; chips: 128 cores each;
* SynOps/step: measured by the integer reference (non-zero inputs × fan-out, over every
  synapse layer), per valid step, on the first {SAMPLES} test recordings (classes 0 to 3, each
  whole: 2.1 to 2.6 s) of the synthetic benchmark at the network's frame size (seed 0, two
  subjects, test subject s01).

Networks: tiny (32×32 input) are the trained models of `docs/results/integer-tiny/models`
(the runs with the default loss); the single-stream tiny variants have no trained model there
and, like every paper-size network (100×100 input, the paper's widths), are untrained and made
active (`benchmarks/bench.py` `make_active`): their SynOps are those of that activity, not of a
trained network's.

| variant | size | neurons | synapses stored | synaptic memory KiB | cores | chips | SynOps/step | over a per-core limit |
|---|---|---|---|---|---|---|---|---|
{rows}

{over}

## Per layer: the paper-size PLIF network

```
{tables[("plif", "paper")]}
```

## The limits (docs/resources.md)

| limit | value | status |
|---|---|---|
{limit_rows}

Reproduce: `make resources-table` (`benchmarks/resources_table.py --out
docs/results/loihi2-resources`; about 10 minutes on 2 cores).
"""


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "docs/results/loihi2-resources")
    parser.add_argument("--variants", nargs="*", default=list(VARIANTS),
                        help="variants to measure (default: all of bench.VARIANTS)")
    args = parser.parse_args(argv)
    from eevact.atomic import write_text
    from eevact.paths import check_output_dir

    check_output_dir(args.out, "--out", files=("resources.json", "README.md"))
    entries, tables = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        for size in SIZES:
            data, what = synthetic(tmp, size)
            for variant in args.variants:
                entry, tables[variant, size] = measure(variant, size, data, what, tmp)
                entries.append(entry)
    limits = entries[0]["report"]["limits"]
    for e in entries:
        del e["report"]["limits"]   # the same for every network: once, at the top
    write_text(args.out / "resources.json",
               json.dumps({"limits": limits, "networks": entries}, indent=1) + "\n")
    write_text(args.out / "README.md", render(entries, limits, tables))
    print(f"wrote {args.out / 'README.md'} and resources.json")
    return 0


if __name__ == "__main__":
    sys.exit(main())
