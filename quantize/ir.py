"""The integer network description (IR): one typed graph that both interpreters consume.

A network is a small graph of plain dataclass nodes in the style of NIR: every node holds
only integers (numpy ``int64`` arrays or Python ints) and shapes, and ``edges`` lists
``(source, target)`` node names. The order of the edges into a :class:`Concat` is the
order of concatenation. ``quantize/`` produces an :class:`IntNetwork`; the batched torch
reference (``eevact.sim.reference``) and the Lava graph builder (``eevact.deploy.graph``)
interpret it, and bit-exactness is a property of those two interpreters.

Conventions (the reference's; ``deploy/`` translates them to Lava's):

* Tensors are PyTorch-ordered: activations ``(C, H, W)``, conv weights
  ``(out, in, kh, kw)`` applied as a cross-correlation (``torch.nn.functional.conv2d``),
  dense weights ``(out, in)``. :class:`Flatten` flattens ``(C, H, W)`` in C order.
* Time: one step is ``dt_us`` microseconds of input (the bin time). Every synapse node
  (:class:`Conv`, :class:`Dense`) delays its output by one step, as Lava's stock
  ``PyConvModelFixed`` / ``PyDenseModelBitAcc`` do; :meth:`IntNetwork.latency` gives each
  node's delay from the input, and the inputs of a :class:`Concat` must have equal
  latency.
* Neuron arithmetic is that of Lava's ``PyLifModelBitAcc`` (``docs/artifact-format.md``, LIF):
  24-bit states, 12-bit decays applied as ``sign(x)·((|x|·(4096 − d)) >> 12)``, synaptic
  input added as ``a_in << 6``, threshold compared as ``v > vth << 6``.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import Union

import numpy as np

#: Bit widths of Loihi 2 / Lava fixed-point quantities used throughout.
WEIGHT_BITS = 8          # signed weight mantissa: [-128, 127]
DECAY_BITS = 12          # unsigned decay: [0, 4095]; unity is 4096
STATE_BITS = 24          # signed membrane / current state
VTH_BITS = 17            # unsigned threshold mantissa; compared as vth << 6
BIAS_MANT_BITS = 13      # signed bias mantissa: [-4096, 4095]
BIAS_EXP_BITS = 3        # unsigned bias exponent: [0, 7]
ACT_SHIFT = 6            # synaptic input enters the state as a_in << 6
VTH_SHIFT = 6            # threshold is compared as vth << 6
DECAY_SHIFT = 12         # decays are in units of 2**-12


@dataclass
class Input:
    """Event-count frames entering the network: ``(C, H, W)`` = ``(2, H, W)`` per step.

    ``max_count`` bounds a pixel's count per step (larger counts are clipped by the
    encoder); it sets the graded message width of the first synapse layer.
    """
    shape: tuple[int, int, int]
    max_count: int


@dataclass
class Conv:
    """2-D convolution: ``a[o] = sum_{i,ky,kx} weight[o,i,ky,kx] · s[i, y·stride+ky−pad, ...]``.

    ``weight``: int, ``(out, in, kh, kw)``, each in [-128, 127] (8-bit mantissa). No
    exponent: Lava's stock Conv ignores ``weight_exp``, so a conv layer's scale lives in
    its neuron. Output: wrapped to signed 24 bits, ``((a + 2²³) mod 2²⁴) − 2²³`` (Lava's
    ``signed_clamp`` in ``lava/proc/conv/utils.py`` is a modulo wrap, not a saturation);
    the quantizer keeps sums inside 24 bits so that the wrap never fires in practice.
    ``in_shape``/``out_shape``: ``(C, H, W)``.
    """
    weight: np.ndarray
    stride: tuple[int, int]
    padding: tuple[int, int]
    in_shape: tuple[int, int, int]
    out_shape: tuple[int, int, int]


@dataclass
class Dense:
    """Fully connected synapses: ``a = (weight @ s) << weight_exp`` (``>>`` if negative).

    ``weight``: int, ``(out, in)``, each in [-128, 127]. ``num_message_bits``: 0 for binary
    input spikes, > 0 for graded (integer-payload) input.
    """
    weight: np.ndarray
    weight_exp: int = 0
    num_message_bits: int = 0


@dataclass
class Flatten:
    """``(C, H, W)`` -> ``(C·H·W,)`` in C order (channel slowest). Pure wiring, no delay."""
    in_shape: tuple[int, int, int]


@dataclass
class Concat:
    """Concatenates 1-D inputs in the order of the edges into this node. Pure wiring."""


@dataclass
class LIF:
    """Lava's stock LIF (``PyLifModelBitAcc``), one process per layer; PLIF maps onto it.

    Per step, with ``a`` the synaptic input (signed integer)::

        u = wrap24(sign(u)·((|u|·(4096 − (du+1))) >> 12) + (a << 6))
        v = clip(sign(v)·((|v|·(4096 − dv)) >> 12) + u + (bias_mant << bias_exp), ±(2²³−1))
        s = v > (vth << 6);   v = 0 where s

    ``du``, ``dv``: 12-bit scalars. ``vth``: 17-bit. ``bias_mant``: 13-bit signed, one per
    channel (``(C,)``, broadcast over H, W) or per neuron; ``bias_exp``: 3-bit scalar.
    ``shape``: ``(C, H, W)`` or ``(N,)``. PLIF uses ``du = 4095`` (u = this step's input).
    """
    shape: tuple[int, ...]
    du: int
    dv: int
    vth: int
    bias_mant: np.ndarray
    bias_exp: int = 0


@dataclass
class LIReadout:
    """Per-class-decay leaky integrator with the early-recognition accumulators.

    Per step, for class ``c`` (integers; states signed 24-bit unless noted)::

        v_c = clip(sign(v_c)·((|v_c|·(4096 − dv_c)) >> 12) + (a_c << 6) + bias_c, ±(2²³−1))
        S_c = S_c + v_c                         (64-bit running sum; mean = S_c / t)
        early_c = v_c > (vth_early << 6)        (fast, approximate trigger)
        mean_c  = S_c > vth_mean · t            (slow, accurate trigger; t = steps so far,
                                                 kept as a second accumulator M += vth_mean)

    ``dv``: ``(n_classes,)`` 12-bit. ``bias``: ``(n_classes,)``, already scaled (fits 24
    bits). ``vth_early`` (17-bit) and ``vth_mean`` (24-bit): thresholds in state units.
    The mean-membrane prediction at step t is ``argmax_c S_c``.
    """
    n_classes: int
    dv: np.ndarray
    bias: np.ndarray
    vth_early: int
    vth_mean: int


Node = Union[Input, Conv, Dense, Flatten, Concat, LIF, LIReadout]
NODE_TYPES: dict[str, type] = {t.__name__: t for t in (Input, Conv, Dense, Flatten, Concat, LIF, LIReadout)}
SYNAPSES = (Conv, Dense)


@dataclass
class IntNetwork:
    """An integer network: named nodes, directed edges, and what a deployment needs to know.

    ``scales`` maps a neuron node's name to the float→integer factor of its state
    (``v_int ≈ scale · v_float``), kept for reports and debugging only; interpreters never
    read it.
    """
    nodes: dict[str, Node]
    edges: list[tuple[str, str]]
    dt_us: int
    class_names: list[str]
    encoding: dict = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)

    # --- graph queries -------------------------------------------------------------
    def predecessors(self, name: str) -> list[str]:
        return [s for s, t in self.edges if t == name]

    def successors(self, name: str) -> list[str]:
        return [t for s, t in self.edges if s == name]

    @property
    def input_name(self) -> str:
        (name,) = [n for n, node in self.nodes.items() if isinstance(node, Input)]
        return name

    @property
    def output_name(self) -> str:
        (name,) = [n for n, node in self.nodes.items() if isinstance(node, LIReadout)]
        return name

    def topological_order(self) -> list[str]:
        """Node names, every node after all of its predecessors (stable w.r.t. insertion)."""
        indegree = {n: 0 for n in self.nodes}
        for _, t in self.edges:
            indegree[t] += 1
        order, ready = [], [n for n in self.nodes if indegree[n] == 0]
        while ready:
            n = ready.pop(0)
            order.append(n)
            for t in self.successors(n):
                indegree[t] -= 1
                if indegree[t] == 0:
                    ready.append(t)
        if len(order) != len(self.nodes):
            raise ValueError("the integer network has a cycle")
        return order

    def latency(self) -> dict[str, int]:
        """Steps of delay from the input to each node's output (one per synapse node)."""
        lat: dict[str, int] = {}
        for n in self.topological_order():
            preds = self.predecessors(n)
            base = max((lat[p] for p in preds), default=0)
            lat[n] = base + (1 if isinstance(self.nodes[n], SYNAPSES) else 0)
        return lat

    def validate(self) -> None:
        """Checks structure and integer ranges; raises ValueError naming the offending node."""
        for s, t in self.edges:
            for n in (s, t):
                if n not in self.nodes:
                    raise ValueError(f"edge ({s!r}, {t!r}) names unknown node {n!r}")
        self.input_name, self.output_name  # exactly one of each
        lat = self.latency()
        for name, node in self.nodes.items():
            preds = self.predecessors(name)
            if isinstance(node, Input):
                if preds:
                    raise ValueError(f"input node {name!r} has predecessors")
                continue
            if not preds:
                raise ValueError(f"node {name!r} has no input")
            if isinstance(node, Concat):
                if len({lat[p] for p in preds}) != 1:
                    raise ValueError(f"concat {name!r} joins streams of different latency "
                                     f"{[lat[p] for p in preds]}")
            elif len(preds) != 1:
                raise ValueError(f"node {name!r} of type {type(node).__name__} has {len(preds)} inputs")
            _check_ranges(name, node)
        self._check_shapes()

    def output_shapes(self) -> dict[str, tuple[int, ...]]:
        """Each node's output shape, derived from the graph (raises ValueError on a mismatch)."""
        out: dict[str, tuple[int, ...]] = {}
        for name in self.topological_order():
            node = self.nodes[name]
            ins = [out[p] for p in self.predecessors(name)]
            if isinstance(node, Input):
                out[name] = tuple(node.shape)
            elif isinstance(node, Conv):
                _expect(name, "input", ins[0], tuple(node.in_shape))
                _expect(name, "weight", node.weight.shape[:2], (node.out_shape[0], node.in_shape[0]))
                out[name] = tuple(node.out_shape)
            elif isinstance(node, Dense):
                _expect(name, "input width", ins[0], (node.weight.shape[1],))
                out[name] = (node.weight.shape[0],)
            elif isinstance(node, Flatten):
                _expect(name, "input", ins[0], tuple(node.in_shape))
                out[name] = (int(np.prod(node.in_shape)),)
            elif isinstance(node, Concat):
                if any(len(s) != 1 for s in ins):
                    raise ValueError(f"concat {name!r} needs flat inputs, got {ins}")
                out[name] = (sum(s[0] for s in ins),)
            elif isinstance(node, LIF):
                _expect(name, "input", ins[0], tuple(node.shape))
                bias = np.asarray(node.bias_mant)
                if bias.size != 1 and bias.shape not in (tuple(node.shape), tuple(node.shape[:1])):
                    raise ValueError(f"node {name!r}: bias_mant shape {bias.shape} fits neither "
                                     f"{tuple(node.shape)} nor per-channel {tuple(node.shape[:1])}")
                out[name] = tuple(node.shape)
            elif isinstance(node, LIReadout):
                _expect(name, "input", ins[0], (node.n_classes,))
                _expect(name, "dv", np.shape(node.dv), (node.n_classes,))
                _expect(name, "bias", np.shape(node.bias), (node.n_classes,))
                out[name] = (node.n_classes,)
        return out

    def _check_shapes(self) -> None:
        self.output_shapes()
        if len(self.class_names) != self.nodes[self.output_name].n_classes:
            raise ValueError(f"{len(self.class_names)} class names for "
                             f"{self.nodes[self.output_name].n_classes} readout classes")


def _expect(name: str, what: str, got, want) -> None:
    if tuple(got) != tuple(want):
        raise ValueError(f"node {name!r}: {what} shape {tuple(got)} does not match {tuple(want)}")


def _in_range(name: str, what: str, value, lo: int, hi: int) -> None:
    arr = np.asarray(value)
    if arr.size and (arr.min() < lo or arr.max() > hi):
        raise ValueError(f"node {name!r}: {what} outside [{lo}, {hi}] "
                         f"(min {arr.min()}, max {arr.max()})")


def _check_ranges(name: str, node: Node) -> None:
    w_lo, w_hi = -(2 ** (WEIGHT_BITS - 1)), 2 ** (WEIGHT_BITS - 1) - 1
    d_hi = 2 ** DECAY_BITS - 1
    s_hi = 2 ** (STATE_BITS - 1) - 1
    if isinstance(node, (Conv, Dense)):
        _in_range(name, "weight", node.weight, w_lo, w_hi)
    if isinstance(node, LIF):
        _in_range(name, "du", node.du, 0, d_hi)
        _in_range(name, "dv", node.dv, 0, d_hi)
        _in_range(name, "vth", node.vth, 0, 2 ** VTH_BITS - 1)
        _in_range(name, "bias_mant", node.bias_mant,
                  -(2 ** (BIAS_MANT_BITS - 1)), 2 ** (BIAS_MANT_BITS - 1) - 1)
        _in_range(name, "bias_exp", node.bias_exp, 0, 2 ** BIAS_EXP_BITS - 1)
    if isinstance(node, LIReadout):
        _in_range(name, "dv", node.dv, 0, d_hi)
        _in_range(name, "bias", node.bias, -s_hi, s_hi)
        _in_range(name, "vth_early", node.vth_early, 0, 2 ** VTH_BITS - 1)
        _in_range(name, "vth_mean", node.vth_mean, 0, s_hi)


def node_fields(node: Node) -> dict:
    """The node's fields as a dict (arrays unchanged); used by serialisers."""
    return {f.name: getattr(node, f.name) for f in fields(node)}
