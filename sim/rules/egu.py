"""The EGU's integer rule in torch (IR :class:`eevact.quantize.ir.EGU`), registered with the
reference; its numpy twin is :mod:`eevact.deploy.egu.models`.

Per step, with ``a`` the ``2n`` values of its synapse and ``σ`` the piecewise-linear
sigmoid (:data:`~eevact.quantize.ir.PWL_RULE`, values in [0, 4096])::

    g  = σ(a[:n] + bias_u)                                 ∈ [0, 4096]      13 bits
    z  = (a[n:] << 6) + bias_z                             state units      int64
    c' = clip(((g·c + (4096 − g)·z + 2048) >> 12) − e, ±(2²³−1))            24 bits
    e' = c' where c' ≥ vth, else 0                         the event       24 bits, ≥ 0
    s  = e' >> event_shift                                 the payload     23 − event_shift bits

``g·c`` is a 13 × 24-bit product (37 bits), ``(4096 − g)·z`` at most 13 + 38 bits: int64
throughout, no wrap anywhere (the rule has none). ``>>`` is the floor shift (the +2048
makes the blend round half up). The state ``(c, e)`` starts at ``(c_init, 0)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from eevact.quantize.ir import ACT_SHIFT, EGU, GATE_ONE, GATE_SHIFT, STATE_MAX, state_limit
from eevact.sim import counting
from eevact.sim.reference import NeuronRule, _as_long, register_rule
from eevact.sim.rules.pwl import pwl

HALF = 1 << (GATE_SHIFT - 1)   # 2048: rounds the blend half up


@dataclass(frozen=True)
class EGUConstants:
    n: int
    gate_lo: int
    gate_shift: int
    gate_table: torch.Tensor
    bias_u: torch.Tensor
    bias_z: torch.Tensor
    vth: torch.Tensor
    event_shift: int
    limit: int = STATE_MAX       # ±(2^(state_bits − 1) − 1): where c saturates

    @classmethod
    def of(cls, p: EGU) -> "EGUConstants":
        return cls(int(p.n), int(p.gate_lo), int(p.gate_shift), _as_long(p.gate_table).reshape(-1),
                   _as_long(p.bias_u).reshape(-1), _as_long(p.bias_z).reshape(-1),
                   _as_long(p.vth).reshape(-1), int(p.event_shift), state_limit(p))


def gate_and_candidate(a: torch.Tensor, k: EGUConstants) -> tuple[torch.Tensor, torch.Tensor]:
    """``(g, z)`` from the synapse's ``a (..., 2n)``: ``g = σ(a[:n] + bias_u)`` ∈ [0, 4096],
    ``z = (a[n:] << 6) + bias_z`` (state units), int64 ``(..., n)`` each."""
    n = k.n
    g = pwl(a[..., :n] + k.bias_u, k.gate_lo, k.gate_shift, k.gate_table)
    return g, (a[..., n:] << ACT_SHIFT) + k.bias_z


def egu_step(a: torch.Tensor, c: torch.Tensor, e: torch.Tensor, k: EGUConstants):
    """One EGU step: ``a (B, 2n)``, state ``c``, ``e`` ``(B, n)`` int64 → ``(s, c', e')``."""
    g, z = gate_and_candidate(a, k)
    c = (((g * c + (GATE_ONE - g) * z + HALF) >> GATE_SHIFT) - e).clamp_(-k.limit, k.limit)
    e = torch.where(c >= k.vth, c, torch.zeros_like(c))
    s = e >> k.event_shift
    return s, c, e


def _run(program, name, node, a, state, consts, record, recurrent):
    """The chunk ``a (n, B, 2n)``: the gates and candidates depend on the input only, so
    they are computed for every step at once; the state recursion runs compiled
    (:func:`eevact.sim.kernels.egu_chunk`), the same integers as :func:`egu_step`."""
    from eevact.sim.kernels import egu_chunk

    k = consts
    c, e = state
    a = a.to(torch.int64)
    steps, batch, n = a.shape[0], c.shape[0], k.n
    g, z = (x.contiguous() for x in gate_and_candidate(a, k))
    c, e = c.reshape(-1).clone(), e.reshape(-1).clone()
    c_all = torch.empty((steps, batch, n), dtype=torch.int64)
    e_all = torch.empty_like(c_all)
    egu_chunk(g.reshape(steps, -1).numpy(), z.reshape(steps, -1).numpy(),
              k.vth.repeat(batch).numpy(), c.numpy(), e.numpy(),
              c_all.reshape(steps, -1).numpy(), e_all.reshape(steps, -1).numpy(), k.limit)
    s = e_all >> k.event_shift
    return s, {"c": c_all, "e": e_all, "s": s}, (c.reshape(batch, n), e.reshape(batch, n))


def _torch_run(program, name, node, a, state, consts, record, recurrent):
    """:func:`egu_step` one step at a time (any device)."""
    c, e = state
    a = a.to(torch.int64)
    c_all = torch.empty((a.shape[0], *c.shape), dtype=torch.int64, device=a.device)
    e_all, s_all = torch.empty_like(c_all), torch.empty_like(c_all)
    for t in range(a.shape[0]):
        s_all[t], c, e = egu_step(a[t], c, e, consts)
        c_all[t], e_all[t] = c, e
    return s_all, {"c": c_all, "e": e_all, "s": s_all}, (c, e)


def initial_state(node, batch: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``(c, e)`` before the first step, ``(B, n)`` int64 each: ``c = c_init`` (a scalar or
    one per unit), ``e = 0``. The EGRU's state is the same pair."""
    n = int(node.n)
    c = torch.broadcast_to(_as_long(node.c_init).reshape(-1), (batch, n)).clone()
    return c, torch.zeros((batch, n), dtype=torch.int64)


def _observe(name, node, a, rec, before, valid, counts, t0=0):
    """``c_saturations``: the blend minus ``e`` before its clip beyond ``±limit``."""
    k = EGUConstants.of(node)
    limit = k.limit
    c_prev, e_prev = counting.previous(rec["c"], before[0]), counting.previous(rec["e"], before[1])
    counts.setdefault("c_saturations", 0)
    g, z = gate_and_candidate(a, k)
    # a convex blend of c and z, rounded, minus e: |blend| ≤ max(|c|, |z|) + 1 + |e|
    if max(counting.peak(c_prev), counting.peak(z)) + 1 + counting.peak(e_prev) > limit:
        blend = ((g * c_prev + (GATE_ONE - g) * z + HALF) >> GATE_SHIFT) - e_prev
        counting.count(counts, "c_saturations", blend.abs() > limit, valid)
    return rec["c"][-1].clone(), rec["e"][-1].clone()


register_rule(EGU, NeuronRule(prepare=lambda program, name, node: EGUConstants.of(node),
                              zeros=initial_state, run=_run, output_bound=STATE_MAX,
                              binary_output=False, torch_run=_torch_run, observe=_observe))
