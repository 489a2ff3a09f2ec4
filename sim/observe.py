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

Per node (``limit`` = 2^(state_bits − 1) − 1, 2²³ − 1 for Loihi 2's 24-bit states; the LIF's
current wraps at 2^(state_bits − 1); ``steps`` = valid steps × units):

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

import dataclasses

import torch
import torch.nn.functional as F

from eevact.early.synops import conv_fanout, dense_fanout
from eevact.quantize.ir import (ACT_SHIFT, ADLIF, DECAY_SHIFT, EGRU, EGU, GATE_ONE, GATE_SHIFT,
                                KA_SHIFT, Conv, Dense, LIF, LIReadout, resets_after,
                                state_limit)
from eevact.sim import reference as R
from eevact.sim.rules import adlif as adlif_rule, egru as egru_rule, egu as egu_rule  # noqa: F401 (registers)

#: Where a Conv's output wraps (Lava's 24-bit ``signed_clamp``).
CONV_WRAP = 1 << 23


def _peak(*tensors) -> int:
    """``Σ max|x|`` over the tensors: a bound on ``|Σ x|`` (0 for none)."""
    return sum(int(t.abs().max()) if torch.is_tensor(t) and t.numel() else abs(int(t))
               for t in tensors)


def _previous(chunk: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """Each step's value one step earlier: ``before`` then ``chunk[:-1]``."""
    return torch.cat([before.unsqueeze(0), chunk[:-1]])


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
        self._consts: dict[str, object] = {}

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
        rule = {LIF: self._lif, ADLIF: self._adlif, EGU: self._egu, EGRU: self._egru,
                LIReadout: self._readout}.get(type(node))
        if rule is not None:
            key = (b0, name)
            if t0 == 0 or key not in self._before:
                self._before[key] = R.NEURON_RULES[type(node)].zeros(node, batch)
            self._before[key] = rule(name, node, ins[0].to(torch.int64), recorded,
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
    @staticmethod
    def _count(counts: dict, key: str, mask: torch.Tensor, valid: torch.Tensor) -> None:
        v = valid.reshape(valid.shape + (1,) * (mask.dim() - 2))
        counts[key] = counts.get(key, 0) + int((mask & v).sum())

    def _add_events(self, counts: dict, events: torch.Tensor, valid: torch.Tensor) -> None:
        units = int(events[0, 0].numel())
        self._count(counts, "events", events != 0, valid)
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
        self._count(counts, "wraps", wrapped.reshape(*x.shape[:2], *exact.shape[1:]), valid)

    def _lif(self, name, node, a, rec, before, valid, counts, t0):
        c = self._consts.setdefault(name, R.LIFConstants.of(node))
        u_prev, v_prev = _previous(rec["u"], before.u), _previous(rec["v"], before.v)
        resets = resets_after(node, t0, a.shape[0])
        if resets is not None:  # the step after a periodic reset starts from 0
            after = torch.from_numpy(resets[:-1])
            u_prev[1:][after] = 0
            v_prev[1:][after] = 0
        # each recomputation only where its bound (|decay(x)| ≤ |x|) allows a count
        counts.setdefault("u_wraps", 0)
        counts.setdefault("v_saturations", 0)
        if _peak(u_prev, a) * (1 << ACT_SHIFT) >= c.max_uv:
            current = R.decay(u_prev, c.keep_u) + (a << ACT_SHIFT)
            self._count(counts, "u_wraps", (current > c.max_uv) | (current <= -c.max_uv), valid)
        if _peak(v_prev, rec["u"], c.bias) > c.v_limit:
            self._count(counts, "v_saturations",
                        (R.decay(v_prev, c.keep_v) + rec["u"] + c.bias).abs() > c.v_limit, valid)
        if resets is not None and resets[-1]:
            return R.LIFState(torch.zeros_like(rec["u"][-1]), torch.zeros_like(rec["v"][-1]))
        return R.LIFState(rec["u"][-1].clone(), rec["v"][-1].clone())

    def _adlif(self, name, node, a, rec, before, valid, counts, t0=0):
        c = self._consts.setdefault(name, adlif_rule.ADLIFConstants.of(node))
        ms, limit = adlif_rule.mulshift, c.limit
        v_prev, w_prev = _previous(rec["v"], before.v), _previous(rec["w"], before.w)
        counts.setdefault("v_saturations", 0)
        counts.setdefault("w_saturations", 0)
        # |mulshift(x, k, n)| ≤ |x|·|k|/2ⁿ ≤ |x| for every k here (|ka| < 2¹⁵, dv ≤ 4096)
        peak_v, peak_w = _peak(v_prev), _peak(w_prev)
        if peak_v + peak_w + _peak(a) * (1 << ACT_SHIFT) + _peak(c.bias) > limit:
            v_hat = adlif_rule.membrane_before_clip(a, v_prev, w_prev, c)
            self._count(counts, "v_saturations", v_hat.abs() > limit, valid)
            coupling = v_hat.clamp(-limit, limit) if c.same_step else v_prev
        else:
            coupling = None
        if peak_w + min(max(peak_v, _peak(rec["v"])) if c.same_step else peak_v, limit) \
                + _peak(c.kb) > limit:
            if coupling is None:
                coupling = (v_prev if not c.same_step else
                            adlif_rule.membrane_before_clip(a, v_prev, w_prev, c)
                            .clamp(-limit, limit))
            w_new = (ms(w_prev, c.keep_w, DECAY_SHIFT) + ms(coupling, c.ka, KA_SHIFT)
                     + c.kb * rec["s"])
            self._count(counts, "w_saturations", w_new.abs() > limit, valid)
        return adlif_rule.ADLIFState(rec["v"][-1].clone(), rec["w"][-1].clone())

    def _egu(self, name, node, a, rec, before, valid, counts, t0=0):
        k = self._consts.setdefault(name, egu_rule.EGUConstants.of(node))
        limit = k.limit
        c_prev, e_prev = _previous(rec["c"], before[0]), _previous(rec["e"], before[1])
        counts.setdefault("c_saturations", 0)
        g, z = egu_rule.gate_and_candidate(a, k)
        # a convex blend of c and z, rounded, minus e: |blend| ≤ max(|c|, |z|) + 1 + |e|
        if max(_peak(c_prev), _peak(z)) + 1 + _peak(e_prev) > limit:
            blend = ((g * c_prev + (GATE_ONE - g) * z + egu_rule.HALF) >> GATE_SHIFT) - e_prev
            self._count(counts, "c_saturations", blend.abs() > limit, valid)
        return rec["c"][-1].clone(), rec["e"][-1].clone()

    def _egru(self, name, node, a, rec, before, valid, counts, t0=0):
        limit = state_limit(node)
        c_hat = torch.where(rec["e"] != 0, rec["e"], rec["c"])
        self._count(counts, "c_saturations", c_hat.abs() >= limit, valid)
        return rec["c"][-1].clone(), rec["e"][-1].clone()

    def _readout(self, name, node, a, rec, before, valid, counts, t0=0):
        c = self._consts.setdefault(name, R.ReadoutConstants.of(node))
        v_prev = _previous(rec["v"], before.v)
        counts.setdefault("v_saturations", 0)
        if _peak(v_prev, c.bias) + _peak(a) * (1 << ACT_SHIFT) > c.v_limit:
            self._count(counts, "v_saturations",
                        (R.decay(v_prev, c.keep) + (a << ACT_SHIFT) + c.bias).abs() > c.v_limit,
                        valid)
        # only v carries into the next chunk's count
        return dataclasses.replace(before, v=rec["v"][-1].clone())
