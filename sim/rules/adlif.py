"""The reference rule of the IR's :class:`~eevact.quantize.ir.ADLIF` (adaptive LIF), in torch.

The integer rule is the node type's docstring, repeated here as the code runs it, with
``mulshift(x, k, n) = sign(x·k)·(|x·k| >> n)`` (sign-magnitude: rounds toward zero, as
Lava's decays) and ``a`` the synaptic input of this step::

    v̂  = clip(mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + (a << 6) + bias, ±(2²³−1))
    s  = v̂ > (vth << 6)
    c  = v̂ if same_step else v
    w' = clip(mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15) + kb·s, ±(2²³−1))
    v' = 0 where s, else v̂

Widths: ``v``, ``w`` signed 24-bit; ``dv``, ``dw`` unsigned 12-bit; ``ka`` signed 12-bit
(units of 2⁻¹⁵); ``kb``, ``bias`` signed 24-bit; ``vth`` unsigned 17-bit. Every product
fits int64 (``|v|·4096 < 2³⁶``, ``|c·ka| < 2³⁴``) and every sum before its clip stays
below 2²⁶ in magnitude, so int64 arithmetic is exact; ``a`` is an int32 port value, so
``a << 6`` (< 2³⁸) is exact in int64 too. The twin of this module is the numpy
``adlif_step`` of ``eevact.deploy.adlif.models``: same names, same order of operations.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from eevact.quantize.ir import (ACT_SHIFT, ADLIF, DECAY_SHIFT, KA_SHIFT, STATE_BITS, VTH_SHIFT,
                                state_limit)
from eevact.sim import counting
from eevact.sim.reference import NeuronRule, _as_long, _per_neuron, register_rule

#: ±(2²³ − 1): both states saturate there.
STATE_LIMIT = (1 << (STATE_BITS - 1)) - 1
#: 4096: a 12-bit decay of ``d`` keeps ``4096 − d`` parts in 4096 of a state.
DECAY_UNITY = 1 << DECAY_SHIFT


def mulshift(x: torch.Tensor, k, n: int) -> torch.Tensor:
    """``sign(x·k)·(|x·k| >> n)``: the product rounded toward zero (int64 in and out;
    ``k`` an int or an int64 tensor broadcasting against ``x``, of either sign)."""
    p = x * k
    return p.sign() * (p.abs() >> n)


@dataclass
class ADLIFState:
    """``v`` (membrane, after its reset) and ``w`` (adaptation), int64 ``(B, *shape)``,
    each a signed 24-bit value."""
    v: torch.Tensor
    w: torch.Tensor

    @classmethod
    def zeros(cls, batch: int, shape: tuple[int, ...]) -> "ADLIFState":
        z = torch.zeros((batch, *shape), dtype=torch.int64)
        return cls(z, z.clone())

    @classmethod
    def initial(cls, node: ADLIF, batch: int) -> "ADLIFState":
        """``v = v_init``, ``w = w_init`` (scalar, per channel or per neuron) for every
        recording: the states before the first step."""
        shape = tuple(int(d) for d in node.shape)

        def start(value, what):
            value = _per_neuron(_as_long(value), shape, f"ADLIF {what}")
            return torch.broadcast_to(value, (batch, *shape)).clone()

        return cls(start(node.v_init, "v_init"), start(node.w_init, "w_init"))


@dataclass(frozen=True)
class ADLIFConstants:
    """An ADLIF node's parameters as the step uses them: int64 tensors broadcasting over
    ``(B, *shape)`` (scalar, per channel ``(C, 1, 1)`` or per neuron): ``keep_v = 4096 − dv``,
    ``dv``, ``keep_w = 4096 − dw``, ``ka``, ``kb``, ``bias``; ``vth`` = ``vth << 6``;
    ``same_step`` (the coupling membrane is ``v̂`` when true, the last step's ``v`` else)."""
    keep_v: torch.Tensor
    dv: torch.Tensor
    keep_w: torch.Tensor
    ka: torch.Tensor
    kb: torch.Tensor
    bias: torch.Tensor
    vth: int
    same_step: bool
    limit: int = STATE_LIMIT     # ±(2^(state_bits − 1) − 1): both states saturate there

    @classmethod
    def of(cls, p: ADLIF) -> "ADLIFConstants":
        shape = tuple(int(d) for d in p.shape)

        def per(value, what):
            return _per_neuron(_as_long(value), shape, f"ADLIF {what}")

        dv, dw = per(p.dv, "dv"), per(p.dw, "dw")
        return cls(keep_v=DECAY_UNITY - dv, dv=dv, keep_w=DECAY_UNITY - dw, ka=per(p.ka, "ka"),
                   kb=per(p.kb, "kb"), bias=per(p.bias, "bias"),
                   vth=int(p.vth) << VTH_SHIFT, same_step=bool(int(p.same_step)),
                   limit=state_limit(p))


def membrane_before_clip(a: torch.Tensor, v: torch.Tensor, w: torch.Tensor,
                         c: ADLIFConstants) -> torch.Tensor:
    """``v̂`` of the rule before its clip, ``mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) +
    (a << 6) + bias`` (int64; any leading axes: a step, or a chunk of steps with the states
    of the step before each)."""
    return (mulshift(v, c.keep_v, DECAY_SHIFT) - mulshift(w, c.dv, DECAY_SHIFT)
            + (a << ACT_SHIFT) + c.bias)


def adlif_step(a: torch.Tensor, state: ADLIFState, consts: ADLIFConstants
               ) -> tuple[torch.Tensor, ADLIFState]:
    """One step of the ADLIF rule (module docstring): ``(a, (v, w)) → (s, (v', w'))``.

    ``a``: int64 ``(B, *shape)``, the synaptic input as received on the int32 port.
    Returns ``s`` (int64 0/1) and the new state. Pure: the inputs are not modified.
    """
    c = consts
    v, w = state.v, state.w
    v_hat = membrane_before_clip(a, v, w, c).clamp_(-c.limit, c.limit)
    s = v_hat > c.vth
    coupling = v_hat if c.same_step else v
    w_new = (mulshift(w, c.keep_w, DECAY_SHIFT) + mulshift(coupling, c.ka, KA_SHIFT)
             + c.kb * s).clamp_(-c.limit, c.limit)
    v_new = v_hat.masked_fill(s, 0)
    return s.to(torch.int64), ADLIFState(v_new, w_new)


def _flat(param: torch.Tensor, batch_shape: tuple[int, ...], scale: int = 1) -> "np.ndarray":
    """``param / scale`` broadcast to ``batch_shape``, flat float64 (exact: a power-of-2 scale)."""
    return (torch.broadcast_to(param, batch_shape).reshape(-1).to(torch.float64) / scale).numpy()


def _run(program, name, node, a, state, consts, record, recurrent):
    """The chunk ``a (n, B, *shape)`` through :func:`eevact.sim.kernels.adlif_chunk` (the
    rule of :func:`adlif_step`, compiled and in float64, exact: one pass over the chunk
    instead of about twenty torch operations per step); records ``v``, ``w``, ``s``."""
    from eevact.sim.kernels import adlif_chunk

    c = consts
    if a.dtype not in (torch.int64, torch.float32, torch.float64):
        a = a.to(torch.int64)
    a = a.contiguous()  # float32 from a float_out synapse: exact integers (< 2²⁴)
    steps, shape = a.shape[0], tuple(a.shape[1:])
    v = state.v.reshape(-1).to(torch.float64)
    w = state.w.reshape(-1).to(torch.float64)
    spikes = torch.empty(a.shape, dtype=torch.bool)
    trace_shape = a.shape if record else (1, 1)
    v_out, w_out = (torch.empty(trace_shape, dtype=torch.float64) for _ in range(2))
    adlif_chunk(a.reshape(steps, -1).numpy(), v.numpy(), w.numpy(),
                _flat(c.keep_v, shape, DECAY_UNITY), _flat(c.dv, shape, DECAY_UNITY),
                _flat(c.keep_w, shape, DECAY_UNITY), _flat(c.ka, shape, 1 << KA_SHIFT),
                _flat(c.kb, shape), _flat(c.bias, shape), float(c.vth), bool(c.same_step),
                spikes.reshape(steps, -1).numpy(), v_out.reshape(v_out.shape[0], -1).numpy(),
                w_out.reshape(w_out.shape[0], -1).numpy(), bool(record), c.limit)
    new_state = ADLIFState(v.to(torch.int64).reshape(shape), w.to(torch.int64).reshape(shape))
    if not record:
        return spikes, {"s": spikes}, new_state
    s = spikes.to(torch.int64)
    return s, {"v": v_out.to(torch.int64), "w": w_out.to(torch.int64), "s": s}, new_state


def _torch_run(program, name, node, a, state, consts, record, recurrent):
    """:func:`adlif_step` one step at a time (any device)."""
    a = a.to(torch.int64)
    out = {k: torch.empty_like(a) for k in ("v", "w", "s")}
    for t in range(a.shape[0]):
        s, state = adlif_step(a[t], state, consts)
        out["v"][t], out["w"][t], out["s"][t] = state.v, state.w, s
    return out["s"], out, state


def _prepare(program, name, node) -> ADLIFConstants:
    """The constants; and the synapse before it may hand over its float result (exact
    integers: ``exact_linear`` returns float only where float32 is exact), which the compiled
    loop reads as it is, saving a conversion of the whole chunk."""
    if program is not None:
        (pred,) = program.preds[name]
        if type(program.net.nodes[pred]).DELAY and program.consumers[pred] == 1 \
                and program.engine == "compiled":
            program.float_out.add(pred)
    return ADLIFConstants.of(node)


def _observe(name, node, a, rec, before, valid, counts, t0=0):
    """``v_saturations``: ``v̂`` before its clip beyond ``±limit``; ``w_saturations``: ``w'``
    before its clip beyond ``±limit`` (each recomputed only where its bound allows one)."""
    c = ADLIFConstants.of(node)
    limit = c.limit
    v_prev, w_prev = counting.previous(rec["v"], before.v), counting.previous(rec["w"], before.w)
    counts.setdefault("v_saturations", 0)
    counts.setdefault("w_saturations", 0)
    # |mulshift(x, k, n)| ≤ |x|·|k|/2ⁿ ≤ |x| for every k here (|ka| < 2¹⁵, dv ≤ 4096)
    peak_v, peak_w = counting.peak(v_prev), counting.peak(w_prev)
    if peak_v + peak_w + counting.peak(a) * (1 << ACT_SHIFT) + counting.peak(c.bias) > limit:
        v_hat = membrane_before_clip(a, v_prev, w_prev, c)
        counting.count(counts, "v_saturations", v_hat.abs() > limit, valid)
        coupling = v_hat.clamp(-limit, limit) if c.same_step else v_prev
    else:
        coupling = None
    if peak_w + min(max(peak_v, counting.peak(rec["v"])) if c.same_step else peak_v, limit) \
            + counting.peak(c.kb) > limit:
        if coupling is None:
            coupling = (v_prev if not c.same_step else
                        membrane_before_clip(a, v_prev, w_prev, c).clamp(-limit, limit))
        w_new = (mulshift(w_prev, c.keep_w, DECAY_SHIFT) + mulshift(coupling, c.ka, KA_SHIFT)
                 + c.kb * rec["s"])
        counting.count(counts, "w_saturations", w_new.abs() > limit, valid)
    return ADLIFState(rec["v"][-1].clone(), rec["w"][-1].clone())


register_rule(ADLIF, NeuronRule(
    prepare=_prepare,
    zeros=lambda node, batch: ADLIFState.initial(node, batch),
    run=_run, output_bound=1, binary_output=True, torch_run=_torch_run, observe=_observe))
