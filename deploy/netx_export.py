"""The integer network -> lava-dl netx HDF5, for the parts netx can express.

netx (``lava.lib.dl.netx.hdf5.Network``) describes one *sequential* network of stock Lava
processes: an input layer, conv and dense synapses each driving a ``LIF`` (netx's CUBA
neuron), flatten. An eevact network is a graph; :func:`netx_parts` finds every path from the
input through such nodes (a ``Conv``/``Dense`` followed by its 24-bit ``LIF``, ``Flatten``)
and each path becomes one netx file: for a two-stream PLIF network one file per stream
(input, the common layer, the stream's conv layers), for a one-stream network of stock
neurons the whole chain up to its last LIF. Everything else is listed, with the reason, by
:func:`netx_parts` and by ``eevact export-netx``: the concatenation (netx's
``create_concat`` raises NotImplementedError), adLIF, EGU and EGRU (no netx neuron), the
readout neuron, the synapses into them.

What netx's semantics cost (:func:`netx_semantics` applies them to the IR, so the cost can
be measured with ``eevact evaluate`` on the result):

* **bias exponent fixed at 6** (``get_neuron_params``: ``'bias_exp': 6``): a LIF bias
  ``m·2^e`` becomes ``m' = m·2^(e−6)`` when ``e ≥ 6`` (exact), else ``m' = rint(m / 2^(6−e))``
  (ties to even): an error of at most ``2^5 = 32`` state units per step, against a
  threshold of ``vth·2^6``;
* **no initial state**: netx starts every ``v`` at 0, so the quantizer's start-up
  cancellation (``LIF.v_init``) is dropped;
* the input's graded counts need ``input_message_bits`` passed to ``hdf5.Network`` by hand
  (the file has no field for it): the bits of ``max_count``, printed on export;
* so does a periodic reset (``LIF.reset_interval``): netx's ``hdf5.Network(reset_interval=I,
  reset_offset=R)`` gives block ``k`` the IR offset ``(R + k − 1) mod I``
  (:func:`eevact.deploy.netx_import.netx_reset_offset`), so a part whose LIFs share one
  ``I`` and follow that pattern keeps its reset and :func:`netx_reset` gives ``(I, R)`` to
  pass (printed on export); any other schedule is dropped, with a note.

Layout written (what ``hdf5.Network`` and ``NetDict`` read): ``/layer/<i>/type`` (bytes),
``shape`` ``(C, H, W)`` or ``(N,)``; conv ``weight`` ``(out, in, kh, kw)`` float32 as a
PyTorch cross-correlation (netx flips it for Lava), ``stride``/``padding``/``dilation`` in
``(y, x)`` order, ``groups``, ``inChannels``, ``outChannels``, ``kernelSize``; dense
``weight`` ``(out, in)``, ``inFeatures``, ``outFeatures``; ``bias`` per channel; ``neuron``:
``type`` ``CUBA``, ``iDecay = du + 1``, ``vDecay = dv``, ``vThMant = vth``, ``refDelay = 1``,
``gradedSpike = False``; ``/simulation/Ts`` (ms) and ``tSample``.
"""
from __future__ import annotations

import copy
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import numpy as np

from eevact.atomic import atomic_path
from eevact.errors import InputError
from eevact.quantize.ir import (ADLIF, BIAS_MANT_BITS, EGRU, EGU, STATE_BITS, Concat, Conv, Dense,
                                Flatten, Input, IntNetwork, LIF, LIReadout, signed)
from eevact.deploy.netx_import import NETX_BIAS_EXP

#: Why a node type cannot go to netx.
REASONS = {
    Concat: "netx has no concatenation (its create_concat raises NotImplementedError)",
    LIReadout: "eevact's readout neuron (per-class decays, running sums, triggers) is no netx neuron",
    ADLIF: "adLIF's adaptation state w is no netx neuron",
    EGU: "EGU's gate is no netx neuron",
    EGRU: "EGRU's gates and recurrence are no netx neuron",
}


