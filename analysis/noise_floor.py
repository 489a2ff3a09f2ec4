"""The agreement's noise floor: how much of a report row's disagreement with the float model
any perturbation of the same size would cause.

A spiking network amplifies every perturbation: a weight a hair larger moves a spike one
step, which moves the next layer's spikes, and a few steps later the readout's argmax may
differ. So an integer row's agreement with the float model (the fraction of (recording,
step) pairs with the same predicted class) is read against the agreement of the float
model with copies of itself whose weights carry random noise of the size that row's
quantization introduces, and nothing else (no rounding, no integer arithmetic).

**The size of a row's perturbation**, per synapse layer ``l`` of the quantizer
(``common``, ``ventral.i``, ``dorsal.i``, ``fusion``, ``readout``)::

    ε_l = RMS(W_deq − W) / RMS(W)        over every weight of the layer

``W`` is the float weight as the quantizer rounds it, ``W_deq`` the row's integer mantissas
``W_int`` back in the same float units (:func:`quantized_weights`):

* spiking layers (PLIF, adLIF) and the LI readout after them: ``W = W_fold·(1 − α)``, the
  conv's batch norm folded in (:func:`eevact.quantize.convert.fold_batchnorm`), ``α`` the
  layer's decay (one per layer for PLIF, per output channel for adLIF, per class for the
  readout); ``W_deq = W_int · 2^(6 + weight_exp) / s`` with ``s`` the layer's state scale
  (``net.scales``; ``weight_exp`` 0 for a conv);
* the EGU's ``fusion.dense``: update rows ``W_int/s_g``, candidate rows ``W_int·64/s_c``;
  the EGRU's: u, r rows ``W_int/s_g``, z rows ``W_int/s_z``, its ``fusion.recurrent``
  ``R_int·S·2^(weight_exp − event_shift)/s_row`` (``eevact/quantize/gated.py``; ``W`` the
  float ``linear`` / ``recurrent`` weights, no decay folded);
* the graded readout after a gated layer: ``W = W_float·(1 − α)``, ``W_deq = W_int ·
  2^(6 + weight_exp) · (s_e / 2^event_shift) / s`` (the payload carries ``s_e/2^es``
  units per float unit).

**The floor at per-layer sizes ε** (:func:`floor`): for each seed ``k = 0 … K−1`` a copy of
the float model whose every synapse weight tensor of layer ``l`` (:func:`layer_parameters`:
``conv.weight``, ``linear.weight``, the EGRU's ``recurrent.weight``; not the batch norm, the
biases, the decays or the thresholds) is replaced by ``W·(1 + ε_l·n)``, computed in float64
and rounded to the parameter's dtype, with ``n`` a standard normal tensor of its shape::

    n = torch.randn(shape, dtype=torch.float64, generator=torch.Generator().manual_seed(
            noise_seed(seed, row, k, layer)))

(:func:`noise_seed`: the first 8 bytes of SHA-256 of ``"{seed}/{row}/{k}/{layer}"`` as a
big-endian integer, its top bit cleared; ``seed`` the report's ``--seed``, ``row`` the
row's label). The copy runs on the CPU on the same recordings, batch size and readout as
the float row, and its agreement with the float model's predictions is
:func:`eevact.early.evaluate.prediction_agreement` with latency 0 (both are float networks:
no pipeline delay). The floor is the mean over the K seeds, reported with the minimum. At
``ε = 0`` every copy is the float model itself, bit for bit, and the floor is exactly 1.

Reading it: a row whose agreement reaches its floor disagrees with the float model no more
than any perturbation of its weights of that size does; only the disagreement beyond
``1 − floor`` is that of the row's own rounding. The floor perturbs weights only, so a
decays, thresholds or states row has its weights' floor (the baseline's, unless a capped
scale moved them).
"""
from __future__ import annotations

import copy
import hashlib
from pathlib import Path

import numpy as np
import torch

from eevact.errors import InputError
from eevact.train.units import unit_of

