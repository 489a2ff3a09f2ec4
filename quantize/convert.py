"""Float model → integer network: BN folding, per-layer scales, mantissas, decays, thresholds.

The float semantics matched (eval mode; ``docs/design.md``): a conv layer computes
``x = BN(Conv(s))``, the fusion layer ``x = Linear(s)``, and their PLIF neurons

    v' = α·v + (1 − α)·x,   s = (v' ≥ θ),   v = 0 where s;

the readout ``v_c = α_c·v_c + (1 − α_c)·(W e + b)_c``; the prediction is the argmax of the
mean membrane. The integer semantics are Lava's stock LIF (``eevact.quantize.ir.LIF``) with
``du = 4095``, so ``u = a << 6`` is this step's synaptic input and

    v = sign(v)·((|v|·(4096 − dv)) >> 12) + (a << 6) + (bias_mant << bias_exp),   s = v > vth << 6.

Matching the two with a state scale ``s_l`` per layer (``v_int ≈ s_l·v_float``)::

    W_int    = rint(W·(1 − α)·s_l / 64)          B-bit mantissa, [−2^(B−1), 2^(B−1)−1]
    bias     = rint((1 − α)·b·s_l)               = bias_mant << bias_exp (13-bit, 3-bit)
    vth      = rint(s_l·θ / 64)                  17-bit unsigned
    dv       = clip(rint((1 − α)·4096), 0, 4095) 12-bit;  du = 4095

where BN (running statistics) is folded first: ``W ← W·γ/√(σ²+ε)``,
``b ← β + (b_conv − μ)·γ/√(σ²+ε)``. Spikes are 0/1 in both domains, so each layer's scale is
independent of its predecessor's; the first conv sees graded event counts, which scale
identically (an integer count multiplies an integer weight).

Weight bits. ``B = weight_bits`` (2..8, default 8: Loihi 2's and Lava's 8-bit mantissa)
sets the signed mantissa range ``[W_lo, W_hi] = [−2^(B−1), 2^(B−1)−1]`` (B = 8: [−128, 127];
B = 4: [−8, 7]); Loihi 2 synapses can store fewer weight bits, which is what the
accuracy-vs-quantization report (``eevact report``) sweeps. ``B`` applies to every synapse
layer, the readout's ``readout.dense`` included: each is a synapse matrix in the same
memory. Only the mantissa range changes: the state (24 bits), the bias (13+3 bits), ``vth``
(17 bits) and the decays (12 bits) keep their widths, and the IR, the artifact and the Lava
graph still carry the mantissas as 8-bit values (a B-bit mantissa is one of them), so the
integer reference and Lava stay bit-exact at every ``B``. At ``B = 8`` every number is what
it was before the knob existed.

Scale choice. ``s_l = 64·W_hi / P(|W·(1 − α)|)`` (state units per float unit) with ``P``
the ``weight_percentile``-th percentile, so the largest (P = 100, the default) weight lands
exactly on ``W_hi`` (127 at 8 bits): the mantissa is the scarcest resource, and with the
maximum no weight is clipped, so there is no systematic error on the strongest synapses,
which in a spiking layer decide most spikes. A lower percentile trades clipping of the few
largest weights for finer steps on the rest; clipped weights are counted. The scale is
capped so ``vth`` fits 17 bits (``s_l ≤ 64·(2¹⁷−1)/θ``); when the cap binds the largest
mantissa is below ``W_hi`` and the report says so (fewer weight bits give a smaller scale,
so the cap binds less often). The readout has no threshold to cap; its trigger levels are
checked against their ranges instead. One scale per layer, not per channel: Lava's LIF
threshold is a scalar.

Dense layers use ``weight_exp = 0``: the B-bit mantissa, not the 24-bit state, limits the
precision, so a positive exponent would only coarsen the mantissa, and a negative one floors
the weighted sum (an extra rounding per step) while the scale can carry the same factor
exactly. Conv layers have no exponent at all (Lava's Conv ignores ``weight_exp``).

adLIF layers (``neuron = "adlif"``) map onto the same Conv/Dense and an IR ``ADLIF`` node
(our own Lava Process) by :func:`quantize_adlif_layer`: BN folded as above, ``(1 − α_c)``
folded into each output channel's weights (α, β, a, b per channel, clamped to their ranges
as the float unit's forward pass clamps them), one state scale per layer chosen as above for
both states ``v`` and ``w``; ``docs/units.md``, "adLIF in integers", has the widths.

Rounding is numpy's ``rint`` (half to even) everywhere. ``>`` (Lava) versus ``≥`` (float) at
the threshold is a quantization decision; both integer interpreters agree on ``>``.
"""
from __future__ import annotations

import hashlib
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from eevact import __version__
from eevact.errors import InputError
from eevact.quantize.ir import (ACT_SHIFT, ADLIF as ADLIFNode, BIAS_EXP_BITS, BIAS_MANT_BITS,
                                DECAY_BITS, KA_BITS, KA_SHIFT, STATE_BITS, VTH_BITS, VTH_SHIFT,
                                WEIGHT_BITS, Concat, Conv, Dense, Flatten, Input, IntNetwork, LIF,
                                LIReadout)
from eevact.eventdata.events import Encoding
from eevact.train.network import ConvPLIF, DensePLIF, Readout, SequenceDropout, load_checkpoint
from eevact.train.gated import EGRU as GatedEGRU, EGU as GatedEGU
from eevact.train.neurons import ADLIF, LI, PLIF
from eevact.train.units import FLOAT_UNITS
from eevact.quantize import gated
from eevact.quantize.startup import cancel_startup
from eevact.quantize.widths import (WEIGHT_BITS_MIN, Widths, check_bits, checkpoint_widths,
                                    decay_mantissa, states_warning, threshold_mantissa)

W_MAX = 2 ** (WEIGHT_BITS - 1) - 1                  # 127: the largest mantissa at 8 bits
W_MIN = -(2 ** (WEIGHT_BITS - 1))                   # -128
DECAY_ONE = 2 ** DECAY_BITS                         # 4096 = a decay factor of 1
DV_MAX = DECAY_ONE - 1                              # 4095
VTH_MAX = 2 ** VTH_BITS - 1                         # 131071
STATE_MAX = 2 ** (STATE_BITS - 1) - 1               # 8388607
BIAS_MANT_MIN = -(2 ** (BIAS_MANT_BITS - 1))        # -4096
BIAS_MANT_MAX = 2 ** (BIAS_MANT_BITS - 1) - 1       # 4095
BIAS_EXP_MAX = 2 ** BIAS_EXP_BITS - 1               # 7
KA_MIN = -(2 ** (KA_BITS - 1))                      # -2048: adLIF coupling, units of 2**-15
KA_MAX = 2 ** (KA_BITS - 1) - 1                     # 2047
#: ``du = 4095`` makes Lava's current decay total: ``u`` is exactly this step's ``a << 6``.
DU_FULL = DECAY_ONE - 1
#: The largest |a| whose ``a << 6`` cannot wrap Lava's 24-bit current ``u``.
A_SAFE_MAX = STATE_MAX >> ACT_SHIFT


