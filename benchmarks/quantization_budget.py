"""Which quantity costs the integer network its agreement with the float model (measured),
for every variant of the model family (PLIF | adLIF × dense | EGU | EGRU fusion, mean or
last readout; the variant is the checkpoint's ``config``).

The float model is compared (prediction agreement over every (recording, step) pair of the
test split, :func:`eevact.early.evaluate.prediction_agreement`) with **float twins**: copies
of the float model that take one group of the integer network's parameters (8-bit weights,
P100, as ``export-lava`` quantizes), dequantized, and compute in exact float arithmetic
(float32 like the model; the piecewise-linear functions interpolate in float64). A twin
holds the integer values exactly: decays and thresholds are pinned (no sigmoid, no clamp
to the float ranges, which a rounded adLIF decay may leave). The groups (``GROUPS``):

* ``decays+thresholds``: PLIF ``α = 1 − dv/4096``, ``θ = vth·64/s``; adLIF ``α``, ``β = 1 −
  dw/4096``, ``θ``; the readout's per-class ``α`` (dimensionless, per step);
* ``weights+biases``: the synapse mantissas and biases of the convs, of a dense fusion layer
  and of the readout (``W_eff = W_int·2^weight_exp·p·64/s``, ``b_eff = bias/s`` in float units
  per step, ``p`` the input's integer units per float unit: 1 for spikes, ``s_e/2^es`` for
  graded payloads);
* ``adaptation a, b`` (adLIF): ``(1 − β)·a = ka/2¹⁵`` (Q15) and ``(1 − β)·b = kb/s``;
* ``gate weights+biases`` (EGU, EGRU): ``fusion.dense`` in the gate and candidate
  pre-activation units (EGU: ``W_u = W_int/s_g``, ``W_z = W_int·64/s_c``; EGRU: ``W_ur =
  W_int/s_g``, ``W_z = W_int/s_z``), their biases (the EGRU's ``b_u + b_Ru``, ``b_r + b_Rr``
  merged as the integer unit merges them, ``b_Rz = bias_hz/s_z``) and the EGRU's recurrent
  ``R = R_int·2^weight_exp·(S/2^es)/s_row``;
* ``piecewise-linear σ/tanh``: the 32-segment tables of ``PWL_RULE`` (``quantize/ir.py``) in
  place of the exact functions, interpolated without the integer floor:
  ``σ(x) ≈ interp(x·s_g; lo + k·2^shift, table)/4096``, ``tanh(x) ≈ interp(x·s_z; …)/S``;
* ``event thresholds`` (EGU, EGRU): ``ϑ = vth/s_e``;
* ``event payload shift`` (EGU, EGRU): what a graded Dense reads (the readout; the EGRU's
  recurrent Dense) is ``e >> es``, in float ``⌊e·s_e/2^es⌋·2^es/s_e``, while the unit's
  own state keeps the whole event;
* ``all parameters``: every group the variant has (the integer network in real arithmetic).

How a group enters a float unit is the table :data:`UNITS` (unit type → the groups it can
take and the function that puts them). The integer network folds the float ``(1 − α)`` into
its mantissas, so its layer adds ``W_eff·s + b_eff`` per step whatever its rounded decay;
a twin with decay ``α'`` therefore gets ``W = W_eff/(1 − α')`` from the integer, or the
float ``W·(1 − α)/(1 − α')`` (exactly ``W`` when ``α' = α``), and adLIF's ``a``, ``b`` the
same with ``β``. Integer quantities no float twin expresses are listed per unit in
:data:`NOT_EXPRESSIBLE` (and in the JSON): the initial states that cancel the start-up
(measured by the start-up twin instead) and the integer arithmetic itself.

Also measured, as before:

* ``start-up not cancelled``: no parameter quantized, but every synapse layer's input
  delayed by one step as the integer network's synapses are, while every bias acts from
  step 0: the integer start-up without the quantizer's initial states
  (``quantize/startup.py``; adLIF layers are not cancelled, so there this *is* the integer
  timing), compared at the pipeline latency;
* ``integer network``: the bit-exact reference, aligned by its latency, which adds the
  integer arithmetic (decays rounded toward zero, ``>`` for ``≥``, floored PWL and shifts,
  the start-up where it is not cancelled). ``all parameters`` minus this is reported as
  ``gap_all_parameters_to_integer``;
* ``integer network, <unit> start-up ideal`` (per neuron type of the variant) and ``…,
  every start-up ideal``: the integer network with those nodes started at their latency
  from zero (:func:`ideal_startup`), i.e. without the start-up the quantizer's initial
  states leave uncancelled (``startup`` counts the channels and units it could not cancel):
  what that start-up costs, in the integer arithmetic itself;
* ``no integer group``: the twin machinery with every value taken from the float model;
  asserted to agree exactly (1.0): the machinery itself changes nothing;
* per layer (every 6th recording): events of float and integer (spikes, or the graded
  events ``e`` of EGU/EGRU), aligned by each node's latency, the fraction of (step, neuron)
  event positions that differ, and for graded events the mean ``|e_int/s_e − e|`` where
  both fire (float units).

Writes JSON (atomically)::

    .venv/bin/python benchmarks/quantization_budget.py RUN/model.pt --data data/synth \\
        --out-dir docs/results/integer-tiny          # → budget-<variant>.json
"""
from __future__ import annotations

