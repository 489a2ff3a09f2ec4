"""Float gated fusion layers (EGU, EGRU) → integer nodes, and the graded readout after them.

Called by :func:`eevact.quantize.convert.quantize_model` for ``fusion_unit = "egu"`` /
``"egru"``. Notation: ``W_hi = 2^(B−1) − 1`` the largest mantissa, ``P(|W|)`` the
``weight_percentile``-th percentile of ``|W|``, ``rint`` numpy's half-to-even rounding.

**EGU** (``fusion.dense`` 2H × N, binary spikes in, ``weight_exp = 0``, then ``fusion.egu``).
Rows ``[0, H)`` (update gate) in gate units ``s_g = W_hi/P(|W_u|)``: ``W_int = rint(W_u·s_g)``,
``bias_u = rint(b_u·s_g)``. Rows ``[H, 2H)`` (candidate) in state scale
``s_c = 64·W_hi/P(|W_z|)``: ``W_int = rint(W_z·s_c/64)`` (the EGU adds ``a << 6``),
``bias_z = rint(b_z·s_c)``, ``vth = rint(ϑ·s_c)``. The sigmoid: 32 segments over about
[−8, 8] in float, ``gate_shift = max(0, round(log2(s_g/2)))``, ``gate_lo = −16·2^gate_shift``,
``gate_table[k] = rint(σ((gate_lo + k·2^gate_shift)/s_g)·4096)``. Events are bounded by the
state clip, ``0 ≤ e ≤ 2²³ − 1``.

**EGRU** (``fusion.dense`` 3H × N, ``fusion.egru``, ``fusion.recurrent`` 3H × H on a recurrent
edge). Fixed state scale ``S = 2^16``: ``|c| ≤ 1`` in float (a convex blend of itself and
tanh ∈ [−1, 1], and the reset only lowers a positive state), and in integers
``|c| ≤ max|tanh_table| ≤ S`` by the same induction (the +2048 rounding cannot leave the
hull: ``(4096·S + 2048) >> 12 = S``), so events and payloads are bounded by ``S``.
Input rows u, r in one gate scale ``s_g = W_hi/P(|W_ur|)`` (they share the sigmoid table),
z rows in ``s_z = W_hi/P(|W_z|)``; tanh table in state units over about [−4, 4] with 32
segments: ``tanh_shift = max(0, round(log2(s_z/4)))``, ``tanh_lo = −16·2^tanh_shift``,
``tanh_table[k] = rint(tanh((tanh_lo + k·2^tanh_shift)/s_z)·S)``. Biases
``bias_u = rint((b_u + bR_u)·s_g)``, ``bias_r`` likewise, ``bias_z = rint(b_z·s_z)``,
``bias_hz = rint(bR_z·s_z)``, ``vth = rint(ϑ·S)``. The recurrent Dense reads payloads
``p = e >> es ≈ e_float·S/2^es`` and must deliver pre-activations in the input rows' units:
``R_int = rint(R·s_row·2^(es + k_R)/S)`` (``s_row = s_g`` for u, r rows, ``s_z`` for z rows),
``weight_exp = −k_R``, one ``k_R`` for the matrix, the largest whose largest mantissa is
still ``≤ W_hi``. Only ``es + k_R`` enters ``R_int``, so the mantissas do not depend on ``es``.

**Graded readout** (``readout.dense`` reading payloads ``p ≈ e_float·s_e/2^es``, ``s_e`` =
``s_c`` or ``S``): ``num_message_bits`` = the payload's width,
``k = floor(log2(s_e/2^es))``, ``weight_exp = −k``,
``s_ro = 64·W_hi·(s_e/2^es)/(P(|W(1−α)|)·2^k)``,
``W_int = rint(W·(1−α)·s_ro·2^k·2^es/(64·s_e)) = rint(W·(1−α)·W_hi/P)``: again independent
of ``es``. Bias ``rint(b·(1−α)·s_ro)``, trigger levels from ``s_ro``.

**event_shift**: Lava's graded Dense computes ``weights.dot(s_in)`` in int32, with a
mixed-sign matrix stored as ``2m``; so a graded Dense cannot wrap when
``max_i Σ_j |2·W_int[i,j]| · p_max < 2³¹`` with ``p_max = e_max >> es``. Since the mantissas
do not depend on ``es``, ``es`` is the smallest shift for which this holds for every graded
Dense reading the unit (readout; for the EGRU also the recurrent one): a proof from the
weights and the rule's bound on ``e``, not a measurement.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from eevact.errors import InputError
from eevact.quantize.ir import (ACT_SHIFT, EGRU, EGU, GATE_ONE, STATE_MAX, VTH_BITS, VTH_SHIFT,
                                Dense, LIReadout)

#: Segments of the sigmoid and tanh tables.
SEGMENTS = 32
#: The EGRU's fixed state scale: 1.0 in float is 2^16 state units.
EGRU_STATE_SCALE = 1 << 16
INT32_LIMIT = 1 << 31


def _scale(weights: np.ndarray, percentile: float, w_hi: int) -> float:
    """``W_hi / P(|W|)`` (mantissa units per float unit); 1.0 for all-zero weights."""
    ref = float(np.percentile(np.abs(weights), percentile)) if weights.size else 0.0
    return 1.0 if ref == 0.0 else w_hi / ref


def _mantissas(values: np.ndarray, factor: float, w_lo: int, w_hi: int) -> tuple[np.ndarray, int]:
    raw = np.rint(np.asarray(values, np.float64) * factor)
    clipped = int(np.count_nonzero((raw < w_lo) | (raw > w_hi)))
    return np.clip(raw, w_lo, w_hi).astype(np.int64), clipped


def _state(values: np.ndarray, lo: int | None = None, hi: int = STATE_MAX) -> tuple[np.ndarray, int]:
    """``rint(values)`` clipped to ``[lo, hi]`` (``lo`` default ``−hi``), and how many clipped."""
    lo = -hi if lo is None else lo
    raw = np.rint(np.asarray(values, np.float64))
    saturated = int(np.count_nonzero((raw < lo) | (raw > hi)))
    return np.clip(raw, lo, hi).astype(np.int64), saturated


def pwl_table(fn, scale: float, half_range: float, out_scale: float) -> tuple[int, int, np.ndarray]:
    """``(lo, shift, table)`` of a 32-segment table of ``out_scale·fn(x/scale)`` over about
    ``[−half_range, half_range]`` in float: knots every ``2^shift ≈ scale·2·half_range/32``."""
    shift = max(0, int(round(math.log2(scale * 2 * half_range / SEGMENTS))))
    lo = -(SEGMENTS // 2) << shift
    knots = lo + (np.arange(SEGMENTS + 1, dtype=np.int64) << shift)
    return int(lo), int(shift), np.rint(fn(knots / scale) * out_scale).astype(np.int64)


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


def smallest_event_shift(weights: list[np.ndarray], event_max: int) -> int:
    """The smallest ``es`` with ``Σ_j |2·W[i,j]|·(event_max >> es) < 2³¹`` for every row of
    every graded Dense ``W`` that reads the payloads."""
    row = max((int(np.abs(2 * np.asarray(w, np.int64)).sum(axis=1).max(initial=0)) for w in weights),
              default=0)
    es = 0
    while row * (int(event_max) >> es) >= INT32_LIMIT:
        es += 1
    return es


def payload_bits(event_max: int, event_shift: int) -> int:
    """Bits of the (non-negative) payload ``e >> event_shift`` with ``0 ≤ e ≤ event_max``."""
    return max(1, (int(event_max) >> int(event_shift)).bit_length())


@dataclass
class GatedFusion:
    """A quantized gated fusion layer before its event_shift is fixed."""
    dense: Dense                 # fusion.dense
    unit: object                 # EGU or EGRU node (event_shift set by finish())
    recurrent_weight: np.ndarray | None   # EGRU: R_int (3H, H); None for the EGU
    recurrent_k: int             # EGRU: es + k_R (the exponent sum that R_int was made for)
    event_scale: float           # s_e: e_int ≈ s_e·e_float
    event_max: int               # proven bound on e_int
    details: dict
    weights_total: int
    weights_clipped: int
    biases_total: int
    biases_saturated: int
    weight_errors: tuple[float, float] = (0.0, 0.0)   # relative to each part's largest |W|: max, mean


def _errors(parts) -> tuple[float, float]:
    """``|W_int/factor − W| / max|W|`` per part ``(W_int, factor, W)``: (max, mean) over all."""
    errs = []
    for w_int, factor, w in parts:
        ref = float(np.abs(w).max(initial=0.0)) or 1.0
        errs.append((np.abs(w_int / factor - w) / ref).reshape(-1))
    e = np.concatenate(errs) if errs else np.zeros(1)
    return float(e.max(initial=0.0)), float(e.mean()) if e.size else 0.0


def egru_state_scale(state_bits: int = 24) -> int:
    """The EGRU's state scale ``S``: 2^16 (1.0 in float), or ``2^(state_bits − 2)`` when a
    narrower state could not hold ``±S`` (``|c| ≤ S``)."""
    return min(EGRU_STATE_SCALE, 1 << (int(state_bits) - 2))


def quantize_egu(module, percentile: float, w_lo: int, w_hi: int, limit: int = STATE_MAX) -> GatedFusion:
    """The EGU fusion layer (``train.gated.EGU``: ``linear`` N→2H, ``threshold``)."""
    H = int(module.hidden)
    W = module.linear.weight.detach().double().numpy()
    b = module.linear.bias.detach().double().numpy()
    theta = module.threshold.detach().double().numpy()
    s_g = _scale(W[:H], percentile, w_hi)
    s_c = (1 << ACT_SHIFT) * _scale(W[H:], percentile, w_hi)
    wu, cu = _mantissas(W[:H], s_g, w_lo, w_hi)
    wz, cz = _mantissas(W[H:], s_c / (1 << ACT_SHIFT), w_lo, w_hi)
    bias_u, su = _state(b[:H] * s_g)
    bias_z, sz = _state(b[H:] * s_c, hi=limit)
    vth, sv = _state(theta * s_c, lo=0, hi=limit)
    gate_lo, gate_shift, gate_table = pwl_table(sigmoid, s_g, 8.0, GATE_ONE)
    unit = EGU(H, gate_lo=gate_lo, gate_shift=gate_shift, gate_table=gate_table,
               bias_u=bias_u, bias_z=bias_z, vth=vth, event_shift=0)
    return GatedFusion(Dense(weight=np.concatenate([wu, wz]), weight_exp=0, num_message_bits=0),
                       unit, None, 0, s_c, limit,
                       {"gate_scale": s_g, "state_scale": s_c}, int(W.size), cu + cz,
                       3 * H, su + sz + sv,
                       _errors([(wu, s_g, W[:H]), (wz, s_c / (1 << ACT_SHIFT), W[H:])]))


def quantize_egru(module, percentile: float, w_lo: int, w_hi: int,
                  state_bits: int = 24) -> GatedFusion:
    """The EGRU fusion layer (``train.gated.EGRU``: ``linear`` N→3H, ``recurrent`` H→3H)."""
    H = int(module.hidden)
    S = egru_state_scale(state_bits)
    W = module.linear.weight.detach().double().numpy()
    b = module.linear.bias.detach().double().numpy()
    R = module.recurrent.weight.detach().double().numpy()
    bR = module.recurrent.bias.detach().double().numpy()
    theta = module.threshold.detach().double().numpy()
    s_g = _scale(W[:2 * H], percentile, w_hi)
    s_z = _scale(W[2 * H:], percentile, w_hi)
    wur, c1 = _mantissas(W[:2 * H], s_g, w_lo, w_hi)
    wz, c2 = _mantissas(W[2 * H:], s_z, w_lo, w_hi)
    row_scale = np.concatenate([np.full(2 * H, s_g), np.full(H, s_z)])[:, None]
    # R_int = rint(R·s_row·2^k/S) with k = es + k_R the largest keeping max|R_int| ≤ W_hi
    peak = float(np.abs(R * row_scale).max(initial=0.0))
    k = 0 if peak == 0.0 else int(math.floor(math.log2(w_hi * S / peak)))
    while peak and np.rint(peak * 2.0 ** k / S) > w_hi:
        k -= 1
    r_int, c3 = _mantissas(R * row_scale * 2.0 ** k / S, 1.0, w_lo, w_hi)
    bias_u, s1 = _state((b[:H] + bR[:H]) * s_g)
    bias_r, s2 = _state((b[H:2 * H] + bR[H:2 * H]) * s_g)
    bias_z, s3 = _state(b[2 * H:] * s_z)
    bias_hz, s4 = _state(bR[2 * H:] * s_z)
    vth, s5 = _state(theta * S, lo=0, hi=(1 << (int(state_bits) - 1)) - 1)
    gate_lo, gate_shift, gate_table = pwl_table(sigmoid, s_g, 8.0, GATE_ONE)
    tanh_lo, tanh_shift, tanh_table = pwl_table(np.tanh, s_z, 4.0, S)
    unit = EGRU(H, gate_lo=gate_lo, gate_shift=gate_shift, gate_table=gate_table,
                tanh_lo=tanh_lo, tanh_shift=tanh_shift, tanh_table=tanh_table,
                bias_u=bias_u, bias_r=bias_r, bias_z=bias_z, bias_hz=bias_hz, vth=vth,
                event_shift=0)
    return GatedFusion(Dense(weight=np.concatenate([wur, wz]), weight_exp=0, num_message_bits=0),
                       unit, r_int, k, float(S), int(np.abs(tanh_table).max()),
                       {"gate_scale": s_g, "candidate_scale": s_z, "state_scale": float(S)},
                       int(W.size + R.size), c1 + c2 + c3, 5 * H, s1 + s2 + s3 + s4 + s5,
                       _errors([(wur, s_g, W[:2 * H]), (wz, s_z, W[2 * H:]),
                                (r_int, row_scale * 2.0 ** k / S, R)]))


def readout_mantissas(weight: np.ndarray, alpha: np.ndarray, percentile: float,
                      w_lo: int, w_hi: int) -> tuple[np.ndarray, int, float]:
    """``W_int = rint(W·(1−α)·W_hi/P)`` of the graded readout → ``(W_int, clipped, P)``."""
    w_eff = weight * (1.0 - alpha)[:, None]
    ref = float(np.percentile(np.abs(w_eff), percentile)) if w_eff.size else 0.0
    ref = ref or 1.0
    w_int, clipped = _mantissas(w_eff, w_hi / ref, w_lo, w_hi)
    return w_int, clipped, ref


def graded_readout_scale(event_scale: float, event_shift: int, ref: float, w_hi: int) -> tuple[float, int]:
    """``(s_ro, k)``: ``k = floor(log2(s_e/2^es))``, ``s_ro = 64·W_hi·(s_e/2^es)/(P·2^k)``."""
    payload_scale = event_scale / 2.0 ** event_shift
    k = int(math.floor(math.log2(payload_scale)))
    if not -23 <= -k <= 23:
        raise InputError(f"readout after the gated layer: weight_exp {-k} outside [-23, 23]")
    return (1 << ACT_SHIFT) * w_hi * payload_scale / (ref * 2.0 ** k), k


def finish(fusion: GatedFusion, readout_weight: np.ndarray) -> tuple[int, Dense | None]:
    """Fixes the event_shift (smallest free of int32 overflow in every graded Dense reading the
    unit) and, for the EGRU, builds the recurrent Dense. Returns ``(es, recurrent Dense)``."""
    weights = [readout_weight] + ([fusion.recurrent_weight] if fusion.recurrent_weight is not None else [])
    es = smallest_event_shift(weights, fusion.event_max)
    fusion.unit.event_shift = es
    if fusion.recurrent_weight is None:
        return es, None
    k_r = fusion.recurrent_k - es
    if not -23 <= -k_r <= 23:
        raise InputError(f"fusion.recurrent: weight_exp {-k_r} outside [-23, 23]")
    return es, Dense(weight=fusion.recurrent_weight, weight_exp=-k_r,
                     num_message_bits=payload_bits(fusion.event_max, es))


def int32_margin(weight: np.ndarray, event_max: int, event_shift: int) -> int:
    """``max_i Σ_j |2·W[i,j]|·(event_max >> es)``: below 2³¹ means no wrap is possible."""
    return int(np.abs(2 * np.asarray(weight, np.int64)).sum(axis=1).max(initial=0)) * \
        (int(event_max) >> int(event_shift))


def readout_node(w_int, bias, alpha, s_ro: float, dv, early, mean, trigger_level,
                 limit: int = STATE_MAX):
    raw = np.rint(bias * (1.0 - alpha) * s_ro)
    saturated = int(np.count_nonzero(np.abs(raw) > limit))
    bias_int = np.clip(raw, -limit, limit).astype(np.int64)
    vth_early = trigger_level(early, s_ro, VTH_SHIFT, (1 << VTH_BITS) - 1, "early threshold")
    vth_mean = trigger_level(mean, s_ro, 0, STATE_MAX, "mean threshold")
    node = LIReadout(n_classes=int(w_int.shape[0]), dv=dv, bias=bias_int, vth_early=vth_early,
                     vth_mean=vth_mean, early_on=int(early is not None), mean_on=int(mean is not None))
    return node, bias_int, saturated
