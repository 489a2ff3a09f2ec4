"""Where the weights' agreement goes: float twins of one float model, each differing from
the next in one thing, measured against the float model (issue 19, section 3).

The issue measured a twin with only the weights rounded (BN folded, P100, one scale per
layer ``s = 127/max|W|``, 127 levels) at 97.25 % agreement for the tiny PLIF model, where
``benchmarks/quantization_budget.py``'s ``weights+biases`` twin (the integer network's
mantissas and biases, dequantized) gives 96.13 %. The twins here take those two apart.

Every twin is a copy of the float model whose synapse layers (the ten convs with their BN
folded in float64, ``fusion.linear``, ``readout.linear``) get a weight ``W'`` and a bias
``b'`` in the float layer's own units (``x = W'·s + b'``; a conv's BN becomes the identity
plus ``b'``, as the budget's twins do it); decays, thresholds and everything else are the
float model's, the arithmetic is the model's float32. With ``α`` the layer's float decay
(PLIF: one per layer; readout: one per class) and ``s_q`` the quantizer's state scale of
the layer (``net.scales``):

* ``folded``: ``W' = W``, ``b' = b`` (the BN folded, nothing rounded: what the folding's
  float32 rounding alone does);
* ``A``: ``W' = rint(W·g)/g`` with ``g = 127/max|W|`` per layer, readout included; ``b' = b``;
* ``A, readout float``: A with ``readout.linear`` left unrounded;
* ``B``: A with one ``g`` per output channel (``127/max|W_o|``);
* ``C``: A plus the integer network's biases: ``b' = bias_int/(s_q·(1 − α))`` (PLIF:
  ``bias_int = bias_mant << bias_exp``, 13-bit mantissa, 3-bit exponent; readout: the 24-bit
  ``bias``): the budget's ``b_eff/(1 − α)``;
* ``D``: the integer network's weights ``W' = W_int·2^weight_exp·64/(s_q·(1 − α))`` (the
  budget's ``W_eff/(1 − α)``), ``b' = b``;
* ``E``: the budget's own ``weights+biases`` twin (``quantization_budget.twin``);
* ``D + integer biases``: D with C's biases, built here; asserted to hold exactly E's
  parameters (the two constructions are the same twin);
* ``A, spiking layers at s_q``: A with every PLIF layer on the quantizer's grid
  ``W' = rint(W·(1 − α)·s_q/64)·64/(s_q·(1 − α))`` (its scale, lowered from
  ``64·127/max|W·(1 − α)|`` so that ``vth << 6`` is exactly ``s_q·θ``:
  ``quantize.convert.spiking_scale``); the readout as in A;
* ``A, readout grid with (1 − α_c) folded``: A with the readout on the quantizer's grid
  (one scale for ``W·(1 − α_c)``, so class ``c``'s step in ``W`` is ``1/(g·(1 − α_c))``
  with ``g = 127/max|W·(1 − α)|``; the quantizer's readout scale is not lowered);
* ``readout only, A grid`` / ``readout only, quantizer's grid``: every other layer float,
  ``readout.linear`` on A's grid or on the quantizer's (whose weights are then exactly the
  integer readout's): the readout's grid alone;
* ``A, scales lowered at random #k`` (k = 0..5, seeded): A with each PLIF layer's ``g``
  times a factor drawn uniformly from the range the quantizer's lowering spans in this
  model (``s_q·max|W·(1 − α)|/(64·127)`` over the PLIF layers): how much agreement moves
  when the grid moves by as much as the quantizer moves it, in no chosen direction.

The two together, spiking layers at ``s_q`` and the readout's folded grid, are exactly D:
asserted (the twin's weights equal D's to the last float32 bit; the mantissas they imply
equal ``W_int`` in every layer). Agreement is
:func:`eevact.early.evaluate.prediction_agreement` over every (recording, step) pair of the
test split, latency 0, readout ``mean``. Writes JSON (atomically)::

    .venv/bin/eevact data synth --out /tmp/synth-data     # = data/synth (seed 0, 72 test recordings)
    .venv/bin/python benchmarks/weight_rounding_gap.py \\
        docs/results/integer-tiny/models/e8d0f976a682d52f/model.pt --data /tmp/synth-data \\
        --out docs/results/integer-tiny/weight-rounding-gap.json

(one thread; 18 float runs of the 72-recording test split, about 7 minutes on one core).
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import quantization_budget as budget  # noqa: E402

from eevact.quantize.ir import ACT_SHIFT  # noqa: E402
from eevact.train.neurons import LI, PLIF  # noqa: E402

LEVELS = 127          # the largest 8-bit mantissa: P100 puts max|W| there
SEED = 0
RANDOM_DRAWS = 6


def float_layer(u: budget.Unit) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(W, b, α)`` of a unit in float64: the folded conv (BN in running statistics, as the
    quantizer folds it) or the linear layer, and the decay per output (PLIF: the layer's one
    ``α`` broadcast; readout: per class)."""
    from eevact.quantize.convert import fold_batchnorm
    if hasattr(u.block, "bn"):
        w, b = fold_batchnorm(u.block.conv, u.block.bn)
    else:
        w = u.block.linear.weight.detach().double().numpy()
        b = u.block.linear.bias.detach().double().numpy()
    alpha = np.broadcast_to(u.unit.alpha.detach().double().numpy().reshape(-1), (w.shape[0],))
    return w, b, alpha.copy()


