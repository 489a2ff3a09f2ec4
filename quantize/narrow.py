"""Narrowing an integer network that has no float model: the report's sweeps on an artifact.

``eevact report FILE.h5`` (an exported or netx-imported network) has no float weights to
quantize again, so each of its rows rounds the artifact's own integers to the row's
:class:`~eevact.quantize.widths.Widths`. Every narrowed number is still one of the IR's
(8-bit weights, 12-bit decays, 17-bit thresholds), so the reference and Lava run the result
bit-exactly, and at the default widths the network is the artifact itself. The rules, per
node type (integers; ``rint`` rounds half to even):

* weights (every :class:`~eevact.quantize.ir.Dense` and :class:`~eevact.quantize.ir.Conv`;
  ``B = widths.weight_bits_of(node name)``, ``P = widths.weight_percentile``): with ``q`` the
  ``P``-th percentile of ``|w|`` rounded up to an integer and ``k = min(max(0, bitlength(q) −
  (B − 1)), 8 − B)``, each weight becomes ``m << k`` with ``m = clip(rint(w / 2^k), −2^(B−1),
  2^(B−1) − 1)``: a ``B``-bit mantissa at the layer's own scale (no exponent changes, so conv
  layers, which have none, narrow like dense ones; ``k ≤ 8 − B`` keeps every ``m << k`` in the
  8-bit field, which matters only for ``q = 128``). At ``B = 8`` the weights are unchanged,
  and so they are at every ``B`` at which they already fit: the rows show the artifact's
  effective width.
Each node type declares what is narrowed (``DECAY_FIELDS``, ``THRESHOLD_FIELD``, or why
nothing is: ``NOT_NARROWED``; :class:`~eevact.quantize.ir.NodeBase`):

* decays (LIF ``du``, ``dv``; adLIF ``dv``, ``dw``; readout ``dv``): ``D`` leading bits, as
  the quantizer rounds them (:func:`~eevact.quantize.widths.decay_mantissa` of ``d / 4096``).
  A decay of 4095 (the state is not kept from one step to the next: the PLIF's current, the
  netx decoder's membrane) is structural and keeps its value.
* thresholds (LIF and adLIF ``vth``; EGU and EGRU ``vth``, one shift per node):
  :func:`~eevact.quantize.widths.threshold_mantissa` at ``T`` bits, clipped to the field. The
  quantizer also caps a layer's scale so that its threshold fits; here the scale is the
  artifact's, so the threshold is only rounded.
* states: every neuron node's ``state_bits`` becomes ``W`` (or stays, if narrower). Nothing
  is rescaled: a threshold above the narrower state limit can no longer be crossed (a node
  type's ``firing_level``), and the row's warnings say which.

The readout's trigger levels, biases, the gates' tables and the adLIF coupling keep their
values, as in the quantizer.
"""
from __future__ import annotations

import copy

import numpy as np

from eevact.errors import InputError
from eevact.quantize.ir import (DECAY_BITS, STATE_BITS, WEIGHT_BITS, Conv, Dense, IntNetwork,
                                parameter_fields, state_limit)
from eevact.quantize.widths import Widths, decay_mantissa, states_warning, threshold_mantissa

#: A decay that keeps nothing of the state from step to step: structural, never rounded.
STRUCTURAL_DECAY = (1 << DECAY_BITS) - 1


def synapse_layers(net: IntNetwork) -> list[str]:
    """The synapse nodes (Dense and Conv) in topological order: an artifact's layers, as the
    report's per-layer sensitivity names them."""
    return [n for n in net.topological_order() if isinstance(net.nodes[n], (Dense, Conv))]