@dataclass
class NetxPart:
    """One sequential path that netx can express: ``nodes`` in order from the input, ending
    at a LIF; ``neurons`` its LIF nodes (one netx block each, in order); ``name`` names its
    file (None: the network's only part)."""
    name: str | None
    nodes: list[str]
    neurons: list[str]


@dataclass
class LayerCost:
    """What netx's semantics change in one LIF: the largest bias change (state units per
    step) and whether a non-zero initial membrane is dropped."""
    node: str
    bias_error: int = 0
    v_init_dropped: bool = False
    notes: list[str] = field(default_factory=list)


def _stock_lif(node) -> bool:
    return isinstance(node, LIF) and int(node.state_bits) == STATE_BITS


def _blocker(net: IntNetwork, name: str) -> bool:
    node = net.nodes[name]
    return (type(node) in REASONS or (isinstance(node, LIF) and not _stock_lif(node))
            or not _dense_ok(node))


def _dense_ok(node) -> bool:
    """netx derives a dense layer's exponent from its weights (``optimize_weight_bits``), so
    only the IR's exponent 0 reaches Lava unchanged; synaptic delays are not written (yet)."""
    return not isinstance(node, Dense) or (int(node.weight_exp) == 0 and not node.max_delay())


def _why_not(net: IntNetwork, name: str) -> str:
    """Why a node is on no netx part: its own type, or the inexpressible node it follows
    or feeds."""
    node = net.nodes[name]
    if type(node) in REASONS:
        return REASONS[type(node)]
    if isinstance(node, LIF) and not _stock_lif(node):
        return f"a {node.state_bits}-bit LIF (netx's LIF has 24-bit states)"
    if not _dense_ok(node) and node.max_delay():
        return "a dense layer with synaptic delays (export-netx does not write delays)"
    if not _dense_ok(node):
        return (f"a dense layer with weight_exp {node.weight_exp} (netx computes the exponent "
                f"from the weights itself)")
    ancestors = [a for a in net.topological_order() if a in net.ancestors(name)]
    blockers = [a for a in ancestors if _blocker(net, a)]
    if blockers:
        return f"follows {blockers[-1]} ({type(net.nodes[blockers[-1]]).__name__}), which netx cannot express"
    targets = [t for t in net.successors(name) if _blocker(net, t)]
    if targets:
        return f"feeds {targets[0]} ({type(net.nodes[targets[0]]).__name__}), which netx cannot express"
    return f"{type(node).__name__} on no path netx can express"


def netx_parts(net: IntNetwork) -> tuple[list[NetxPart], dict[str, str]]:
    """Every maximal path from the input through netx-expressible nodes, and the nodes on
    none of them with the reason (``{node: reason}``)."""
    def steps(name: str) -> list[list[str]]:
        """The expressible continuations after ``name``: a synapse + its LIF, or a flatten
        + (recursively) what follows it."""
        out = []
        for succ in net.successors(name):
            node = net.nodes[succ]
            if isinstance(node, (Conv, Dense)) and _dense_ok(node):
                targets = net.successors(succ)
                lif = targets[0] if len(targets) == 1 else None
                if lif is not None and _stock_lif(net.nodes[lif]) and not net.recurrent_input(lif):
                    out.append([succ, lif])
            elif isinstance(node, Flatten):
                out.extend([succ] + rest for rest in steps(succ) if rest)
        return out

    def paths(prefix: list[str]) -> list[list[str]]:
        nexts = steps(prefix[-1])
        if not nexts:
            return [prefix]
        return [p for nxt in nexts for p in paths(prefix + nxt)]

    start = [net.input_name]
    first = net.successors(net.input_name)
    if len(first) == 1 and _stock_lif(net.nodes[first[0]]):  # an input layer of neurons
        start.append(first[0])
    found = [p for p in paths(start) if any(_stock_lif(net.nodes[n]) for n in p)]
    covered = {n for p in found for n in p}
    skipped = {n: _why_not(net, n) for n in net.topological_order() if n not in covered}
    parts = []
    for p in found:
        tail = [n.split(".")[0] for n in p if n != net.input_name and n.split(".")[0] != "common"]
        name = tail[0] if tail and len(found) > 1 else None
        parts.append(NetxPart(name=name, nodes=p,
                              neurons=[n for n in p if isinstance(net.nodes[n], LIF)]))
    if len({p.name for p in parts}) != len(parts):
        for i, part in enumerate(parts):
            part.name = f"part{i}"
    return parts, skipped