#: The floor curve every model report carries: one ε for every layer.
CURVE_EPSILONS = (1e-4, 1e-3, 4e-3)
#: Seeds per floor unless ``--noise-seeds`` says otherwise (0 switches the floor off).
DEFAULT_NOISE_SEEDS = 2
#: The synapse weight tensors of a layer, under the layer's module (``model.<layer>.<child>``).
WEIGHT_CHILDREN = ("conv", "linear", "recurrent")
#: ``u = a << 6``: a mantissa enters the state 64 times larger (``eevact.quantize.ir.ACT_SHIFT``).
ACT_SHIFT = 6


def layer_parameters(model: torch.nn.Module, layers) -> dict[str, list[str]]:
    """``{layer: [parameter names]}``: each quantizer layer's synapse weight tensors
    (``<layer>.conv.weight``, ``<layer>.linear.weight``, ``<layer>.recurrent.weight``, those
    the model has); InputError for a layer with none."""
    names = dict(model.named_parameters())
    out = {}
    for layer in layers:
        found = [f"{layer}.{child}.weight" for child in WEIGHT_CHILDREN
                 if f"{layer}.{child}.weight" in names]
        if not found:
            raise InputError(f"layer {layer} has no synapse weights in the float model")
        out[layer] = found
    return out


def _array(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().cpu().numpy()


def _decay_rows(alpha: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``(1 − α)`` shaped to multiply the output rows of ``w`` (a scalar α for every row)."""
    keep = 1.0 - np.broadcast_to(np.asarray(alpha, np.float64).reshape(-1), (w.shape[0],))
    return keep.reshape((-1,) + (1,) * (w.ndim - 1))


def quantized_weights(model: torch.nn.Module, net, qreport) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """``{layer: [(W, W_deq), ...]}``: per part of each quantizer layer, the float weights as
    the quantizer rounds them and the integer network's mantissas in the same units (module
    docstring). ``net``, ``qreport``: :func:`eevact.quantize.convert.quantize_model` of
    ``model`` at some widths."""
    from eevact.quantize.convert import fold_batchnorm

    out: dict[str, list[tuple[np.ndarray, np.ndarray]]] = {}
    gated = getattr(model.config, "fusion_unit", "dense") in ("egu", "egru")
    for layer, r in qreport.layers.items():
        synapse = net.nodes[r.synapse]
        w_int = np.asarray(synapse.weight, np.float64)
        unit = 2.0 ** (ACT_SHIFT + int(getattr(synapse, "weight_exp", 0)))
        if layer == "fusion" and gated:
            out[layer] = _gated_parts(model.fusion, net, r.details, model.config.fusion_unit)
            continue
        if layer == "readout":
            w = _array(model.readout.linear.weight)
            w = w * _decay_rows(_array(model.readout.li.alpha), w)
            if getattr(synapse, "num_message_bits", 0):  # payloads of the gated fusion layer
                source = net.predecessors(r.synapse)[0]
                unit *= net.scales[source] / 2.0 ** int(net.nodes[source].event_shift)
            out[layer] = [(w, w_int * unit / r.scale)]
            continue
        block = model.get_submodule(layer)
        if hasattr(block, "conv"):
            w, _ = fold_batchnorm(block.conv, block.bn)
        else:
            w = _array(block.linear.weight)
        alpha = _array(unit_of(block.neuron).decay(block.neuron))
        out[layer] = [(w * _decay_rows(alpha, w), w_int * unit / r.scale)]
    return out


def _gated_parts(module, net, details: dict, kind: str) -> list[tuple[np.ndarray, np.ndarray]]:
    """The EGU / EGRU fusion layer's parts (``eevact/quantize/gated.py``'s scales)."""
    H = int(module.hidden)
    w = _array(module.linear.weight)
    w_int = np.asarray(net.nodes["fusion.dense"].weight, np.float64)
    s_g = float(details["gate_scale"])
    if kind == "egu":
        s_c = float(details["state_scale"])
        return [(w[:H], w_int[:H] / s_g), (w[H:], w_int[H:] * 2.0 ** ACT_SHIFT / s_c)]
    s_z, S = float(details["candidate_scale"]), float(details["state_scale"])
    recurrent = net.nodes["fusion.recurrent"]
    es = int(net.nodes["fusion.egru"].event_shift)
    row_scale = np.concatenate([np.full(2 * H, s_g), np.full(H, s_z)])[:, None]
    r_deq = (np.asarray(recurrent.weight, np.float64) * S * 2.0 ** (int(recurrent.weight_exp) - es)
             / row_scale)
    return [(w[:2 * H], w_int[:2 * H] / s_g), (w[2 * H:], w_int[2 * H:] / s_z),
            (_array(module.recurrent.weight), r_deq)]


def weight_epsilon(model: torch.nn.Module, net, qreport) -> dict[str, float]:
    """``{layer: ε_l}``, ``ε_l = RMS(W_deq − W) / RMS(W)`` over all of the layer's parts
    (0 for an all-zero layer)."""
    eps = {}
    for layer, parts in quantized_weights(model, net, qreport).items():
        err = sum(float(np.sum((deq - w) ** 2)) for w, deq in parts)
        ref = sum(float(np.sum(w ** 2)) for w, _ in parts)
        eps[layer] = float(np.sqrt(err / ref)) if ref > 0 else 0.0
    return eps


def noise_seed(seed: int, row: str, k: int, layer: str) -> int:
    """The generator seed of seed ``k``'s noise on ``layer`` in the floor of ``row``: the
    first 8 bytes of SHA-256 of ``"{seed}/{row}/{k}/{layer}"``, big-endian, top bit cleared."""
    digest = hashlib.sha256(f"{int(seed)}/{row}/{int(k)}/{layer}".encode()).digest()
    return int.from_bytes(digest[:8], "big") & ((1 << 63) - 1)


@torch.no_grad()
def perturbed(model: torch.nn.Module, epsilon: dict[str, float], seed: int, row: str,
              k: int) -> torch.nn.Module:
    """A copy of ``model`` whose synapse weights of each layer ``l`` are ``W·(1 + ε_l·n)``
    (module docstring); ``model`` is left as it is."""
    out = copy.deepcopy(model)
    params = dict(out.named_parameters())
    for layer, names in layer_parameters(out, epsilon).items():
        for name in names:
            p = params[name]
            g = torch.Generator().manual_seed(noise_seed(seed, row, k, layer))
            n = torch.randn(p.shape, dtype=torch.float64, generator=g)
            p.copy_((p.detach().double().cpu() * (1.0 + float(epsilon[layer]) * n)).to(p.dtype))
    return out


def floor(model: torch.nn.Module, dataset, reference_scores: torch.Tensor,
          epsilon: dict[str, float], *, seed: int, row: str, seeds: int, batch_size: int,
          readout: str = "mean") -> dict:
    """The noise floor at per-layer sizes ``epsilon`` (module docstring):
    ``{"agreements": [one per seed], "agreement_mean", "agreement_min", "pairs"}``.
    ``reference_scores``: the float model's scores ``(T, N, n)`` on ``dataset`` (the float
    row's)."""
    from eevact.early.evaluate import prediction_agreement
    from eevact.train.float_eval import float_outputs

    if seeds < 1:
        raise InputError(f"a noise floor needs at least one seed, got {seeds}")
    agreements, pairs = [], None
    for k in range(seeds):
        copy_k = perturbed(model, epsilon, seed, row, k)
        scores, _, lengths, _, _ = float_outputs(copy_k, dataset, batch_size, readouts=(readout,),
                                                 progress=False, count_synops=False)
        result = prediction_agreement(reference_scores, scores[readout], lengths, 0)
        agreements.append(result["agreement"])
        pairs = result["pairs"]
    return {"agreements": agreements, "agreement_mean": float(np.mean(agreements)),
            "agreement_min": float(min(agreements)), "pairs": pairs}


def open_float(model_path: str | Path, data_dir: str | Path, data_format: str = "folder"):
    """``(float model, its test split)`` as :func:`eevact.train.float_eval.evaluate_checkpoint`
    opens them (the recordings, in the order, of the float row's scores)."""
    from eevact.eventdata.dataset import EventDataset
    from eevact.eventdata.events import Encoding
    from eevact.eventdata.formats import open_dataset
    from eevact.train.network import load_checkpoint

    model, checkpoint = load_checkpoint(model_path)
    dataset = EventDataset(open_dataset(data_dir, data_format), "test",
                           Encoding.from_dict(checkpoint["encoding"]))
    return model.eval(), dataset