def narrow_weights(weight: np.ndarray, bits: int,
                   percentile: float = 100.0) -> tuple[np.ndarray, int, int]:
    """``(m << k, k, clipped)`` (module docstring, weights) of one layer's int weights;
    ``clipped``: how many ``rint(w / 2^k)`` fell outside the ``bits``-bit mantissa."""
    w = np.asarray(weight, np.int64)
    q = int(np.ceil(np.percentile(np.abs(w), percentile))) if w.size else 0
    k = min(max(0, q.bit_length() - (bits - 1)), WEIGHT_BITS - bits)
    r = np.rint(w / float(1 << k))
    lo, hi = -(1 << (bits - 1)), (1 << (bits - 1)) - 1
    m = np.clip(r, lo, hi)
    return m.astype(np.int64) << k, k, int(((r < lo) | (r > hi)).sum())


def _narrow_decay(value, bits: int):
    arr = np.asarray(value, np.int64)
    out = np.where(arr == STRUCTURAL_DECAY, arr, decay_mantissa(arr / float(1 << DECAY_BITS), bits))
    return int(out) if np.ndim(value) == 0 else out.astype(np.int64)


def _narrow_threshold(value, bits: int | None, hi: int):
    arr = np.atleast_1d(np.asarray(value, np.int64))
    out, _ = threshold_mantissa(arr, bits)
    out = np.minimum(out, hi)
    return int(out[0]) if np.ndim(value) == 0 else out.astype(np.int64)


def narrow_network(net: IntNetwork,
                   widths: Widths) -> tuple[IntNetwork, dict[str, dict], list[str]]:
    """A copy of ``net`` with its integers narrowed to ``widths`` (module docstring), what
    happened to each synapse node's weights (the report's per-layer fields: ``scale`` as
    ``2^−k``, ``weights_clipped``, relative errors against the artifact's own weights), and
    the warnings. InputError for a ``layer_weight_bits`` name that is no synapse node."""
    layers = synapse_layers(net)
    unknown = sorted(set(dict(widths.layer_weight_bits)) - set(layers))
    if unknown:
        raise InputError(f"no layer named {', '.join(unknown)} (this network's layers: "
                         f"{', '.join(layers)})")
    out = copy.deepcopy(net)
    per_layer, warnings = {}, []
    for name in layers:
        node = out.nodes[name]
        w = np.asarray(node.weight, np.int64)
        narrowed, k, clipped = narrow_weights(w, widths.weight_bits_of(name), widths.weight_percentile)
        err = np.abs(narrowed - w) / max(1, int(np.abs(w).max(initial=0)))
        node.weight = narrowed
        per_layer[name] = {"scale": 2.0 ** -k,
                           "weight_mantissa_max": int(np.abs(narrowed >> k).max(initial=0)),
                           "weights_total": int(w.size), "weights_clipped": clipped,
                           "weight_rel_error_max": float(err.max(initial=0.0)),
                           "weight_rel_error_mean": float(err.mean()) if w.size else 0.0,
                           "threshold_rel_error": None, "scale_capped_by_threshold": False}
    for name, node in out.nodes.items():
        kind = type(node)       # what each node type narrows, it declares (quantize/ir.py)
        for fname in kind.DECAY_FIELDS:
            setattr(node, fname, _narrow_decay(getattr(node, fname), widths.decay_bits))
        if kind.THRESHOLD_FIELD is not None:
            top = parameter_fields(kind)[kind.THRESHOLD_FIELD]["hi"]
            setattr(node, kind.THRESHOLD_FIELD, _narrow_threshold(
                getattr(node, kind.THRESHOLD_FIELD), widths.threshold_bits, top))
        if hasattr(node, "state_bits"):  # narrowing never widens a what-if artifact's states
            node.state_bits = min(int(node.state_bits), widths.state_bits)
            level = node.firing_level()
            if level is not None and level > state_limit(node):
                warnings.append(f"{name}: firing needs a state of {level}, beyond the "
                                f"{node.state_bits}-bit state limit {state_limit(node)}: "
                                f"{'it' if np.ndim(node.vth) == 0 else 'a unit'} cannot fire")
    if widths.state_bits != STATE_BITS:
        warnings.insert(0, states_warning(widths.state_bits))
    out.validate()
    return out, per_layer, warnings