import argparse
import copy
import json
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from eevact.quantize.ir import ACT_SHIFT, DECAY_SHIFT, GATE_ONE, KA_SHIFT, VTH_SHIFT
from eevact.train.gated import EGRU, EGU
from eevact.train.neurons import ADLIF, LI, PLIF

DECAYS = "decays+thresholds"
WEIGHTS = "weights+biases"
ADAPTATION = "adaptation a, b"
GATES = "gate weights+biases"
PWL = "piecewise-linear σ/tanh"
EVENT_THRESHOLDS = "event thresholds"
PAYLOAD = "event payload shift"
#: Every group, in the order they are measured (module docstring).
GROUPS = (DECAYS, WEIGHTS, ADAPTATION, GATES, PWL, EVENT_THRESHOLDS, PAYLOAD)
NEUTRAL, ALL = "no integer group", "all parameters"
UNITY = 1 << DECAY_SHIFT


@dataclass
class Unit:
    """One float unit of a twin with its integer counterpart: ``name`` the layer
    (``common``, ``ventral.0``, …, ``fusion``, ``readout``), ``block`` the float layer that
    holds the synapse, ``unit`` its neuron/gated module, ``node`` / ``synapse`` the integer
    nodes' names, ``model`` the whole twin (a payload hook sits on the readout)."""
    name: str
    block: nn.Module
    unit: nn.Module
    node: str
    synapse: str
    model: nn.Module


def units(model, net) -> list[Unit]:
    """Every unit of ``model`` in graph order, paired with the nodes of ``net``."""
    from eevact.quantize.convert import NEURON_QUANTIZERS

    suffix = {EGU: "egu", EGRU: "egru", LI: "li",
              **{module: q.suffix for module, q in NEURON_QUANTIZERS.items()}}
    blocks = [("common", model.common)]
    blocks += [(f"{s}.{i}", b) for s in ("ventral", "dorsal") for i, b in enumerate(getattr(model, s))]
    blocks += [("fusion", model.fusion), ("readout", model.readout)]
    out = []
    for name, block in blocks:
        unit = block.li if name == "readout" else getattr(block, "neuron", block)
        synapse = f"{name}.conv" if hasattr(block, "conv") else f"{name}.dense"
        out.append(Unit(name, block, unit, f"{name}.{suffix[type(unit)]}", synapse, model))
    return out


# --- putting integer values into float units ------------------------------------------

def _pin(module: nn.Module, **values) -> None:
    """Makes the named properties / methods of ``module`` return ``values`` (PLIF's and LI's
    ``alpha = sigmoid(raw_alpha)``, adLIF's ``clamped``, the gated units' clamped
    ``threshold``): a twin holds the integer's values exactly, not through a sigmoid (an ulp
    off) nor clamped to the float ranges (a rounded adLIF decay may leave them). Swaps the
    module's class for a subclass that only adds these (its forward is the float one)."""
    cls = type(module)
    module.__class__ = type(f"Twin{cls.__name__}", (cls,),
                            {k: property(lambda self, v=v: v) for k, v in values.items()})


def _f64(t: torch.Tensor) -> np.ndarray:
    return t.detach().double().numpy()


def _keep(d) -> np.ndarray:
    """The decay factor ``1 − d/4096`` of a 12-bit decay ``d``."""
    return 1.0 - np.asarray(d, np.float64) / UNITY


