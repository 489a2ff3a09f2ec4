"""IR -> Lava process graph: one stock Lava process per IR node, our own only for the readout.

:func:`build_lava_graph` interprets an :class:`~eevact.quantize.ir.IntNetwork` as Lava
processes that run on ``Loihi2SimCfg(select_tag="fixed_pt")``; the batched torch
reference (``eevact.sim.reference``) is the other interpreter of the same IR, and the two
agree bit for bit. How each node maps, and why:

* ``Input`` -> ``RingBuffer`` holding the recording's counts, clipped to ``max_count`` as the
  reference clips them, as ``(W, H, C, T)`` int32: Lava tensors are ``(x, y, channel)``
  and the ring buffer's last axis is time (it sends ``data[..., (t−1) % T]`` at Lava step
  ``t``, so the graph is built for exactly the steps to run).
* ``Conv`` -> ``lava.proc.conv.process.Conv``. The IR kernel ``(out, in, kh, kw)`` is a
  PyTorch cross-correlation; Lava's CPU model wants ``(out, kx, ky, in)`` and computes a
  true convolution (scipy ``convolve2d``), so the kernel is transposed to
  ``(out, kw, kh, in)`` *and* flipped in both spatial axes; stride and padding go in
  Lava's ``(x, y)`` order. A conv fed by the input gets graded messages
  (``num_message_bits`` = bits of ``max_count``): its inputs are event counts, not spikes.
* ``Dense`` -> ``lava.proc.dense.process.Dense`` with ``num_weight_bits = 8`` (Loihi's
  8-bit weight field) and the IR's ``num_message_bits``. For a mixed-sign matrix the sign
  shares the 8-bit field: Lava keeps even values in [−256, 254] (``truncate_weights``
  clears the lowest bit), so an IR mantissa m in [−128, 127] is stored as 2m with
  ``weight_exp`` one lower: ``(Σ 2m·x) >> 1`` is ``Σ m·x`` exactly (the sum of even
  numbers is even; for a negative IR exponent, ``floor(2Σ / 2^(k+1)) = floor(Σ / 2^k)``).
  A single-sign matrix keeps its 8-bit magnitudes [0, 255] and is stored as it is
  (:func:`lava_dense_weights`). A Dense with synaptic delays (``delay`` not all 0) is
  Lava's stock ``lava.proc.dense.process.DelayDense`` instead (``PyDelayDenseModelBitAcc``:
  an input at Lava step ``t`` through a synapse of delay ``d`` reaches the output at
  ``t + 1 + d``; each delay's sum shifted by ``weight_exp`` on its own), with the same
  stored weights and the delays as an ``(out, in)`` matrix in the weights' column order.
* ``Flatten``: Lava flattens its ``(W, H, C)`` tensors in C order (``ReshapePort``,
  ``.flatten()``), the IR flattens ``(C, H, W)``; the Dense columns are permuted so that
  Lava's flatten order meets the IR's weights.
* ``Concat``: Lava 0.10.0's compiler rejects ``ConcatPort`` for Python models
  (it raises "ConcatPorts are not yet supported"), so a Dense after a Concat
  becomes one Dense per concatenated input (its block of columns), all sending into the
  same neuron ``a_in``; Lava's InPort adds all incoming connections point-wise (int32),
  which is the matrix product over the concatenation. That is exact for
  ``weight_exp >= 0`` (shifting left commutes with the sum); a negative exponent would
  floor each part separately, so such a Dense is rejected.
* ``LIF`` -> ``lava.proc.lif.process.LIF`` (``PyLifModelBitAcc``), shape ``(W, H, C)``
  behind a conv, ``(N,)`` behind a dense; a per-channel bias is broadcast over ``(H, W)``.
  A LIF with ``state_bits`` < 24 (the report's what-if widths, no chip setting) is
  :class:`eevact.deploy.narrow_lif.process.NarrowLIF`: the stock model at that width.
  A LIF with a periodic reset (``reset_interval`` I > 0, ``reset_offset`` K) gets two of
  Lava's own ``lava.proc.io.reset.Reset(interval=I, offset=K)`` processes, one connected
  to its ``u`` Var, one to its ``v`` (as lava-dl's ``test_tinynet`` does): each writes 0 in
  the post-management phase of Lava step ``t`` where ``(t − 1) mod I = K``, after that
  step's update (``LavaGraph.resets``; the runner reads such a node's ``u`` and ``v`` in the
  pre-management phase, before that write: :mod:`eevact.deploy.prewire`).
* ``Delta``, ``SigmaDelta``, ``Sigma`` (netx's SDNN layers) -> Lava's stock
  ``lava.proc.sdn`` processes of those names (``PyDeltaModelFixed``, ...), their shapes and
  parameters laid out as a LIF's; a conv reading their graded payloads gets
  ``num_message_bits`` 24 (Lava's CPU model only asks whether it is above 0).
* Every other neuron type -> the Process of our own that :data:`eevact.deploy.processes.OWN_PROCESSES`
  names for it (the readout: :class:`eevact.deploy.readout.process.LIReadout`), built by one
  generic rule (``_Builder._own``): its parameters under their IR names, input ``a_in``,
  recurrent input ``r_in``, events ``s_out``.

Every synapse process delays by one step, exactly as the IR says, so no re-alignment is
needed anywhere; the streams into a Concat have equal latency (``IntNetwork.validate``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

import eevact.deploy  # noqa: F401  (installs the Python 3.11 shim before lava is imported)
from lava.magma.core.process.process import AbstractProcess
from lava.proc.conv.process import Conv as LavaConv
from lava.proc.dense.process import DelayDense as LavaDelayDense
from lava.proc.dense.process import Dense as LavaDense
from lava.proc.io.injector import Injector
from lava.proc.io.reset import Reset
from lava.proc.io.source import RingBuffer
from lava.proc.lif.process import LIF as LavaLIF
from lava.proc.sdn.process import ActivationMode
from lava.proc.sdn.process import Delta as LavaDelta
from lava.proc.sdn.process import Sigma as LavaSigma
from lava.proc.sdn.process import SigmaDelta as LavaSigmaDelta
from lava.utils.weightutils import SignMode, determine_sign_mode

from eevact.deploy.processes import OWN_PROCESSES
from eevact.deploy.readout.process import LIReadout as LavaLIReadout
from eevact.errors import InputError
from eevact.quantize.ir import (PAYLOAD_BITS_MAX, STATE_BITS, Concat, Conv, Dense, Delta, Flatten,
                                Input, IntNetwork, LIF, Sigma, SigmaDelta, parameter_fields)


@dataclass(frozen=True)
class NodeLayout:
    """How one node's tensor is laid out in the IR (``(C, H, W)`` or ``(N,)``) and in Lava
    (``(W, H, C)`` or ``(N,)``)."""
    ir_shape: tuple[int, ...]
    lava_shape: tuple[int, ...]

    def to_ir(self, values: np.ndarray) -> np.ndarray:
        """``(..., *lava_shape)`` -> ``(..., *ir_shape)`` (leading axes, e.g. time, kept)."""
        return _reverse_last3(values) if len(self.ir_shape) == 3 else np.asarray(values)

    def to_lava(self, values: np.ndarray) -> np.ndarray:
        """``(..., *ir_shape)`` -> ``(..., *lava_shape)``."""
        return _reverse_last3(values) if len(self.ir_shape) == 3 else np.asarray(values)


def _reverse_last3(values) -> np.ndarray:
    """``(C, H, W)`` <-> ``(W, H, C)`` on the last three axes: the same swap both ways."""
    values = np.asarray(values)
    lead = tuple(range(values.ndim - 3))
    return np.transpose(values, lead + (values.ndim - 1, values.ndim - 2, values.ndim - 3))


#: Steps of input the host may send ahead of a streamed graph (Lava's Injector channel).
INJECTOR_BUFFER = 16


@dataclass
class LavaGraph:
    """The Lava processes of one IR network, built for one recording of ``steps`` steps.

    ``processes[node]``: the processes implementing that node: one, except a Dense after
    a Concat (one Dense per concatenated input, whose outputs sum in the next neuron);
    wiring nodes (Flatten, Concat) have none. ``source`` (the Input's RingBuffer) and
    ``readout`` are also in ``processes``. ``layout[node]`` converts its arrays between
    Lava's and the IR's layout. ``resets[node]``: the ``io.reset.Reset`` processes of a LIF
    with a periodic reset (one on ``u``, one on ``v``).
    """
    net: IntNetwork
    source: RingBuffer | Injector
    readout: LavaLIReadout
    processes: dict[str, list[AbstractProcess]]
    layout: dict[str, NodeLayout]
    steps: int
    order: list[str] = field(default_factory=list)
    resets: dict[str, list[AbstractProcess]] = field(default_factory=dict)

    def to_ir(self, node: str, values: np.ndarray) -> np.ndarray:
        """A Lava array of ``node`` (leading axes kept) in the IR's layout."""
        return self.layout[node].to_ir(values)


def lava_shape(ir_shape: tuple[int, ...]) -> tuple[int, ...]:
    """``(C, H, W)`` -> ``(W, H, C)``; 1-D shapes are the same in both."""
    ir_shape = tuple(int(d) for d in ir_shape)
    return ir_shape[::-1] if len(ir_shape) == 3 else ir_shape


def conv_weight_to_lava(weight: np.ndarray) -> np.ndarray:
    """PyTorch cross-correlation kernel ``(out, in, kh, kw)`` -> Lava convolution kernel
    ``(out, kx, ky, in)``: transpose to ``(out, kw, kh, in)`` and flip both spatial axes."""
    w = np.asarray(weight)
    return np.ascontiguousarray(w.transpose(0, 3, 2, 1)[:, ::-1, ::-1, :])


def dense_columns_to_lava(weight: np.ndarray, ir_shape: tuple[int, ...]) -> np.ndarray:
    """Permutes the columns of ``weight (out, prod(ir_shape))``, which read a ``(C, H, W)``
    tensor flattened in C order, so that they read Lava's ``(W, H, C)`` C-order flatten."""
    w = np.asarray(weight)
    if len(ir_shape) != 3:
        return w
    C, H, W = ir_shape
    return np.ascontiguousarray(w.reshape(w.shape[0], C, H, W).transpose(0, 3, 2, 1)
                                .reshape(w.shape[0], W * H * C))


def message_bits(max_count: int) -> int:
    """Graded message width that carries counts 0..max_count (at least 1 bit)."""
    return max(1, int(max_count).bit_length())


def lava_dense_weights(weight: np.ndarray, weight_exp: int) -> tuple[np.ndarray, int]:
    """IR mantissas and exponent -> what Lava's Dense stores with ``num_weight_bits = 8``:
    ``(2·weight, weight_exp − 1)`` for a mixed-sign matrix (Loihi's 8-bit field holds even
    values in [−256, 254] when the sign shares it), ``(weight, weight_exp)`` for a
    single-sign one (magnitudes [0, 255])."""
    w = np.asarray(weight, dtype=np.int64)
    if determine_sign_mode(w) == SignMode.MIXED:
        return 2 * w, int(weight_exp) - 1
    return w, int(weight_exp)


def prepare_frames(net: IntNetwork, frames) -> np.ndarray:
    """Checks one recording's counts ``(T, C, H, W)`` against the IR's input and returns
    them as int64, clipped to ``max_count`` (what the encoder and the reference do)."""
    node = net.nodes[net.input_name]
    arr = np.asarray(frames)
    if arr.dtype == bool:
        arr = arr.astype(np.int64)
    if not np.issubdtype(arr.dtype, np.integer):
        raise InputError(f"frames must hold integer event counts, got dtype {arr.dtype}")
    if arr.ndim != 4 or tuple(arr.shape[1:]) != tuple(node.shape):
        raise InputError(f"frames have shape {tuple(arr.shape)}, expected (T, "
                         f"{', '.join(str(d) for d in node.shape)})")
    if arr.shape[0] == 0:
        raise InputError("frames have no time steps")
    low = int(node.min_count)
    if arr.size and arr.min() < 0 and low >= 0:
        raise InputError("frames hold negative event counts")
    return np.clip(arr.astype(np.int64), min(low, 0), int(node.max_count))


def _per_neuron(values, shape: tuple[int, ...], what: str) -> np.ndarray:
    """A scalar, per-channel ``(C,)`` or per-neuron parameter as a full IR-shaped array."""
    arr = np.asarray(values, dtype=np.int64)
    if arr.ndim == 0 or arr.shape == shape:
        return np.broadcast_to(arr, shape).copy()
    if len(shape) == 3 and arr.shape == (shape[0],):
        return np.broadcast_to(arr.reshape(shape[0], 1, 1), shape).copy()
    raise InputError(f"{what} has shape {arr.shape}, expected {shape} or ({shape[0]},)")


class _Builder:
    """Walks the IR in topological order, creating and connecting the Lava processes."""

    def __init__(self, net: IntNetwork, frames: np.ndarray | None, steps: int | None = None):
        self.net = net
        self.frames = frames
        self.steps = int(frames.shape[0]) if frames is not None else int(steps)
        self.processes: dict[str, list[AbstractProcess]] = {}
        self.layout: dict[str, NodeLayout] = {}
        self.out_port = {}      # spiking source node -> its Lava OutPort
        self.shape: dict[str, tuple[int, ...]] = {}  # IR output shape of every node
        self.resets: dict[str, list[AbstractProcess]] = {}

    #: The node types that become Lava's stock processes (or only wiring), by handler.
    STOCK = {Input: "_input", Conv: "_conv", Dense: "_dense", Flatten: "_flatten",
             Concat: "_concat", LIF: "_lif", Delta: "_sdn", SigmaDelta: "_sdn", Sigma: "_sdn"}

    def build(self) -> LavaGraph:
        order = self.net.topological_order()
        for name in order:
            node = self.net.nodes[name]
            handler = getattr(self, self.STOCK[type(node)]) if type(node) in self.STOCK else None
            if handler is None and type(node) in OWN_PROCESSES:
                handler = self._own
            if handler is None:
                raise InputError(f"node {name!r}: Lava has no mapping for "
                                 f"{type(node).__name__}")
            handler(name, node)
            if type(node).DELAY:
                self._connect_recurrent(name)
        source = self.processes[self.net.input_name][0]
        readout = self.processes[self.net.output_name][0]
        return LavaGraph(net=self.net, source=source, readout=readout,
                         processes=self.processes, layout=self.layout,
                         steps=self.steps, order=order, resets=self.resets)

    # --- helpers ---------------------------------------------------------------------
    def _pred(self, name: str) -> str:
        preds = self.net.predecessors(name)
        if len(preds) != 1:
            raise InputError(f"node {name!r} has {len(preds)} inputs, expected 1")
        return preds[0]

    def _set_layout(self, name: str, ir_shape: tuple[int, ...]) -> None:
        ir_shape = tuple(int(d) for d in ir_shape)
        self.shape[name] = ir_shape
        self.layout[name] = NodeLayout(ir_shape, lava_shape(ir_shape))

    def _spike_source(self, name: str, consumer: str) -> str:
        if name not in self.out_port:
            raise InputError(f"node {consumer!r} reads {name!r} "
                             f"({type(self.net.nodes[name]).__name__}); a synapse must read "
                             f"the input or a LIF layer")
        return name

    def _segments(self, name: str, consumer: str) -> list[str]:
        """The spiking sources whose flattened outputs, concatenated, feed ``consumer``."""
        node = self.net.nodes[name]
        if isinstance(node, Flatten):
            return self._segments(self._pred(name), consumer)
        if isinstance(node, Concat):
            return [s for p in self.net.predecessors(name) for s in self._segments(p, consumer)]
        return [self._spike_source(name, consumer)]

    def _message_bits(self, source: str) -> int:
        """The graded message width a conv reading ``source`` needs: the bits of the input's
        range, the widest payload for a node type with graded events, 0 for spikes."""
        node = self.net.nodes[source]
        if isinstance(node, Input):
            return message_bits(max(int(node.max_count), -int(node.min_count)))
        return PAYLOAD_BITS_MAX if type(node).GRADED else 0

    def _synapse_outputs(self, name: str) -> list:
        return [p.a_out for p in self.processes[name]]

    # --- node handlers ---------------------------------------------------------------
    def _input(self, name: str, node: Input) -> None:
        self._set_layout(name, node.shape)
        if self.frames is None:  # streamed: the host sends each step's counts
            src = Injector(shape=lava_shape(node.shape), buffer_size=INJECTOR_BUFFER)
            self.processes[name] = [src]
            self.out_port[name] = src.out_port
            return
        data = np.ascontiguousarray(self.frames.transpose(3, 2, 1, 0)).astype(np.int32)
        src = RingBuffer(data=data)
        self.processes[name] = [src]
        self.out_port[name] = src.s_out

    def _conv(self, name: str, node: Conv) -> None:
        pred = self._spike_source(self._pred(name), name)
        in_shape = tuple(int(d) for d in node.in_shape)
        out_shape = tuple(int(d) for d in node.out_shape)
        w = np.asarray(node.weight)
        if self.shape[pred] != in_shape or len(in_shape) != 3:
            raise InputError(f"conv {name!r} expects input {in_shape}, but {pred!r} "
                             f"gives {self.shape[pred]}")
        stride = tuple(int(s) for s in node.stride)
        padding = tuple(int(p) for p in node.padding)
        if w.ndim != 4 or min(stride) < 1 or min(padding) < 0:
            raise InputError(f"conv {name!r}: weight {w.shape}, stride {stride}, padding "
                             f"{padding} are not a 2-D convolution")
        expected = (w.shape[0],) + tuple(
            (size + 2 * pad - k) // s + 1
            for size, pad, k, s in zip(in_shape[1:], padding, w.shape[2:], stride))
        if w.shape[1] != in_shape[0] or expected != out_shape:
            raise InputError(f"conv {name!r}: weight {w.shape}, stride {stride}, padding "
                             f"{padding} do not map {in_shape} to {out_shape}")
        bits = self._message_bits(pred)
        conv = LavaConv(weight=conv_weight_to_lava(w), input_shape=lava_shape(in_shape),
                        stride=stride[::-1], padding=padding[::-1],
                        num_message_bits=bits, name=name)
        self.out_port[pred].connect(conv.s_in)
        self.processes[name] = [conv]
        self._set_layout(name, out_shape)

    def _dense(self, name: str, node: Dense) -> None:
        w = np.asarray(node.weight)
        if w.ndim != 2:
            raise InputError(f"dense {name!r}: weight has shape {w.shape}, expected (out, in)")
        sources = self._segments(self._pred(name), name)
        sizes = [int(np.prod(self.shape[s])) for s in sources]
        if sum(sizes) != w.shape[1]:
            raise InputError(f"dense {name!r}: weight has {w.shape[1]} columns, its input "
                             f"has {sum(sizes)} values")
        if len(sources) > 1 and (int(node.weight_exp) < 0 or int(node.num_message_bits) > 0):
            raise InputError(f"dense {name!r} after a concat has weight_exp {node.weight_exp} "
                             f"and num_message_bits {node.num_message_bits}: Lava can split "
                             f"only a binary Dense with weight_exp >= 0 exactly")
        delays = node.delays() if node.max_delay() else None
        parts, start = [], 0
        for i, (src, size) in enumerate(zip(sources, sizes)):
            block, exp = lava_dense_weights(
                dense_columns_to_lava(w[:, start:start + size], self.shape[src]), node.weight_exp)
            args = dict(weights=block, weight_exp=exp, num_weight_bits=8,
                        num_message_bits=int(node.num_message_bits),
                        name=name if len(sources) == 1 else f"{name}[{i}]")
            if delays is None:
                dense = LavaDense(**args)
            else:  # the same column permutation as the weights; int64, as DelayDense wants
                block_delays = dense_columns_to_lava(delays[:, start:start + size],
                                                     self.shape[src]).astype(int)
                dense = LavaDelayDense(delays=block_delays,
                                       max_delay=max(1, int(block_delays.max())), **args)
            start += size
            port = self.out_port[src]
            (port.flatten() if len(self.shape[src]) > 1 else port).connect(dense.s_in)
            parts.append(dense)
        self.processes[name] = parts
        self._set_layout(name, (w.shape[0],))

    def _flatten(self, name: str, node: Flatten) -> None:
        pred = self._pred(name)
        if self.shape[pred] != tuple(int(d) for d in node.in_shape):
            raise InputError(f"flatten {name!r} expects {tuple(node.in_shape)}, but "
                             f"{pred!r} gives {self.shape[pred]}")
        self.shape[name] = (int(np.prod(node.in_shape)),)

    def _concat(self, name: str, node: Concat) -> None:
        preds = self.net.predecessors(name)
        for p in preds:
            if len(self.shape[p]) != 1:
                raise InputError(f"concat {name!r} input {p!r} is not 1-D ({self.shape[p]})")
        self.shape[name] = (sum(self.shape[p][0] for p in preds),)

    def _neuron_input(self, name: str, shape: tuple[int, ...]) -> list:
        """The ports that send into a LIF's ``a_in``: its synapse's, or the input source's
        for an input layer of neurons (a netx import: the counts are their ``a_in``)."""
        pred = self._pred(name)
        if not isinstance(self.net.nodes[pred], (Conv, Dense, Input)):
            raise InputError(f"neuron {name!r} reads {pred!r} "
                             f"({type(self.net.nodes[pred]).__name__}); it must read a "
                             f"Conv, a Dense or the input")
        if self.shape[pred] != shape:
            raise InputError(f"neuron {name!r} has shape {shape}, but {pred!r} "
                             f"gives {self.shape[pred]}")
        if isinstance(self.net.nodes[pred], Input):
            return [self.out_port[pred]]
        return self._synapse_outputs(pred)

    def _lif(self, name: str, node: LIF) -> None:
        shape = tuple(int(d) for d in node.shape)
        inputs = self._neuron_input(name, shape)
        self._set_layout(name, shape)
        bias = self.layout[name].to_lava(_per_neuron(node.bias_mant, shape,
                                                     f"LIF {name!r} bias_mant"))
        v_init = self.layout[name].to_lava(_per_neuron(node.v_init, shape, f"LIF {name!r} v_init"))
        params = dict(shape=lava_shape(shape), du=int(node.du), dv=int(node.dv),
                      vth=int(node.vth), bias_mant=np.ascontiguousarray(bias),
                      bias_exp=int(node.bias_exp), v=np.ascontiguousarray(v_init), name=name)
        if int(node.state_bits) == STATE_BITS:
            lif = LavaLIF(**params)
        else:  # the report's what-if widths: the stock model at a narrower width
            from eevact.deploy.narrow_lif.process import NarrowLIF
            lif = NarrowLIF(state_bits=int(node.state_bits), **params)
        for port in inputs:
            port.connect(lif.a_in)
        self.processes[name] = [lif]
        self.out_port[name] = lif.s_out
        if int(node.reset_interval):
            self.resets[name] = []
            for var in (lif.u, lif.v):
                reset = Reset(interval=int(node.reset_interval), offset=int(node.reset_offset))
                reset.connect_var(var)
                self.resets[name].append(reset)

    def _sdn(self, name: str, node) -> None:
        """A sigma-delta node -> Lava's stock ``lava.proc.sdn`` process of the same name
        (``Delta``, ``SigmaDelta``, ``Sigma``), which takes the IR's unscaled ``vth`` and
        ``bias`` and scales them by ``2^(spike_exp + state_exp)`` itself, as the IR's rule
        does."""
        shape = tuple(int(d) for d in node.shape)
        inputs = self._neuron_input(name, shape)
        self._set_layout(name, shape)
        # Lava's Sigma and Delta take no name (their __init__ has no **kwargs)
        if isinstance(node, Sigma):
            proc = LavaSigma(shape=lava_shape(shape))
        else:
            exps = dict(vth=int(node.vth), cum_error=bool(node.cum_error),
                        spike_exp=int(node.spike_exp), state_exp=int(node.state_exp))
            if isinstance(node, Delta):
                proc = LavaDelta(shape=lava_shape(shape), **exps)
            else:
                bias = self.layout[name].to_lava(_per_neuron(node.bias, shape,
                                                             f"SigmaDelta {name!r} bias"))
                proc = LavaSigmaDelta(shape=lava_shape(shape), bias=np.ascontiguousarray(bias),
                                      act_mode=ActivationMode(int(node.act_mode)), name=name,
                                      **exps)
        for port in inputs:
            port.connect(proc.a_in)
        self.processes[name] = [proc]
        self.out_port[name] = proc.s_out

    def _own(self, name: str, node) -> None:
        """A node type with a Process of our own (:data:`eevact.deploy.processes.OWN_PROCESSES`):
        the Process takes ``shape`` (Lava layout) and every parameter field of the node under
        its IR name, a per-channel parameter broadcast to the Lava layout; the synapse before
        it sends into ``a_in``, the one on its recurrent edge (connected when that synapse is
        built) into ``r_in``; graded or binary events leave through ``s_out``."""
        cls = OWN_PROCESSES[type(node)]
        pred = self._pred(name)
        if not isinstance(self.net.nodes[pred], (Conv, Dense)):
            raise InputError(f"neuron {name!r} reads {pred!r} "
                             f"({type(self.net.nodes[pred]).__name__}); it must read a "
                             f"Conv or Dense")
        shape = tuple(int(d) for d in node.output_shape(name, [self.shape[pred]]))
        self._set_layout(name, shape)
        kwargs = {}
        for key, meta in parameter_fields(node).items():
            value = getattr(node, key)
            if meta["per"] == "channel":
                value = np.ascontiguousarray(self.layout[name].to_lava(
                    _per_neuron(value, shape, f"{type(node).__name__} {name!r} {key}")))
            elif meta["per"] == "scalar":
                value = int(value)
            else:
                value = np.asarray(value, dtype=np.int64).copy()
            kwargs[key] = value
        proc = cls(shape=lava_shape(shape), name=name, **kwargs)
        for port in self._synapse_outputs(pred):
            port.connect(proc.a_in)
        self.processes[name] = [proc]
        if type(node).EVENTS is not None:
            self.out_port[name] = proc.s_out

    def _connect_recurrent(self, synapse: str) -> None:
        """Sends a synapse on a recurrent edge into its target's ``r_in`` (the target comes
        first in the order: the synapse reads it)."""
        for src, dst in self.net.recurrent_edges:
            if src == synapse:
                for port in self._synapse_outputs(src):
                    port.connect(self.processes[dst][0].r_in)


def maps_to_lava(node_type: type) -> bool:
    """Whether the graph builder has a mapping for ``node_type``: a stock Lava process (or
    wiring, :attr:`_Builder.STOCK`) or a Process of our own (:data:`OWN_PROCESSES`)."""
    return node_type in _Builder.STOCK or node_type in OWN_PROCESSES


def build_lava_graph(net: IntNetwork, frames: np.ndarray | None, *,
                     steps: int | None = None) -> LavaGraph:
    """Builds the Lava processes of ``net`` for one recording.

    ``frames``: integer event counts ``(T, C, H, W)`` (the IR's input shape per step); the
    graph's RingBuffer plays them once over ``T`` steps. ``frames=None``: the source is
    Lava's stock ``Injector`` instead (its blocking channel: one array per step, in Lava's
    ``(W, H, C)`` layout), and the host streams the counts in while ``steps`` steps run
    (:func:`eevact.sim.lava_runner.stream_lava`). Raises :class:`InputError` for a network
    that is invalid or has a node Lava cannot express.
    """
    try:
        net.validate()
    except ValueError as exc:
        raise InputError(f"invalid integer network: {exc}") from None
    if frames is None:
        if steps is None or int(steps) < 1:
            raise InputError("a streamed Lava graph needs steps >= 1")
        return _Builder(net, None, steps).build()
    return _Builder(net, prepare_frames(net, frames)).build()
