"""The piecewise-linear function of :data:`eevact.quantize.ir.PWL_RULE` in numpy (int64), for
the ProcessModels of the gated units; written side by side with its torch twin
``eevact.sim.rules.pwl`` (same names, same order of operations), not calling it.

    r = x − lo;   k = r >> shift  (floor)
    f = table[0]                                     where k < 0
    f = table[K]                                     where k ≥ K
    f = table[k] + ((table[k+1] − table[k])·(r − (k << shift))) >> shift   otherwise (floor)

On a neuron core the same integers come from the branch-free sum
``table[0] + Σ_k ((Δ_k·clamp(r − k·2^shift, 0, 2^shift)) >> shift)`` (K multiply-adds, no
table lookup, no division): every segment below ``k`` contributes its whole ``Δ``, the one
containing ``r`` its floored part, the ones above nothing.
"""
from __future__ import annotations

import numpy as np


def pwl(x: np.ndarray, lo: int, shift: int, table: np.ndarray) -> np.ndarray:
    """``f(x)``; ``x`` any integer array, ``table`` ``(K + 1,)``, ``K ≥ 1``. Returns int64."""
    x = np.asarray(x).astype(np.int64)
    table = np.asarray(table).astype(np.int64).reshape(-1)
    shift = int(shift)
    K = table.size - 1
    r = x - np.int64(lo)
    k = np.right_shift(r, shift)
    kc = np.clip(k, 0, K - 1)
    frac = np.clip(r - np.left_shift(kc, shift), 0, (1 << shift) - 1)
    left = table[kc]
    f = left + np.right_shift((table[kc + 1] - left) * frac, shift)
    f = np.where(k < 0, table[0], f)
    return np.where(k >= K, table[K], f)


def pwl_branch_free(x: np.ndarray, lo: int, shift: int, table: np.ndarray) -> np.ndarray:
    """The same integers as :func:`pwl` as ``table[0] + Σ_k ((Δ_k·clamp(r − k·2^shift, 0,
    2^shift)) >> shift)``: the form a neuron core computes without a lookup (tests check
    the two agree)."""
    x = np.asarray(x).astype(np.int64)
    table = np.asarray(table).astype(np.int64).reshape(-1)
    shift = int(shift)
    r = x - np.int64(lo)
    out = np.full(x.shape, table[0], dtype=np.int64)
    for k, delta in enumerate(np.diff(table)):
        part = np.clip(r - (np.int64(k) << shift), 0, 1 << shift)
        out += np.right_shift(delta * part, shift)
    return out