def _payload_scale(net, synapse: str) -> float:
    """Integer input units per float unit of what ``synapse`` reads: 1 for spikes, ``s_e/2^es``
    for the payloads of a gated unit (``num_message_bits > 0``)."""
    if not getattr(net.nodes[synapse], "num_message_bits", 0):   # spikes, or the first conv's counts
        return 1.0
    source = next(n for n in net.nodes if n.startswith("fusion.") and hasattr(net.nodes[n], "event_shift"))
    return net.scales[source] / 2.0 ** net.nodes[source].event_shift


def _synapse(u: Unit, net, w_eff, b_eff, leak_float, leak_twin, take: bool) -> None:
    """The layer's input ``x = W·s + b`` for a twin whose neuron has decay ``leak_twin``.

    The integer layer adds ``W_eff·s + b_eff`` per step (float units, ``(1 − α)`` folded in):
    with ``take`` the twin gets ``W = W_eff/(1 − α')``, ``b = b_eff/(1 − α')`` (a conv: the
    folded weight, BN the identity plus that bias); without, the float ``W``, ``b`` times
    ``(1 − α)/(1 − α')`` per output (BN's γ and β scaled; exactly 1 when ``α' = α``)."""
    n_out = net.nodes[u.synapse].weight.shape[0]
    gain_in = np.broadcast_to(1.0 - np.asarray(leak_twin, np.float64), (n_out,))
    gain = torch.from_numpy(np.broadcast_to(1.0 - np.asarray(leak_float, np.float64), (n_out,)) / gain_in)
    if take:
        shape = (n_out,) + (1,) * (w_eff.ndim - 1)
        weight = torch.from_numpy(w_eff / gain_in.reshape(shape))
        bias = torch.from_numpy(np.broadcast_to(b_eff, (n_out,)) / gain_in)
    layer = u.block.linear if hasattr(u.block, "linear") else u.block.conv
    if take and hasattr(u.block, "bn"):
        layer.weight.copy_(weight)
        bn = u.block.bn
        bn.running_mean.zero_()
        bn.running_var.fill_(1 - bn.eps)
        bn.weight.fill_(1)
        bn.bias.copy_(bias)
    elif take:
        layer.weight.copy_(weight)
        layer.bias.copy_(bias)
    else:
        scaled = u.block.bn if hasattr(u.block, "bn") else layer
        scaled.weight.mul_(gain.reshape((n_out,) + (1,) * (scaled.weight.dim() - 1)).float())
        scaled.bias.mul_(gain.float())


def _effective_weights(u: Unit, net) -> tuple[np.ndarray, float]:
    """``(W_int·2^weight_exp·p·64/s, s)``: the integer synapse in float units per step, for a
    neuron whose state takes the input as ``a << 6`` (PLIF, adLIF, LI)."""
    syn, s = net.nodes[u.synapse], net.scales[u.node]
    w = np.asarray(syn.weight, np.float64) * 2.0 ** getattr(syn, "weight_exp", 0)
    return w * _payload_scale(net, u.synapse) * (1 << ACT_SHIFT) / s, s


def put_plif(u: Unit, net, report, groups) -> None:
    """PLIF: ``α = 1 − dv/4096``, ``θ = vth·64/s``; weights and ``bias_mant << bias_exp``."""
    node, plif = net.nodes[u.node], u.unit
    w_eff, s = _effective_weights(u, net)
    alpha = float(plif.alpha)
    twin = float(_keep(node.dv)) if DECAYS in groups else alpha
    _pin(plif, alpha=torch.tensor(twin, dtype=torch.float32) if DECAYS in groups else plif.alpha.detach())
    if DECAYS in groups:
        plif.theta.fill_(node.vth * (1 << VTH_SHIFT) / s)
    bias = np.asarray(node.bias_mant, np.float64) * 2.0 ** node.bias_exp / s
    _synapse(u, net, w_eff, bias, alpha, twin, WEIGHTS in groups)


