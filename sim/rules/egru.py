"""The EGRU's integer rule in torch (IR :class:`eevact.quantize.ir.EGRU`), registered with
the reference; its numpy twin is :mod:`eevact.deploy.egru.models`.

Per step, with ``a`` (``3n``: update, reset, candidate) from the forward Dense, ``h``
(``3n``) from the recurrent Dense reading this unit's payloads of the previous step, ``σ``
and ``tanh`` piecewise-linear (:data:`~eevact.quantize.ir.PWL_RULE`)::

    g_u = σ(a_u + h_u + bias_u),   g_r = σ(a_r + h_r + bias_r)          ∈ [0, 4096]
    z   = tanh(a_z + bias_z + ((g_r·(h_z + bias_hz) + 2048) >> 12))     state units
    ĉ   = clip((g_u·c + (4096 − g_u)·z + 2048) >> 12, ±(2²³−1))
    o   = ĉ ≥ vth;   e' = ĉ where o, else 0;   c' = ĉ − vth where o, else ĉ
    s   = e' >> event_shift

``h`` is computed inside the time loop exactly as the recurrent Dense computes it
(``_DenseOp.frames`` of the previous step's payloads ``e >> event_shift``: int32 product,
mixed-sign doubling, floor shift, int32 port), so the Dense node, run afterwards on the
recorded payloads, reports the same ``h`` at every step. int64 throughout. The state
``(c, e)`` starts at ``(c_init, 0)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from eevact.quantize.ir import EGRU, GATE_ONE, GATE_SHIFT, STATE_MAX, state_limit
from eevact.sim import counting
from eevact.sim.reference import NeuronRule, _as_long, register_rule
from eevact.sim.rules.egu import initial_state
from eevact.sim.rules.pwl import pwl

HALF = 1 << (GATE_SHIFT - 1)


@dataclass(frozen=True)
class EGRUConstants:
    n: int
    gate_lo: int
    gate_shift: int
    gate_table: torch.Tensor
    tanh_lo: int
    tanh_shift: int
    tanh_table: torch.Tensor
    bias_u: torch.Tensor
    bias_r: torch.Tensor
    bias_z: torch.Tensor
    bias_hz: torch.Tensor
    vth: torch.Tensor
    event_shift: int
    limit: int = STATE_MAX       # ±(2^(state_bits − 1) − 1): where ĉ saturates

    @classmethod
    def of(cls, p: EGRU) -> "EGRUConstants":
        vec = lambda x: _as_long(x).reshape(-1)  # noqa: E731
        return cls(int(p.n), int(p.gate_lo), int(p.gate_shift), vec(p.gate_table),
                   int(p.tanh_lo), int(p.tanh_shift), vec(p.tanh_table), vec(p.bias_u),
                   vec(p.bias_r), vec(p.bias_z), vec(p.bias_hz), vec(p.vth), int(p.event_shift),
                   state_limit(p))


def gate_and_candidate(a: torch.Tensor, h: torch.Tensor, k: EGRUConstants
                       ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(g_u, z)`` from ``a``, ``h`` ``(B, 3n)``: the update gate ∈ [0, 4096] and the
    candidate (state units, through the reset gate and the tanh), int64 ``(B, n)`` each."""
    n = k.n
    g_u = pwl(a[:, :n] + h[:, :n] + k.bias_u, k.gate_lo, k.gate_shift, k.gate_table)
    g_r = pwl(a[:, n:2 * n] + h[:, n:2 * n] + k.bias_r, k.gate_lo, k.gate_shift, k.gate_table)
    reset = (g_r * (h[:, 2 * n:] + k.bias_hz) + HALF) >> GATE_SHIFT
    return g_u, pwl(a[:, 2 * n:] + k.bias_z + reset, k.tanh_lo, k.tanh_shift, k.tanh_table)


def egru_step(a: torch.Tensor, h: torch.Tensor, c: torch.Tensor, k: EGRUConstants):
    """One EGRU step: ``a``, ``h`` ``(B, 3n)``, state ``c`` ``(B, n)`` int64 → ``(s, c', e')``."""
    g_u, z = gate_and_candidate(a, h, k)
    c_hat = ((g_u * c + (GATE_ONE - g_u) * z + HALF) >> GATE_SHIFT).clamp_(-k.limit, k.limit)
    fired = c_hat >= k.vth
    e = torch.where(fired, c_hat, torch.zeros_like(c_hat))
    c = torch.where(fired, c_hat - k.vth, c_hat)
    return e >> k.event_shift, c, e