def per_row(v: np.ndarray, w: np.ndarray) -> np.ndarray:
    """A per-output vector shaped to broadcast against ``w`` (out, ...)."""
    return np.asarray(v, np.float64).reshape((w.shape[0],) + (1,) * (w.ndim - 1))


def on_grid(w: np.ndarray, g) -> np.ndarray:
    """``rint(W·g)/g``: ``W`` on the grid of step ``1/g`` (``g`` scalar or per row)."""
    return np.rint(w * g) / g


def per_layer(w: np.ndarray) -> float:
    return LEVELS / float(np.abs(w).max())


def per_channel(w: np.ndarray) -> np.ndarray:
    return per_row(LEVELS / np.abs(w.reshape(w.shape[0], -1)).max(axis=1), w)


def quantizer_grid(w: np.ndarray, alpha: np.ndarray, s_q: float) -> np.ndarray:
    """The quantizer's grid in ``W`` units: ``g = s_q·(1 − α)/64`` per row."""
    return per_row(s_q * (1.0 - alpha) / (1 << ACT_SHIFT), w)


def integer_weights(u: budget.Unit, net, alpha: np.ndarray) -> np.ndarray:
    """``W_eff/(1 − α)``: the integer synapse in the float layer's units (the budget's
    ``_effective_weights`` divided as its ``_synapse`` divides it)."""
    w_eff, _ = budget._effective_weights(u, net)
    return w_eff / per_row(1.0 - alpha, w_eff)


def integer_biases(u: budget.Unit, net, alpha: np.ndarray) -> np.ndarray:
    """``bias_int/(s_q·(1 − α))``: PLIF ``bias_mant << bias_exp``, readout ``bias``."""
    node, s = net.nodes[u.node], net.scales[u.node]
    if isinstance(u.unit, PLIF):
        bias = np.asarray(node.bias_mant, np.float64) * 2.0 ** node.bias_exp
    else:
        bias = np.asarray(node.bias, np.float64)
    return np.broadcast_to(bias / s, alpha.shape) / (1.0 - alpha)


@torch.no_grad()
def put(u: budget.Unit, w: np.ndarray, b: np.ndarray) -> None:
    """``x = W'·s + b'`` into the twin's layer: a conv gets the folded weight and an identity
    BN plus ``b'`` (as ``quantization_budget._synapse`` does), a linear layer both."""
    if hasattr(u.block, "bn"):
        u.block.conv.weight.copy_(torch.from_numpy(w))
        bn = u.block.bn
        bn.running_mean.zero_()
        bn.running_var.fill_(1 - bn.eps)
        bn.weight.fill_(1)
        bn.bias.copy_(torch.from_numpy(np.ascontiguousarray(b)))
    else:
        u.block.linear.weight.copy_(torch.from_numpy(w))
        u.block.linear.bias.copy_(torch.from_numpy(np.ascontiguousarray(b)))