def put_adlif(u: Unit, net, report, groups) -> None:
    """adLIF: ``α``, ``β`` from ``dv``, ``dw``; ``θ``; weights and bias; ``a = ka/2¹⁵/(1 − β')``,
    ``b = kb/(s·(1 − β'))`` (else the float ``a``, ``b`` times ``(1 − β)/(1 − β')``)."""
    node, adlif = net.nodes[u.node], u.unit
    w_eff, s = _effective_weights(u, net)
    alpha, beta, a, b = (_f64(p).reshape(-1) for p in adlif.clamped(3))
    n = alpha.size
    alpha_t = np.broadcast_to(_keep(node.dv), (n,)) if DECAYS in groups else alpha
    beta_t = np.broadcast_to(_keep(node.dw), (n,)) if DECAYS in groups else beta
    if ADAPTATION in groups:
        a_t = np.broadcast_to(np.asarray(node.ka, np.float64) / (1 << KA_SHIFT), (n,)) / (1 - beta_t)
        b_t = np.broadcast_to(np.asarray(node.kb, np.float64) / s, (n,)) / (1 - beta_t)
    else:
        gain = (1 - beta) / (1 - beta_t)
        a_t, b_t = a * gain, b * gain
    params = tuple(torch.from_numpy(np.array(p, np.float64)).float() for p in (alpha_t, beta_t, a_t, b_t))
    _pin(adlif, clamped=lambda ndim, p=params: tuple(x.reshape((n,) + (1,) * (ndim - 3)) for x in p))
    if DECAYS in groups:
        adlif.theta.fill_(node.vth * (1 << VTH_SHIFT) / s)
    _synapse(u, net, w_eff, np.asarray(node.bias, np.float64) / s, alpha, alpha_t, WEIGHTS in groups)


def put_readout(u: Unit, net, report, groups) -> None:
    """The LI readout: per-class ``α = 1 − dv/4096``; weights (graded payloads: ``p = s_e/2^es``)
    and bias ``bias/s``."""
    node, li = net.nodes[u.node], u.unit
    w_eff, s = _effective_weights(u, net)
    alpha = _f64(li.alpha)
    twin = _keep(node.dv) if DECAYS in groups else alpha
    _pin(li, alpha=torch.from_numpy(twin).float() if DECAYS in groups else li.alpha.detach())
    _synapse(u, net, w_eff, np.asarray(node.bias, np.float64) / s, alpha, twin, WEIGHTS in groups)


def pwl_function(lo: int, shift: int, table, in_scale: float, out_scale: float):
    """``f(x) = interp(x·in_scale; knots lo + k·2^shift, values table)/out_scale``, the end
    values outside: :data:`~eevact.quantize.ir.PWL_RULE` in exact arithmetic (no floor),
    evaluated in float64 and returned in ``x``'s dtype."""
    values = torch.as_tensor(np.asarray(table, np.float64))
    K, step = values.numel() - 1, 2.0 ** shift

    def f(x: torch.Tensor) -> torch.Tensor:
        r = (x.double() * in_scale - lo) / step
        k = r.floor().clamp(0, K - 1)
        frac = (r - k).clamp(0, 1)
        left = values[k.long()]
        return ((left + (values[k.long() + 1] - left) * frac) / out_scale).to(x.dtype)

    return f


def _truncate(step: float):
    """A forward pre-hook: the input ``e`` as the graded Dense reads it, ``⌊e/step⌋·step``."""
    return lambda module, args: (torch.floor(args[0].double() / step).to(args[0].dtype) * step,)


def put_gated(u: Unit, net, report, groups) -> None:
    """EGU / EGRU: gate weights and biases, the piecewise-linear σ (and tanh), the event
    thresholds ``vth/s_e`` and the payload shift (module docstring)."""
    node, dense, unit = net.nodes[u.node], net.nodes[u.synapse], u.unit
    details = report.layers["fusion"].details
    s_e, H = net.scales[u.node], unit.hidden
    egru = isinstance(unit, EGRU)
    s_g = details["gate_scale"]
    s_z = details["candidate_scale"] if egru else details["state_scale"] / (1 << ACT_SHIFT)
    row = np.concatenate([np.full((2 if egru else 1) * H, s_g), np.full(H, s_z)])
    if GATES in groups:
        unit.linear.weight.copy_(torch.from_numpy(np.asarray(dense.weight, np.float64) / row[:, None]))
        if egru:
            bias = np.concatenate([node.bias_u / s_g, node.bias_r / s_g, node.bias_z / s_z])
            rec = net.nodes["fusion.recurrent"]
            r_int = np.asarray(rec.weight, np.float64) * 2.0 ** rec.weight_exp
            unit.recurrent.weight.copy_(torch.from_numpy(r_int * _payload_scale(net, "fusion.recurrent")
                                                         / row[:, None]))
            unit.recurrent.bias.copy_(torch.from_numpy(np.concatenate([np.zeros(2 * H), node.bias_hz / s_z])))
        else:   # the candidate enters the state as a << 6, in state units s_c = 64·s_z
            bias = np.concatenate([node.bias_u / s_g, node.bias_z / (s_z * (1 << ACT_SHIFT))])
        unit.linear.bias.copy_(torch.from_numpy(bias))
    threshold = torch.from_numpy(np.asarray(node.vth, np.float64) / s_e).float()
    _pin(unit, threshold=threshold if EVENT_THRESHOLDS in groups else unit.threshold.detach())
    if PWL in groups:
        unit.sigmoid = pwl_function(node.gate_lo, node.gate_shift, node.gate_table, s_g, GATE_ONE)
        if egru:
            unit.tanh = pwl_function(node.tanh_lo, node.tanh_shift, node.tanh_table, s_z, s_e)
    if PAYLOAD in groups:
        step = 2.0 ** node.event_shift / s_e
        for reader in [u.model.readout.linear] + ([unit.recurrent] if egru else []):
            reader.register_forward_pre_hook(_truncate(step))


