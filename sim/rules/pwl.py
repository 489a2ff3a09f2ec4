"""The piecewise-linear function of :data:`eevact.quantize.ir.PWL_RULE` in torch (int64,
vectorised); its numpy twin is :mod:`eevact.deploy.pwl`.

With ``lo`` (the first knot), ``shift`` (knots every ``2^shift``) and ``table`` (``K + 1``
values at the knots ``lo + k·2^shift``)::

    r = x − lo;   k = r >> shift  (floor)
    f = table[0]                                     where k < 0
    f = table[K]                                     where k ≥ K
    f = table[k] + ((table[k+1] − table[k])·(r − (k << shift))) >> shift   otherwise (floor)

Widths: ``x`` is int64 (an int32 synaptic sum plus a 24-bit bias), ``r − (k << shift)`` is
in ``[0, 2^shift)`` (``shift ≤ 23``), a table step ``Δ`` is at most 25 bits signed, so the
product stays below 2⁴⁸. Outside the table the fraction is clamped before the product (the
``where`` discards that value anyway), so no intermediate can overflow int64.
"""
from __future__ import annotations

import torch


def pwl(x: torch.Tensor, lo: int, shift: int, table: torch.Tensor) -> torch.Tensor:
    """``f(x)`` of :data:`~eevact.quantize.ir.PWL_RULE`; ``x`` int64 of any shape, ``table``
    int64 ``(K + 1,)`` with ``K ≥ 1``. Returns int64 of ``x``'s shape."""
    x = x.to(torch.int64)
    table = table.to(torch.int64)
    K = int(table.numel()) - 1
    r = x - int(lo)
    k = r >> int(shift)
    kc = k.clamp(0, K - 1)
    frac = (r - (kc << int(shift))).clamp_(0, (1 << int(shift)) - 1)
    left = table[kc]
    f = left + (((table[kc + 1] - left) * frac) >> int(shift))
    f = torch.where(k < 0, table[0], f)
    return torch.where(k >= K, table[K], f)
