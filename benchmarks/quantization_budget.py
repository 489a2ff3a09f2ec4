"""Which quantity costs a PLIF network its agreement with the float model (measured).

For a trained two-stream PLIF ``model.pt``, the float model is compared (prediction
agreement over every (recording, step) pair of the test split,
:func:`eevact.early.evaluate.prediction_agreement`) with float twins that take some of the
integer network's parameters (8-bit weights, P100, as ``export-lava`` quantizes),
dequantized, and compute in exact float arithmetic:

* ``decays+thresholds``: only ``α = 1 − dv/4096`` and ``θ = vth·64/s`` of every layer;
* ``weights+biases``: only the synapse mantissas (``W_int·64/(s·(1−α))``) and the biases;
* ``all parameters``: both (the integer network with real arithmetic);
* ``start-up not cancelled``: no parameter quantized, but every synapse layer's input
  delayed by one step as the integer network's synapses are, while every bias acts from
  step 0: the integer network's start-up without the quantizer's initial states
  (``quantize/startup.py``: a layer ``L`` synapses deep would integrate its bias ``L``
  steps before its first input arrives), compared at the pipeline latency;

and with the integer network itself (the bit-exact reference, aligned by its latency),
which adds the integer arithmetic (decays rounded toward zero, ``>`` for ``≥``, the
pipeline's start-up). Also per layer: spikes of float and integer, and the fraction of
(step, neuron) spike values that differ. Writes JSON.

    .venv/bin/python benchmarks/quantization_budget.py RUN/model.pt --data data/synth \\
        --out docs/results/integer-tiny/budget-plif.json
"""
from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path

import numpy as np
import torch

CONV_LAYERS = ["common"] + [f"{s}.{i}" for s in ("ventral", "dorsal") for i in range(4)]


def _logit(p):
    return np.log(p / (1 - p))


def twin(model, net, weights: bool, dynamics: bool):
    """A copy of the float PLIF model with the integer network's weights/biases and/or decays
    and thresholds, dequantized."""
    out = copy.deepcopy(model)
    with torch.no_grad():
        for name in CONV_LAYERS + ["fusion"]:
            if name not in {n.rsplit(".", 1)[0] for n in net.nodes}:
                continue
            blk = out.get_submodule(name)
            syn = net.nodes[f"{name}.conv" if name != "fusion" else "fusion.dense"]
            lif, s = net.nodes[f"{name}.lif"], net.scales[f"{name}.lif"]
            a = 1 - lif.dv / 4096
            if weights:
                bias = np.broadcast_to(np.asarray(lif.bias_mant) * 2 ** lif.bias_exp, (syn.weight.shape[0],))
                alpha_f = float(blk.plif.alpha)  # the folding used the float α
                w = torch.from_numpy(syn.weight * 64 / (s * (1 - alpha_f)))
                b = torch.from_numpy(bias / (s * (1 - alpha_f)))
                if name == "fusion":
                    blk.linear.weight.copy_(w)
                    blk.linear.bias.copy_(b)
                else:
                    blk.conv.weight.copy_(w)
                    blk.bn.running_mean.zero_()
                    blk.bn.running_var.fill_(1 - blk.bn.eps)
                    blk.bn.weight.fill_(1)
                    blk.bn.bias.copy_(b)
            if dynamics:
                blk.plif.raw_alpha.fill_(float(_logit(a)))
                blk.plif.theta.fill_(lif.vth * 64 / s)
        dense, li, s = net.nodes["readout.dense"], net.nodes["readout.li"], net.scales["readout.li"]
        a_int = 1 - li.dv / 4096
        a_f = out.readout.li.alpha.detach().double().numpy()
        if weights:
            out.readout.linear.weight.copy_(torch.from_numpy(dense.weight * 64 / (s * (1 - a_f))[:, None]))
            out.readout.linear.bias.copy_(torch.from_numpy(li.bias / (s * (1 - a_f))))
        if dynamics:
            out.readout.li.raw_alpha.copy_(torch.from_numpy(_logit(a_int)))
    return out


def delayed(model):
    """A copy of the float model with the integer network's timing: each synapse layer reads
    its input one step late (zeros at step 0); biases, as in the integer network, act from
    step 0."""
    out = copy.deepcopy(model)

    def shifted(forward):
        return lambda x, *a, **k: forward(torch.cat([torch.zeros_like(x[:1]), x[:-1]], 0), *a, **k)

    for name in CONV_LAYERS + ["fusion", "readout"]:
        try:
            layer = out.get_submodule(name)
        except AttributeError:
            continue
        layer.forward = shifted(layer.forward)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args(argv)

    from eevact.atomic import write_text
    from eevact.early.evaluate import prediction_agreement
    from eevact.eventdata.dataset import collate_padded
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.sim.evaluate_cli import open_test_split, score_network
    from eevact.sim.reference import run_reference
    from eevact.train.float_eval import float_scores
    from eevact.train.network import load_checkpoint

    net, _ = quantize_checkpoint(args.model)
    model, ckpt = load_checkpoint(args.model)
    if ckpt["config"]["neuron"] != "plif" or ckpt["config"]["fusion_unit"] != "dense":
        raise SystemExit("quantization_budget: a PLIF network with a dense fusion is needed")
    dataset = open_test_split(net, args.data)
    reference, labels, lengths, _ = float_scores(model, dataset, 8, progress=False)
    result = {"model": str(args.model), "data": str(args.data), "agreement": {}}
    for label, w, d in (("decays+thresholds", False, True), ("weights+biases", True, False),
                        ("all parameters", True, True)):
        scores, *_ = float_scores(twin(model, net, w, d), dataset, 8, progress=False)
        result["agreement"][label] = prediction_agreement(reference, scores, lengths, 0)["agreement"]
    latency = net.latency()[net.output_name]
    scores, *_ = float_scores(delayed(model), dataset, 8, progress=False)
    result["agreement"]["start-up not cancelled"] = prediction_agreement(reference, scores, lengths, latency)["agreement"]
    fixed = score_network(net, dataset, 8, progress=False, float_scores=reference)
    result["agreement"]["integer network"] = fixed["agreement"]["agreement"]

    # per layer, on every 6th recording: float vs integer spikes, aligned by each latency
    items = [dataset[i] for i in range(0, len(dataset), 6)]
    frames, _, _ = collate_padded(items)
    spikes = {}
    hooks = [m.register_forward_hook(lambda m, i, o, name=name: spikes.__setitem__(name[:-5], o))
             for name, m in model.named_modules() if name.endswith(".plif")]
    with torch.no_grad():
        model(frames.float())
    for h in hooks:
        h.remove()
    trace = run_reference(net, frames, record=True).trace
    lat, steps = net.latency(), frames.shape[0]
    layers = {}
    for name, s_f in spikes.items():
        node = f"{name}.lif"
        L = lat[node]
        f, q = s_f[:steps - L] != 0, trace[node]["s"][L:steps] != 0
        layers[name] = {"float_spikes": int(f.sum()), "integer_spikes": int(q.sum()),
                        "differing_fraction_of_float_spikes": float((f != q).sum()) / max(int(f.sum()), 1)}
    result["layers"] = layers
    result["command"] = "python benchmarks/quantization_budget.py " + " ".join(argv or sys.argv[1:])
    write_text(args.out, json.dumps(result, indent=2) + "\n")
    for k, v in result["agreement"].items():
        print(f"agreement with float, {k}: {100 * v:.2f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