def netx_bias(node: LIF) -> tuple[np.ndarray, int]:
    """``(bias_mant at exponent 6, largest change in state units)`` of a LIF's bias."""
    mant = np.asarray(node.bias_mant, dtype=np.int64)
    exp = int(node.bias_exp)
    if exp >= NETX_BIAS_EXP:
        new = mant << (exp - NETX_BIAS_EXP)
    else:
        new = np.rint(mant / float(1 << (NETX_BIAS_EXP - exp))).astype(np.int64)
    error = np.abs((new << NETX_BIAS_EXP) - (mant << exp))
    return new, int(error.max()) if error.size else 0


def netx_reset(net: IntNetwork, part: NetxPart) -> tuple[int, int] | None:
    """``(reset_interval, reset_offset)`` of ``hdf5.Network`` that gives every block of
    ``part`` its LIF's periodic reset, None when none of them has one; ValueError when the
    schedules are not netx's (different intervals, some layers without, or offsets off the
    ``(R + k − 1) mod I`` pattern)."""
    schedules = [(int(net.nodes[n].reset_interval), int(net.nodes[n].reset_offset))
                 for n in part.neurons]
    intervals = {i for i, _ in schedules}
    if intervals == {0}:
        return None
    if len(intervals) != 1:
        raise ValueError(f"reset intervals {sorted(intervals)} differ between the layers")
    (interval,) = intervals
    phases = {(k_off - k + 1) % interval for k, (_, k_off) in enumerate(schedules)}
    if len(phases) != 1:
        raise ValueError("reset offsets do not advance by one per layer, as netx's do")
    return interval, phases.pop()


def netx_semantics(net: IntNetwork, parts: list[NetxPart]) -> tuple[IntNetwork, list[LayerCost]]:
    """A copy of ``net`` in which every LIF on a netx part computes what netx gives Lava
    (bias at exponent 6, ``v_init`` 0, a periodic reset only as :func:`netx_reset` finds
    one), and the cost per LIF."""
    out = copy.deepcopy(net)
    costs = []
    for part in parts:
        try:
            netx_reset(net, part)
        except ValueError as exc:
            for name in part.neurons:
                node = out.nodes[name]
                if int(node.reset_interval):
                    costs.append(LayerCost(node=name, notes=[
                        f"periodic reset (interval {node.reset_interval}, offset "
                        f"{node.reset_offset}) dropped: {exc}"]))
                node.reset_interval = node.reset_offset = 0
    lifs = [n for p in parts for n in p.nodes if isinstance(net.nodes[n], LIF)]
    input_neurons = {p.nodes[1] for p in parts if p.neurons and p.neurons[0] == p.nodes[1]}
    for name in dict.fromkeys(lifs):
        node = out.nodes[name]
        cost = LayerCost(node=name)
        bias, cost.bias_error = netx_bias(node)
        if name in input_neurons and np.any(bias != 0):
            # netx's Input block builds its neurons without a bias
            cost.bias_error = int(np.abs(np.asarray(node.bias_mant) << int(node.bias_exp)).max())
            cost.notes.append("netx's input neurons have no bias: dropped")
            bias = np.zeros_like(bias)
        lo, hi = signed(BIAS_MANT_BITS)
        if bias.size and (bias.min() < lo or bias.max() > hi):
            cost.notes.append(f"bias mantissa at exponent 6 outside Loihi 2's 13 bits "
                              f"({bias.min()}..{bias.max()})")
            bias = np.clip(bias, lo, hi)
            cost.bias_error = int(np.abs((bias << NETX_BIAS_EXP)
                                         - (np.asarray(node.bias_mant) << int(node.bias_exp))).max())
        if np.any(np.asarray(node.v_init) != 0):
            cost.v_init_dropped = True
        node.bias_mant, node.bias_exp = bias, NETX_BIAS_EXP
        node.v_init = np.zeros((), dtype=np.int64)
        costs.append(cost)
    return out, costs