#: How each integer group enters each float unit: unit type → (the groups it can take, the
#: function that puts them). A group a unit lacks is not part of it (adaptation of a PLIF).
UNITS = {
    PLIF: ((DECAYS, WEIGHTS), put_plif),
    ADLIF: ((DECAYS, WEIGHTS, ADAPTATION), put_adlif),
    EGU: ((GATES, PWL, EVENT_THRESHOLDS, PAYLOAD), put_gated),
    EGRU: ((GATES, PWL, EVENT_THRESHOLDS, PAYLOAD), put_gated),
    LI: ((DECAYS, WEIGHTS), put_readout),
}
_ARITHMETIC = ("integer arithmetic, in the integer network only: decays multiply and shift "
               "toward zero, > against the float ≥, 24-bit clips")
#: Integer quantities no float twin takes, per unit, and why.
NOT_EXPRESSIBLE = {
    "PLIF": {"v_init": "the start-up cancellation: a float layer has no pipeline delay to cancel "
                       "(measured by 'start-up not cancelled')", "arithmetic": _ARITHMETIC},
    "ADLIF": {"arithmetic": _ARITHMETIC + "; the start-up is not cancelled for adLIF "
                                          "(measured by 'start-up not cancelled')"},
    "EGU": {"arithmetic": "integer arithmetic: PWL interpolation floored, blend rounded half up, "
                          "state in integer state units, 24-bit clip"},
    "EGRU": {"arithmetic": "integer arithmetic: PWL interpolation floored, blend and reset-gate "
                           "product rounded half up, the recurrent Dense's floor shift"},
    "LI": {"v_init, S_init, M_init": "the start-up cancellation (measured by 'start-up not "
                                     "cancelled')",
           "vth_early, vth_mean": "trigger levels: not part of the argmax prediction",
           "arithmetic": _ARITHMETIC + "; a graded readout's Dense floors by its weight_exp"},
}


def variant_groups(model) -> list[str]:
    """The groups the variant has, in :data:`GROUPS` order."""
    have = {g for m in model.modules() if type(m) in UNITS for g in UNITS[type(m)][0]}
    return [g for g in GROUPS if g in have]


@torch.no_grad()
def twin(model, net, report, groups) -> nn.Module:
    """A copy of the float model that takes the integer ``groups`` (names of :data:`GROUPS`)
    of ``net``, dequantized; every other value is the float model's, through the same code
    (``groups`` empty: the same function as ``model``)."""
    unknown = set(groups) - set(GROUPS)
    if unknown:
        raise ValueError(f"unknown integer groups {sorted(unknown)}")
    out = copy.deepcopy(model)
    for u in units(out, net):
        if type(u.unit) not in UNITS:
            raise ValueError(f"layer {u.name}: unit {type(u.unit).__name__} has no float twin "
                             f"here (add how its integers enter it to UNITS)")
        UNITS[type(u.unit)][1](u, net, report, frozenset(groups))
    return out


def delayed(model):
    """A copy of the float model with the integer network's timing: each synapse layer reads
    its input one step late (zeros at step 0); biases, as in the integer network, act from
    step 0."""
    out = copy.deepcopy(model)

    def shifted(forward):
        return lambda x, *a, **k: forward(torch.cat([torch.zeros_like(x[:1]), x[:-1]], 0), *a, **k)

    for block in [out.common, *out.ventral, *out.dorsal, out.fusion, out.readout]:
        block.forward = shifted(block.forward)
    return out