def build(model, net, recipe) -> torch.nn.Module:
    """A twin: ``recipe(u, W, b, α) → (W', b')`` for every synapse layer."""
    out = copy.deepcopy(model)
    for u in budget.units(out, net):
        w, b, alpha = float_layer(u)
        put(u, *recipe(u, w, b, alpha))
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)
    torch.set_num_threads(1)

    from eevact.atomic import write_text
    from eevact.early.evaluate import prediction_agreement
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.sim.evaluate_cli import open_test_split
    from eevact.train.float_eval import float_scores
    from eevact.train.network import load_checkpoint

    net, report = quantize_checkpoint(args.model)
    model, _ = load_checkpoint(args.model)
    dataset = open_test_split(net, args.data)

    def scores_of(m):
        return float_scores(m, dataset, args.batch_size, readout="mean", progress=False,
                            count_synops=False)[0]

    reference, _, lengths, _ = float_scores(model, dataset, args.batch_size, readout="mean",
                                            progress=False, count_synops=False)
    pairs = prediction_agreement(reference, reference, lengths, 0)["pairs"]

    # --- the quantizer's per-layer choices, for the JSON ---------------------------------
    layers, lowering = {}, []
    for u in budget.units(model, net):
        w, b, alpha = float_layer(u)
        s_q = net.scales[u.node]
        g_a = per_layer(w)
        g_fold = LEVELS * (1 << ACT_SHIFT) / float(np.abs(w * per_row(1 - alpha, w)).max())
        ratio = s_q / g_fold
        row = {"scale_s_q": s_q, "unlowered_scale_64x127_over_max_W_1_minus_alpha": g_fold,
               "lowering_s_q_over_unlowered": ratio,
               "weight_mantissa_max": report.layers[u.name].weight_mantissa_max,
               "alpha": [float(a) for a in alpha] if isinstance(u.unit, LI) else float(alpha[0]),
               "step_in_W_A": 1.0 / g_a,
               "step_in_W_quantizer_per_row_min_max": [float(x) for x in (
                   (1 << ACT_SHIFT) / (s_q * (1 - alpha)).max(), (1 << ACT_SHIFT) / (s_q * (1 - alpha)).min())]}
        if isinstance(u.unit, LI):   # the levels each class's row uses, integer and A
            row["row_mantissa_max_integer"] = [int(x) for x in np.abs(np.asarray(
                net.nodes[u.synapse].weight)).max(axis=1)]
            row["row_mantissa_max_A"] = [int(x) for x in np.abs(np.rint(w * g_a)).max(axis=1)]
        if isinstance(u.unit, PLIF):
            node = net.nodes[u.node]
            row["bias_exp"] = int(node.bias_exp)
            lowering.append(ratio)
        b_q = integer_biases(u, net, alpha)
        row["bias_error_max_over_A_weight_step"] = float(np.abs(b_q - b).max() * g_a)
        layers[u.name] = row
    lo, hi = min(lowering), max(lowering)

    # --- the twins ----------------------------------------------------------------------
    def a_recipe(u, w, b, a):
        return on_grid(w, per_layer(w)), b

    def a_float_readout(u, w, b, a):
        return (w, b) if isinstance(u.unit, LI) else a_recipe(u, w, b, a)

    def b_recipe(u, w, b, a):
        return on_grid(w, per_channel(w)), b

    def c_recipe(u, w, b, a):
        return on_grid(w, per_layer(w)), integer_biases(u, net, a)

    def d_recipe(u, w, b, a):
        return integer_weights(u, net, a), b

    def d_int_bias(u, w, b, a):
        return integer_weights(u, net, a), integer_biases(u, net, a)

    def spiking_at_s_q(u, w, b, a):
        if isinstance(u.unit, LI):
            return a_recipe(u, w, b, a)
        return on_grid(w, quantizer_grid(w, a, net.scales[u.node])), b

    def readout_folded(u, w, b, a):   # the readout's s_q is not lowered (no threshold)
        if not isinstance(u.unit, LI):
            return a_recipe(u, w, b, a)
        return on_grid(w, quantizer_grid(w, a, net.scales[u.node])), b

    def both(u, w, b, a):
        return (readout_folded if isinstance(u.unit, LI) else spiking_at_s_q)(u, w, b, a)

    def readout_only(grid):
        def recipe(u, w, b, a):
            return (grid(u, w, b, a) if isinstance(u.unit, LI) else (w, b))
        return recipe

    rng = np.random.default_rng(SEED)
    draws = [{u.name: float(rng.uniform(lo, hi)) for u in budget.units(model, net)
              if isinstance(u.unit, PLIF)} for _ in range(RANDOM_DRAWS)]

    def lowered(factors):
        def recipe(u, w, b, a):
            if isinstance(u.unit, LI):
                return a_recipe(u, w, b, a)
            return on_grid(w, per_layer(w) * factors[u.name]), b
        return recipe

    # the exactness checks: (spiking layers at s_q + readout folded grid) is D, bit for bit;
    # the mantissas it implies are W_int; our D + integer biases holds E's parameters
    d_twin, both_twin = build(model, net, d_recipe), build(model, net, both)
    for (k, x), (_, y) in zip(d_twin.state_dict().items(), both_twin.state_dict().items()):
        assert torch.equal(x, y), f"{k}: the quantizer's grid rebuilt here is not D"
    for u in budget.units(model, net):
        w, _, a = float_layer(u)
        mantissas = np.rint(w * per_row(1 - a, w) * net.scales[u.node] / (1 << ACT_SHIFT))
        assert np.array_equal(mantissas, np.asarray(net.nodes[u.synapse].weight)), u.name
    e_twin = budget.twin(model, net, report, [budget.WEIGHTS])
    e_own = build(model, net, d_int_bias)
    for (k, x), (_, y) in zip(e_twin.state_dict().items(), e_own.state_dict().items()):
        assert torch.equal(x, y), f"{k}: D + integer biases is not the budget's twin"

    twins = [
        ("folded", "BN folded in float64, nothing rounded", build(model, net, lambda u, w, b, a: (w, b))),
        ("A", "weights on 127/max|W| per layer (readout too), float biases", build(model, net, a_recipe)),
        ("A, readout float", "A without rounding readout.linear", build(model, net, a_float_readout)),
        ("B", "A with one scale per output channel", build(model, net, b_recipe)),
        ("C", "A + the integer network's biases", build(model, net, c_recipe)),
        ("D", "the integer network's weights, float biases", d_twin),
        ("E", "the budget's weights+biases twin (= D + the integer biases, asserted)", e_twin),
        ("A, spiking layers at s_q", "A with the PLIF layers on the quantizer's lowered scale",
         build(model, net, spiking_at_s_q)),
        ("A, readout grid with (1 − α_c) folded", "A with the readout on the quantizer's grid",
         build(model, net, readout_folded)),
        ("readout only, A grid", "only readout.linear rounded, on 127/max|W|",
         build(model, net, readout_only(a_recipe))),
        ("readout only, quantizer's grid", "only readout.linear rounded, to the integer readout's weights",
         build(model, net, readout_only(readout_folded))),
    ] + [(f"A, scales lowered at random #{k}", f"A with each PLIF layer's scale times U({lo:.4f}, {hi:.4f})",
          build(model, net, lowered(f))) for k, f in enumerate(draws)]

    agreement, what = {}, {}
    for label, description, m in twins:
        agreement[label] = prediction_agreement(reference, scores_of(m), lengths, 0)["agreement"]
        what[label] = description
        print(f"{label:45s} {100 * agreement[label]:6.2f} %  ({description})", flush=True)

    ag = agreement
    randoms = [ag[f"A, scales lowered at random #{k}"] for k in range(RANDOM_DRAWS)]
    attribution = {
        "A_minus_E": ag["A"] - ag["E"],
        "path A -> D -> E": {"weights' grid (A -> D)": ag["A"] - ag["D"],
                             "biases (D -> E)": ag["D"] - ag["E"]},
        "path A -> C -> E": {"biases (A -> C)": ag["A"] - ag["C"],
                             "weights' grid (C -> E)": ag["C"] - ag["E"]},
        "A -> D split, spiking scales first": {
            "spiking layers' lowered scale": ag["A"] - ag["A, spiking layers at s_q"],
            "readout's folded grid": ag["A, spiking layers at s_q"] - ag["D"]},
        "A -> D split, readout first": {
            "readout's folded grid": ag["A"] - ag["A, readout grid with (1 − α_c) folded"],
            "spiking layers' lowered scale": ag["A, readout grid with (1 − α_c) folded"] - ag["D"]},
        "readout alone (every other layer float)": {
            "A grid": 1 - ag["readout only, A grid"],
            "quantizer's grid": 1 - ag["readout only, quantizer's grid"]},
        "random lowering": {"mean": float(np.mean(randoms)), "std": float(np.std(randoms, ddof=1)),
                            "min": min(randoms), "max": max(randoms)},
    }
    result = {
        "model": str(args.model), "data": str(args.data), "readout": "mean", "latency_steps": 0,
        "pairs": pairs, "agreement": agreement, "twins": what, "attribution": attribution,
        "random_lowering_factors": draws, "lowering_range": [lo, hi], "seed": SEED,
        "layers": layers,
        "checks": ["spiking layers at s_q + readout's folded grid == D (every parameter, bit for bit)",
                   "rint(W·(1 − α)·s_q/64) == the exported mantissas W_int (every layer)",
                   "D + integer biases == quantization_budget.twin(..., [weights+biases]) (bit for bit)"],
        "command": "python benchmarks/weight_rounding_gap.py " + " ".join(argv or sys.argv[1:]),
    }
    write_text(args.out, json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
