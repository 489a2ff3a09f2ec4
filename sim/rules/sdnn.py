"""The sigma-delta neurons' integer rules in torch (IR :class:`~eevact.quantize.ir.Delta`,
:class:`~eevact.quantize.ir.SigmaDelta`, :class:`~eevact.quantize.ir.Sigma`: netx's SDNN
layers), registered with the reference; their numpy twins are Lava's own stock models
(``lava.proc.sdn.models``: ``PyDeltaModelFixed``, ``PySigmaDeltaModelFixed``,
``PySigmaModelFixed``), which eevact's Lava graph uses unchanged.

Per step, with ``a`` the graded synaptic input, ``E = spike_exp + state_exp`` and
``θ = vth << E`` (all int32, as Lava's models compute: a sum that leaves int32 wraps)::

    Sigma:        sigma = sigma + a;   s = sigma
    SigmaDelta:   sigma = sigma + a;   x = max(sigma + (bias << E), 0)   (ReLU; UNIT: no max)
    Delta:        x = a << E
    both deltas:  d = x − act + residue
                  s' = d where |d| ≥ θ (cum_error: error += d; where |error| ≥ θ), else 0
                  error = 0 where s' ≠ 0;   residue = d − s';   act = x
                  s = s' >> state_exp       (floor; the payload carries spike_exp fraction bits)

The states ``sigma``, ``act``, ``residue``, ``error`` start at 0 (Lava's Vars' ``init``).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from eevact.quantize.ir import SDN_RELU, Delta, Sigma, SigmaDelta
from eevact.sim.reference import NeuronRule, _as_long, register_rule, wrap_int32


@dataclass(frozen=True)
class SDNConstants:
    """``theta = vth << E``, ``bias = bias << E`` (a SigmaDelta's, broadcast to the layer,
    int64), ``relu``, ``cum_error``, ``exp = E`` (a Delta's input shift), ``state_exp``."""
    theta: int
    bias: torch.Tensor | None
    relu: bool
    cum_error: bool
    exp: int
    state_exp: int

    @classmethod
    def of(cls, node) -> "SDNConstants":
        if isinstance(node, Sigma):  # a sum only: no delta encoder
            return cls(0, None, False, False, 0, 0)
        e = int(node.spike_exp) + int(node.state_exp)
        bias = None
        if isinstance(node, SigmaDelta):
            b = _as_long(node.bias)
            shape = tuple(int(d) for d in node.shape)
            if b.dim() == 1 and len(shape) == 3 and b.shape[0] == shape[0]:
                b = b.reshape(-1, 1, 1)
            bias = torch.broadcast_to(b << e, shape).clone()
        return cls(int(node.vth) << e, bias, isinstance(node, SigmaDelta) and
                   int(node.act_mode) == SDN_RELU, bool(node.cum_error), e, int(node.state_exp))


def _zeros(node, batch: int) -> dict[str, torch.Tensor]:
    shape = (batch, *(int(d) for d in node.shape))
    names = ("sigma",) if isinstance(node, Sigma) else ("sigma", "act", "residue", "error")
    return {k: torch.zeros(shape, dtype=torch.int64) for k in names}


def delta_step(x: torch.Tensor, state: dict, k: SDNConstants) -> torch.Tensor:
    """The delta encoder on ``x`` (``state``'s ``act``, ``residue``, ``error`` updated in
    place): returns the payload ``s = s' >> state_exp`` (int64)."""
    d = wrap_int32(wrap_int32(x - state["act"]) + state["residue"])
    if k.cum_error:
        state["error"] = wrap_int32(state["error"] + d)
        sent = torch.where(state["error"].abs() >= k.theta, d, torch.zeros_like(d))
        state["error"] = torch.where(sent != 0, torch.zeros_like(d), state["error"])
    else:
        sent = torch.where(d.abs() >= k.theta, d, torch.zeros_like(d))
    state["residue"] = wrap_int32(d - sent)
    state["act"] = x
    return sent >> k.state_exp


def sdn_step(a: torch.Tensor, state: dict, node, k: SDNConstants) -> torch.Tensor:
    """One step of a Delta, SigmaDelta or Sigma node: ``a (B, *shape)`` int64, ``state``
    updated in place; returns what the node sends (``s``)."""
    if isinstance(node, Delta):
        return delta_step(wrap_int32(a << k.exp), state, k)
    state["sigma"] = wrap_int32(state["sigma"] + a)
    if isinstance(node, Sigma):
        return state["sigma"].clone()
    x = wrap_int32(state["sigma"] + k.bias)
    return delta_step(x.clamp(min=0) if k.relu else x, state, k)


#: Why the observer counts nothing here (``NeuronRule.unobserved``).
UNOBSERVED = ("Lava's sigma-delta models compute in int32 and clip nothing (their 24-bit "
              "Vars are not enforced): no saturation to count")
#: ``kind`` of :func:`eevact.sim.kernels.sdn_chunk` per node type.
KINDS = {Delta: 0, SigmaDelta: 1, Sigma: 2}


def _run(program, name, node, a, state, consts, record, recurrent):
    """The chunk ``a (n, B, *shape)`` through :func:`eevact.sim.kernels.sdn_chunk` (the rule
    of :func:`sdn_step`, compiled: one pass instead of about fifteen torch operations per
    step), every ``TRACE`` variable recorded."""
    from eevact.sim.kernels import sdn_chunk

    k = consts
    a = a.to(torch.int64)
    steps, batch = a.shape[:2]
    flat = {key: v.to(torch.int64).contiguous().reshape(-1).clone() for key, v in state.items()}
    for key in ("act", "residue", "error"):
        flat.setdefault(key, torch.zeros(1, dtype=torch.int64))
    out = {var: torch.empty_like(a) for var in ("s", "sigma", "act", "residue", "error")}
    bias = (torch.zeros(1, dtype=torch.int64) if k.bias is None else
            torch.broadcast_to(k.bias, a.shape[1:]).contiguous().reshape(-1))
    sdn_chunk(a.contiguous().reshape(steps, -1).numpy(), KINDS[type(node)], k.exp, bias.numpy(),
              k.theta, k.relu, k.cum_error, k.state_exp,
              *(flat[key].numpy() for key in ("sigma", "act", "residue", "error")),
              *(out[var].reshape(steps, -1).numpy() for var in ("s", "sigma", "act", "residue",
                                                                 "error")))
    new = {key: flat[key].reshape(batch, *a.shape[2:]) for key in state}
    return out["s"], {var: out[var] for var in type(node).TRACE}, new


def _torch_run(program, name, node, a, state, consts, record, recurrent):
    """The chunk ``a (n, B, *shape)`` one :func:`sdn_step` at a time, every ``TRACE``
    variable recorded (element-wise torch operations: any device)."""
    a = a.to(torch.int64)
    state = {k: v.to(a.device).clone() for k, v in state.items()}
    out = {var: torch.empty_like(a) for var in type(node).TRACE}
    for t in range(a.shape[0]):
        out["s"][t] = sdn_step(a[t], state, node, consts)
        for var in out:
            if var != "s":
                out[var][t] = state[var]
    return out["s"], out, state


for _type in (Delta, SigmaDelta, Sigma):
    register_rule(_type, NeuronRule(prepare=lambda program, name, node: SDNConstants.of(node),
                                    zeros=_zeros, run=_run, output_bound=None,
                                    binary_output=False, torch_run=_torch_run,
                                    unobserved=UNOBSERVED))
