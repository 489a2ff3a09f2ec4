"""The batched integer reference: a torch interpreter of the IR, bit-exact with Lava 0.10.0.

This is one of the two interpreters of :mod:`eevact.quantize.ir` (the other is the Lava
graph of ``eevact.deploy.graph``); both must agree on every value at every step. Every
rule below reproduces the arithmetic of Lava's stock fixed-point ProcessModels as
installed (``lava/proc/lif/models.py``: ``PyLifModelBitAcc``; ``lava/proc/dense/models.py``:
``PyDenseModelBitAcc``; ``lava/proc/conv/models.py``: ``PyConvModelFixed``), including the
int32 width of Lava's ports and buffers, which the CPU simulator never checks but numpy
applies (wrap-around) on every assignment into them.

Timing (``docs/design.md``): a synapse node's output at step ``t`` is computed from its
input at ``t − 1`` and is zero at ``t = 0`` (Lava's ``run_spk`` sends last step's buffer
before computing the new one), neurons and wiring nodes add no delay, and the RingBuffer
source sends ``data[..., (t − 1) % T]`` at Lava step ``t`` (counted from 1). Hence step
``t`` here is Lava step ``t + 1`` for every node and state.

Layout of a run: the network is fed forward node by node in topological order over a
chunk of time steps at once. Synapses are batched over (steps × recordings) as one conv
or matmul; neuron dynamics loop over the steps only, vectorised over recordings and
neurons. States carried between chunks (neuron states, each synapse's last input frame
for the delay, a delayed Dense's sums still owed to the next ``1 + max delay`` steps) make
the chunk length invisible in the result; it only bounds memory.

Exactness of the batched synapses: CPU torch has no int64 convolution, so conv (and, for
speed, dense) run in floating point on integer-valued tensors. With
``bound = max_o Σ_i |w[o, i]| · max |x|`` every product and every partial sum of any
summation order is an integer of magnitude ≤ ``bound``; float32 represents all integers
up to 2**24 exactly and float64 up to 2**53, so the float result is the exact integer
whenever ``bound < 2**24`` (float32) or ``bound < 2**53`` (float64). Beyond that the
input is split into base-2**k digits (``x = hi · 2**k + lo``, ``0 ≤ lo < 2**k``) whose
products each satisfy the float64 bound, and recombined in int64. float32 is only used
when torch is set to IEEE float32 arithmetic (no TF32/bf16 shortcuts) and oneDNN is
enabled (otherwise torch may pick NNPACK, whose Winograd/FFT convolutions are not exact).
"""
from __future__ import annotations

import copy
import dataclasses
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
import torch
import torch.nn.functional as F

from eevact.errors import InputError
from eevact.sim import counting
from eevact.quantize.ir import (
    ACT_SHIFT, DECAY_SHIFT, STATE_BITS, VTH_SHIFT, Concat, Conv, Dense, Flatten, Input,
    IntNetwork, LIF, LIReadout, resets_after, state_limit,
)

#: 2**23: Lava's ``max_uv_val`` of the 24-bit states (``uv_bitwidth = 24``).
MAX_UV = 1 << (STATE_BITS - 1)
#: ±(2**23 − 1): Lava's ``pos_voltage_limit`` / ``neg_voltage_limit`` for ``v``.
V_LIMIT = MAX_UV - 1
#: 4096: a 12-bit decay of ``d`` keeps ``4096 − d`` parts in 4096 of a state.
DECAY_UNITY = 1 << DECAY_SHIFT

#: Elements of one node's per-chunk tensor (steps × recordings × neurons) a run aims at.
CHUNK_ELEMENTS = 1 << 22
#: The fewest steps a chunk should hold (:meth:`_Program.batch_size`).
MIN_CHUNK_STEPS = 16

_FLOAT32_EXACT = 1 << 24
_FLOAT64_EXACT = 1 << 53


# --- integer helpers -------------------------------------------------------------------

def wrap_int32(x: torch.Tensor) -> torch.Tensor:
    """Two's-complement wrap of int64 values to int32, as numpy does when an int64 result
    is stored in one of Lava's int32 ports or buffers, or when int32 arithmetic overflows."""
    return ((x + (1 << 31)) & 0xFFFFFFFF) - (1 << 31)


def wrap_signed(x: torch.Tensor, bits: int) -> torch.Tensor:
    """Lava's ``conv.utils.signed_clamp``: ``(x + base // 2) % base - base // 2`` with
    ``base = 1 << bits``. Despite its name this wraps modulo ``2**bits``, it does not
    saturate."""
    base = 1 << bits
    return torch.remainder(x + base // 2, base) - base // 2


def decay(x: torch.Tensor, keep) -> torch.Tensor:
    """Lava's sign-magnitude decay ``sign(x)·((|x|·keep) >> 12)`` (rounds toward zero).

    ``keep`` = ``4096 − d`` (a Python int in [0, 4096] or an int64 tensor broadcastable to
    ``x``). Lava (``AbstractPyLifModelFixed.subthr_dynamics``)::

        decayed_curr = np.int64(self.u) * (self.decay_unity - decay_const_u)
        decayed_curr = np.sign(decayed_curr) * np.right_shift(np.abs(decayed_curr), self.decay_shift)

    A plain ``>>`` of a negative product would round toward −∞ instead. The product of an
    int32 state and a 13-bit factor fits int64.
    """
    if isinstance(keep, int):
        if keep == DECAY_UNITY:
            return x  # (|x|·4096) >> 12 == |x| exactly
        if keep == 0:
            return torch.zeros_like(x)
    out = x.abs().mul_(keep)
    out >>= DECAY_SHIFT
    return out.mul_(x.sign())


def _as_long(x) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=torch.int64)


# --- LIF (Lava PyLifModelBitAcc) --------------------------------------------------------

@dataclass
class LIFState:
    """State of a LIF layer: ``u`` (current) and ``v`` (voltage), int64 ``(B, *shape)``,
    each holding a value of Lava's int32 ``u``/``v`` Vars (24-bit nominal; ``u`` can leave
    that range through Lava's wrap rule, see :func:`lif_step`); ``t``: the steps run so far
    (the clock of a periodic reset, :func:`eevact.quantize.ir.resets_after`)."""
    u: torch.Tensor
    v: torch.Tensor
    t: int = 0

    @classmethod
    def zeros(cls, batch: int, shape: tuple[int, ...]) -> "LIFState":
        z = torch.zeros((batch, *shape), dtype=torch.int64)
        return cls(z, z.clone())

    @classmethod
    def initial(cls, node: LIF, batch: int) -> "LIFState":
        """``u = 0`` and ``v = v_init`` (scalar, per channel or per neuron) for every recording."""
        shape = tuple(int(d) for d in node.shape)
        v = _per_neuron(_as_long(node.v_init), shape, "LIF v_init")
        return cls(torch.zeros((batch, *shape), dtype=torch.int64),
                   torch.broadcast_to(v, (batch, *shape)).clone())


@dataclass(frozen=True)
class LIFConstants:
    """A LIF node's parameters as the step uses them (computed once per run).

    ``keep_u = 4096 − (du + 1)`` (Lava's ``ds_offset = 1``), ``keep_v = 4096 − dv``
    (``dm_offset = 0``), ``bias`` = ``bias_mant << bias_exp`` (int64 tensor broadcastable
    to ``(B, *shape)``; 13-bit mantissa, 3-bit exponent → at most 20 bits), ``vth`` =
    ``vth << 6`` (17-bit → 23-bit); ``max_uv = 2^(state_bits − 1)`` (Lava's ``max_uv_val``,
    2²³ at 24 bits) and ``v_limit = max_uv − 1``: where the current wraps and the voltage
    saturates.
    """
    keep_u: int
    keep_v: int
    bias: torch.Tensor
    vth: int
    max_uv: int = MAX_UV
    v_limit: int = V_LIMIT

    @classmethod
    def of(cls, p: LIF) -> "LIFConstants":
        bias = _as_long(p.bias_mant) << int(p.bias_exp)
        max_uv = 1 << (int(p.state_bits) - 1)
        return cls(keep_u=DECAY_UNITY - (int(p.du) + 1), keep_v=DECAY_UNITY - int(p.dv),
                   bias=_per_neuron(bias, tuple(p.shape), "LIF bias_mant"),
                   vth=int(p.vth) << VTH_SHIFT, max_uv=max_uv, v_limit=max_uv - 1)


def _per_neuron(values: torch.Tensor, shape: tuple[int, ...], what: str) -> torch.Tensor:
    """A per-neuron or per-channel (``(C,)`` for a ``(C, H, W)`` layer) parameter, shaped to
    broadcast over ``(B, *shape)``."""
    if values.dim() == 0 or tuple(values.shape) == shape:
        return values
    if len(shape) == 3 and tuple(values.shape) == (shape[0],):
        return values.reshape(shape[0], 1, 1)
    raise InputError(f"{what} has shape {tuple(values.shape)}, expected {shape} or ({shape[0]},)")


