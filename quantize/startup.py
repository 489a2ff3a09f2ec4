"""Cancelling the pipeline's start-up with initial states.

Every synapse delays by one step, so a neuron layer ``L`` synapses from the input receives
its first input at step ``L``, while its bias acts from step 0: during ``L`` steps it
integrates the bias alone, which the float model (no delays) never does, and a bias-driven
neuron keeps the phase it gained for as long as it keeps firing. Measured on the trained
tiny PLIF net, that start-up alone costs as much agreement with the float model as its 8-bit
weights (``benchmarks/quantization_budget.py``: 95.7 % in exact float arithmetic).

The integer states can undo it exactly: start each layer from the ``v_init`` that reaches
``v = 0`` at step ``L − 1`` under its bias-only dynamics, so that from step ``L`` on it
computes what the float layer computes from step 0 (shifted by ``L``). Bias-only dynamics
are integer and known (``v = mulshift(v, 4096 − dv, 12) + bias``, the input being zero), and
each step can be inverted exactly: ``mulshift(x, keep, 12) = d`` holds for
``x = sign(d)·ceil(|d|·4096/keep)`` (the decay is a floor of a factor below 1, so every
integer is reached). The readout also starts its running sum and the mean trigger's
accumulator at minus what the start-up adds (``S_init``, ``M_init``), so that its running
mean, and so the prediction, counts only the steps the float readout counts.

The same holds for the units of our own Processes, each inverted step by step from the
target state (0) at step ``L − 1`` back to the start, the synaptic input being zero (every
layer before it was cancelled and does not fire during its own start-up):

* adLIF (``v_init``, ``w_init``; the step of :class:`~eevact.quantize.ir.ADLIF` with
  ``a = 0``, no spike). With ``same_step`` (``c = v̂``) the step is exactly invertible, as
  PLIF's: ``w`` from ``w' − mulshift(v̂, ka, 15)``, then ``v`` from
  ``v̂ + mulshift(w, dv, 12) − bias``. In the paper's order (``c = v``, the previous
  membrane) ``w'`` needs the ``v`` being solved for: the two exact half-inversions are
  alternated (Gauss–Seidel; the coupling ``|ka|/2¹⁵ ≤ 0.033`` makes it converge in a few
  rounds) and the pair whose forward step lands nearest is kept, so the state at ``L − 1``
  is 0 or, where no integer pair lands exactly, within :data:`ADLIF_TOLERANCE` LSBs of it.
* EGU and EGRU (``c_init``; ``e`` starts at 0). With zero input, gates and candidate are
  constant, ``g = σ(bias_u)``, ``z = bias_z`` (EGU) or ``z = tanh(bias_z + ((σ(bias_r)·bias_hz
  + 2048) >> 12))`` (EGRU, whose recurrent input is zero while it does not fire), and the step
  is the blend ``c' = (g·c + (4096 − g)·z + 2048) >> 12``: for ``g > 0`` the integers ``c``
  that land on a given ``c'`` form a run of ``≥ 4096/g ≥ 1`` values around the rational
  inverse ``(4096·c' − (4096 − g)·z)/g``, so its rounding or a neighbour lands exactly.

Every start is then run forward with the reference's own rule (``eevact.sim.rules``) for
the ``L`` steps and accepted only if it stays within 24 bits, never spikes or sends an event,
and ends at 0 (adLIF in the paper's order: within the tolerance). Where the start would
itself spike (a negative bias needs a positive start that can cross the threshold),
saturate, or cannot land (an EGU gate shut at ``g = 0`` has no memory), the layer (channel,
unit) keeps its start 0 and is counted.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import numpy as np
import torch

from eevact.quantize.ir import (ADLIF, DECAY_SHIFT, EGRU, EGU, GATE_ONE, KA_SHIFT, VTH_SHIFT,
                                Delta, IntNetwork, LIF, LIReadout, Sigma, SigmaDelta, state_limit)
from eevact.sim.rules import adlif as adlif_rule, egru as egru_rule, egu as egu_rule

UNITY = 1 << DECAY_SHIFT
#: How far (state LSBs; a threshold step is 64) an adLIF layer in the paper's order may end
#: from 0 at step L − 1 where no integer start lands exactly (same_step, PLIF and the gated
#: units land exactly).
ADLIF_TOLERANCE = 4
#: Rounds of the paper-order adLIF inversion (it converges in 2–3 where it converges).
ADLIF_ROUNDS = 8


def _decay(x: int, keep: int) -> int:
    p = x * keep
    return p >> DECAY_SHIFT if p >= 0 else -((-p) >> DECAY_SHIFT)


def _undecay(d: int, keep: int) -> int:
    """An ``x`` with ``_decay(x, keep) == d`` (``0 < keep < 4096``)."""
    x = math.ceil(abs(d) * UNITY / keep)
    return x if d >= 0 else -x


def start_state(bias: int, keep: int, steps: int) -> tuple[int, list[int]]:
    """``(v_init, trajectory)``: the start from which ``steps`` bias-only steps
    ``v = decay(v) + bias`` end at exactly 0, and the ``steps`` values ``v(0) … v(steps − 1)``
    (the last is 0). ``keep = 4096 − dv``; with ``keep = 0`` (no memory) the start is
    irrelevant and ``v(t) = bias``."""
    if steps <= 0:
        return 0, []
    if keep == 0:
        return 0, [bias] * steps
    v = 0
    trajectory = [0]
    for _ in range(steps):
        v = _undecay(v - bias, keep)
        trajectory.append(v)
    trajectory.reverse()           # [v(−1) = v_init, v(0), …, v(steps − 1) = 0]
    v_init, path = trajectory[0], trajectory[1:]
    check = v_init
    for t in range(steps):       # the forward rule must land on the path (it does: exact inverse)
        check = _decay(check, keep) + bias
        assert check == path[t], (bias, keep, steps, t)
    return v_init, path


def _undecay_tensor(d: torch.Tensor, keep: torch.Tensor) -> torch.Tensor:
    """:func:`_undecay` elementwise on int64 tensors (``0 < keep ≤ 4096``), in integers:
    ``sign(d)·ceil(|d|·4096/keep)``."""
    x = (d.abs() * UNITY + keep - 1) // keep
    return torch.where(d < 0, -x, x)


def adlif_preimage(v1: torch.Tensor, w1: torch.Tensor, k: "adlif_rule.ADLIFConstants"):
    """``(v, w)`` whose bias-only adLIF step (``a = 0``, no spike) lands on ``(v1, w1)``
    (int64 tensors broadcasting with ``k``'s parameters), and the elementwise miss
    ``|v̂ − v1| + |w' − w1|`` of that step (0: exact; always 0 with ``same_step``).

    The step to invert is ``v̂ = mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + bias``,
    ``w' = mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15)``; each equation alone is
    inverted exactly by :func:`_undecay_tensor`, given the other state: ``w`` from
    ``w1 − mulshift(c, ka, 15)``, ``v`` from ``v1 + mulshift(w, dv, 12) − bias``. With
    ``same_step`` ``c = v̂ = v1`` is known, so that is the whole inverse; otherwise ``c = v``
    is the unknown, and the two are alternated (module docstring)."""
    def w_given(c):
        return _undecay_tensor(w1 - adlif_rule.mulshift(c, k.ka, KA_SHIFT), k.keep_w)

    def v_given(w):
        return _undecay_tensor(v1 + adlif_rule.mulshift(w, k.dv, DECAY_SHIFT) - k.bias, k.keep_v)

    def miss(v, w):
        _, after = adlif_rule.adlif_step(torch.zeros_like(v), adlif_rule.ADLIFState(v, w), k)
        return (after.v - v1).abs() + (after.w - w1).abs()

    if k.same_step:
        w = w_given(v1)
        v = v_given(w)
        return v, w, miss(v, w)
    w = w_given(v1)          # round 0 takes the unknown previous membrane to be v1
    best_v, best_w = v_given(w), w
    best = miss(best_v, best_w)
    v = best_v
    for _ in range(ADLIF_ROUNDS):
        if not bool(best.any()):
            break            # every element lands exactly
        w = w_given(v)
        v = v_given(w)
        err = miss(v, w)
        better = err < best
        best_v, best_w = torch.where(better, v, best_v), torch.where(better, w, best_w)
        best = torch.where(better, err, best)
    return best_v, best_w, best


def adlif_start(node: ADLIF, steps: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(v_init, w_init, accepted)`` of an adLIF layer ``steps`` synapses deep: tensors of
    its parameters' broadcast shape (scalar, ``(C, 1, 1)`` or per neuron), the start of
    ``steps`` bias-only steps inverted from ``(0, 0)`` at step ``steps − 1``, and where the
    reference's rule, run forward from it, stays below 2²³ − 1, never spikes and ends within
    :data:`ADLIF_TOLERANCE` of 0 (exactly 0 with ``same_step``); 0 where not accepted."""
    k = adlif_rule.ADLIFConstants.of(node)
    shape = torch.broadcast_shapes(*(x.shape for x in (k.keep_v, k.keep_w, k.ka, k.kb, k.bias)))
    v = w = torch.zeros(shape, dtype=torch.int64)
    for _ in range(steps):
        v, w, _ = adlif_preimage(v, w, k)
    v_init, w_init = v, w
    limit = state_limit(node)
    ok = (v.abs() < limit) & (w.abs() < limit)
    state = adlif_rule.ADLIFState(v, w)
    for _ in range(steps):  # the forward check: the reference's rule itself
        s, state = adlif_rule.adlif_step(torch.zeros_like(v), state, k)
        ok &= (s == 0) & (state.v.abs() < limit) & (state.w.abs() < limit)
    tolerance = 0 if k.same_step else ADLIF_TOLERANCE
    ok &= (state.v.abs() <= tolerance) & (state.w.abs() <= tolerance)
    zero = torch.zeros_like(v)
    return torch.where(ok, v_init, zero), torch.where(ok, w_init, zero), ok


def blend_preimage(d: torch.Tensor, g: torch.Tensor, z: torch.Tensor, step) -> tuple[torch.Tensor, torch.Tensor]:
    """``(c, landed)``: per unit a ``c`` whose bias-only gated step ``step(c) -> (e, c')``
    (the rule of ``c' = (g·c + (4096 − g)·z + 2048) >> 12``) lands exactly on ``d``, tried
    at the rounded rational inverse ``(4096·d − (4096 − g)·z)/g`` and its two neighbours;
    ``landed`` is False where none does (``g = 0``: ``c'`` is ``z`` whatever ``c``, which
    lands only where ``d = z``, with the candidate 0)."""
    num = GATE_ONE * d - (GATE_ONE - g) * z
    g_safe = g.clamp(min=1)
    rounded = torch.div(2 * num + g_safe, 2 * g_safe, rounding_mode="floor")
    c = torch.zeros_like(d)
    landed = torch.zeros_like(d, dtype=torch.bool)
    for offset in (0, -1, 1):
        candidate = rounded + offset
        _, after = step(candidate)
        hit = (after == d) & ~landed
        c, landed = torch.where(hit, candidate, c), landed | hit
    return c, landed


def gated_start(node: EGU | EGRU, steps: int, recurrent: torch.Tensor | None = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
    """``(c_init, accepted)``, ``(n,)`` each, of an EGU or EGRU layer ``steps`` synapses deep:
    the start of ``steps`` bias-only steps (:func:`blend_preimage`, from ``c = 0`` at step
    ``steps − 1`` back), accepted where the reference's rule, run forward from it, stays
    below 2²³ − 1, sends no event and lands on 0; 0 where not accepted. ``recurrent``: an
    EGRU's recurrent input ``h`` at each start-up step, ``(steps, 3n)`` (None: zero)."""
    n = int(node.n)
    if isinstance(node, EGU):
        k = egu_rule.EGUConstants.of(node)
        a = torch.zeros((1, 2 * n), dtype=torch.int64)

        def at(t):
            def step(c):
                _, c, e = egu_rule.egu_step(a, c, torch.zeros_like(c), k)
                return e, c
            return (*egu_rule.gate_and_candidate(a, k), step)
    else:
        k = egru_rule.EGRUConstants.of(node)
        a = torch.zeros((1, 3 * n), dtype=torch.int64)
        h = torch.zeros((steps, 3 * n), dtype=torch.int64) if recurrent is None else recurrent

        def at(t):
            def step(c):
                _, c, e = egru_rule.egru_step(a, h[t:t + 1], c, k)
                return e, c
            return (*egru_rule.gate_and_candidate(a, h[t:t + 1], k), step)
    parts = [at(t) for t in range(steps)]
    c = torch.zeros((1, n), dtype=torch.int64)
    ok = torch.ones((1, n), dtype=torch.bool)
    for g, z, step in reversed(parts):
        c, landed = blend_preimage(c, g, z, step)
        ok &= landed
    c_init = c
    ok &= c.abs() < state_limit(node)
    for _, _, step in parts:  # the forward check: the reference's rule itself
        e, c = step(c)
        ok &= (e == 0) & (c.abs() < state_limit(node))
    ok &= c == 0
    return torch.where(ok, c_init, 0).reshape(n), ok.reshape(n)


def egru_start(net: IntNetwork, name: str, steps: int) -> tuple[np.ndarray, torch.Tensor]:
    """``(c_init, accepted)`` of the EGRU node ``name``, its recurrence included: the units
    left at 0 may fire during the start-up, and their events reach every unit through the
    recurrent Dense one step later, so the start-up input is not zero. Alternates
    :func:`gated_start` under the recurrent input ``h`` seen so far with a run of the whole
    network (the reference, ``steps`` steps: before step ``steps`` nothing of the input has
    reached the layer) that measures ``h``, until the run sees the ``h`` assumed and every
    accepted unit lands on 0 without an event in it. A unit refused once stays at 0, so
    ``h`` (made by those units alone) settles and the rounds end (at most ``n + 2``; else
    every unit starts at 0). Leaves ``node.c_init`` set to the result."""
    from eevact.sim.reference import run_reference

    node = net.nodes[name]
    n = int(node.n)
    synapse = net.recurrent_input(name)
    frames = torch.zeros((steps, 1, *net.nodes[net.input_name].shape), dtype=torch.int64)
    h = torch.zeros((steps, 3 * n), dtype=torch.int64)
    dropped = torch.zeros(n, dtype=torch.bool)
    for _ in range(n + 2):
        c_init, ok = gated_start(node, steps, h)
        dropped |= ~ok             # once refused, a unit stays at 0: the rounds must end
        ok = ~dropped
        node.c_init = torch.where(ok, c_init, 0).numpy()
        trace = run_reference(net, frames, record=True, count_synops=False).trace
        e, c_end = trace[name]["e"][:, 0], trace[name]["c"][-1, 0]
        landed = ok & ~(e != 0).any(0) & (c_end == 0)
        seen = h if synapse is None else trace[synapse]["a"][:, 0]
        if torch.equal(seen, h):   # h as assumed: a unit that missed had forward input
            if torch.equal(landed, ok):
                return node.c_init, ok
            dropped |= ~landed
        h = seen
    node.c_init = np.zeros(n, dtype=np.int64)
    return node.c_init, torch.zeros(n, dtype=torch.bool)


def _channel_form(values: torch.Tensor, shape: tuple[int, ...]) -> np.ndarray:
    """A tensor of a parameter's broadcast shape (scalar, ``(C, 1, 1)``, per neuron) as the
    IR stores a per-channel field (scalar, ``(C,)``, per neuron)."""
    out = values.numpy().astype(np.int64)
    if len(shape) == 3 and out.shape == (shape[0], 1, 1):
        return out.reshape(shape[0])
    return out


@dataclass(frozen=True)
class StartUp:
    """How :func:`cancel_startup` starts a neuron node type: ``start(net, name, node, steps)``
    sets the node's initial states in place, for ``steps`` steps of start-up, and returns
    ``(looked_at, kept_zero)``, counted as ``"<key>_<per>"`` and ``"<key>_kept_zero"``;
    with ``per`` None it returns nothing and ``"<key>"`` is True once it ran (the readout)."""
    key: str
    per: str | None
    start: Callable


#: The start-up of each neuron node type, in the order the counts are written.
START_UPS: dict[type, StartUp] = {}
#: Neuron node types with no start-up, and why (tests/test_node_types.py holds every type to
#: one of the two).
NO_START_UP: dict[type, str] = {}


def starts_up(node_type: type, key: str, per: str | None):
    """Decorator: registers the function as the :class:`StartUp` of ``node_type``."""
    def register(start: Callable) -> Callable:
        START_UPS[node_type] = StartUp(key, per, start)
        return start
    return register


@starts_up(LIF, "lif", "channels")
def _lif_start(net: IntNetwork, name: str, node: LIF, steps: int) -> tuple[int, int]:
    """A PLIF layer's ``v_init`` per channel (``du = 4095``: ``u`` is this step's input
    only); a LIF with a current state has no start-up cancellation (none is looked at)."""
    if node.du != UNITY - 1:
        return 0, 0
    keep = UNITY - int(node.dv)
    bias = (np.asarray(node.bias_mant, dtype=np.int64) << int(node.bias_exp)).reshape(-1)
    threshold = int(node.vth) << VTH_SHIFT
    v_init = np.zeros(bias.shape, dtype=np.int64)
    kept_zero = 0
    for i, b in enumerate(bias.tolist()):
        start, path = start_state(int(b), keep, steps)
        if all(v <= threshold and abs(v) <= state_limit(node) for v in [start, *path]):
            v_init[i] = start
        else:
            kept_zero += 1
    node.v_init = v_init if np.asarray(node.bias_mant).ndim else v_init.reshape(())
    return int(bias.size), kept_zero


@starts_up(ADLIF, "adlif", "channels")
def _adlif_start(net: IntNetwork, name: str, node: ADLIF, steps: int) -> tuple[int, int]:
    v_init, w_init, ok = adlif_start(node, steps)
    shape = tuple(int(d) for d in node.shape)
    node.v_init, node.w_init = _channel_form(v_init, shape), _channel_form(w_init, shape)
    return int(ok.numel()), int((~ok).sum())


@starts_up(EGU, "egu", "units")
def _egu_start(net: IntNetwork, name: str, node: EGU, steps: int) -> tuple[int, int]:
    c_init, ok = gated_start(node, steps)
    node.c_init = c_init.numpy().astype(np.int64)
    return int(ok.numel()), int((~ok).sum())


@starts_up(EGRU, "egru", "units")
def _egru_start(net: IntNetwork, name: str, node: EGRU, steps: int) -> tuple[int, int]:
    _, ok = egru_start(net, name, steps)
    return int(ok.numel()), int((~ok).sum())


@starts_up(LIReadout, "readout", None)
def _readout_start(net: IntNetwork, name: str, node: LIReadout, steps: int) -> None:
    """``v_init`` per class, and the running sum's ``S_init`` and the mean trigger's
    ``M_init`` at minus what the start-up adds."""
    keep = UNITY - np.asarray(node.dv, dtype=np.int64).reshape(-1)
    bias = np.asarray(node.bias, dtype=np.int64).reshape(-1)
    v_init = np.zeros(bias.shape, dtype=np.int64)
    s_init = np.zeros(bias.shape, dtype=np.int64)
    for c in range(bias.size):
        start, path = start_state(int(bias[c]), int(keep[c]), steps)
        if all(abs(v) <= state_limit(node) for v in [start, *path]):
            v_init[c], s_init[c] = start, -sum(path)
    node.v_init, node.S_init = v_init, s_init
    node.M_init = -int(node.vth_mean) * steps


for _sdn in (Delta, SigmaDelta, Sigma):
    NO_START_UP[_sdn] = ("only import-netx builds sigma-delta layers, and a network trained "
                         "elsewhere keeps the start-up it was trained with")


def cancel_startup(net: IntNetwork) -> dict:
    """Sets the initial states of every neuron node with a :class:`StartUp` (``LIF``,
    ``ADLIF``, ``EGU``, ``EGRU``) and of the readout (in place) so that the start-up cancels;
    returns the counts ``{"<unit>_channels" (LIF, ADLIF) or "<unit>_units" (EGU, EGRU): n,
    "<unit>_kept_zero": n, "readout": bool}``: the channels or units looked at, and those
    left at 0 because their start would spike, saturate or not land."""
    latency = net.latency()
    stats: dict = {}
    for up in START_UPS.values():
        stats.update({up.key: False} if up.per is None else
                     {f"{up.key}_{up.per}": 0, f"{up.key}_kept_zero": 0})
    for name, node in net.nodes.items():
        up = START_UPS.get(type(node))
        if up is None:
            continue
        counts = up.start(net, name, node, latency[name])
        if up.per is None:
            stats[up.key] = True
        else:
            stats[f"{up.key}_{up.per}"] += counts[0]
            stats[f"{up.key}_kept_zero"] += counts[1]
    return stats
