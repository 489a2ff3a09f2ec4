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
recorded payloads, reports the same ``h`` at every step. int64 throughout.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from eevact.quantize.ir import EGRU, GATE_ONE, GATE_SHIFT, STATE_MAX
from eevact.sim.reference import NeuronRule, _as_long, register_rule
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

    @classmethod
    def of(cls, p: EGRU) -> "EGRUConstants":
        vec = lambda x: _as_long(x).reshape(-1)  # noqa: E731
        return cls(int(p.n), int(p.gate_lo), int(p.gate_shift), vec(p.gate_table),
                   int(p.tanh_lo), int(p.tanh_shift), vec(p.tanh_table), vec(p.bias_u),
                   vec(p.bias_r), vec(p.bias_z), vec(p.bias_hz), vec(p.vth), int(p.event_shift))


def egru_step(a: torch.Tensor, h: torch.Tensor, c: torch.Tensor, k: EGRUConstants):
    """One EGRU step: ``a``, ``h`` ``(B, 3n)``, state ``c`` ``(B, n)`` int64 → ``(s, c', e')``."""
    n = k.n
    g_u = pwl(a[:, :n] + h[:, :n] + k.bias_u, k.gate_lo, k.gate_shift, k.gate_table)
    g_r = pwl(a[:, n:2 * n] + h[:, n:2 * n] + k.bias_r, k.gate_lo, k.gate_shift, k.gate_table)
    reset = (g_r * (h[:, 2 * n:] + k.bias_hz) + HALF) >> GATE_SHIFT
    z = pwl(a[:, 2 * n:] + k.bias_z + reset, k.tanh_lo, k.tanh_shift, k.tanh_table)
    c_hat = ((g_u * c + (GATE_ONE - g_u) * z + HALF) >> GATE_SHIFT).clamp_(-STATE_MAX, STATE_MAX)
    fired = c_hat >= k.vth
    e = torch.where(fired, c_hat, torch.zeros_like(c_hat))
    c = torch.where(fired, c_hat - k.vth, c_hat)
    return e >> k.event_shift, c, e


def _run(program, name, node, a, state, consts, record, recurrent):
    c, e = state
    n_steps = a.shape[0]
    out = {v: torch.empty((n_steps, *c.shape), dtype=torch.int64) for v in ("c", "e", "s")}
    zero_h = torch.zeros((c.shape[0], 3 * consts.n), dtype=torch.int64)
    for t in range(n_steps):
        s_prev = e >> consts.event_shift
        h = zero_h if recurrent is None else recurrent.frames(s_prev)
        s, c, e = egru_step(a[t].to(torch.int64), h, c, consts)
        out["c"][t], out["e"][t], out["s"][t] = c, e, s
    return out["s"], out, (c, e)


def _zeros(node, batch):
    z = torch.zeros((batch, int(node.n)), dtype=torch.int64)
    return z, z.clone()


register_rule(EGRU, NeuronRule(prepare=lambda program, name, node: EGRUConstants.of(node),
                               zeros=_zeros, run=_run, output_bound=STATE_MAX,
                               binary_output=False))