def weight_range(weight_bits: int = WEIGHT_BITS) -> tuple[int, int]:
    """The signed ``weight_bits``-bit mantissa range ``(−2^(b−1), 2^(b−1) − 1)``:
    8 → ``(−128, 127)``, 4 → ``(−8, 7)``, 2 → ``(−2, 1)``. InputError outside 2..8."""
    check_weight_bits(weight_bits)
    return -(1 << (weight_bits - 1)), (1 << (weight_bits - 1)) - 1


def check_weight_bits(weight_bits) -> int:
    """``weight_bits`` as an int in ``WEIGHT_BITS_MIN..WEIGHT_BITS`` (2..8), else InputError."""
    return check_bits(weight_bits, WEIGHT_BITS_MIN, WEIGHT_BITS, "weight bits")


@dataclass
class LayerReport:
    """How one layer quantized. Errors are in float units of the layer.

    ``weight_rel_error_*``: ``|W_int·64/s − W·(1−α)|`` over the layer's largest
    ``|W·(1−α)|``; ``threshold_rel_error``: ``|vth·64/s − θ| / θ``; ``bias_max_error``:
    largest ``|bias_int/s − (1−α)·b|``; ``alpha_max_error``: largest ``|(1 − dv/4096) − α|``.
    ``input_bound``: worst-case ``|a|`` per step (all inputs at their maximum with the
    weights' signs); above ``A_SAFE_MAX`` Lava's 24-bit ``u = a << 6`` could wrap.
    ``adlif``: an adLIF layer's own statistics (None for PLIF layers; see
    :func:`quantize_adlif_layer`).
    """
    synapse: str
    neuron: str
    scale: float
    weight_mantissa_max: int
    weights_total: int
    weights_clipped: int
    weight_rel_error_max: float
    weight_rel_error_mean: float
    biases_total: int
    biases_saturated: int
    bias_exp: int | None
    bias_max_error: float
    thresholds: dict[str, int]
    threshold_rel_error: float | None
    dv: list[int]
    alpha_max_error: float
    input_bound: int
    u_overflow_possible: bool
    scale_capped_by_threshold: bool = False
    adlif: dict | None = None
    #: Gated fusion layers and the graded readout after them: scales, event_shift, the
    #: proven int32 bound of each graded Dense (``eevact.quantize.gated``); None elsewhere.
    details: dict | None = None


@dataclass
class QuantReport:
    """Per-layer quantization statistics, keyed by layer name (``"common"``, ``"ventral.0"``,
    …, ``"fusion"``, ``"readout"``), human-readable warnings, and the ``weight_bits`` /
    ``weight_percentile`` the network was quantized with."""
    layers: dict[str, LayerReport] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    weight_bits: int = WEIGHT_BITS
    weight_percentile: float = 100.0
    widths: Widths = field(default_factory=Widths)

    @property
    def weights_clipped(self) -> int:
        return sum(r.weights_clipped for r in self.layers.values())

    @property
    def biases_saturated(self) -> int:
        return sum(r.biases_saturated for r in self.layers.values())

    def to_dict(self) -> dict:
        return {"layers": {k: asdict(v) for k, v in self.layers.items()},
                "weight_bits": int(self.weight_bits),
                "weight_percentile": float(self.weight_percentile),
                "widths": self.widths.to_dict(),
                "weights_clipped": self.weights_clipped,
                "biases_saturated": self.biases_saturated,
                "warnings": list(self.warnings)}


# --- folding -------------------------------------------------------------------------

