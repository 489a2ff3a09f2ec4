"""Fingerprints of what the committed models quantize to, so that a refactor can show it
changed nothing: ``python benchmarks/integer_fingerprints.py [--out FILE] [--compare FILE]``.

For every ``model.pt`` under ``docs/results/`` (the trained tiny models of every variant and
the fine-tuned ones), the SHA-256 of ``quantize_checkpoint``'s whole result: every node's
fields (integers, with dtype and shape), the edges, the scales, the metadata (the start-up
counts included; eevact's version left out) and the quantization report; and of one
fake-quantized forward and backward pass (``eevact.analysis.fakequant.FakeQuantNet`` at
6-bit weights on 60 steps of seeded random events: the readout values and every parameter's
gradient), the integers fine-tuning trains through. ``--compare FILE`` exits 1 naming each
model whose fingerprint differs from FILE's. The integers' fingerprint holds on any machine
(a given model.pt gives the same integers everywhere); the gradients are float arithmetic,
so theirs holds on one machine. Issue 21's restructuring was checked this way against the
tree before it (benchmarks/results/integer_fingerprints.json, written at commit 7ec038f):
all 16 models identical in both.
"""
from __future__ import annotations

import argparse
import dataclasses
import glob
import hashlib
import json
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]


def _plain(x):
    if isinstance(x, np.ndarray):
        return [str(x.dtype), list(x.shape), x.tolist()]
    if isinstance(x, np.generic):
        return x.item()
    if dataclasses.is_dataclass(x):
        return {type(x).__name__: {f.name: _plain(getattr(x, f.name)) for f in dataclasses.fields(x)}}
    if isinstance(x, dict):
        return {str(k): _plain(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_plain(v) for v in x]
    return x


def integers(path: str) -> str:
    from eevact.quantize.convert import quantize_checkpoint

    net, report = quantize_checkpoint(path)
    meta = json.loads(json.dumps(net.metadata, default=str))
    meta.get("quantization", {}).pop("eevact_version", None)
    meta.pop("eevact_version", None)
    blob = json.dumps(_plain({"nodes": net.nodes, "edges": net.edges, "scales": net.scales,
                              "meta": meta, "report": report}), default=str)
    return hashlib.sha256(blob.encode()).hexdigest()


def fake_quant(path: str) -> str:
    from eevact.analysis.fakequant import FakeQuantNet
    from eevact.quantize.widths import Widths
    from eevact.train.network import load_checkpoint

    model, ckpt = load_checkpoint(path)
    model.eval()
    net = FakeQuantNet(model, Widths(weight_bits=6), ckpt["class_names"], ckpt["encoding"])
    g = torch.Generator().manual_seed(1)
    frames = (torch.rand((60, 2, 2, *ckpt["config"]["input_size"]), generator=g) < 0.05).to(torch.int64)
    out = net(frames)
    out.sum().backward()
    h = hashlib.sha256(out.detach().numpy().tobytes())
    for name, p in model.named_parameters():
        if p.grad is not None:
            h.update(name.encode())
            h.update(p.grad.numpy().tobytes())
    return h.hexdigest()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=None, help="write the fingerprints here (JSON)")
    parser.add_argument("--compare", type=Path, default=None, help="fingerprints to compare with")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    found = {}
    for path in sorted(glob.glob(str(ROOT / "docs/results/**/model.pt"), recursive=True)):
        name = str(Path(path).relative_to(ROOT))
        found[name] = {"integers": integers(path), "fake_quant": fake_quant(path)}
        print(found[name]["integers"][:16], found[name]["fake_quant"][:16], name)
    if args.out:
        from eevact.atomic import write_text
        write_text(args.out, json.dumps(found, indent=1) + "\n")
    if args.compare:
        expected = json.loads(args.compare.read_text())
        differ = [n for n in sorted(set(found) | set(expected)) if found.get(n) != expected.get(n)]
        for n in differ:
            print(f"differs: {n}", file=sys.stderr)
        return 1 if differ else 0
    return 0


if __name__ == "__main__":
    sys.exit(main())