def lif_step(a: torch.Tensor, state: LIFState, p: LIF,
             consts: LIFConstants | None = None, *,
             in_range: bool = False) -> tuple[torch.Tensor, LIFState]:
    """One step of Lava's ``PyLifModelBitAcc``: ``(a, (u, v)) → (s, (u', v'))``.

    ``a``: int64 ``(B, *shape)``, the synaptic input as received on Lava's int32 port.
    With ``keep_u = 4096 − (du + 1)``, ``keep_v = 4096 − dv`` (12-bit ``du``, ``dv``),
    ``bias = bias_mant << bias_exp`` (13-bit signed mantissa, 3-bit exponent) and
    int32 arithmetic (``wrap32``) exactly where Lava's is int32::

        c  = wrap32(sign(u)·((|u|·keep_u) >> 12) + wrap32(a << 6))
        u' = c − 2²⁴ if c > 2²³;  c + 2²⁴ if c ≤ −2²³;  else c
        v' = clip(wrap32(sign(v)·((|v|·keep_v) >> 12) + u' + bias), −(2²³−1), 2²³−1)
        s  = v' > (vth << 6)    (17-bit vth; strictly greater)
        v' = 0 where s

    The ``u'`` rule is Lava's, quirks included: it subtracts 2²⁴ once rather than wrapping
    modulo 2²⁴, leaves ``c = 2²³`` unchanged, maps ``−2²³`` to ``+2²³``, and its second
    test looks at the already-wrapped value but adds to the unwrapped one::

        wrapped_curr = np.where(decayed_curr > self.max_uv_val,
                                decayed_curr - 2 * self.max_uv_val, decayed_curr)
        wrapped_curr = np.where(wrapped_curr <= -self.max_uv_val,
                                decayed_curr + 2 * self.max_uv_val, wrapped_curr)

    (``2²³`` is ``max_uv = 2^(state_bits − 1)``, ``2²³ − 1`` the ``v_limit``: a node's
    ``state_bits``.) ``in_range=True`` states that the caller has proved ``|a << 6| < 2²³``
    and ``|c| < 2²³`` for every neuron (:func:`run_reference` does, per chunk, from ``max|a|``
    and ``max|u|``). Then every wrap above is the identity (before the clip
    ``|v'| < 2²³ + 2²³ + 2²⁰``, far inside int32) and the step skips them.

    Returns ``s`` (int64 0/1) and the new state. Pure: the inputs are not modified.
    """
    c = LIFConstants.of(p) if consts is None else consts
    if in_range:
        u = a << ACT_SHIFT
        if c.keep_u:
            u += decay(state.u, c.keep_u)
        v = (decay(state.v, c.keep_v) + u).add_(c.bias).clamp_(-c.v_limit, c.v_limit)
    else:
        # np.left_shift(activation_in, 6) and `decayed_curr += activation_in` run in int32
        cur = wrap_int32(decay(state.u, c.keep_u) + wrap_int32(a << ACT_SHIFT))
        u = torch.where(cur > c.max_uv, cur - 2 * c.max_uv, cur)
        u = torch.where(u <= -c.max_uv, cur + 2 * c.max_uv, u)
        v = wrap_int32(decay(state.v, c.keep_v) + u + c.bias).clamp_(-c.v_limit, c.v_limit)
    s = v > c.vth
    v = v.masked_fill_(s, 0)
    return s.to(torch.int64), LIFState(u, v)


# --- LI readout (IR LIReadout) ----------------------------------------------------------