def fold_batchnorm(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[np.ndarray, np.ndarray]:
    """``BN(Conv(s))`` in eval mode as one conv: returns ``(weight (out,in,kh,kw), bias (out,))``.

    ``k = γ/√(σ² + ε)``, ``W' = W·k[o]``, ``b' = β + (b_conv − μ)·k`` (float64).
    """
    if bn.running_mean is None or bn.running_var is None:
        raise InputError("batch norm without running statistics cannot be folded")
    mean = bn.running_mean.detach().double().numpy()
    var = bn.running_var.detach().double().numpy()
    gamma = bn.weight.detach().double().numpy() if bn.weight is not None else np.ones_like(mean)
    beta = bn.bias.detach().double().numpy() if bn.bias is not None else np.zeros_like(mean)
    k = gamma / np.sqrt(var + bn.eps)
    weight = conv.weight.detach().double().numpy() * k[:, None, None, None]
    conv_bias = conv.bias.detach().double().numpy() if conv.bias is not None else 0.0
    return weight, beta + (conv_bias - mean) * k


# --- integer pieces ------------------------------------------------------------------

def split_bias(values: np.ndarray) -> tuple[np.ndarray, int, int]:
    """``values ≈ mant << exp`` with one 3-bit exponent, as small as the mantissas allow.

    Returns ``(mant int64, exp, n_saturated)``; a value too large even for ``exp = 7`` is
    saturated to the 13-bit mantissa range and counted.
    """
    values = np.asarray(values, dtype=np.float64)
    for exp in range(BIAS_EXP_MAX + 1):
        mant = np.rint(values / 2 ** exp)
        if mant.size == 0 or (mant.min() >= BIAS_MANT_MIN and mant.max() <= BIAS_MANT_MAX):
            return mant.astype(np.int64), exp, 0
    saturated = int(np.count_nonzero((mant < BIAS_MANT_MIN) | (mant > BIAS_MANT_MAX)))
    return np.clip(mant, BIAS_MANT_MIN, BIAS_MANT_MAX).astype(np.int64), BIAS_EXP_MAX, saturated


def decay_of(alpha: np.ndarray, decay_bits: int = DECAY_BITS) -> np.ndarray:
    """``dv = clip(rint((1 − α)·4096), 0, 4095)`` (12-bit; Lava multiplies by 4096 − dv); with
    ``decay_bits`` D < 12 its D leading bits only (:func:`eevact.quantize.widths.decay_mantissa`)."""
    return decay_mantissa(1.0 - np.asarray(alpha, np.float64), decay_bits)


def weight_scale(weights: np.ndarray, percentile: float, weight_bits: int = WEIGHT_BITS) -> float:
    """The state scale that puts the ``percentile``-th |weight| on the largest mantissa.

    ``s = 64·W_hi / P(|W|)`` state units per float unit, ``W_hi = 2^(b−1) − 1`` for
    ``b = weight_bits`` (127 at 8 bits, 7 at 4). A weight enters the state as
    ``W_int << 6``, hence the factor 64. All-zero weights give ``inf`` (any scale is
    exact; the caller caps it).
    """
    w_hi = weight_range(weight_bits)[1]
    ref = float(np.percentile(np.abs(weights), percentile)) if weights.size else 0.0
    return math.inf if ref == 0.0 else (1 << ACT_SHIFT) * w_hi / ref


def spiking_scale(w_eff: np.ndarray, theta: float, percentile: float,
                  weight_bits: int = WEIGHT_BITS, exact_threshold: bool = True,
                  vth_max: int = VTH_MAX) -> tuple[float, bool]:
    """The state scale of a spiking layer (PLIF on the stock LIF, adLIF) and whether the
    threshold's width (17 bits, or ``vth_max``) capped it.

    ``s = 64·W_hi / P(|W·(1−α)|)`` (:func:`weight_scale`), capped so ``vth = s·θ/64`` fits 17
    bits; then, with ``exact_threshold``, lowered to the nearest scale at which ``s·θ`` is a
    multiple of 64, so that ``vth << 6`` *is* ``s·θ``: Lava compares against ``vth << 6``, so
    the threshold's resolution is 64 state units, and rounding ``s·θ/64`` moved the integer
    threshold by up to half of that (0.57 % of θ at the trained tiny PLIF's first layer,
    which then fired 1.1 % more than its float twin). The price is at most one step of
    the largest mantissa (127 → 126 when ``64/(s·θ)`` exceeds 0.4 %).
    """
    scale = weight_scale(w_eff, percentile, weight_bits)
    scale_cap = (1 << VTH_SHIFT) * vth_max / theta if theta > 0 else math.inf
    capped = scale > scale_cap
    scale = min(scale, scale_cap)
    if math.isinf(scale):  # all-zero weights and θ = 0: nothing to resolve, unit step
        return float(1 << ACT_SHIFT), capped
    if exact_threshold and theta > 0:
        steps = math.floor(scale * theta / (1 << VTH_SHIFT))
        if steps >= 1:
            scale = (1 << VTH_SHIFT) * steps / theta
    return scale, capped


def quantize_weights(weights: np.ndarray, scale: float,
                     weight_bits: int = WEIGHT_BITS) -> tuple[np.ndarray, int, float, float]:
    """``rint(W·s/64)`` clipped to the ``weight_bits``-bit range ``[−2^(b−1), 2^(b−1) − 1]``
    → ``(W_int int64, n_clipped, rel_err_max, rel_err_mean)`` (errors as in LayerReport)."""
    w_lo, w_hi = weight_range(weight_bits)
    raw = np.rint(weights * scale / (1 << ACT_SHIFT))
    clipped = int(np.count_nonzero((raw < w_lo) | (raw > w_hi)))
    w_int = np.clip(raw, w_lo, w_hi).astype(np.int64)
    ref = float(np.abs(weights).max()) if weights.size else 0.0
    if ref == 0.0:
        return w_int, clipped, 0.0, 0.0
    err = np.abs(w_int * (1 << ACT_SHIFT) / scale - weights) / ref
    return w_int, clipped, float(err.max()), float(err.mean())


def input_bound(w_int: np.ndarray, max_input: int) -> int:
    """Worst-case ``|a|`` of one step: per output, the larger of its positive and negative
    weight sums times the largest input value (inputs are non-negative)."""
    rows = w_int.reshape(w_int.shape[0], -1)
    pos = np.where(rows > 0, rows, 0).sum(axis=1)
    neg = -np.where(rows < 0, rows, 0).sum(axis=1)
    return int(np.maximum(pos, neg).max(initial=0)) * int(max_input)


def _layer_report(synapse: str, neuron: str, scale: float, w_int: np.ndarray,
                  weight_stats: tuple[int, float, float], max_input: int, bias_int: np.ndarray,
                  b_eff: np.ndarray, saturated: int, dv: np.ndarray, alpha, **specific) -> LayerReport:
    """The statistics every layer reports; ``specific`` holds the neuron type's own fields."""
    clipped, err_max, err_mean = weight_stats
    bound = input_bound(w_int, max_input)
    return LayerReport(
        synapse=synapse, neuron=neuron, scale=scale,
        weight_mantissa_max=int(np.abs(w_int).max(initial=0)),
        weights_total=int(w_int.size), weights_clipped=clipped,
        weight_rel_error_max=err_max, weight_rel_error_mean=err_mean,
        biases_total=int(np.size(bias_int)), biases_saturated=saturated,
        bias_max_error=float(np.abs(bias_int / scale - b_eff).max(initial=0.0)),
        dv=[int(d) for d in np.asarray(dv).reshape(-1)],
        alpha_max_error=float(np.abs((1.0 - np.asarray(dv) / DECAY_ONE) - alpha).max()),
        input_bound=bound, u_overflow_possible=bound > A_SAFE_MAX, **specific)


@dataclass
class _Quantized:
    weight: np.ndarray
    lif: LIF | ADLIFNode      # the layer's neuron node (an ADLIF node for adLIF layers)
    report: LayerReport


def quantize_plif_layer(weight: np.ndarray, bias: np.ndarray, alpha: float, theta: float, *,
                        synapse: str, neuron: str, shape: tuple[int, ...], max_input: int,
                        weight_percentile: float = 100.0, weight_bits: int = WEIGHT_BITS,
                        decay_bits: int = DECAY_BITS, vth_max: int = VTH_MAX) -> _Quantized:
    """One synapse + PLIF layer with folded float ``weight`` (out, ...) and ``bias`` (out,);
    mantissas of ``weight_bits`` bits, ``dv`` of ``decay_bits`` leading bits, ``vth`` at most
    ``vth_max`` (module docstring; :mod:`eevact.quantize.widths`)."""
    if not math.isfinite(theta) or theta < 0:
        raise InputError(f"layer {neuron}: threshold θ={theta} is not representable "
                         f"(Lava's vth is an unsigned integer)")
    if not 0.0 < alpha < 1.0:
        raise InputError(f"layer {neuron}: decay α={alpha} outside (0, 1)")
    w_eff = weight * (1.0 - alpha)
    b_eff = bias * (1.0 - alpha)
    scale, capped = spiking_scale(w_eff, theta, weight_percentile, weight_bits, vth_max=vth_max)
    w_int, clipped, err_max, err_mean = quantize_weights(w_eff, scale, weight_bits)
    bias_mant, bias_exp, saturated = split_bias(b_eff * scale)
    vth = int(np.clip(np.rint(scale * theta / (1 << VTH_SHIFT)), 0, vth_max))
    dv = int(decay_of(alpha, decay_bits))
    report = _layer_report(
        synapse, neuron, scale, w_int, (clipped, err_max, err_mean), max_input,
        bias_mant.astype(np.float64) * 2 ** bias_exp, b_eff, saturated, np.array([dv]), alpha,
        bias_exp=bias_exp, thresholds={"vth": vth},
        threshold_rel_error=(abs(vth * (1 << VTH_SHIFT) / scale - theta) / theta) if theta > 0 else None,
        scale_capped_by_threshold=capped)
    lif = LIF(shape=tuple(shape), du=DU_FULL, dv=dv, vth=vth, bias_mant=bias_mant, bias_exp=bias_exp)
    return _Quantized(w_int, lif, report)


def quantize_adlif_layer(weight: np.ndarray, bias: np.ndarray, alpha: np.ndarray, beta: np.ndarray,
                         a: np.ndarray, b: np.ndarray, theta: float, order: str, *, synapse: str,
                         neuron: str, shape: tuple[int, ...], max_input: int,
                         weight_percentile: float = 100.0,
                         weight_bits: int = WEIGHT_BITS, decay_bits: int = DECAY_BITS,
                         vth_max: int = VTH_MAX, state_limit: int = STATE_MAX) -> _Quantized:
    """One synapse + adLIF layer (IR :class:`~eevact.quantize.ir.ADLIF`) from folded float
    ``weight (out, ...)``, ``bias (out,)`` and the clamped per-channel ``α, β, a, b`` (out,).

    The float unit ``v̂ = α·v + (1−α)·(x − w)``, ``w' = β·w + (1−β)·(a·c + b·s)`` maps with
    one state scale ``s`` for the layer (``v_int ≈ s·v``, ``w_int ≈ s·w``)::

        W_int = rint(W·(1 − α_o)·s / 64)          (1 − α) folded into each output channel
        s     = 64·W_hi / P(|W·(1 − α)|)          as weight_scale, capped so vth fits 17 bits
        vth   = rint(s·θ / 64)                    17-bit
        dv    = rint((1 − α)·4096), dw = rint((1 − β)·4096)      12-bit, clipped to 4095
        ka    = rint((1 − β)·a·2¹⁵)               signed 12-bit, clipped (counted)
        kb    = rint((1 − β)·b·s)                 24-bit, saturated (counted)
        bias  = rint((1 − α)·b_bn·s)              24-bit, saturated (counted)
        same_step = 1 for order "sparch", 0 for "paper"

    One scale per layer (not per channel): the threshold is one scalar, and the adaptation
    ``w`` shares the membrane's units (``v̂`` subtracts ``(1−α)·w``). The report's ``adlif``
    holds ``dw``, ``ka``, ``kb``, their counts of clipped values and their largest errors in
    float units (``beta_max_error``: ``|(1 − dw/4096) − β|``; ``ka_max_error``:
    ``|ka/2¹⁵ − (1−β)·a|``; ``kb_max_error``: ``|kb/s − (1−β)·b|``), and
    ``input_wrap_possible``: the worst-case input reaches 2²³, where a Conv's 24-bit output
    would wrap (the adLIF's own ``a << 6`` is exact int64 arithmetic, no 24-bit current).
    """
    if not math.isfinite(theta) or theta < 0:
        raise InputError(f"layer {neuron}: threshold θ={theta} is not representable "
                         f"(the adLIF vth is an unsigned integer)")
    alpha, beta, a, b = (np.asarray(p, dtype=np.float64).reshape(-1) for p in (alpha, beta, a, b))
    n_out = weight.shape[0]
    for what, p in (("α", alpha), ("β", beta), ("a", a), ("b", b)):
        if p.size != n_out:
            raise InputError(f"layer {neuron}: {p.size} values of {what} for {n_out} channels")
        if not np.all(np.isfinite(p)):
            raise InputError(f"layer {neuron}: {what} is not finite")
    if np.any(alpha <= 0) or np.any(alpha >= 1) or np.any(beta <= 0) or np.any(beta >= 1):
        raise InputError(f"layer {neuron}: decays α, β outside (0, 1)")
    if order not in ("paper", "sparch"):
        raise InputError(f"layer {neuron}: adLIF order {order!r} has no integer mapping")
    w_eff = weight * (1.0 - alpha).reshape((n_out,) + (1,) * (weight.ndim - 1))
    b_eff = bias * (1.0 - alpha)
    scale, capped = spiking_scale(w_eff, theta, weight_percentile, weight_bits, vth_max=vth_max)
    w_int, clipped, err_max, err_mean = quantize_weights(w_eff, scale, weight_bits)
    raw_bias = np.rint(b_eff * scale)
    saturated = int(np.count_nonzero(np.abs(raw_bias) > state_limit))
    bias_int = np.clip(raw_bias, -state_limit, state_limit).astype(np.int64)
    vth = int(np.clip(np.rint(scale * theta / (1 << VTH_SHIFT)), 0, vth_max))
    dv, dw = decay_of(alpha, decay_bits), decay_of(beta, decay_bits)
    ka_float = (1.0 - beta) * a
    raw_ka = np.rint(ka_float * (1 << KA_SHIFT))
    ka_clipped = int(np.count_nonzero((raw_ka < KA_MIN) | (raw_ka > KA_MAX)))
    ka = np.clip(raw_ka, KA_MIN, KA_MAX).astype(np.int64)
    kb_float = (1.0 - beta) * b
    raw_kb = np.rint(kb_float * scale)
    kb_saturated = int(np.count_nonzero(np.abs(raw_kb) > state_limit))
    kb = np.clip(raw_kb, -state_limit, state_limit).astype(np.int64)
    report = _layer_report(
        synapse, neuron, scale, w_int, (clipped, err_max, err_mean), max_input, bias_int, b_eff,
        saturated, dv, alpha, bias_exp=None, thresholds={"vth": vth},
        threshold_rel_error=(abs(vth * (1 << VTH_SHIFT) / scale - theta) / theta) if theta > 0 else None,
        scale_capped_by_threshold=capped)
    report.u_overflow_possible = False  # no 24-bit current u: a << 6 enters v̂ in int64
    report.adlif = {
        "order": order, "same_step": int(order == "sparch"),
        "dw": [int(d) for d in dw],
        "beta_max_error": float(np.abs((1.0 - dw / DECAY_ONE) - beta).max()),
        "ka": [int(k) for k in ka], "ka_clipped": ka_clipped,
        "ka_max_error": float(np.abs(ka / (1 << KA_SHIFT) - ka_float).max()),
        "kb": [int(k) for k in kb], "kb_saturated": kb_saturated,
        "kb_max_error": float(np.abs(kb / scale - kb_float).max()),
        "input_wrap_possible": report.input_bound > STATE_MAX,
    }
    node = ADLIFNode(shape=tuple(int(d) for d in shape), dv=dv, dw=dw, ka=ka, kb=kb,
                     bias=bias_int, vth=vth, same_step=int(order == "sparch"))
    return _Quantized(w_int, node, report)


def _trigger_level(value: float | None, scale: float, shift: int, hi: int, what: str) -> int:
    """A user trigger level in float membrane units → ``rint(scale·value / 2**shift)``."""
    if value is None:
        return hi
    if not math.isfinite(value) or value < 0:
        raise InputError(f"{what} must be a finite number ≥ 0, got {value}")
    level = int(np.rint(scale * value / 2 ** shift))
    if level > hi:
        raise InputError(f"{what} {value} is above the largest representable readout level "
                         f"{hi * 2 ** shift / scale:.6g} (membrane scale {scale:.6g})")
    return level


def quantize_readout(weight: np.ndarray, bias: np.ndarray, alpha: np.ndarray, *, synapse: str,
                     neuron: str, early_threshold: float | None, mean_threshold: float | None,
                     weight_percentile: float = 100.0, weight_bits: int = WEIGHT_BITS,
                     decay_bits: int = DECAY_BITS,
                     state_limit: int = STATE_MAX) -> tuple[np.ndarray, LIReadout, LayerReport]:
    """The LI readout: one scale for all classes (so argmax is preserved), ``(1 − α_c)`` folded
    into each class's row, ``dv_c = rint((1 − α_c)·4096)``, bias in state units (24 bits),
    ``weight_bits``-bit weight mantissas like every other synapse layer."""
    if np.any(alpha <= 0) or np.any(alpha >= 1):
        raise InputError(f"layer {neuron}: decays α outside (0, 1)")
    w_eff = weight * (1.0 - alpha)[:, None]
    b_eff = bias * (1.0 - alpha)
    scale = weight_scale(w_eff, weight_percentile, weight_bits)
    if math.isinf(scale):
        scale = float(1 << ACT_SHIFT)
    w_int, clipped, err_max, err_mean = quantize_weights(w_eff, scale, weight_bits)
    raw_bias = np.rint(b_eff * scale)
    saturated = int(np.count_nonzero(np.abs(raw_bias) > state_limit))
    bias_int = np.clip(raw_bias, -state_limit, state_limit).astype(np.int64)
    dv = decay_of(alpha, decay_bits)
    vth_early = _trigger_level(early_threshold, scale, VTH_SHIFT, VTH_MAX, "early threshold")
    vth_mean = _trigger_level(mean_threshold, scale, 0, STATE_MAX, "mean threshold")
    report = _layer_report(
        synapse, neuron, scale, w_int, (clipped, err_max, err_mean), 1, bias_int, b_eff,
        saturated, dv, alpha, bias_exp=None,
        thresholds={"vth_early": vth_early, "vth_mean": vth_mean}, threshold_rel_error=None)
    node = LIReadout(n_classes=int(w_int.shape[0]), dv=dv, bias=bias_int,
                     vth_early=vth_early, vth_mean=vth_mean,
                     early_on=int(early_threshold is not None), mean_on=int(mean_threshold is not None))
    return w_int, node, report


# --- the model walk ------------------------------------------------------------------

def _check_children(module: nn.Module, name: str, allowed: dict[str, type]) -> None:
    """Every child must be one of the expected modules: anything else has no integer mapping."""
    for child_name, child in module.named_children():
        where = f"{name}.{child_name}"
        expected = allowed.get(child_name)
        if expected is None:
            raise InputError(f"layer {where} ({type(child).__name__}) has no integer mapping")
        if not isinstance(child, expected):
            raise InputError(f"layer {where} is a {type(child).__name__}, expected "
                             f"{expected.__name__}: no integer mapping")
    for child_name, expected in allowed.items():
        if expected is not SequenceDropout and not isinstance(getattr(module, child_name, None), expected):
            raise InputError(f"layer {name} lacks its {child_name} ({expected.__name__})")


@dataclass(frozen=True)
class NeuronQuantizer:
    """How a float unit's layer becomes IR nodes: its neuron node is ``<layer>.<suffix>``,
    and ``quantize(unit, layer, weight, bias, *, synapse, shape, max_input,
    weight_percentile, weight_bits, decay_bits, vth_max, state_limit) -> _Quantized`` gives
    the synapse's integer weights, the node and the layer's report from the unit module and
    the layer's folded float ``weight (out, ...)`` and ``bias (out,)`` (``vth_max``,
    ``state_limit``: the widths' bounds, :class:`_Builder`)."""
    suffix: str
    quantize: Callable


#: The quantizer of each float unit module (:mod:`eevact.train.units`): a unit without one
#: has no integer mapping, and ``quantize_model`` names it.
NEURON_QUANTIZERS: dict[type[nn.Module], NeuronQuantizer] = {}


def quantizes(module: type[nn.Module], suffix: str):
    """Decorator: registers the function as the :class:`NeuronQuantizer` of ``module``."""
    def register(quantize: Callable) -> Callable:
        NEURON_QUANTIZERS[module] = NeuronQuantizer(suffix, quantize)
        return quantize
    return register


def quantizable_neurons() -> tuple[str, ...]:
    """The float units (``NetworkConfig.neuron`` values) that have a quantizer."""
    return tuple(name for name, unit in FLOAT_UNITS.items() if unit.module in NEURON_QUANTIZERS)


def _neuron_child(block: nn.Module) -> str:
    """The child name of a spiking layer's neuron: its ``neuron_name`` where that names a
    unit with a quantizer, else ``"plif"`` (so a missing or foreign neuron is reported under
    ``.plif``, as before adLIF layers mapped)."""
    name = getattr(block, "neuron_name", "plif")
    return name if name in quantizable_neurons() else "plif"


def plif_params(plif: PLIF, name: str) -> tuple[float, float]:
    """``(α, θ)`` of a one-decay unit (PLIF, or a unit built like it), float64; InputError for
    a per-neuron decay or threshold, which Lava's stock LIF cannot hold."""
    alpha, theta = plif.alpha.detach().double(), plif.theta.detach().double()
    if alpha.numel() != 1 or theta.numel() != 1:
        raise InputError(f"layer {name}: per-neuron decay or threshold has no stock-LIF mapping "
                         f"(Lava's LIF has scalar dv and vth)")
    return float(alpha), float(theta)


@quantizes(PLIF, suffix="lif")
def _plif_layer(unit: PLIF, layer: str, weight, bias, *, state_limit: int, **common) -> _Quantized:
    """A PLIF layer on Lava's stock LIF (``state_limit`` is Lava's own 24 bits there)."""
    alpha, theta = plif_params(unit, f"{layer}.plif")
    return quantize_plif_layer(weight, bias, alpha, theta, neuron=f"{layer}.lif", **common)


@quantizes(ADLIF, suffix="adlif")
def _adlif_layer(unit: ADLIF, layer: str, weight, bias, **common) -> _Quantized:
    """An adLIF layer on our ADLIF Process, from its clamped per-channel parameters."""
    alpha, beta, a, b = (p.detach().double().numpy().reshape(-1) for p in unit.clamped(3))
    theta = unit.theta.detach().double()
    if theta.numel() != 1:
        raise InputError(f"layer {layer}.adlif: per-neuron threshold has no integer "
                         f"mapping (the adLIF vth is one scalar per layer)")
    return quantize_adlif_layer(weight, bias, alpha, beta, a, b, float(theta), unit.order,
                                neuron=f"{layer}.adlif", **common)


def _conv_geometry(conv: nn.Conv2d, name: str, in_shape: tuple[int, int, int]):
    """``(stride, padding, out_shape)`` of a mappable conv; InputError names what is not."""
    if conv.groups != 1:
        raise InputError(f"layer {name}: groups={conv.groups} is not supported (only 1)")
    if tuple(conv.dilation) != (1, 1):
        raise InputError(f"layer {name}: dilation={tuple(conv.dilation)} is not supported (only 1)")
    kh, kw = conv.kernel_size
    if kh % 2 == 0 or kw % 2 == 0:
        raise InputError(f"layer {name}: kernel {kh}x{kw} is not odd")
    if conv.padding_mode != "zeros":
        raise InputError(f"layer {name}: padding_mode {conv.padding_mode!r} is not supported (only zeros)")
    if isinstance(conv.padding, str):  # "same" is k//2 at stride 1, "valid" is 0
        padding = (kh // 2, kw // 2) if conv.padding == "same" else (0, 0)
    else:
        padding = tuple(int(p) for p in conv.padding)
    stride = tuple(int(s) for s in conv.stride)
    c, h, w = in_shape
    if conv.in_channels != c:
        raise InputError(f"layer {name}: expects {conv.in_channels} input channels, gets {c}")
    out_h = (h + 2 * padding[0] - kh) // stride[0] + 1
    out_w = (w + 2 * padding[1] - kw) // stride[1] + 1
    if out_h < 1 or out_w < 1:
        raise InputError(f"layer {name}: input {h}x{w} is too small for kernel {kh}x{kw}")
    return stride, padding, (conv.out_channels, out_h, out_w)


class _Builder:
    """Collects nodes, edges, scales and layer reports in graph order."""

    def __init__(self, widths: Widths):
        self.nodes: dict = {}
        self.edges: list[tuple[str, str]] = []
        self.scales: dict[str, float] = {}
        self.report = QuantReport(weight_bits=widths.weight_bits,
                                  weight_percentile=widths.weight_percentile, widths=widths)
        self.widths = widths
        self.weight_percentile = widths.weight_percentile
        #: where every state saturates, and the LIF's and adLIF's largest ``vth``: its
        #: threshold width, and ``vth << 6`` inside the state (:mod:`eevact.quantize.widths`)
        self.state_limit = (1 << (widths.state_bits - 1)) - 1
        self.vth_max = min(VTH_MAX if widths.threshold_bits is None else (1 << widths.threshold_bits) - 1,
                           self.state_limit >> VTH_SHIFT)
        self.recurrent_edges: list[tuple[str, str]] = []

    def add(self, name: str, node, source: str | None) -> str:
        self.nodes[name] = node
        if source is not None:
            self.edges.append((source, name))
        return name

    def conv_layer(self, block: nn.Module, name: str, source: str, in_shape, max_input: int):
        neuron_child = _neuron_child(block)
        _check_children(block, name, {"conv": nn.Conv2d, "bn": nn.BatchNorm2d,
                                      neuron_child: FLOAT_UNITS[neuron_child].module,
                                      "dropout": SequenceDropout})
        stride, padding, out_shape = _conv_geometry(block.conv, f"{name}.conv", in_shape)
        try:
            weight, bias = fold_batchnorm(block.conv, block.bn)
        except InputError as exc:
            raise InputError(f"layer {name}.bn: {exc}") from exc
        q, node_name = self._neuron(block, neuron_child, name, weight, bias, f"{name}.conv",
                                    out_shape, max_input)
        conv = Conv(weight=q.weight, stride=stride, padding=padding, in_shape=tuple(in_shape),
                    out_shape=out_shape)
        self.add(f"{name}.conv", conv, source)
        self._record(name, q.report)
        return self.add(node_name, q.lif, f"{name}.conv"), out_shape

    def dense_layer(self, block: nn.Module, name: str, source: str, in_features: int):
        neuron_child = _neuron_child(block)
        _check_children(block, name, {"linear": nn.Linear, neuron_child: FLOAT_UNITS[neuron_child].module,
                                      "dropout": SequenceDropout})
        linear = block.linear
        if linear.in_features != in_features:
            raise InputError(f"layer {name}.linear expects {linear.in_features} inputs, "
                             f"the streams give {in_features}")
        weight = linear.weight.detach().double().numpy()
        bias = (linear.bias.detach().double().numpy() if linear.bias is not None
                else np.zeros(linear.out_features))
        q, node_name = self._neuron(block, neuron_child, name, weight, bias, f"{name}.dense",
                                    (linear.out_features,), 1)
        self.add(f"{name}.dense", Dense(weight=q.weight, weight_exp=0, num_message_bits=0), source)
        self._record(name, q.report)
        return self.add(node_name, q.lif, f"{name}.dense"), linear.out_features

    def _neuron(self, block, neuron_child: str, name: str, weight, bias, synapse: str,
                shape, max_input: int) -> tuple[_Quantized, str]:
        """The layer's synapse weights and neuron node ``<name>.<suffix>``, by the unit's
        :class:`NeuronQuantizer` (a stock LIF ``<name>.lif`` for a PLIF, an ADLIF node
        ``<name>.adlif`` for an adLIF)."""
        unit = getattr(block, neuron_child)
        quantizer = NEURON_QUANTIZERS[type(unit)]
        q = quantizer.quantize(unit, name, weight, bias, synapse=synapse, shape=tuple(shape),
                               max_input=max_input, weight_percentile=self.weight_percentile,
                               weight_bits=self.widths.weight_bits_of(name),
                               decay_bits=self.widths.decay_bits, vth_max=self.vth_max,
                               state_limit=self.state_limit)
        return q, f"{name}.{quantizer.suffix}"

    def gated_layer(self, module: nn.Module, unit: str, source: str, in_features: int):
        """The EGU / EGRU fusion layer (:mod:`eevact.quantize.gated`): ``fusion.dense`` and the
        unit node now; its event_shift (and the EGRU's ``fusion.recurrent``) once the readout's
        weights are known (:meth:`graded_readout`). Returns ``(fusion, unit node name, H)``."""
        children = {"linear": nn.Linear, "dropout": SequenceDropout}
        if unit == "egru":
            children["recurrent"] = nn.Linear
        _check_children(module, "fusion", children)
        if module.linear.in_features != in_features:
            raise InputError(f"layer fusion.linear expects {module.linear.in_features} inputs, "
                             f"the streams give {in_features}")
        w_lo, w_hi = weight_range(self.widths.weight_bits_of("fusion"))
        if unit == "egu":
            fusion = gated.quantize_egu(module, self.weight_percentile, w_lo, w_hi, self.state_limit)
        else:
            fusion = gated.quantize_egru(module, self.weight_percentile, w_lo, w_hi,
                                         self.widths.state_bits)
        fusion.unit.vth, vth_exp = threshold_mantissa(fusion.unit.vth, self.widths.threshold_bits)
        fusion.details["vth_exponent"] = vth_exp
        self.add("fusion.dense", fusion.dense, source)
        name = self.add(f"fusion.{unit}", fusion.unit, "fusion.dense")
        self.scales[name] = fusion.event_scale
        return fusion, name, int(module.hidden)

    def graded_readout(self, fusion, weight, bias, alpha, early_threshold, mean_threshold):
        """The readout after graded events; fixes the unit's event_shift first."""
        if np.any(alpha <= 0) or np.any(alpha >= 1):
            raise InputError("layer readout.li: decays α outside (0, 1)")
        w_lo, w_hi = weight_range(self.widths.weight_bits_of("readout"))
        w_int, clipped, ref = gated.readout_mantissas(weight, alpha, self.weight_percentile, w_lo, w_hi)
        es, recurrent = gated.finish(fusion, w_int)
        unit_name = f"fusion.{type(fusion.unit).__name__.lower()}"
        bounds = {"readout.dense": gated.int32_margin(w_int, fusion.event_max, es)}
        if recurrent is not None:
            self.add("fusion.recurrent", recurrent, unit_name)
            self.recurrent_edges.append(("fusion.recurrent", unit_name))
            bounds["fusion.recurrent"] = gated.int32_margin(recurrent.weight, fusion.event_max, es)
        s_ro, k = gated.graded_readout_scale(fusion.event_scale, es, ref, w_hi)
        dv = decay_of(alpha, self.widths.decay_bits)
        li_node, bias_int, saturated = gated.readout_node(w_int, bias, alpha, s_ro, dv, early_threshold,
                                                          mean_threshold, _trigger_level,
                                                          self.state_limit)
        bits = gated.payload_bits(fusion.event_max, es)
        w_eff = weight * (1.0 - alpha)[:, None]
        err = np.abs(w_int * ref / w_hi - w_eff) / max(float(np.abs(w_eff).max(initial=0.0)), 1e-300)
        details = {"event_shift": es, "payload_bits": bits, "event_max": int(fusion.event_max),
                   "weight_exp": -k, "int32_bound": bounds, **fusion.details}
        self._record_gated(fusion, unit_name, details)
        report = LayerReport(
            synapse="readout.dense", neuron="readout.li", scale=s_ro,
            weight_mantissa_max=int(np.abs(w_int).max(initial=0)), weights_total=int(w_int.size),
            weights_clipped=clipped, weight_rel_error_max=float(err.max(initial=0.0)),
            weight_rel_error_mean=float(err.mean()) if err.size else 0.0,
            biases_total=int(bias_int.size), biases_saturated=saturated, bias_exp=None,
            bias_max_error=float(np.abs(bias_int / s_ro - bias * (1.0 - alpha)).max(initial=0.0)),
            thresholds={"vth_early": int(li_node.vth_early), "vth_mean": int(li_node.vth_mean)},
            threshold_rel_error=None, dv=[int(d) for d in dv],
            alpha_max_error=float(np.abs((1.0 - dv / DECAY_ONE) - alpha).max()),
            input_bound=bounds["readout.dense"] >> max(k, 0), u_overflow_possible=False,
            details={"payload_bits": bits, "weight_exp": -k, "int32_bound": bounds["readout.dense"]})
        return Dense(weight=w_int, weight_exp=-k, num_message_bits=bits), li_node, report

    def _record_gated(self, fusion, unit_name: str, details: dict) -> None:
        unit = fusion.unit
        w = np.asarray(fusion.dense.weight)
        self._record("fusion", LayerReport(
            synapse="fusion.dense", neuron=unit_name, scale=fusion.event_scale,
            weight_mantissa_max=int(np.abs(w).max(initial=0)), weights_total=fusion.weights_total,
            weights_clipped=fusion.weights_clipped, weight_rel_error_max=fusion.weight_errors[0],
            weight_rel_error_mean=fusion.weight_errors[1], biases_total=fusion.biases_total,
            biases_saturated=fusion.biases_saturated, bias_exp=None, bias_max_error=0.0,
            thresholds={"vth_max": int(np.max(unit.vth))}, threshold_rel_error=None, dv=[],
            alpha_max_error=0.0, input_bound=input_bound(w, 1), u_overflow_possible=False,
            details=details))

    def _record(self, layer: str, report: LayerReport) -> None:
        self.report.layers[layer] = report
        self.scales[report.neuron] = report.scale
        if report.weights_clipped:
            self.report.warnings.append(f"{layer}: {report.weights_clipped} of {report.weights_total} "
                                        f"weights clipped to {self.widths.weight_bits_of(layer)} bits")
        if report.biases_saturated:
            self.report.warnings.append(f"{layer}: {report.biases_saturated} of {report.biases_total} "
                                        f"biases saturated")
        if report.u_overflow_possible:
            self.report.warnings.append(f"{layer}: worst-case input {report.input_bound} exceeds "
                                        f"{A_SAFE_MAX}; Lava's 24-bit current could wrap")
        for what, key, total in (("adLIF couplings ka", "ka_clipped", "ka"),
                                 ("adLIF spike adaptations kb", "kb_saturated", "kb")):
            if report.adlif and report.adlif[key]:
                self.report.warnings.append(f"{layer}: {report.adlif[key]} of "
                                            f"{len(report.adlif[total])} {what} saturated")
        if report.adlif and report.adlif["input_wrap_possible"]:
            self.report.warnings.append(f"{layer}: worst-case input {report.input_bound} reaches "
                                        f"2**23; a conv's 24-bit output could wrap")
        if report.scale_capped_by_threshold:
            self.report.warnings.append(f"{layer}: scale capped so the threshold fits "
                                        f"{self.vth_max.bit_length()} bits "
                                        f"(largest weight mantissa {report.weight_mantissa_max})")


def _plain(value):
    """Tensors, numpy values and tuples → JSON-ready Python types (the artifact stores JSON)."""
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    return value


#: The network variants the integer pipeline maps: every float unit with a quantizer
#: (:func:`quantizable_neurons`: PLIF on the stock LIF, adLIF on our ADLIF Process), a dense
#: spiking fusion layer or a gated one (EGU, EGRU: our own Processes,
#: ``eevact.quantize.gated``), both streams or either one alone: every variant the training
#: side builds.
QUANTIZABLE_STREAMS = (("ventral", "dorsal"), ("ventral",), ("dorsal",))
QUANTIZABLE_FUSION = ("dense", "egu", "egru")


def _check_variant(config) -> None:
    """InputError naming the variant unless it is one :func:`quantize_model` covers."""
    neuron, fusion_unit, streams = config.neuron, config.fusion_unit, tuple(config.streams)
    neurons = quantizable_neurons()
    if neuron not in neurons or fusion_unit not in QUANTIZABLE_FUSION \
            or streams not in QUANTIZABLE_STREAMS:
        raise InputError(f"network variant neuron={neuron}, fusion_unit={fusion_unit}, "
                         f"streams={'+'.join(streams)} has no integer mapping (quantize covers "
                         f"neuron={' or '.join(neurons)}, "
                         f"fusion_unit={' or '.join(QUANTIZABLE_FUSION)}, streams ventral+dorsal, "
                         f"ventral or dorsal)")


def quantize_model(model: nn.Module, *, class_names: list[str], encoding: dict, dt_us: int,
                   provenance: dict, early_threshold: float | None = None,
                   mean_threshold: float | None = None,
                   weight_percentile: float = 100.0,
                   weight_bits: int = WEIGHT_BITS,
                   widths: Widths | None = None) -> tuple[IntNetwork, QuantReport]:
    """A float :class:`~eevact.train.network.TwoStreamNet` → validated :class:`IntNetwork`.

    ``encoding`` is an :class:`~eevact.eventdata.events.Encoding` dict; its ``frame_shape`` must
    equal the model's input ``(in_channels, *config.input_size)``, and its ``max_count`` (the
    largest count per pixel and step) is the first conv's graded input range.
    ``early_threshold`` / ``mean_threshold`` are user-chosen trigger levels of the
    early-recognition readout in float membrane units (``None``: the trigger is off,
    ``early_on`` / ``mean_on`` = 0, and its level is the largest representable one). ``weight_bits`` (2..8, default 8) is the signed weight
    mantissa width of every synapse layer, readout included; ``weight_percentile`` (0, 100]
    picks the |weight| that maps to the largest mantissa ``2^(b−1) − 1`` (127 at 8 bits; see
    the module docstring). ``provenance`` goes into ``metadata``, with ``quantization``
    (``weight_bits``, ``weight_percentile``, trigger levels) added. ``widths``
    (:class:`~eevact.quantize.widths.Widths`): every width at once, decays, thresholds and
    per-layer weight bits included; given, it replaces ``weight_bits`` and
    ``weight_percentile``.
    """
    if widths is None:
        widths = Widths.of(weight_bits=weight_bits, weight_percentile=weight_percentile)
    weight_bits, weight_percentile = widths.weight_bits, widths.weight_percentile
    for attr in ("common", "ventral", "dorsal", "fusion", "readout", "config"):
        if not hasattr(model, attr):
            raise InputError(f"model {type(model).__name__} has no {attr!r}: not a two-stream network")
    _check_variant(model.config)
    fusion_type = {"dense": DensePLIF, "egu": GatedEGU, "egru": GatedEGRU}[model.config.fusion_unit]
    allowed_top = {"common": ConvPLIF, "ventral": nn.ModuleList, "dorsal": nn.ModuleList,
                   "fusion": fusion_type, "readout": Readout}
    for child_name, child in model.named_children():
        if child_name not in allowed_top:
            raise InputError(f"layer {child_name} ({type(child).__name__}) has no integer mapping")
        if not isinstance(child, allowed_top[child_name]):
            raise InputError(f"layer {child_name} is a {type(child).__name__}, expected "
                             f"{allowed_top[child_name].__name__}: no integer mapping")
    enc = Encoding.from_dict(dict(encoding))
    h, w = model.config.input_size
    in_shape = (int(model.common.conv.in_channels), int(h), int(w))
    if tuple(enc.frame_shape) != in_shape:
        raise InputError(f"encoding gives frames {enc.frame_shape}, the model expects {in_shape}")
    n_classes = model.readout.linear.out_features
    if len(class_names) != n_classes:
        raise InputError(f"{len(class_names)} class names for a readout of {n_classes} classes")

    b = _Builder(widths)
    src = b.add("input", Input(shape=in_shape, max_count=enc.max_count), None)
    common, shape = b.conv_layer(model.common, "common", src, in_shape, enc.max_count)

    streams = [("ventral", model.ventral), ("dorsal", model.dorsal)]
    streams = [(n, s) for n, s in streams if n in tuple(model.config.streams)]
    for stream_name, layers in streams:
        for i, block in enumerate(layers):
            if not isinstance(block, ConvPLIF):
                raise InputError(f"layer {stream_name}.{i} is a {type(block).__name__}, expected "
                                 f"ConvPLIF: no integer mapping")
    if len(streams) == 2 and len(model.ventral) != len(model.dorsal):
        raise InputError(f"layer dorsal: {len(model.dorsal)} layers against ventral's "
                         f"{len(model.ventral)}; concatenated streams need equal depth (delay)")
    flats, features = [], 0
    for stream_name, layers in streams:
        src, s_shape = common, shape
        for i, block in enumerate(layers):
            src, s_shape = b.conv_layer(block, f"{stream_name}.{i}", src, s_shape, 1)
        flats.append(b.add(f"{stream_name}.flatten", Flatten(in_shape=tuple(s_shape)), src))
        features += math.prod(s_shape)
    if len(flats) == 2:
        src = b.add("fusion.concat", Concat(), None)
        b.edges.extend((f, src) for f in flats)  # ventral first, then dorsal: the float concat order
    else:
        src = flats[0]
    gated_fusion = None
    if fusion_type is DensePLIF:
        src, fused = b.dense_layer(model.fusion, "fusion", src, features)
    else:
        gated_fusion, src, fused = b.gated_layer(model.fusion, model.config.fusion_unit, src, features)

    _check_children(model.readout, "readout", {"linear": nn.Linear, "li": LI})
    linear = model.readout.linear
    if linear.in_features != fused:
        raise InputError(f"layer readout.linear expects {linear.in_features} inputs, fusion gives {fused}")
    alpha = model.readout.li.alpha.detach().double().numpy().reshape(-1)
    if alpha.size == 1:
        alpha = np.full(n_classes, alpha[0])
    if alpha.size != n_classes:
        raise InputError(f"layer readout.li has {alpha.size} decays for {n_classes} classes")
    bias = (linear.bias.detach().double().numpy() if linear.bias is not None else np.zeros(n_classes))
    if gated_fusion is None:
        w_int, li_node, report = quantize_readout(
            linear.weight.detach().double().numpy(), bias, alpha, synapse="readout.dense",
            neuron="readout.li", early_threshold=early_threshold, mean_threshold=mean_threshold,
            weight_percentile=weight_percentile, weight_bits=widths.weight_bits_of("readout"),
            decay_bits=widths.decay_bits, state_limit=b.state_limit)
        readout_dense = Dense(weight=w_int, weight_exp=0, num_message_bits=0)
    else:
        readout_dense, li_node, report = b.graded_readout(
            gated_fusion, linear.weight.detach().double().numpy(), bias, alpha,
            early_threshold, mean_threshold)
    b.add("readout.dense", readout_dense, src)
    b._record("readout", report)
    b.add("readout.li", li_node, "readout.dense")
    if widths.state_bits != STATE_BITS:
        b.report.warnings.append(states_warning(widths.state_bits))
    unknown = sorted(set(dict(widths.layer_weight_bits)) - set(b.report.layers))
    if unknown:
        raise InputError(f"no layer named {', '.join(unknown)} (this network's layers: "
                         f"{', '.join(b.report.layers)})")

    metadata = _plain(dict(provenance))
    metadata["quantization"] = {"weight_bits": weight_bits, "weight_percentile": weight_percentile,
                                "early_threshold": early_threshold, "mean_threshold": mean_threshold}
    if widths != Widths.of(weight_bits=weight_bits, weight_percentile=weight_percentile):
        metadata["quantization"]["widths"] = widths.to_dict()
    for node in b.nodes.values():  # every neuron's states at the one width (ir.state_limit)
        if hasattr(node, "state_bits"):
            node.state_bits = widths.state_bits
    net = IntNetwork(nodes=b.nodes, edges=b.edges, dt_us=int(dt_us), class_names=[str(c) for c in class_names],
                     encoding=enc.to_dict(), scales=b.scales, metadata=metadata,
                     recurrent_edges=b.recurrent_edges)
    # the start-up: every layer starts where its bias-only warm-up ends at 0 (quantize/startup.py)
    metadata["quantization"]["startup"] = cancel_startup(net)
    net.validate()
    return net, b.report


def sha256_of(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def quantize_checkpoint(path: str | Path, *, early_threshold: float | None = None,
                        mean_threshold: float | None = None, weight_percentile: float | None = None,
                        weight_bits: int | None = None, widths: Widths | None = None,
                        provenance: dict | None = None) -> tuple[IntNetwork, QuantReport]:
    """``model.pt`` → ``(IntNetwork, QuantReport)``; provenance records the file's SHA-256,
    the eevact version and the checkpoint's config and metadata (``provenance`` adds to it).
    ``weight_bits`` / ``weight_percentile`` (default 8, 100): as in :func:`quantize_model`,
    checked before the file is read; ``widths`` as in :func:`quantize_model`. With none of
    the three, a fine-tuned checkpoint is quantized at the widths it was fine-tuned for
    (:func:`eevact.quantize.widths.checkpoint_widths`), any other at Loihi 2's."""
    if widths is None and (weight_bits is not None or weight_percentile is not None):
        widths = Widths.of(weight_bits=WEIGHT_BITS if weight_bits is None else weight_bits,
                           weight_percentile=100.0 if weight_percentile is None else weight_percentile)
    model, ckpt = load_checkpoint(path)
    if widths is None:
        widths = checkpoint_widths(ckpt) or Widths()
    try:
        encoding = Encoding.from_dict(ckpt["encoding"]).to_dict()
    except InputError as exc:
        raise InputError(f"model checkpoint {path}: {exc}") from exc
    record = {"source": str(path), "source_sha256": sha256_of(path), "tool_version": __version__,
              "created_by": f"eevact {__version__} quantize", "config": ckpt["config"],
              "checkpoint_metadata": ckpt["metadata"], **(provenance or {})}
    return quantize_model(model, class_names=list(ckpt["class_names"]), encoding=encoding,
                          dt_us=int(encoding["bin_us"]), provenance=record,
                          early_threshold=early_threshold, mean_threshold=mean_threshold,
                          widths=widths)
