"""What the integer network does on real data: saturations, wraps, event rates and SynOps, counted.

The quantizer proves worst-case bounds (:class:`~eevact.quantize.convert.QuantReport`); this
counts what a dataset actually makes happen, in one run of the reference with an
:class:`Observer` (``run_reference(..., observe=observer)``), over every recording's valid
steps only (``t < length``: a batch's zero-padded tail is not data). Every count is exact: it
recomputes, from the node's rule and the recorded values of the step before, the value that
met a clip or a wrap, because a trace holds states *after* their resets (a membrane that hit
its limit and fired is 0 in the trace). A LIF's periodic reset (``reset_interval``) is the
exception: the trace holds the states before it, so the step after a reset step starts from
0, not from the recorded values.

A neuron node's counts are its unit's own: the ``observe`` of its
:class:`~eevact.sim.reference.NeuronRule`, next to the rule it recomputes (a unit that
counts nothing says why in ``unobserved``, which the counts carry as ``"unobserved"`` and
the report prints). Per node (``limit`` = 2^(state_bits − 1) − 1, 2²³ − 1 for Loihi 2's
24-bit states; the LIF's current wraps at 2^(state_bits − 1); ``steps`` = valid steps ×
units):

========== ================ ================================================================
node       count            what it counts (steps × units where …)
========== ================ ================================================================
LIF        ``u_wraps``      ``decay(u) + (a << 6)`` left ``(−2²³, 2²³]``: Lava's rule wrapped
                            the current
LIF        ``v_saturations`` ``decay(v) + u + bias`` lay beyond ``±limit`` and was clipped
ADLIF      ``v_saturations`` ``v̂`` before its clip beyond ``±limit``
ADLIF      ``w_saturations`` ``w'`` before its clip beyond ``±limit``
EGU        ``c_saturations`` the blend minus ``e`` before its clip beyond ``±limit``
EGRU       ``c_saturations`` ``ĉ`` *at* ``±limit`` (``ĉ = e'`` where the unit fired, else
                            ``c'``): the recurrent input is no part of the unit's trace, so
                            this counts the clip's hits, not the values beyond it
LIReadout  ``v_saturations`` ``decay(v) + (a << 6) + bias`` beyond ``±limit``
Delta, …   —                nothing: Lava's sigma-delta models clip nothing (``unobserved``)
Conv       ``wraps``        the exact sum left signed 24 bits (Lava's ``signed_clamp``);
                            counted where the chunk's ``max|x|`` times the weights' largest
                            row sum reaches 2²³, else 0 by that bound
Dense      ``wraps``        never counted (``None``): the quantizer proves every Dense below
                            Lava's int32 (graded ones by their event shift)
========== ================ ================================================================

and for every node with output events (spikes, graded payloads) ``events`` (non-zero outputs)
and ``rate = events / (units × valid steps)``; for every synapse ``synops``: non-zero inputs
times their fan-out (:mod:`eevact.early.synops`), summed over valid steps.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F

from eevact.early.synops import conv_fanout, dense_fanout
from eevact.quantize.ir import Conv, Dense
from eevact.sim import counting
from eevact.sim import reference as R

#: Where a Conv's output wraps (Lava's 24-bit ``signed_clamp``).
CONV_WRAP = 1 << 23


class Observer:
    """Counts (module docstring) for one network over recordings of ``lengths`` (int, ``(N,)``,
    in the order the frames are given to ``run_reference``); for several runs (batches),
    :meth:`next_batch` before each one adds them up. Call :meth:`result` at the end."""

    def __init__(self, net, lengths: torch.Tensor | None = None):
        self.net = net
        self.lengths = torch.as_tensor([] if lengths is None else lengths, dtype=torch.int64)
        self.samples = int(self.lengths.numel())
        self.counts: dict[str, dict] = {}
        self._before: dict[tuple[int, str], object] = {}
        # fan-outs now: they take autograd, which the reference's inference mode has not
        self._fanout = {name: (conv_fanout(torch.as_tensor(node.weight), tuple(node.in_shape),
                                           node.stride, node.padding) if isinstance(node, Conv)
                               else dense_fanout(torch.as_tensor(node.weight)))
                        for name, node in net.nodes.items() if isinstance(node, (Conv, Dense))}

    def next_batch(self, lengths: torch.Tensor) -> "Observer":
        """The next run's recordings (their counts add to the ones so far)."""
        self.lengths = torch.as_tensor(lengths, dtype=torch.int64)
        self.samples += int(self.lengths.numel())
        self._before.clear()
        return self

    # --- the callback ---------------------------------------------------------------------
    def __call__(self, b0: int, t0: int, name: str, node, ins, recorded) -> None:
        first = next(iter(recorded.values()), None) if recorded else (ins[0] if ins else None)
        if first is None:
            return
        steps, batch = first.shape[:2]
        valid = (t0 + torch.arange(steps)[:, None]) < self.lengths[b0:b0 + batch][None, :]
        counts = self.counts.setdefault(name, {"type": type(node).__name__})
        event_var = type(node).EVENTS
        if event_var is not None and event_var in recorded:
            self._add_events(counts, recorded[event_var], valid)
        if isinstance(node, (Conv, Dense)):
            self._synapse(name, node, ins[0], valid, counts)
            return
        rule = R.NEURON_RULES.get(type(node))
        if rule is None:
            return
        if rule.observe is None:  # the unit says why it has nothing to count
            counts["unobserved"] = rule.unobserved
            return
        key = (b0, name)
        if t0 == 0 or key not in self._before:
            self._before[key] = rule.zeros(node, batch)
        self._before[key] = rule.observe(name, node, ins[0].to(torch.int64), recorded,
                                         self._before[key], valid, counts, t0)

    def result(self) -> dict:
        """``{node: {"type", counts…, "steps": valid steps × units, "rate"}}`` (plain ints and
        floats, in the network's order); a synapse's ``synops_per_sample`` is its ``synops``
        over the recordings observed."""
        out = {}
        for name in self.net.topological_order():
            if name not in self.counts:
                continue
            c = dict(self.counts[name])
            if "events" in c:
                c["rate"] = c["events"] / c["steps"] if c["steps"] else 0.0
            if "synops" in c:
                c["synops_per_sample"] = c["synops"] / max(1, self.samples)
            out[name] = c
        return out

    # --- per node type --------------------------------------------------------------------
    def _add_events(self, counts: dict, events: torch.Tensor, valid: torch.Tensor) -> None:
        units = int(events[0, 0].numel())
        counting.count(counts, "events", events != 0, valid)
        counts["steps"] = counts.get("steps", 0) + int(valid.sum()) * units

    def _synapse(self, name, node, x, valid, counts) -> None:
        nonzero = (x != 0)
        v = valid.reshape(valid.shape + (1,) * (x.dim() - 2))
        counts["synops"] = counts.get("synops", 0) + int(((nonzero & v) * self._fanout[name]).sum())
        if isinstance(node, Dense):
            counts.setdefault("wraps", None)
            return
        w = torch.as_tensor(node.weight, dtype=torch.float64)
        row_l1 = float(w.abs().reshape(w.shape[0], -1).sum(1).max())
        counts.setdefault("wraps", 0)
        if row_l1 * float(x.abs().max()) < CONV_WRAP:
            return  # no sum of this chunk can reach 2²³
        xs = x.to(torch.float64).reshape(-1, *x.shape[2:])
        exact = F.conv2d(xs, w, stride=tuple(node.stride), padding=tuple(node.padding))
        wrapped = (exact >= CONV_WRAP) | (exact < -CONV_WRAP)
        counting.count(counts, "wraps", wrapped.reshape(*x.shape[:2], *exact.shape[1:]), valid)