@dataclass
class ReadoutState:
    """State of the early-recognition readout: ``v`` (24-bit membrane), ``S`` (64-bit
    running sum of ``v``), ``M`` (64-bit running ``vth_mean·t``), int64 ``(B, n_classes)``
    each, and the trigger's ``armed``, ``early_sent`` (0/1) and quiet counter ``q``, int64
    ``(B,)`` (they stay at 1, 0, 0 unless ``rest_steps > 0``)."""
    v: torch.Tensor
    S: torch.Tensor
    M: torch.Tensor
    armed: torch.Tensor
    early_sent: torch.Tensor
    q: torch.Tensor

    @classmethod
    def zeros(cls, batch: int, n_classes: int) -> "ReadoutState":
        z = torch.zeros((batch, n_classes), dtype=torch.int64)
        return cls(z, z.clone(), z.clone(), *cls._trigger(batch))

    @staticmethod
    def _trigger(batch: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Armed, nothing sent, not quiet: every recording starts ready to trigger."""
        return (torch.ones(batch, dtype=torch.int64), torch.zeros(batch, dtype=torch.int64),
                torch.zeros(batch, dtype=torch.int64))

    @classmethod
    def initial(cls, node: LIReadout, batch: int) -> "ReadoutState":
        """``v = v_init``, ``S = S_init`` (per class), ``M = M_init`` for every recording."""
        n = int(node.n_classes)

        def per_class(value):
            return torch.broadcast_to(_as_long(value).reshape(-1), (batch, n)).clone()

        return cls(per_class(node.v_init), per_class(node.S_init),
                   torch.full((batch, n), int(node.M_init), dtype=torch.int64),
                   *cls._trigger(batch))


@dataclass(frozen=True)
class ReadoutConstants:
    """``keep = 4096 − dv`` (int64 ``(n,)``, 12-bit ``dv``), ``bias`` (int64 ``(n,)``,
    24-bit), ``vth_early << 6`` (17-bit → 23-bit), ``vth_mean`` (24-bit), whether each
    trigger is on, and ``rest_steps`` (16-bit; 0: no arming)."""
    keep: torch.Tensor
    bias: torch.Tensor
    vth_early: int
    vth_mean: int
    early_on: bool = True
    mean_on: bool = True
    v_limit: int = V_LIMIT
    rest_steps: int = 0
    M_rest: int = 0

    @classmethod
    def of(cls, p: LIReadout) -> "ReadoutConstants":
        n = int(p.n_classes)
        keep, bias = DECAY_UNITY - _as_long(p.dv).reshape(-1), _as_long(p.bias).reshape(-1)
        if keep.numel() != n or bias.numel() != n:
            raise InputError(f"LIReadout dv/bias have {keep.numel()}/{bias.numel()} entries, "
                             f"expected n_classes = {n}")
        return cls(keep, bias, int(p.vth_early) << VTH_SHIFT, int(p.vth_mean),
                   bool(p.early_on), bool(p.mean_on), state_limit(p), int(p.rest_steps),
                   int(p.M_rest))


def li_readout_step(a: torch.Tensor, state: ReadoutState, p: LIReadout,
                    consts: ReadoutConstants | None = None
                    ) -> tuple[torch.Tensor, torch.Tensor, ReadoutState]:
    """One step of the IR's ``LIReadout``: ``(a, state) → (early, mean, state')``.

    ``a``: int64 ``(B, n)`` from the Dense before it. Per class ``c`` (int64 arithmetic)::

        v' = clip(sign(v)·((|v|·(4096 − dv_c)) >> 12) + (a << 6) + bias_c, −(2²³−1), 2²³−1)
        S' = S + v'            (64-bit; S'/t is the running mean of v)
        M' = M + vth_mean      (= vth_mean·t without a multiply; 24-bit vth_mean)
        over = v' > (vth_early << 6)     (17-bit vth_early)
        early = early_on and over
        mean  = mean_on and S' > M'

    ``dv_c`` 12-bit per class, ``bias_c`` already scaled (24-bit). No spike, no reset.
    With ``rest_steps > 0`` the two outputs are gated by :func:`trigger_step` (the IR's
    arming rule). Returns ``early`` and ``mean`` as int64 0/1 and the new state.
    """
    c = ReadoutConstants.of(p) if consts is None else consts
    v = (decay(state.v, c.keep) + (a << ACT_SHIFT) + c.bias).clamp_(-c.v_limit, c.v_limit)
    S = state.S + v
    M = state.M + c.vth_mean
    over = v > c.vth_early
    early = over & c.early_on
    mean = (S > M) & c.mean_on
    new = ReadoutState(v, S, M, state.armed, state.early_sent, state.q)
    if c.rest_steps:
        early, mean, new = trigger_step(over, early, mean, new, c.rest_steps, c.M_rest)
    return early.to(torch.int64), mean.to(torch.int64), new


def trigger_step(over: torch.Tensor, early: torch.Tensor, mean: torch.Tensor,
                 state: ReadoutState, rest_steps: int, M_rest: int = 0
                 ) -> tuple[torch.Tensor, torch.Tensor, ReadoutState]:
    """The readout's arming rule (``rest_steps = N > 0``, :class:`~eevact.quantize.ir.LIReadout`):
    the level comparisons ``over``, ``early``, ``mean`` (bool ``(B, n)``) of this step in,
    the trigger events out. An early event is the first crossing since the readout was
    armed; a final (mean) event disarms it and restarts the accumulators; ``N`` quiet steps
    in a row (no class over the early level) re-arm it and restart them again (``S = 0``,
    ``M = M_rest``)."""
    armed = state.armed.bool()[:, None]
    early = early & armed & ~state.early_sent.bool()[:, None]
    mean = mean & armed
    fired, active = mean.any(dim=1), over.any(dim=1)
    sent = state.early_sent | early.any(dim=1).to(torch.int64)
    q = torch.where(active | fired, 0, (state.q + 1).clamp_(max=rest_steps))
    rest = ~fired & (q == rest_steps)
    restart = (fired | rest)[:, None]
    S = state.S.masked_fill(restart, 0)
    M = state.M.masked_fill(restart, M_rest)
    armed = torch.where(fired, 0, torch.where(rest, 1, state.armed))
    sent = torch.where(rest, 0, sent)
    return early, mean, ReadoutState(state.v, S, M, armed, sent, q)


# --- synapses ----------------------------------------------------------------------------

def _float32_is_exact() -> bool:
    """True when torch's float32 conv/matmul on this CPU are plain IEEE float32 (nothing here
    sets these switches; a user's global setting is respected by falling back to float64)."""
    if torch.get_float32_matmul_precision() != "highest":
        return False
    if not torch.backends.mkldnn.enabled:
        return False  # without oneDNN, torch may use NNPACK (Winograd/FFT) for float32 conv
    for owner in (torch.backends, getattr(torch.backends.mkldnn, "conv", None),
                  getattr(torch.backends.mkldnn, "matmul", None)):
        if getattr(owner, "fp32_precision", "none") not in ("none", "ieee"):
            return False
    return True


def exact_linear(x: torch.Tensor, apply: Callable[[torch.Tensor], torch.Tensor],
                 row_l1: int, x_max: int | None = None, as_float: bool = False) -> torch.Tensor:
    """``apply(x)`` exactly, for an integer linear map ``apply`` (conv or matmul with fixed
    integer weights) evaluated in floating point.

    ``x``: int64. ``row_l1`` = ``max_o Σ_i |w[o, i]|``. With ``bound = row_l1 · max|x|``
    (which bounds every product and every partial sum of the map): float32 when
    ``bound < 2**24``, float64 when ``bound < 2**53``, otherwise the digit split
    ``x = hi · 2**k + lo`` (``lo = x & (2**k − 1)``, ``hi = x >> k``, exact for negative
    ``x`` too) with ``row_l1 · 2**k < 2**53``, recombined in int64. ``apply`` receives a
    float tensor of ``x``'s shape and returns the float result. ``x_max``: a known bound on
    ``max|x|`` (e.g. 1 for spikes), which saves a pass over ``x``. Returns int64, or with
    ``as_float`` the float32 result itself where float32 was exact (integers, < 2**24).
    """
    if x_max is None:
        x_max = int(x.abs().max()) if x.numel() else 0
    bound = row_l1 * x_max
    if bound < _FLOAT32_EXACT and x.device.type == "cpu" and _float32_is_exact():
        out = apply(x.to(torch.float32))
        return out if as_float else out.to(torch.int64)
    if bound < _FLOAT64_EXACT:
        return apply(x.to(torch.float64)).to(torch.int64)
    k = max(1, (_FLOAT64_EXACT // max(row_l1, 1)).bit_length() - 1)
    lo, hi = x & ((1 << k) - 1), x >> k
    return exact_linear(hi, apply, row_l1) * (1 << k) + exact_linear(lo, apply, row_l1)


#: Every this many calls a synapse operator times both its ways again, to follow a change in
#: its input's sparsity (a network falls silent, or wakes up).
REPROBE_CALLS = 16
#: The fraction of a call's items (at least one) that a timing probe runs both ways: the
#: same items, so that the two per-item costs compare like with like, and few of them, so
#: that running the slower way costs little (a dense conv of sparse spikes can be 8× slower).
PROBE_FRACTION = 1 / 16


class _EventDriven:
    """A synapse operator's two ways to the exact integer sums of its linear map: the dense
    operator (:func:`exact_linear`: oneDNN's conv or matmul in float) and an event-driven
    scatter kernel of :mod:`eevact.sim.kernels` (work ∝ non-zero inputs). Which is faster
    depends on the input's density and on the layer's shape (measured,
    ``make bench-kernels``: the event-driven conv wins below about 2–3 % non-zero inputs
    on every conv of the tiny graph, the input frames' included, the Dense below about
    16 %), so each operator times both on a slice of its own inputs (:data:`PROBE_FRACTION`,
    every :data:`REPROBE_CALLS` calls) and runs the rest the faster way. Both sums are exact
    integers, so the choice changes no value, only the time."""

    def _init_events(self, kernel, taps: torch.Tensor, args: tuple, out_shape: tuple):
        self._kernel, self._args, self._out_shape = kernel, args, out_shape
        self._taps32 = taps.to(torch.float32).contiguous().numpy()
        self._taps64 = taps.to(torch.int64).contiguous().numpy()
        self._seconds_per_element = {"events": None, "dense": None}
        self._calls = 0
        self.force: str | None = None  # "events" or "dense": no timing (tests)

    def to(self, device) -> "_EventDriven":
        """The operator with its weight tensors on ``device`` (a copy; the numba taps stay:
        off the CPU only the dense way runs)."""
        moved = copy.copy(self)
        for key, value in vars(self).items():
            if isinstance(value, torch.Tensor):
                setattr(moved, key, value.to(device))
        return moved

    def _sums(self, way: str, x: torch.Tensor, x_max: int, out: torch.Tensor) -> None:
        """``out = apply(x)`` one way (``out``: float32 where float32 is exact, else int64)."""
        as_float = out.dtype == torch.float32
        if way == "dense":
            out.copy_(exact_linear(x, self._apply, self.row_l1, x_max, as_float))
        else:
            self._kernel(x.contiguous().numpy(), self._taps32 if as_float else self._taps64,
                         *self._args, out.numpy())

    def _probe(self, x: torch.Tensor, x_max: int, out: torch.Tensor) -> None:
        """Times both ways on ``x`` (the first probe twice: its first calls load kernels)."""
        cost = self._seconds_per_element
        for _ in range(2 if cost["events"] is None else 1):
            for way in cost:
                t0 = time.perf_counter()
                self._sums(way, x, x_max, out)
                seconds = (time.perf_counter() - t0) / x.numel()
                cost[way] = seconds if cost[way] is None else (cost[way] + seconds) / 2

    def _exact_sums(self, x: torch.Tensor, x_max: int, as_float: bool) -> torch.Tensor:
        """``apply(x)`` exactly, as :func:`exact_linear` returns it (int64, or float32 when
        ``as_float`` and float32 is exact), the faster way."""
        if x.is_floating_point() or x.numel() == 0 or x.device.type != "cpu":
            return exact_linear(x, self._apply, self.row_l1, x_max, as_float)
        as_float = (as_float and self.row_l1 * x_max < _FLOAT32_EXACT and x.device.type == "cpu"
                    and _float32_is_exact())
        out = torch.empty((x.shape[0], *self._out_shape),
                          dtype=torch.float32 if as_float else torch.int64)
        cost, done = self._seconds_per_element, 0
        if self.force is None:
            if self._calls % REPROBE_CALLS == 0 or None in cost.values():
                done = max(1, int(x.shape[0] * PROBE_FRACTION))
                self._probe(x[:done], x_max, out[:done])
            self._calls += 1
        way = self.force or min(cost, key=cost.get)
        if done < x.shape[0]:
            self._sums(way, x[done:], x_max, out[done:])
        return out


class _ConvOp(_EventDriven):
    """A Conv node's weights in torch form; ``frames`` maps ``(N, C, H, W)`` int64 to the
    24-bit wrapped ``(N, C', H', W')`` int64 output, without delay."""

    def __init__(self, p: Conv):
        self.p = p
        w = _as_long(p.weight)
        if w.dim() != 4:
            raise InputError(f"conv weight has shape {tuple(w.shape)}, expected (out, in, kh, kw)")
        self.w64 = w.to(torch.float64)
        self.w32 = w.to(torch.float32)
        self.row_l1 = int(w.abs().sum(dim=(1, 2, 3)).max()) if w.numel() else 0
        self.stride, self.padding = tuple(int(s) for s in p.stride), tuple(int(s) for s in p.padding)
        (C, H, W), (Co, Ho, Wo) = tuple(p.in_shape), tuple(p.out_shape)
        expected = (Co, C) + tuple((size + 2 * pad - k) // st + 1 for size, pad, k, st in
                                   zip((H, W), self.padding, w.shape[2:], self.stride))
        if (tuple(w.shape[:2]) + (Ho, Wo)) != expected or min(self.stride) < 1:
            raise InputError(f"conv weight {tuple(w.shape)}, stride {self.stride}, padding "
                             f"{self.padding} do not map {tuple(p.in_shape)} to {tuple(p.out_shape)}")
        from eevact.sim.kernels import scatter_conv
        self._init_events(scatter_conv, w.permute(1, 2, 3, 0), self.stride + self.padding,
                          (Co, Ho, Wo))

    def _apply(self, xf: torch.Tensor) -> torch.Tensor:
        w = self.w32 if xf.dtype == torch.float32 else self.w64
        return F.conv2d(xf, w, stride=self.stride, padding=self.padding)

    def frames(self, x: torch.Tensor, x_max: int | None = None, as_float: bool = False) -> torch.Tensor:
        """Lava's ``PyConvModelFixed``: ``utils.conv`` (a true convolution with scipy, on
        the builder's flipped and transposed kernel = this cross-correlation), then
        ``clamp_precision`` = ``signed_clamp(x, bits=24)``, a wrap modulo 2**24. Lava casts
        the float64 sum to int32 before that wrap; the two agree while |sum| < 2**31.
        The wrap is skipped when ``row_l1 · max|x| < 2**23`` proves it the identity."""
        if x_max is None:
            x_max = int(x.abs().max()) if x.numel() else 0
        in_24_bits = self.row_l1 * x_max < (1 << (STATE_BITS - 1))
        out = self._exact_sums(x, x_max, as_float and in_24_bits)
        if in_24_bits:
            return out
        return wrap_signed(out, STATE_BITS)

    def fanout(self) -> torch.Tensor:
        """Per input element ``(C, H, W)``: how many (output, non-zero weight) pairs read it,
        i.e. the adjoint conv of ones with the non-zero pattern (int64)."""
        C, H, W = self.p.in_shape
        _, Ho, Wo = self.p.out_shape
        kh, kw = self.w64.shape[2:]
        extra = tuple(size + 2 * pad - k - (o - 1) * s for size, pad, k, o, s in
                      zip((H, W), self.padding, (kh, kw), (Ho, Wo), self.stride))
        ones = torch.ones((1, self.w64.shape[0], Ho, Wo), dtype=torch.float64)
        fan = F.conv_transpose2d(ones, (self.w64 != 0).to(torch.float64), stride=self.stride,
                                 padding=self.padding, output_padding=extra)
        return fan[0].to(torch.int64)


class _DenseOp(_EventDriven):
    """A Dense node's weights in torch form; ``frames`` maps ``(N, in)`` int64 to the
    ``(N, out)`` int64 output Lava's port carries, without delay."""

    def __init__(self, p: Dense):
        self.p = p
        w = _as_long(p.weight)
        if w.dim() != 2:
            raise InputError(f"dense weight has shape {tuple(w.shape)}, expected (out, in)")
        self.w = w
        self.wt64 = w.t().to(torch.float64).contiguous()
        self.wt32 = w.t().to(torch.float32).contiguous()
        self.row_l1 = int(w.abs().sum(dim=1).max()) if w.numel() else 0
        self.exp = int(p.weight_exp)
        self.graded = int(p.num_message_bits) > 0
        # Lava stores a mixed-sign matrix as 2·w with weight_exp − 1 (8-bit weights, the sign
        # sharing the field; eevact.deploy.graph.lava_dense_weights)
        self.doubled = bool((w > 0).any() and (w < 0).any())
        from eevact.sim.kernels import scatter_dense
        self._init_events(scatter_dense, w.t(), (), (w.shape[0],))

    def _apply(self, xf: torch.Tensor) -> torch.Tensor:
        return xf @ (self.wt32 if xf.dtype == torch.float32 else self.wt64)

    def frames(self, x: torch.Tensor, x_max: int | None = None, as_float: bool = False) -> torch.Tensor:
        """Lava's ``PyDenseModelBitAcc.run_spk``::

            if self.num_message_bits.item() > 0:
                a_accum = self.weights.dot(s_in)            # int32 · int32: int32
            else:
                s_in = self.s_in.recv().astype(bool)
                a_accum = self.weights[:, s_in].sum(axis=1)  # int32 summed: int64
            self.a_buff = (np.left_shift(a_accum, self.weight_exp) if self.weight_exp > 0
                           else np.right_shift(a_accum, -self.weight_exp))

        so binary input is ``x != 0``, a negative exponent is an arithmetic (floor, toward
        −∞) shift, and the result is stored into the int32 ``a_out`` port. The builder
        stores a mixed-sign matrix as ``2·w`` with ``weight_exp − 1`` (Loihi's 8-bit
        field), so Lava's accumulator holds ``2·(w @ s)``: the same result after the shift,
        except where the graded int32 product wraps, which is modelled here as Lava does it.
        """
        if not self.graded:
            x, x_max = (x != 0), 1
            if self.exp == 0 and self.row_l1 < (1 << 31):  # no shift, no int32 wrap possible
                return self._exact_sums(x, 1, as_float)
        if x_max is None:
            x_max = int(x.abs().max()) if x.numel() else 0
        acc = self._exact_sums(x, x_max, False)
        exp = self.exp
        if self.doubled:
            acc, exp = acc * 2, exp - 1
        if self.graded:
            acc = wrap_int32(acc)
        acc = acc << exp if exp > 0 else acc >> -exp
        return wrap_int32(acc)

    def fanout(self) -> torch.Tensor:
        """Per input: the number of non-zero weights in its column (int64 ``(in,)``)."""
        return (self.w != 0).sum(dim=0).to(torch.int64)


class _DelayDenseOp(_DenseOp):
    """A Dense node with synaptic delays (``Dense.delay`` not all 0): Lava's ``DelayDense``
    (``PyDelayDenseModelBitAcc``). ``frames`` maps ``(N, in)`` int64 to ``(N, R)`` int64:
    the shifted sum of every (output, delay) pair some synapse has, one column per pair
    (``rows_out``: its output; ``groups``: ``(d, start, stop)``, the columns of delay
    ``d``), unwrapped; :func:`_delay_dense_steps` places each column ``1 + d`` steps later
    and wraps the total to int32.

    Lava's step (``run_spk``, after sending ``a_buff[:, 0]``)::

        a_accum = (vstack([where(delays == k, weights, 0) for k in 0..D]) * s_in).sum(1)
        a_buff[:, 0] = 0;  a_buff = roll(a_buff, -1)        # column k now holds step t+1+k
        a_buff += shift(a_accum.reshape(D + 1, out).T, weight_exp)   # int32 buffer

    so every delay's sum is shifted on its own (``np.left_shift``/``right_shift`` of the
    int64 sum: a floor for a negative exponent), and the int32 buffer wraps the total. The
    weights are Lava's stored ones (a mixed-sign matrix as ``2w`` with ``weight_exp − 1``,
    as :class:`_DenseOp`). A graded input is multiplied element-wise in int32 before the
    (int64) sum; that product cannot wrap while ``max|stored w| · max|x| < 2**31``, which is
    checked (a payload beyond it is refused: not modelled)."""

    def __init__(self, p: Dense):
        super().__init__(p)
        rows_out, blocks, self.groups, start = [], [], [], 0
        for d, wd in p.delay_groups().items():
            live = np.flatnonzero((wd != 0).any(axis=1))
            if live.size:
                rows_out.append(live)
                blocks.append(wd[live])
                self.groups.append((d, start, start + live.size))
                start += live.size
        if not blocks:  # every weight 0: one zero column, so that the sums have a shape
            rows_out, blocks = [np.zeros(1, dtype=np.int64)], [np.zeros((1, self.w.shape[1]), np.int64)]
        wc = torch.from_numpy(np.concatenate(blocks).astype(np.int64))
        self.rows_out = torch.from_numpy(np.concatenate(rows_out).astype(np.int64))
        self.max_delay = int(p.max_delay())
        self.width = int(wc.shape[0])
        self.wt64 = wc.t().to(torch.float64).contiguous()
        self.wt32 = wc.t().to(torch.float32).contiguous()
        self.max_stored = int(self.w.abs().max()) * (2 if self.doubled else 1) if self.w.numel() else 0
        from eevact.sim.kernels import scatter_dense
        self._init_events(scatter_dense, wc.t(), (), (self.width,))

    def frames(self, x: torch.Tensor, x_max: int | None = None, as_float: bool = False) -> torch.Tensor:
        if not self.graded:
            x, x_max = (x != 0), 1
        elif x_max is None:
            x_max = int(x.abs().max()) if x.numel() else 0
        if self.graded and self.max_stored * x_max >= (1 << 31):
            raise InputError(f"a graded Dense with synaptic delays and payloads up to {x_max}: "
                             f"Lava's DelayDense multiplies in int32, and a weight of "
                             f"{self.max_stored} times that can wrap (not modelled)")
        acc = self._exact_sums(x, x_max, False)
        exp = self.exp
        if self.doubled:
            acc, exp = acc * 2, exp - 1
        return acc << exp if exp > 0 else acc >> -exp


def _delay_dense_steps(op: _DelayDenseOp, s: torch.Tensor, pending: torch.Tensor | None,
                       x_max: int | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """A delayed Dense over the chunk ``s (T, B, in)``: ``a[t] = wrap32(Σ_d shift(W_d @
    s[t − 1 − d]))`` and the new ``pending (D + 1, B, out)``: what the chunk's inputs (and
    earlier ones) still owe the next ``D + 1`` steps, unwrapped (Lava's ``a_buff``);
    ``pending`` of the previous chunk (None: zeros) is added to this chunk's first steps."""
    T, B = s.shape[:2]
    sums = op.frames(s.reshape(T * B, *s.shape[2:]), x_max).reshape(T, B, -1)
    D, n_out = op.max_delay, op.w.shape[0]
    out = torch.zeros((T + D + 1, B, n_out), dtype=torch.int64, device=sums.device)
    if pending is not None:
        out[:D + 1] += pending
    for d, start, stop in op.groups:
        out[d + 1:d + 1 + T].index_add_(2, op.rows_out[start:stop], sums[:, :, start:stop])
    return wrap_int32(out[:T]), out[T:].clone()


def _delayed(s: torch.Tensor, previous: torch.Tensor | None) -> torch.Tensor:
    """``out[t] = s[t − 1]`` with ``out[0] = previous`` (zeros when None): the one-step
    synaptic delay of Lava's send-then-compute ``run_spk``."""
    out = torch.empty_like(s)
    out[0] = 0 if previous is None else previous
    out[1:] = s[:-1]
    return out


def _time_major(s, feature_shape: tuple[int, ...], what: str) -> torch.Tensor:
    s = torch.as_tensor(s)
    if s.is_floating_point() or s.is_complex():
        raise InputError(f"{what} must be an integer tensor, got {s.dtype}")
    if s.dim() != 2 + len(feature_shape) or tuple(s.shape[2:]) != tuple(feature_shape):
        raise InputError(f"{what} has shape {tuple(s.shape)}, expected (T, B, "
                         f"{', '.join(str(d) for d in feature_shape)})")
    return s.to(torch.int64)


def _synapse_all_steps(op, s: torch.Tensor, previous: torch.Tensor | None = None,
                       x_max: int | None = None, as_float: bool = False) -> torch.Tensor:
    T, B = s.shape[:2]
    out = op.frames(_delayed(s, previous).reshape(T * B, *s.shape[2:]), x_max, as_float)
    return out.reshape(T, B, *out.shape[1:])


def conv_all_steps(s, p: Conv) -> torch.Tensor:
    """All steps of a Conv node at once: ``a[t] = wrap24(conv(s[t − 1]))``, ``a[0] = 0``.

    ``s``: integer ``(T, B, C, H, W)``; the conv is the cross-correlation
    ``a[o, y, x] = Σ_{i,ky,kx} w[o, i, ky, kx] · s[i, y·sy + ky − py, x·sx + kx − px]`` of
    ``torch.nn.functional.conv2d`` on the IR's 8-bit weights (no ``weight_exp``: Lava's Conv
    ignores it), graded input (the builder uses ``num_message_bits > 0``), output wrapped to
    signed 24 bits as Lava's ``signed_clamp`` does. Returns int64 ``(T, B, C', H', W')``.
    """
    op = _ConvOp(p)
    out = _synapse_all_steps(op, _time_major(s, tuple(p.in_shape), "conv input"))
    _check_shape(out.shape[2:], p.out_shape, "conv output")
    return out


def dense_all_steps(s, p: Dense) -> torch.Tensor:
    """All steps of a Dense node at once: ``a[t] = wrap32(shift(W @ s[t − 1], weight_exp))``;
    with synaptic delays ``a[t] = wrap32(Σ_d shift(W_d @ s[t − 1 − d], weight_exp))``
    (:class:`~eevact.quantize.ir.Dense`, :class:`_DelayDenseOp`).

    ``s``: integer ``(T, B, N)``, binary (``s != 0``) when ``num_message_bits == 0``; the
    shift is ``<< weight_exp`` or, for a negative exponent, an arithmetic ``>>`` (rounds
    toward −∞, as ``np.right_shift``); ``a[0] = 0``. Returns int64 ``(T, B, out)``.
    """
    w = np.asarray(p.weight)
    s = _time_major(s, (w.shape[1],), "dense input")
    if p.max_delay():
        return _delay_dense_steps(_DelayDenseOp(p), s, None)[0]
    return _synapse_all_steps(_DenseOp(p), s)


def _check_shape(got, expected, what: str) -> None:
    if tuple(got) != tuple(expected):
        raise InputError(f"{what} has shape {tuple(got)}, but the IR says {tuple(expected)}")


# --- running a network ----------------------------------------------------------------------

def trace_vars(node_type: type) -> tuple[str, ...]:
    """The variables a node type records in a trace: its declared ``TRACE``
    (:class:`eevact.quantize.ir.NodeBase`); the same names as its Lava Vars/OutPorts."""
    return tuple(node_type.TRACE)


@dataclass(frozen=True)
class NeuronRule:
    """How the reference runs one neuron node type (every node that is not wiring, a
    synapse or the input): the integer rule written once in torch, behind four calls.

    ``prepare(program, name, node) -> consts``: the node's parameters as the step uses them
    (once per run; may record static facts on ``program``). ``zeros(node, batch) -> state``.
    ``run(program, name, node, a, state, consts, record, recurrent) -> (out, recorded,
    state)``: one chunk of steps, ``a`` the synaptic input ``(n, B, *shape)``, ``recurrent``
    the operator of the synapse on the node's recurrent edge (None without one);
    ``recorded`` holds the node's ``TRACE`` variables of the chunk (all of them when
    ``record``; at least what the readout needs otherwise). ``output_bound``: a static
    bound on ``max|out|`` (None: unknown), ``binary_output``: outputs only in {0, 1}.
    ``torch_run``: the same as ``run`` with torch operations only, one step of the rule's
    step function at a time (the ``torch`` engine: any device); it always records.
    ``observe(name, node, a, recorded, before, valid, counts, t0) -> before``: counts, into
    the dict ``counts``, the (step, unit) pairs of the chunk where the rule's states met
    their clip or wrap (:mod:`eevact.sim.observe`; ``a`` int64, ``recorded`` the chunk's
    trace, ``before`` what the observer needs of the step before the chunk, a ``zeros``
    state at the start, ``valid (T, B)`` the recordings' valid steps, ``t0`` the chunk's
    first step) and returns ``before`` for the next chunk; or None, with ``unobserved``
    saying why nothing is counted (the report shows it).
    """
    prepare: Callable
    zeros: Callable
    run: Callable
    output_bound: int | None = None
    binary_output: bool = False
    torch_run: Callable | None = None
    observe: Callable | None = None
    unobserved: str | None = None


#: Neuron node type -> its rule. A unit module adds its entry with :func:`register_rule`.
NEURON_RULES: dict[type, NeuronRule] = {}


def register_rule(node_type: type, rule: NeuronRule) -> None:
    NEURON_RULES[node_type] = rule


@dataclass
class ReferenceResult:
    """What :func:`run_reference` returns.

    ``readout``: the LIReadout's ``v``, ``S``, ``early``, ``mean``, int64 ``(T, B, n)``.
    ``trace``: with ``record=True``, ``{node: {var: int64 (T, B, *shape)}}`` in the IR's
    layout (each node type's declared ``TRACE``), else None. ``synops``: per synapse node,
    ``{"macs": (B,), "acs": (B,)}`` int64 counts over the whole run (NeuroBench style: a
    non-zero input element times a non-zero weight it meets is one op; ACs when the node's
    input can only hold values in {−1, 0, 1}, MACs otherwise; every input step the synapse
    receives is counted, also the last one, whose result Lava computes after the run).
    """
    readout: dict[str, torch.Tensor]
    trace: dict[str, dict[str, torch.Tensor]] | None = None
    synops: dict[str, dict[str, torch.Tensor]] = field(default_factory=dict)


def scores_mean(result: ReferenceResult) -> torch.Tensor:
    """Mean-membrane prediction scores at every step, int64 ``(T, B, n)``: ``S`` itself,
    since ``S[t] / (t + 1)`` has the same argmax over classes as ``S[t]``."""
    return result.readout["S"]


#: How the reference computes: ``compiled`` (numba kernels and event-driven synapses; CPU
#: only, the default there) or ``torch`` (every rule's torch step function, one step at a
#: time, dense synapses in float64: any torch device; the same integers).
ENGINES = ("compiled", "torch")


def _device_and_engine(device, engine: str | None) -> tuple[torch.device, str]:
    try:
        device = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError(f"unknown device {device!r} (cpu, cuda, cuda:N)") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise InputError(f"device {device}: CUDA is not available on this machine")
    engine = engine or ("compiled" if device.type == "cpu" else "torch")
    if engine not in ENGINES:
        raise InputError(f"unknown engine {engine!r} ({', '.join(ENGINES)})")
    if engine == "compiled" and device.type != "cpu":
        raise InputError(f"the compiled engine runs on the CPU only, not on {device}")
    return device, engine


def to_device(obj, device):
    """A rule's constants or state (a tensor, a tuple of them, or a dataclass holding them)
    with every tensor moved to ``device``."""
    if isinstance(obj, torch.Tensor):
        return obj.to(device)
    if isinstance(obj, tuple):
        return tuple(to_device(x, device) for x in obj)
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        moved = {f.name: to_device(getattr(obj, f.name), device) for f in dataclasses.fields(obj)
                 if f.init and isinstance(getattr(obj, f.name), (torch.Tensor, tuple))}
        return dataclasses.replace(obj, **moved)
    return obj


class _Program:
    """An IR network prepared for running: order, consumers, per-node torch operators."""

    def __init__(self, net: IntNetwork, device="cpu", engine: str | None = None):
        try:
            net.validate()
        except ValueError as exc:
            raise InputError(f"invalid integer network: {exc}") from None
        self.device, self.engine = _device_and_engine(device, engine)
        self.net = net
        self.order = net.topological_order()
        self.preds = {n: net.predecessors(n) for n in self.order}
        self.consumers = {n: len(net.successors(n)) for n in self.order}
        self.input = net.input_name
        self.output = net.output_name
        self.ops, self.fanouts = {}, {}
        self.feature_shape: dict[str, tuple[int, ...]] = {}
        self.binary: dict[str, bool] = {}  # node output only takes values in {−1, 0, 1}
        self.input_max: dict[str, int | None] = {}
        self.a_bound: dict[str, int] = {}
        self.float_out: set[str] = set()  # synapses whose (non-recorded) output stays float
        self.recurrent = {dst: src for src, dst in net.recurrent_edges}
        self.work_width: dict[str, int] = {}  # a node's widest per-step tensor, where wider than its output
        for name in self.order:
            self._prepare(name, net.nodes[name])
        if self.engine == "torch":
            for name, op in self.ops.items():
                if isinstance(op, _EventDriven):
                    op = op.to(self.device)
                    op.force = "dense"  # the numba scatter kernels are the compiled engine's
                    self.ops[name] = op
                else:
                    self.ops[name] = to_device(op, self.device)
            self.fanouts = {n: f.to(self.device) for n, f in self.fanouts.items()}

    def _prepare(self, name: str, node) -> None:
        preds = self.preds[name]
        in_shape = self.feature_shape[preds[0]] if preds else None
        if isinstance(node, Input):
            shape, binary = tuple(node.shape), int(node.max_count) <= 1 and int(node.min_count) >= -1
        elif isinstance(node, Conv):
            _check_shape(in_shape, node.in_shape, f"input of conv {name!r}")
            op = self.ops[name] = _ConvOp(node)
            self.fanouts[name] = op.fanout()
            shape, binary = tuple(node.out_shape), False
        elif isinstance(node, Dense):
            op = self.ops[name] = _DelayDenseOp(node) if node.max_delay() else _DenseOp(node)
            if isinstance(op, _DelayDenseOp):
                self.work_width[name] = op.width  # its per-(output, delay) sums
            _check_shape(in_shape, (op.w.shape[1],), f"input of dense {name!r}")
            self.fanouts[name] = op.fanout()
            shape, binary = (op.w.shape[0],), False
        elif isinstance(node, Flatten):
            _check_shape(in_shape, node.in_shape, f"input of flatten {name!r}")
            shape, binary = (int(np.prod(node.in_shape)),), self.binary[preds[0]]
        elif isinstance(node, Concat):
            for p in preds:
                if len(self.feature_shape[p]) != 1:
                    raise InputError(f"concat {name!r} input {p!r} is not 1-D "
                                     f"(shape {self.feature_shape[p]})")
            shape = (sum(self.feature_shape[p][0] for p in preds),)
            binary = all(self.binary[p] for p in preds)
        elif type(node) in NEURON_RULES:
            rule = NEURON_RULES[type(node)]
            try:
                shape = tuple(node.output_shape(name, [in_shape]))
            except ValueError as exc:
                raise InputError(str(exc)) from None
            self.ops[name] = rule.prepare(self, name, node)
            binary = rule.binary_output
        else:
            raise InputError(f"node {name!r} has unsupported type {type(node).__name__}")
        self.feature_shape[name], self.binary[name] = shape, binary
        # A static bound on max|output| where the node type gives one (saves a pass per synapse).
        if isinstance(node, Input):
            self.input_max[name] = max(int(node.max_count), -int(node.min_count))
        elif type(node) in NEURON_RULES:
            self.input_max[name] = NEURON_RULES[type(node)].output_bound
        elif isinstance(node, (Flatten, Concat)):
            bounds = [self.input_max[p] for p in preds]
            self.input_max[name] = None if None in bounds else max(bounds)
        else:
            self.input_max[name] = None

    def batch_size(self, batch: int, T: int) -> int:
        """Recordings run together by default: all of them, unless a chunk of the widest
        node would then hold fewer than :data:`MIN_CHUNK_STEPS` steps. A neuron kernel keeps
        a block of neurons in cache over the steps of a chunk, so one step per chunk of a
        wide batch (a paper-size layer is 80,000 neurons per recording) would stream every
        state through memory at every step."""
        widest = self._widest()
        fit = CHUNK_ELEMENTS // max(1, MIN_CHUNK_STEPS * widest)
        return max(1, min(batch, fit)) if T >= MIN_CHUNK_STEPS else batch

    def _widest(self) -> int:
        return max([int(np.prod(s)) for s in self.feature_shape.values()]
                   + list(self.work_width.values()))

    def chunk_steps(self, batch: int, T: int) -> int:
        widest = self._widest()
        return max(1, min(T, CHUNK_ELEMENTS // max(1, batch * widest)))


def _prepare_frames(frames, node: Input) -> torch.Tensor:
    if isinstance(frames, np.ndarray):
        frames = torch.from_numpy(frames)
    frames = torch.as_tensor(frames).cpu()
    if frames.is_floating_point() or frames.is_complex():
        raise InputError(f"frames must hold integer event counts, got dtype {frames.dtype}")
    if frames.dim() != 5 or tuple(frames.shape[2:]) != tuple(node.shape):
        raise InputError(f"frames have shape {tuple(frames.shape)}, expected (T, B, "
                         f"{', '.join(str(d) for d in node.shape)})")
    if frames.shape[0] == 0 or frames.shape[1] == 0:
        raise InputError(f"frames have shape {tuple(frames.shape)}: no steps or no recordings")
    # unsigned counts cannot be negative; a min is one pass without a temporary (a signed
    # input, Input.min_count < 0, is clipped to its range instead)
    if int(node.min_count) >= 0 and frames.dtype not in (torch.bool, torch.uint8) \
            and int(frames.min()) < 0:
        raise InputError("frames hold negative event counts")
    return frames


#: What each platform's probe reports as a LIF's ``v`` on a step the neuron spikes: Lava's
#: CPU model (the default) records the state after the step, 0 after the spike's reset; a
#: Loihi 2 chip's probe reports 128, while the next step still starts from 0 (measured on
#: every one of the 275,436 spike steps of lava-dl's chip traces of PilotNet LIF, refDelay 1
#: in every layer, so whether it scales with the refractory delay is not known:
#: ``docs/results/chip-traces``). A probe's view only: no state changes.
SPIKE_STEP_V = {"lava": None, "loihi2": 128}


def probe_view(net: IntNetwork, trace: dict, probes: str = "lava") -> dict:
    """``trace`` as ``probes``' platform reports it (:data:`SPIKE_STEP_V`): with
    ``"loihi2"`` every ``LIF``'s ``v`` is 128 where its ``s`` fired (a new dict; the other
    variables are the same tensors); with ``"lava"`` the trace itself."""
    if probes not in SPIKE_STEP_V:
        raise InputError(f"probes must be one of {', '.join(SPIKE_STEP_V)}, got {probes!r}")
    value = SPIKE_STEP_V[probes]
    if value is None:
        return trace
    out = dict(trace)
    for name, node in net.nodes.items():
        if isinstance(node, LIF) and name in trace:
            variables = dict(trace[name])
            variables["v"] = torch.where(variables["s"] != 0, torch.full_like(variables["v"], value),
                                         variables["v"])
            out[name] = variables
    return out


def run_reference(net: IntNetwork, frames, *, record: bool = False,
                  batch_size: int | None = None, progress: bool = False,
                  chunk_steps: int | None = None, count_synops: bool = True,
                  observe: Callable | None = None, device="cpu",
                  engine: str | None = None, probes: str = "lava",
                  input_bias=None) -> ReferenceResult:
    """Runs the integer network on event-count frames, bit-exact with the Lava graph.

    ``frames``: integer tensor or array ``(T, B, *Input.shape)`` of non-negative counts;
    counts above ``Input.max_count`` are clipped to it (a signed input, ``Input.min_count
    < 0``, takes values down to ``min_count``: netx's SDNN inputs). Nodes run in
    ``net.topological_order()``: Flatten is a C-order reshape, Concat joins its inputs
    along the feature axis in edge order, synapses and neurons follow :func:`conv_all_steps`,
    :func:`dense_all_steps`, :func:`lif_step`, :func:`li_readout_step`.

    ``record``: also return every node's trace (int64; memory grows with T·B·neurons).
    ``batch_size``: recordings run together (default: all). ``chunk_steps``: steps fed
    forward together (default: as many as keep one node's chunk near
    :data:`CHUNK_ELEMENTS` elements); neither changes the result. ``progress``: a tqdm bar
    over steps × recordings. ``count_synops``: also count effective synaptic operations
    (``ReferenceResult.synops``; None when off). ``observe``: called as ``observe(b0, t0,
    name, node, ins, recorded)`` after every node's chunk, with the recordings' offset
    ``b0`` in ``frames``, the chunk's first step ``t0``, the node's inputs and its recorded
    ``TRACE`` variables (every node records while observed; nothing is kept for the
    result unless ``record``): how :mod:`eevact.sim.observe` counts saturations without
    holding a whole trace. ``device``, ``engine``: where and how it computes
    (:data:`ENGINES`; default the compiled engine on the CPU, the torch engine on any other
    device); results always come back on the CPU, the same integers either way.
    ``probes``: how the recorded trace reads the states (:func:`probe_view`): ``"lava"``
    (default: Lava's CPU model, bit-exact with eevact's Lava graph) or ``"loihi2"`` (what a
    Loihi 2 chip's probes report; the dynamics are the same). The chip's reset timing is
    the network's own (``import-netx --reset-timing loihi2``). ``input_bias``: one
    ``bias_mant`` per recording for the network's input layer of neurons (``(B, C, H, W)``,
    ``(B, C)`` or ``(B,)``; :func:`eevact.deploy.netx_import.check_input_bias`), replacing the
    node's own: lava-dl's way to feed a sample, each recording its own, in one batched run
    (the same integers as :func:`~eevact.deploy.netx_import.with_input_bias` one at a time).
    """
    if probes not in SPIKE_STEP_V:
        raise InputError(f"probes must be one of {', '.join(SPIKE_STEP_V)}, got {probes!r}")
    program = _Program(net, device, engine)
    frames = _prepare_frames(frames, net.nodes[program.input])
    T, B = frames.shape[:2]
    if batch_size is not None and int(batch_size) < 1:
        raise InputError(f"batch_size must be at least 1, got {batch_size}")
    if chunk_steps is not None and int(chunk_steps) < 1:
        raise InputError(f"chunk_steps must be at least 1, got {chunk_steps}")
    bias = None if input_bias is None else _input_bias(program, input_bias, B)
    bs = program.batch_size(B, T) if batch_size is None else min(int(batch_size), B)
    from tqdm import tqdm
    parts = []
    with torch.inference_mode(), tqdm(total=T * B, unit="step", disable=not progress,
                                      desc="reference") as bar:
        for b0 in range(0, B, bs):
            sub = frames[:, b0:b0 + bs]
            steps = program.chunk_steps(sub.shape[1], T) if chunk_steps is None else int(chunk_steps)
            biased = program if bias is None else _biased(program, *bias, b0, sub.shape[1])
            parts.append(_run_batch(biased, sub, record, steps, bar, count_synops,
                                    None if observe is None else
                                    (lambda *args, b0=b0: observe(b0, *args))))
    result = _concat_batches(parts)
    if record and probes != "lava":
        result = dataclasses.replace(result, trace=probe_view(net, result.trace, probes))
    return result


def _input_bias(program: _Program, input_bias, batch: int) -> tuple[str, torch.Tensor]:
    """``(input neurons, bias = bias_mant << bias_exp as (B, *shape) int64)``."""
    from eevact.deploy.netx_import import check_input_bias

    name, values = check_input_bias(program.net, input_bias, batched=True)
    if values.shape[0] != batch:
        raise InputError(f"input bias for {values.shape[0]} recordings, frames hold {batch}")
    node = program.net.nodes[name]
    shape = tuple(int(d) for d in node.shape)
    # each recording's bias broadcast as a node's own bias_mant is (_per_neuron)
    bias = torch.stack([torch.broadcast_to(_per_neuron(m << int(node.bias_exp), shape,
                                                       "input bias"), shape)
                        for m in torch.from_numpy(values)])
    return name, bias.contiguous()


def _biased(program: _Program, name: str, bias: torch.Tensor, b0: int, b: int) -> _Program:
    """``program`` with the LIF ``name``'s bias that of recordings ``b0 … b0 + b − 1``: a
    ``(b, *shape)`` bias broadcasts over the batch as a per-neuron one does."""
    out = copy.copy(program)
    out.ops = dict(program.ops)
    out.ops[name] = dataclasses.replace(program.ops[name],
                                        bias=bias[b0:b0 + b].to(program.device))
    return out


def _run_batch(program: _Program, frames: torch.Tensor, record: bool, steps: int,
               bar, count_synops: bool = True, observe: Callable | None = None) -> ReferenceResult:
    stream = ReferenceStream(program, frames.shape[1], record=record, count_synops=count_synops,
                             observe=observe)
    parts = []
    for t0 in range(0, frames.shape[0], steps):
        parts.append(stream.feed(frames[t0:t0 + steps]))
        bar.update(parts[-1].readout["v"].shape[0] * frames.shape[1])
    readout = {k: torch.cat([p.readout[k] for p in parts]) for k in parts[0].readout}
    trace = ({n: {k: torch.cat([p.trace[n][k] for p in parts]) for k in d}
              for n, d in parts[0].trace.items()} if record else None)
    return ReferenceResult(readout=readout, trace=trace, synops=stream.synops())


class ReferenceStream:
    """The network run forward one chunk of steps at a time, every state carried from one
    :meth:`feed` to the next: how a stream of any length runs in memory that does not grow
    with it (:func:`run_reference` is this over the chunks of a whole recording).

    ``net``: an :class:`IntNetwork` (or a prepared program); ``batch``: recordings run
    together. ``record``, ``count_synops``, ``observe``: as :func:`run_reference`.
    """

    def __init__(self, net, batch: int, *, record: bool = False, count_synops: bool = True,
                 observe: Callable | None = None, device="cpu", engine: str | None = None):
        self.program = net if isinstance(net, _Program) else _Program(net, device, engine)
        self.batch, self.record, self.observe = int(batch), record, observe
        self.steps = 0  # steps fed so far
        self.carry: dict[str, object] = {}
        self._synops = ({n: torch.zeros(self.batch, dtype=torch.int64, device=self.program.device)
                         for n in self.program.fanouts} if count_synops else None)

    def feed(self, frames) -> ReferenceResult:
        """Runs the next steps ``frames (t, B, *Input.shape)``; returns their readout (and,
        when recording, their trace), int64 ``(t, B, …)``; ``synops`` is left empty (the
        counts so far are :meth:`synops`)."""
        program = self.program
        net = program.net
        if not isinstance(frames, torch.Tensor) or frames.dim() != 5 or frames.shape[1] != self.batch:
            frames = _prepare_frames(frames, net.nodes[program.input])
        if frames.shape[1] != self.batch:
            raise InputError(f"frames hold {frames.shape[1]} recordings, the stream {self.batch}")
        frames = frames.to(program.device)
        max_count = int(net.nodes[program.input].max_count)
        record, observe = self.record, self.observe
        values: dict[str, torch.Tensor] = {}
        remaining = dict(program.consumers)
        pieces: dict[str, dict[str, torch.Tensor]] = {}
        readout: dict[str, torch.Tensor] = {}
        with torch.inference_mode():
            for name in program.order:
                node = net.nodes[name]
                ins = [values[p] for p in program.preds[name]]
                out, recorded = _run_node(program, name, node, ins, frames, max_count,
                                          self.carry, self._synops, record or observe is not None)
                kept = observe is not None or name == program.output or \
                    (record and trace_vars(type(node)))
                if program.device.type != "cpu" and kept:  # what is kept comes to the CPU
                    recorded = {k: v.cpu() for k, v in recorded.items()}
                if observe is not None:
                    observe(self.steps, name, node, [x.cpu() for x in ins], recorded)
                values[name] = out
                if record and trace_vars(type(node)):
                    pieces[name] = dict(recorded)
                if name == program.output:
                    readout = {k: recorded[k] for k in trace_vars(LIReadout)}
                for p in program.preds[name]:
                    remaining[p] -= 1
                    if remaining[p] == 0:
                        del values[p]  # consumed by all its successors
        self.steps += frames.shape[0]
        return ReferenceResult(readout=readout, trace=pieces if record else None, synops={})

    def synops(self) -> dict[str, dict[str, torch.Tensor]] | None:
        """Effective synaptic operations over every step fed so far (as
        :attr:`ReferenceResult.synops`), None when not counted."""
        if self._synops is None:
            return None
        syn = {}
        for n, count in self._synops.items():
            zero = torch.zeros_like(count)
            count = count.cpu()
            syn[n] = ({"macs": zero.cpu(), "acs": count.clone()} if _binary_input(self.program, n)
                      else {"macs": count.clone(), "acs": zero.cpu()})
        return syn


def _binary_input(program: _Program, name: str) -> bool:
    node = program.net.nodes[name]
    if isinstance(node, Dense) and not program.ops[name].graded:
        return True  # Lava's binary Dense sees `s_in.astype(bool)`
    return program.binary[program.preds[name][0]]


def _run_node(program: _Program, name: str, node, ins: list[torch.Tensor],
              frames: torch.Tensor, max_count: int, carry: dict, synops: dict, record: bool
              ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One node over one chunk of steps: its output ``(t, B, *shape)`` and the trace
    variables of that chunk (a LIF's ``u``, ``v`` only when recording)."""
    if isinstance(node, Input):
        low = int(node.min_count) if int(node.min_count) < 0 else None
        if record:
            s = frames.to(torch.int64).clamp_(min=low, max=max_count)
        else:  # counts stay in their (small) dtype; the first synapse converts them once
            s = frames if frames.dtype == torch.bool else frames.clamp(min=low, max=max_count)
        return s, {"s": s}
    if isinstance(node, (Conv, Dense)):
        (x,) = ins
        op = program.ops[name]
        if synops is not None:
            nonzero = (x != 0).sum(dim=0)
            synops[name] += (nonzero * program.fanouts[name]).reshape(nonzero.shape[0], -1).sum(dim=1)
        x_max = program.input_max[program.preds[name][0]]
        if isinstance(op, _DelayDenseOp):  # carries what its delays still owe (Lava's a_buff)
            a, carry[name] = _delay_dense_steps(op, x, carry.get(name), x_max)
            return a, {"a": a}
        a = _synapse_all_steps(op, x, carry.get(name), x_max,
                               as_float=not record and name in program.float_out)
        carry[name] = x[-1].clone()
        return a, {"a": a}
    if isinstance(node, Flatten):
        (x,) = ins
        return x.reshape(*x.shape[:2], -1), {}
    if isinstance(node, Concat):
        return torch.cat(ins, dim=2), {}
    (a,) = ins
    rule = NEURON_RULES[type(node)]
    state = carry.get(name)
    if state is None:
        state = to_device(rule.zeros(node, a.shape[1]), program.device)
    recurrent = program.recurrent.get(name)
    run = rule.torch_run if program.engine == "torch" else rule.run
    out, recorded, carry[name] = run(program, name, node, a, state, program.ops[name],
                                     record or name == program.output,
                                     None if recurrent is None else program.ops[recurrent])
    return out, recorded


# --- the rules of the two neuron types Lava has models for ---------------------------------

def _lif_prepare(program: "_Program", name: str, node: LIF) -> LIFConstants:
    """LIF constants, and the static bound on its synaptic input (``row_l1 · max|x|``) that
    lets a chunk skip the range pass; a PLIF whose bound is in range takes float64 input
    from its synapse (``program.float_out``)."""
    consts = LIFConstants.of(node)
    pred = program.preds[name][0]
    op = program.ops.get(pred)
    if isinstance(op, (_ConvOp, _DenseOp)):
        x_max = program.input_max[program.preds[pred][0]]
        if isinstance(op, _DenseOp):
            x_max = x_max if op.graded else 1  # binary Dense sees s != 0
        if x_max is not None and (isinstance(op, _ConvOp) or op.exp == 0):
            program.a_bound[name] = op.row_l1 * x_max
            if consts.keep_u == 0 and (program.a_bound[name] << ACT_SHIFT) < consts.max_uv \
                    and program.consumers[pred] == 1 and program.engine == "compiled":
                # the LIF always takes the float64 path: its synapse may hand over floats
                program.float_out.add(pred)
    return consts


def _lif_run(program, name, node, a, state, consts, record, recurrent):
    in_range = _chunk_provably_in_range(a, state, consts, program.a_bound.get(name))
    resets = resets_after(node, state.t, a.shape[0])
    if in_range and consts.keep_u == 0:  # every PLIF in range: one compiled pass
        carry = state if isinstance(state, PlifCarry) else PlifCarry.of(state, consts)
        s, trace = plif_pass(a, carry, consts, record, resets)
        return s, trace, carry
    if isinstance(state, PlifCarry):
        state = state.state()
    if in_range and not record:
        s, state = lif_chunk_in_range(a, state, consts, resets=resets)
        return s, {"s": s}, state
    return _lif_steps(a, state, node, consts, record, in_range)


def _lif_steps(a, state, node, consts, record, in_range):
    """The chunk one :func:`lif_step` at a time (torch only: any device), with the node's
    periodic reset (:func:`eevact.quantize.ir.resets_after`) after the steps it names:
    ``u`` and ``v`` recorded before it, the next step started from 0."""
    a = a.to(torch.int64)
    n, t0 = a.shape[0], state.t
    resets = resets_after(node, t0, n)
    s = torch.empty_like(a)
    u, v = (torch.empty_like(a), torch.empty_like(a)) if record else (None, None)
    for t in range(n):
        s[t], state = lif_step(a[t], state, node, consts, in_range=in_range)
        if record:
            u[t], v[t] = state.u, state.v
        if resets is not None and resets[t]:
            state = LIFState(torch.zeros_like(state.u), torch.zeros_like(state.v))
    state.t = t0 + n
    return s, ({"u": u, "v": v, "s": s} if record else {"s": s}), state


def _lif_torch(program, name, node, a, state, consts, record, recurrent):
    in_range = _chunk_provably_in_range(a, state, consts, program.a_bound.get(name))
    return _lif_steps(a, state, node, consts, True, in_range)


def _readout_torch(program, name, node, a, state, consts, record, recurrent):
    """:func:`li_readout_step` one step at a time (any device)."""
    a = a.to(torch.int64)
    out = {k: torch.empty_like(a) for k in trace_vars(LIReadout)}
    for t in range(a.shape[0]):
        early, mean, state = li_readout_step(a[t], state, node, consts)
        out["v"][t], out["S"][t], out["early"][t], out["mean"][t] = state.v, state.S, early, mean
    return out["v"], out, state


def _readout_run(program, name, node, a, state, consts, record, recurrent):
    """The chunk through :func:`eevact.sim.kernels.readout_chunk` (the rule of
    :func:`li_readout_step`, compiled: one pass instead of about ten torch operations per
    step); the readout is the network's output, so its trace is always kept."""
    from eevact.sim.kernels import readout_chunk

    c = consts
    a = a.to(torch.int64).contiguous()
    new = ReadoutState(*(x.clone().contiguous() for x in (state.v, state.S, state.M, state.armed,
                                                           state.early_sent, state.q)))
    v_out, S_out, early, mean = (torch.empty_like(a) for _ in range(4))
    readout_chunk(a.numpy(), c.keep.contiguous().numpy(), c.bias.contiguous().numpy(),
                  c.vth_early, c.vth_mean, c.early_on, c.mean_on, c.rest_steps, c.M_rest,
                  *(x.numpy() for x in (new.v, new.S, new.M, new.armed, new.early_sent, new.q)),
                  v_out.numpy(), S_out.numpy(), early.numpy(), mean.numpy(), c.v_limit)
    return v_out, {"v": v_out, "S": S_out, "early": early, "mean": mean}, new


def _lif_observe(name, node, a, rec, before, valid, counts, t0):
    """``u_wraps``: ``decay(u) + (a << 6)`` left ``(−2²³, 2²³]`` (Lava's rule wrapped the
    current); ``v_saturations``: ``decay(v) + u + bias`` beyond ``±limit`` (clipped). The
    step after a periodic reset starts from 0 (the trace holds the states before it)."""
    c = LIFConstants.of(node)
    u_prev, v_prev = counting.previous(rec["u"], before.u), counting.previous(rec["v"], before.v)
    resets = resets_after(node, t0, a.shape[0])
    if resets is not None:  # the step after a periodic reset starts from 0
        after = torch.from_numpy(resets[:-1])
        u_prev[1:][after] = 0
        v_prev[1:][after] = 0
    # each recomputation only where its bound (|decay(x)| ≤ |x|) allows a count
    counts.setdefault("u_wraps", 0)
    counts.setdefault("v_saturations", 0)
    if counting.peak(u_prev, a) * (1 << ACT_SHIFT) >= c.max_uv:
        current = decay(u_prev, c.keep_u) + (a << ACT_SHIFT)
        counting.count(counts, "u_wraps", (current > c.max_uv) | (current <= -c.max_uv), valid)
    if counting.peak(v_prev, rec["u"], c.bias) > c.v_limit:
        counting.count(counts, "v_saturations",
                       (decay(v_prev, c.keep_v) + rec["u"] + c.bias).abs() > c.v_limit, valid)
    if resets is not None and resets[-1]:
        return LIFState(torch.zeros_like(rec["u"][-1]), torch.zeros_like(rec["v"][-1]))
    return LIFState(rec["u"][-1].clone(), rec["v"][-1].clone())


def _readout_observe(name, node, a, rec, before, valid, counts, t0):
    """``v_saturations``: ``decay(v) + (a << 6) + bias`` beyond ``±limit``."""
    c = ReadoutConstants.of(node)
    v_prev = counting.previous(rec["v"], before.v)
    counts.setdefault("v_saturations", 0)
    if counting.peak(v_prev, c.bias) + counting.peak(a) * (1 << ACT_SHIFT) > c.v_limit:
        counting.count(counts, "v_saturations",
                       (decay(v_prev, c.keep) + (a << ACT_SHIFT) + c.bias).abs() > c.v_limit,
                       valid)
    # only v carries into the next chunk's count
    return dataclasses.replace(before, v=rec["v"][-1].clone())


register_rule(LIF, NeuronRule(prepare=_lif_prepare,
                              zeros=lambda node, batch: LIFState.initial(node, batch),
                              run=_lif_run, output_bound=1, binary_output=True,
                              torch_run=_lif_torch, observe=_lif_observe))
register_rule(LIReadout, NeuronRule(prepare=lambda program, name, node: ReadoutConstants.of(node),
                                    zeros=lambda node, batch: ReadoutState.initial(node, batch),
                                    run=_readout_run, torch_run=_readout_torch,
                                    observe=_readout_observe))


def lif_chunk_in_range(a: torch.Tensor, state: LIFState, c: LIFConstants, record: bool = False,
                       resets: np.ndarray | None = None
                       ) -> tuple[torch.Tensor, LIFState] | tuple[torch.Tensor, LIFState, dict]:
    """:func:`lif_step` with ``in_range=True`` over a chunk of steps ``a (n, B, *shape)``, in
    float64: returns the spikes ``(n, B, *shape)`` (bool: the synapses downstream convert
    them once, to the float type they compute in) and the final state.

    The same integers, fewer operations per step. In range (see :func:`lif_step`) every
    value is below 2²⁵ in magnitude and every decay product ``|x|·keep`` below 2³⁵, so
    float64 holds them exactly; ``keep/4096`` is a dyadic fraction, so ``x·(keep/4096)`` is
    the exact rational and ``trunc`` of it is Lava's sign-magnitude
    ``sign(x)·((|x|·keep) >> 12)`` (both round toward zero). With ``du = 4095``
    (``keep_u = 0``, every PLIF) ``u_t = a_t << 6`` needs no recursion and the loop is
    :func:`eevact.sim.kernels.plif_chunk`, one compiled pass over the chunk; otherwise five
    element-wise torch operations per step. ``record`` (``du = 4095`` only): also return the
    chunk's trace ``{"u", "v", "s"}`` (int64), ``u = a << 6`` and ``v`` from the same pass.
    ``resets``: bool ``(n,)``, the steps after which ``u`` and ``v`` are set to 0 (the node's
    periodic reset, :func:`eevact.quantize.ir.resets_after`; None: none); the final state's
    ``t`` is ``state.t + n``.
    """
    if c.keep_u == 0:
        carry = PlifCarry.of(state, c)
        s, trace = plif_pass(a, carry, c, record, resets)
        return (s, carry.state(), trace) if record else (s, carry.state())
    n = a.shape[0]
    keep_v = c.keep_v / DECAY_UNITY
    v = state.v.to(torch.float64)
    drive = a.to(torch.float64).mul_(1 << ACT_SHIFT)            # a << 6, exact (< 2²³)
    bias = c.bias.to(torch.float64)
    keep_u = c.keep_u / DECAY_UNITY
    u = state.u.to(torch.float64)
    spikes = torch.empty(a.shape, dtype=torch.bool)
    for t in range(n):
        u.mul_(keep_u).trunc_().add_(drive[t])
        v.mul_(keep_v).trunc_().add_(u).add_(bias)
        v.clamp_(-c.v_limit, c.v_limit)
        torch.gt(v, c.vth, out=spikes[t])
        v.masked_fill_(spikes[t], 0.0)
        if resets is not None and resets[t]:
            u.zero_()
            v.zero_()
    return spikes, LIFState(u.to(torch.int64), v.to(torch.int64), state.t + n)


@dataclass
class PlifCarry:
    """A PLIF's state from one in-range chunk to the next in the form the compiled pass
    works in, so that nothing is converted per chunk: ``v`` float64 ``(B·N,)`` (exact
    integers), ``bias`` float64 ``(B·N,)`` (``bias_mant << bias_exp`` broadcast once), and
    where ``u`` comes from: ``u = a_last << 6`` (``du = 4095``: the current is this step's
    input only) or, before the first pass or after a periodic reset, ``u`` itself; ``t``:
    the steps run so far (as :attr:`LIFState.t`)."""
    v: torch.Tensor
    bias: torch.Tensor
    shape: tuple[int, ...]
    u: torch.Tensor | None = None
    a_last: torch.Tensor | None = None
    t: int = 0

    @classmethod
    def of(cls, state: LIFState, c: LIFConstants) -> "PlifCarry":
        shape = tuple(state.v.shape)
        bias = torch.broadcast_to(c.bias, shape).to(torch.float64).contiguous().reshape(-1)
        return cls(state.v.to(torch.float64).contiguous().reshape(-1), bias, shape, u=state.u,
                   t=state.t)

    def state(self) -> LIFState:
        u = self.u if self.a_last is None else self.a_last.to(torch.int64) << ACT_SHIFT
        return LIFState(u, self.v.to(torch.int64).reshape(self.shape), self.t)


def plif_pass(a: torch.Tensor, carry: PlifCarry, c: LIFConstants, record: bool = False,
              resets: np.ndarray | None = None) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """One in-range chunk ``a (n, B, *shape)`` of a PLIF through
    :func:`eevact.sim.kernels.plif_chunk`, ``carry`` updated in place: the spikes (bool; int64
    when recording) and the chunk's trace (``{"s"}``, or ``{"u", "v", "s"}`` int64 when
    ``record``: ``u = a << 6`` and ``v`` after each step from the same pass). ``resets``:
    bool ``(n,)``, the steps after which ``u``, ``v`` are set to 0 (recorded before), or
    None."""
    from eevact.sim.kernels import plif_chunk  # numba: one compiled pass over the chunk

    n = a.shape[0]
    spikes = torch.empty(a.shape, dtype=torch.bool)
    v_out = torch.empty(a.shape if record else (1, 1), dtype=torch.float64)
    reset = np.zeros(n, dtype=np.bool_) if resets is None else np.ascontiguousarray(resets, np.bool_)
    plif_chunk(a.contiguous().reshape(n, -1).numpy(), carry.bias.numpy(), carry.v.numpy(),
               c.keep_v / DECAY_UNITY, float(c.vth), spikes.reshape(n, -1).numpy(),
               v_out.reshape(v_out.shape[0], -1).numpy(), record, reset, c.v_limit)
    carry.a_last, carry.u = a[-1].clone(), None
    if reset[-1]:  # the chunk ends with a periodic reset: the next step starts from u = 0
        carry.a_last, carry.u = None, torch.zeros(carry.shape, dtype=torch.int64)
    carry.t += n
    if not record:
        return spikes, {"s": spikes}
    s = spikes.to(torch.int64)
    return s, {"u": a.to(torch.int64) << ACT_SHIFT, "v": v_out.to(torch.int64), "s": s}


def _chunk_provably_in_range(a: torch.Tensor, state: LIFState, c: LIFConstants,
                        a_bound: int | None = None) -> bool:
    """Whether ``|c| < 2²³`` holds at every step of the chunk ``a`` (``(n, B, *shape)``),
    so :func:`lif_step` may run with ``in_range=True``.

    While no wrap happens ``u_t = decay(u_{t−1}) + (a_t << 6)``, so with ``A = 64·max|a|``
    ``|u_t| ≤ |u_0| + t·A`` (``≤ A`` when ``keep_u = 0``, ``du = 4095``): the chunk is in
    range when that bound at ``t = n`` is below 2²³. ``a_bound``: a static bound on
    ``max|a|`` (from the synapse's weights and input range), tried before a pass over ``a``."""
    if a_bound is not None and (a_bound << ACT_SHIFT) < c.max_uv and c.keep_u == 0:
        return True
    A = int(a.abs().max()) << ACT_SHIFT if a.numel() else 0
    if c.keep_u == 0:
        return A < c.max_uv
    u0 = int(state.u.abs().max()) if state.u.numel() else 0
    return u0 + a.shape[0] * A < c.max_uv


def _concat_batches(parts: list[ReferenceResult]) -> ReferenceResult:
    if len(parts) == 1:
        return parts[0]
    readout = {k: torch.cat([p.readout[k] for p in parts], dim=1) for k in parts[0].readout}
    trace = None
    if parts[0].trace is not None:
        trace = {n: {k: torch.cat([p.trace[n][k] for p in parts], dim=1) for k in d}
                 for n, d in parts[0].trace.items()}
    synops = None
    if parts[0].synops is not None:
        synops = {n: {k: torch.cat([p.synops[n][k] for p in parts]) for k in d}
                  for n, d in parts[0].synops.items()}
    return ReferenceResult(readout=readout, trace=trace, synops=synops)


import eevact.sim.rules  # noqa: E402,F401  (registers the units' rules)