@contextmanager
def ideal_startup(net, node_types: tuple[type, ...]):
    """While open, the integer reference runs the neuron nodes of ``node_types`` as if each
    started at the step its input first arrives (its latency ``l``): its output is zero
    before ``l`` and its state is reset to zero (not to the quantizer's initial states) at
    ``l``, which removes its start-up entirely, cancellable or not. A diagnostic, not a
    network Lava could run: what the start-up still costs, measured in the integer
    arithmetic itself. Runs one step per chunk (slow)."""
    import dataclasses

    import eevact.sim.reference as R
    from eevact.quantize.ir import parameter_fields

    latency = net.latency()
    zeroed = {}
    for name, node in net.nodes.items():
        if isinstance(node, node_types) and type(node) in R.NEURON_RULES:
            initial = [k for k, m in parameter_fields(node).items() if m["role"] == "initial"]
            zeroed[name] = dataclasses.replace(node, **{k: 0 for k in initial})
    run_node, chunk_steps = R._run_node, R._Program.chunk_steps

    def patched(program, name, node, ins, frames, max_count, carry, synops, record):
        if name not in zeroed:
            return run_node(program, name, node, ins, frames, max_count, carry, synops, record)
        steps = carry.setdefault("ideal-startup steps", {})  # no node has this name
        t = steps[name] = steps.get(name, -1) + 1
        if t == latency[name]:
            carry[name] = R.NEURON_RULES[type(node)].zeros(zeroed[name], ins[0].shape[1])
        out, recorded = run_node(program, name, node, ins, frames, max_count, carry, synops, record)
        if t < latency[name]:
            out, recorded = torch.zeros_like(out), {k: torch.zeros_like(v) for k, v in recorded.items()}
        return out, recorded

    R._run_node, R._Program.chunk_steps = patched, lambda self, batch, T: 1
    try:
        yield sorted(zeroed)
    finally:
        R._run_node, R._Program.chunk_steps = run_node, chunk_steps


def variant_name(config: dict, loss: str, readout: str) -> str:
    """``plif``, ``plif-egu``, ``adlif-egru-tet-last``, …: neuron, fusion unless dense, loss
    unless CEM, readout unless mean, stream unless both."""
    parts = [config["neuron"]]
    parts += [config["fusion_unit"]] if config["fusion_unit"] != "dense" else []
    parts += [loss] if loss != "cem" else []
    parts += [readout] if readout != "mean" else []
    parts += list(config["streams"]) if len(config["streams"]) == 1 else []
    return "-".join(parts)