def _run(program, name, node, a, state, consts, record, recurrent):
    """The chunk ``a (n, B, 3n)``, one step at a time (the recurrence needs the last step's
    payloads): ``h = R·(e >> event_shift)`` with the recurrent Dense's own operator, then
    the cell compiled (:func:`eevact.sim.kernels.egru_cell`), the same integers as
    :func:`egru_step`."""
    from eevact.sim.kernels import egru_cell

    k = consts
    c, e = state
    a = a.to(torch.int64)
    steps, batch, n = a.shape[0], c.shape[0], k.n
    x_u = (a[..., :n] + k.bias_u).contiguous()
    x_r = (a[..., n:2 * n] + k.bias_r).contiguous()
    x_z = (a[..., 2 * n:] + k.bias_z).contiguous()
    bias_hz, vth = k.bias_hz.repeat(batch).numpy(), k.vth.repeat(batch).numpy()
    gate, tanh = k.gate_table.contiguous().numpy(), k.tanh_table.contiguous().numpy()
    c = c.reshape(-1).clone()
    c_all = torch.empty((steps, batch, n), dtype=torch.int64)
    e_all = torch.empty_like(c_all)
    zero_h = torch.zeros((batch, 3 * n), dtype=torch.int64)
    for t in range(steps):
        h = zero_h if recurrent is None else recurrent.frames(e >> k.event_shift)
        h_u, h_r, h_z = h[:, :n], h[:, n:2 * n], h[:, 2 * n:]
        egru_cell((x_u[t] + h_u).reshape(-1).numpy(), (x_r[t] + h_r).reshape(-1).numpy(),
                  x_z[t].reshape(-1).numpy(), h_z.contiguous().reshape(-1).numpy(), bias_hz, vth,
                  k.gate_lo, k.gate_shift, gate, k.tanh_lo, k.tanh_shift, tanh, c.numpy(),
                  c_all[t].reshape(-1).numpy(), e_all[t].reshape(-1).numpy(), k.limit)
        e = e_all[t]
    s = e_all >> k.event_shift
    return s, {"c": c_all, "e": e_all, "s": s}, (c.reshape(batch, n), e.clone())


def _torch_run(program, name, node, a, state, consts, record, recurrent):
    """:func:`egru_step` one step at a time, the recurrent Dense in between (any device)."""
    k = consts
    c, e = state
    a = a.to(torch.int64)
    c_all = torch.empty((a.shape[0], *c.shape), dtype=torch.int64, device=a.device)
    e_all, s_all = torch.empty_like(c_all), torch.empty_like(c_all)
    zero_h = torch.zeros((c.shape[0], 3 * k.n), dtype=torch.int64, device=a.device)
    for t in range(a.shape[0]):
        h = zero_h if recurrent is None else recurrent.frames(e >> k.event_shift)
        s_all[t], c, e = egru_step(a[t], h, c, k)
        c_all[t], e_all[t] = c, e
    return s_all, {"c": c_all, "e": e_all, "s": s_all}, (c, e)


def _observe(name, node, a, rec, before, valid, counts, t0=0):
    """``c_saturations``: ``ĉ`` *at* ``±limit`` (``ĉ = e'`` where the unit fired, else
    ``c'``): the recurrent input is no part of the unit's trace, so this counts the clip's
    hits, not the values beyond it."""
    limit = state_limit(node)
    c_hat = torch.where(rec["e"] != 0, rec["e"], rec["c"])
    counting.count(counts, "c_saturations", c_hat.abs() >= limit, valid)
    return rec["c"][-1].clone(), rec["e"][-1].clone()


register_rule(EGRU, NeuronRule(prepare=lambda program, name, node: EGRUConstants.of(node),
                               zeros=initial_state, run=_run, output_bound=STATE_MAX,
                               binary_output=False, torch_run=_torch_run, observe=_observe))