def _bytes(text: str) -> np.ndarray:
    return np.array([text.encode("ascii")], dtype="S10")


def _neuron(g: h5py.Group, node: LIF) -> None:
    n = g.create_group("neuron")
    n["type"] = _bytes("CUBA")
    n["iDecay"] = np.int64(int(node.du) + 1)
    n["vDecay"] = np.int64(int(node.dv))
    n["vThMant"] = np.int64(int(node.vth))
    n["refDelay"] = np.int64(1)
    n["gradedSpike"] = np.bool_(False)


def _bias(g: h5py.Group, node: LIF, shape: tuple[int, ...]) -> None:
    b = np.asarray(node.bias_mant, dtype=np.int64)
    if b.ndim == 0:
        b = np.full(shape[0], int(b))
    elif b.shape != (shape[0],):
        raise InputError(f"LIF bias of shape {b.shape}: only per-channel biases go to netx")
    g["bias"] = b.astype(np.float32)


def write_netx(net: IntNetwork, part: NetxPart, path: str | os.PathLike) -> Path:
    """Writes ``part`` of ``net`` (apply :func:`netx_semantics` first: the LIF biases must be
    at exponent 6) as a netx file, atomically."""
    shapes = net.output_shapes()
    nodes = part.nodes
    with atomic_path(path) as tmp:
        with h5py.File(tmp, "w") as f:
            layers = f.create_group("layer")
            inp: Input = net.nodes[nodes[0]]
            g = layers.create_group("0")
            g["type"] = _bytes("input")
            g["shape"] = np.array(inp.shape, dtype=np.int64)
            k = 1
            if len(nodes) > 1 and isinstance(net.nodes[nodes[1]], LIF):
                _neuron(g, net.nodes[nodes[1]])
                k = 2
            i = 1
            while k < len(nodes):
                name = nodes[k]
                node = net.nodes[name]
                g = layers.create_group(str(i))
                i += 1
                if isinstance(node, Flatten):
                    g["type"] = _bytes("flatten")
                    g["shape"] = np.array(shapes[name], dtype=np.int64)
                    k += 1
                    continue
                lif: LIF = net.nodes[nodes[k + 1]]
                if int(lif.bias_exp) != NETX_BIAS_EXP or np.any(np.asarray(lif.v_init) != 0):
                    raise InputError(f"LIF {nodes[k + 1]!r}: bias exponent {lif.bias_exp} or a "
                                     f"non-zero v_init; apply netx_semantics first")
                out_shape = shapes[nodes[k + 1]]
                if isinstance(node, Conv):
                    w = np.asarray(node.weight)
                    g["type"] = _bytes("conv")
                    g["shape"] = np.array(out_shape, dtype=np.int64)
                    g["weight"] = w.astype(np.float32)
                    g["stride"] = np.array(node.stride, dtype=np.int64)
                    g["padding"] = np.array(node.padding, dtype=np.int64)
                    g["dilation"] = np.array([1, 1], dtype=np.int64)
                    g["groups"] = np.int64(1)
                    g["inChannels"] = np.int64(w.shape[1])
                    g["outChannels"] = np.int64(w.shape[0])
                    g["kernelSize"] = np.array(w.shape[2:], dtype=np.int64)
                else:  # netx_parts takes only exponent-0 dense layers (_dense_ok)
                    w = np.asarray(node.weight)
                    g["type"] = _bytes("dense")
                    g["shape"] = np.array(out_shape, dtype=np.int64)
                    g["weight"] = w.astype(np.float32)
                    g["inFeatures"] = np.int64(w.shape[1])
                    g["outFeatures"] = np.int64(w.shape[0])
                _bias(g, lif, out_shape)
                _neuron(g, lif)
                k += 2
            sim = f.create_group("simulation")
            sim["Ts"] = np.float64(net.dt_us / 1000.0)
            sim["tSample"] = np.int64(1)
    return Path(path)