def layer_events(model, net, frames) -> dict:
    """Per spiking/gated layer: events of float and integer (aligned by the node's latency),
    the fraction of float event positions that differ, and for graded events the mean
    ``|e_int/s_e − e|`` where both fire."""
    from eevact.sim.reference import run_reference

    outputs, hooks = {}, []
    for u in units(model, net):
        if isinstance(u.unit, LI):
            continue
        hooks.append(u.unit.register_forward_hook(
            lambda m, i, o, node=u.node: outputs.__setitem__(node, o[0] if isinstance(o, tuple) else o)))
    with torch.no_grad():
        model(frames.float())
    for h in hooks:
        h.remove()
    trace = run_reference(net, frames, record=True).trace
    lat, steps = net.latency(), frames.shape[0]
    layers = {}
    for node, out in outputs.items():
        graded = "e" in type(net.nodes[node]).TRACE
        L = lat[node]
        f = out[:steps - L].double()
        q = trace[node]["e" if graded else "s"][L:steps].double()
        if graded:
            q = q / net.scales[node]
        fired_f, fired_q = f != 0, q != 0
        row = {"float_events": int(fired_f.sum()), "integer_events": int(fired_q.sum()),
               "differing_fraction_of_float_events": float((fired_f != fired_q).sum()) / max(int(fired_f.sum()), 1)}
        if graded:
            both = fired_f & fired_q
            row["mean_abs_event_error_where_both_fire"] = float((f - q).abs()[both].mean()) if both.any() else None
        layers[node] = row
    return layers


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("model", type=Path)
    parser.add_argument("--data", type=Path, required=True)
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--out", type=Path, help="the JSON file")
    where.add_argument("--out-dir", type=Path, help="a folder: writes budget-<variant>.json there")
    parser.add_argument("--readout", choices=("mean", "last"), default="mean",
                        help="the run's readout (rows sharing a training run differ only in it)")
    parser.add_argument("--batch-size", type=int, default=8)
    args = parser.parse_args(argv)

    from eevact.atomic import write_text
    from eevact.early.evaluate import prediction_agreement
    from eevact.eventdata.dataset import collate_padded
    from eevact.quantize.convert import quantize_checkpoint
    from eevact.quantize.ir import LIReadout
    from eevact.sim.evaluate_cli import open_test_split, score_network
    from eevact.sim.reference import NEURON_RULES
    from eevact.train.float_eval import float_scores
    from eevact.train.network import load_checkpoint

    net, report = quantize_checkpoint(args.model)
    model, ckpt = load_checkpoint(args.model)
    loss = ckpt["metadata"].get("loss", "cem")
    name = variant_name(ckpt["config"], loss, args.readout)
    out = args.out or args.out_dir / f"budget-{name}.json"
    dataset = open_test_split(net, args.data)

    def scores_of(m):
        return float_scores(m, dataset, args.batch_size, readout=args.readout, progress=False,
                            count_synops=False)[0]

    reference, _, lengths, _ = float_scores(model, dataset, args.batch_size, readout=args.readout,
                                            progress=False, count_synops=False)
    groups = variant_groups(model)
    agreement = {}
    for label, taken in [(NEUTRAL, [])] + [(g, [g]) for g in groups] + [(ALL, groups)]:
        agreement[label] = prediction_agreement(reference, scores_of(twin(model, net, report, taken)),
                                                lengths, 0)["agreement"]
        print(f"agreement with float, {label}: {100 * agreement[label]:.2f} %", flush=True)
    # the twin machinery with only float values must be the float model itself
    assert agreement[NEUTRAL] == 1.0, agreement[NEUTRAL]
    latency = net.latency()[net.output_name]
    agreement["start-up not cancelled"] = prediction_agreement(reference, scores_of(delayed(model)),
                                                               lengths, latency)["agreement"]
    fixed = score_network(net, dataset, args.batch_size, readout=args.readout, progress=False,
                          float_scores=reference)
    agreement["integer network"] = fixed["agreement"]["agreement"]
    for label in ("start-up not cancelled", "integer network"):
        print(f"agreement with float, {label}: {100 * agreement[label]:.2f} %", flush=True)
    ideal = {}
    types = sorted({type(n) for n in net.nodes.values()
                    if type(n) in NEURON_RULES and not isinstance(n, LIReadout)}, key=lambda t: t.__name__)
    for label, chosen in [(f"{t.__name__} start-up ideal", (t,)) for t in types] + \
            ([("every start-up ideal", tuple(types))] if len(types) > 1 else []):
        with ideal_startup(net, chosen) as nodes:
            run = score_network(net, dataset, args.batch_size, readout=args.readout,
                                progress=False, float_scores=reference)
        agreement[f"integer network, {label}"] = run["agreement"]["agreement"]
        ideal[label] = nodes
        print(f"agreement with float, integer network, {label}: "
              f"{100 * agreement[f'integer network, {label}']:.2f} %", flush=True)

    frames, _, _ = collate_padded([dataset[i] for i in range(0, len(dataset), 6)])
    present = {type(m).__name__ for m in model.modules() if type(m) in UNITS}
    result = {
        "model": str(args.model), "data": str(args.data),
        "variant": {"name": name, "neuron": ckpt["config"]["neuron"],
                    "fusion_unit": ckpt["config"]["fusion_unit"],
                    "streams": list(ckpt["config"]["streams"]), "loss": loss, "readout": args.readout},
        "agreement": agreement,
        "gap_all_parameters_to_integer": agreement[ALL] - agreement["integer network"],
        "groups": {g: [m.__name__ for m in UNITS if g in UNITS[m][0] and m.__name__ in present]
                   for g in groups},
        "not_expressible": {k: v for k, v in NOT_EXPRESSIBLE.items() if k in present},
        "startup": net.metadata["quantization"]["startup"],
        "latency_steps": latency,
        "ideal_startup_nodes": ideal,
        "layers": layer_events(model, net, frames),
        "command": "python benchmarks/quantization_budget.py " + " ".join(argv or sys.argv[1:]),
    }
    write_text(out, json.dumps(result, indent=2, ensure_ascii=False) + "\n")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
