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
  latency. A :class:`Dense` may add per-synapse delays on top of that step (``delay``,
  Lava's ``DelayDense``); its latency counts the one step they all have.
* Neuron arithmetic is that of Lava's ``PyLifModelBitAcc`` (``docs/artifact-format.md``, LIF):
  24-bit states, 12-bit decays applied as ``sign(x)·((|x|·(4096 − d)) >> 12)``, synaptic
  input added as ``a_in << 6``, threshold compared as ``v > vth << 6``.
* A ``LIF`` may have a periodic state reset (``reset_interval``, ``reset_offset``; default
  none): :func:`resets_after` gives the steps after which its ``u`` and ``v`` are zeroed.
* Every neuron node has ``state_bits`` (default 24): its states saturate at
  ``±(2^(state_bits−1) − 1)`` (:func:`state_limit`) and the LIF current wraps at that width,
  wherever the rules below say ``2²³``. Only 24 is a Loihi 2 setting; narrower widths are the
  report's what-if sweep, run by both interpreters alike.
"""
from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import ClassVar, Union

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


#: The state range of Lava's 24-bit signed states, ``±(2²³ − 1)`` (Lava's voltage limits).
STATE_MAX = (1 << (STATE_BITS - 1)) - 1
#: The largest event payload a graded message may carry (Lava's graded spikes: 24 bits).
PAYLOAD_BITS_MAX = 24
#: The narrowest state a neuron node may declare (``state_bits``): what-if widths below
#: Loihi 2's 24 bits for the accuracy-vs-quantization report; 24 is the deployable one.
STATE_BITS_MIN = 12
#: The readout's quiet counter is 16 bits wide: a trigger rests after at most 65535 steps.
REST_STEPS_MAX = (1 << 16) - 1
#: The longest synaptic delay a :class:`Dense` may declare (``delay``), in steps beyond the
#: one every synapse has: Loihi 2 holds 6 bits (Lava's ``DelayDense`` accepts 0..63), netx
#: clamps a file's delays to 62 (``hdf5.Network.create_dense``, with ``max_delay=62``).
DELAY_MAX = 62
#: The longest periodic reset interval a neuron node may declare (``reset_interval``): Lava's
#: ``io.reset.Reset`` keeps it (and the step count it compares with) in a Python int Var;
#: eevact bounds it at int32 (no chip limit is known here).
RESET_INTERVAL_MAX = (1 << 31) - 1


def state_limit(node) -> int:
    """``2^(state_bits − 1) − 1``: where a neuron node's states saturate (``±``); 2²³ − 1 for
    Loihi 2's 24-bit states."""
    return (1 << (int(node.state_bits) - 1)) - 1


def resets_after(node, t0: int, steps: int) -> np.ndarray | None:
    """The periodic reset of a neuron node with ``reset_interval = I > 0`` and
    ``reset_offset = K`` (``0 ≤ K < I``), over the steps ``t0 … t0 + steps − 1``: a bool
    array ``(steps,)``, True at step ``t`` (counted from 0) where ``t mod I = K``. After the
    update of such a step the node's states are set to 0, so that the next step starts
    from zero; a trace records the states of the step *before* this reset. None when the
    node has no reset (``I = 0``).

    That is Lava's ``lava.proc.io.reset.Reset(interval=I, offset=K)`` connected to the
    state Vars: in its post-management phase of Lava step ``t + 1`` (counted from 1) it
    writes 0 where ``(t + 1 − 1) mod I = K``, after that step's update. netx's
    ``hdf5.Network(reset_interval=I, reset_offset=R)`` (``LIFReset``, zeroing *before* the
    update of Lava step ``t`` where ``t mod I = (R + 1 + i) mod I`` in its ``i``-th block)
    is the same schedule with ``K = (R + i − 1) mod I``
    (:func:`eevact.deploy.netx_import.netx_reset_offset`) while
    the states start at 0; both give every step's ``u``, ``v``, ``s`` as recorded here."""
    interval = int(getattr(node, "reset_interval", 0))
    if interval == 0:
        return None
    t = np.arange(int(t0), int(t0) + int(steps), dtype=np.int64)
    return (t % interval) == int(node.reset_offset)


def state_bits_field():
    """The ``state_bits`` field of every neuron node type: the width its states saturate
    (or, for the LIF current, wrap) at, 24 by default (Loihi 2); narrower widths only for
    the report's what-if sweep (``quantize/widths.py``)."""
    return param("config", STATE_BITS_MIN, STATE_BITS, default=STATE_BITS)


# --- declared semantics -------------------------------------------------------------------
#
# Every node type declares, in its own class and nowhere else, what the generic machinery
# (validation, the artifact, parameter counts, the reference's traces, the Lava probes)
# needs: its fields, with the integer range and the role of every parameter as field
# metadata (:func:`param`); how many inputs it takes (``ARITY``); whether it delays by a
# step (``DELAY``); the variables it records per step (``TRACE``: the reference's trace
# keys and, one for one, the names of the Lava Vars/OutPorts that hold them); and its output
# shape given its input shapes (:meth:`output_shape`), which is also its shape check.

#: Roles of a parameter field; ``weight``, ``bias`` and ``decay`` are what the chip stores
#: per synapse or neuron and what parameter counts count.
ROLES = ("weight", "bias", "decay", "threshold", "exponent", "table", "config", "initial")
COUNTED_ROLES = ("weight", "bias", "decay")


def param(role: str, lo: int, hi: int, per: str = "scalar", default=None, zero_array: bool = False):
    """A parameter field: integers in ``[lo, hi]``; ``per`` says which shapes it may have:
    ``"scalar"`` (a Python int), ``"channel"`` (a scalar, one value per channel ``(C,)`` of a
    ``(C, H, W)`` layer, or one per neuron), ``"unit"`` (exactly one per unit, ``(n,)``),
    ``"table"`` (a 1-D table), ``"any"`` (a weight tensor; its shape is the node's own check).
    Role ``"initial"``: a state's value before the first step (not a stored parameter); an
    initial ``"unit"`` field may also be a scalar (its zero default: every unit starts there)."""
    if role not in ROLES:
        raise ValueError(f"unknown parameter role {role!r}")
    meta = {"role": role, "lo": int(lo), "hi": int(hi), "per": per}
    if zero_array:  # an array field that defaults to a 0-d zero (an array default must be fresh)
        return field(default_factory=lambda: np.zeros((), dtype=np.int64), metadata=meta)
    if default is None:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


def signed(bits: int) -> tuple[int, int]:
    """``[−2^(bits−1), 2^(bits−1) − 1]``."""
    return -(1 << (bits - 1)), (1 << (bits - 1)) - 1


def unsigned(bits: int) -> tuple[int, int]:
    """``[0, 2^bits − 1]``."""
    return 0, (1 << bits) - 1


def parameter_fields(cls_or_node) -> dict[str, dict]:
    """``{field name: its param metadata}`` of a node type, in field order."""
    return {f.name: dict(f.metadata) for f in fields(cls_or_node) if "role" in f.metadata}


class NodeBase:
    """What every node type declares (class attributes) and what follows from it."""
    #: Forward inputs: an int, or None for "one or more" (Concat).
    ARITY: ClassVar[int | None] = 1
    #: Steps of delay from its input to its output (1 for every synapse: Lava's send-then-compute).
    DELAY: ClassVar[int] = 0
    #: Per-step variables in a trace; the same names as the Lava Vars/OutPorts that hold them.
    TRACE: ClassVar[tuple[str, ...]] = ()
    #: The trace variable holding the node's output events (spikes or graded payloads), if any.
    EVENTS: ClassVar[str | None] = None
    #: Whether the node takes one recurrent input (an edge in ``IntNetwork.recurrent_edges``).
    RECURRENT_INPUT: ClassVar[bool] = False
    #: Whether its events are graded payloads (integers) rather than binary spikes: a synapse
    #: reading it needs graded messages (Lava's ``num_message_bits > 0``).
    GRADED: ClassVar[bool] = False
    #: A neuron type's persistent per-unit variables on the chip, as ``(24-bit words, what
    #: they are)`` (per-layer scalars and per-unit parameters not counted): what
    #: ``eevact resources`` charges a unit. None for the input, synapses and wiring.
    STATE_WORDS: ClassVar[tuple[int, str] | None] = None
    #: What ``eevact report FILE.h5`` narrows (``quantize/narrow.py``): the decay fields
    #: rounded to the row's leading bits, and the threshold field rounded to its bits (capped
    #: at the field's declared range). A neuron type that declares neither says why in
    #: ``NOT_NARROWED``.
    DECAY_FIELDS: ClassVar[tuple[str, ...]] = ()
    THRESHOLD_FIELD: ClassVar[str | None] = None
    NOT_NARROWED: ClassVar[str | None] = None
    # Every node type also defines ``output_shape(name, input_shapes) -> shape`` (its shape
    # check); :func:`register_node_type` refuses a type without one.

    def n_units(self) -> int | None:
        """Units a ``"unit"`` parameter has one value for (None: no such parameters)."""
        return None

    def firing_level(self) -> int | None:
        """The state a unit must reach to fire, for the unit that needs the most (its rule's
        threshold in state units; None: no firing threshold): above :func:`state_limit` some
        unit can never fire (the report's narrowed rows warn)."""
        return None

    def check_recurrent_shape(self, name: str, shape: tuple[int, ...]) -> None:
        """Checks the shape its recurrent input delivers (types with ``RECURRENT_INPUT``)."""
        raise ValueError(f"node {name!r} ({type(self).__name__}) takes no recurrent input")

    def parameter_count(self) -> int:
        """Stored integers of the counted roles (weights, biases, decays)."""
        return int(sum(np.size(getattr(self, n)) for n, m in parameter_fields(self).items()
                       if m["role"] in COUNTED_ROLES))

    def check_parameters(self, name: str, shape: tuple[int, ...] | None = None) -> None:
        """Every parameter within its range and of an allowed shape; ValueError names it."""
        for key, meta in parameter_fields(self).items():
            value = getattr(self, key)
            arr = np.asarray(value)
            per = meta["per"]
            if per == "scalar" and arr.ndim != 0:
                raise ValueError(f"node {name!r}: {key} must be a scalar, has shape {arr.shape}")
            if per == "unit" and arr.shape != (self.n_units(),) and \
                    not (meta["role"] == "initial" and arr.ndim == 0):
                raise ValueError(f"node {name!r}: {key} has shape {arr.shape}, expected "
                                 f"({self.n_units()},)")
            if per == "table" and (arr.ndim != 1 or arr.size < 2):
                raise ValueError(f"node {name!r}: {key} must be a 1-D table of at least 2 "
                                 f"entries, has shape {arr.shape}")
            if per == "channel" and shape is not None and arr.ndim and \
                    arr.shape not in (tuple(shape), tuple(shape[:1])):
                raise ValueError(f"node {name!r}: {key} shape {arr.shape} fits neither "
                                 f"{tuple(shape)} nor per-channel {tuple(shape[:1])}")
            _in_range(name, key, value, meta["lo"], meta["hi"])


@dataclass
class Input(NodeBase):
    """Event-count frames entering the network: ``(C, H, W)`` = ``(2, H, W)`` per step.

    ``max_count`` bounds a pixel's count per step (larger counts are clipped by the
    encoder); it sets the graded message width of the first synapse layer. ``min_count``
    (0 for event counts, the default) is the smallest value a step may hold: below 0 for a
    signed graded input, as netx's SDNN tests feed pixel values or the payloads of a
    skipped delta layer; values outside ``[min_count, max_count]`` are clipped.
    """
    shape: tuple[int, int, int]
    max_count: int
    min_count: int = 0
    ARITY: ClassVar = 0
    TRACE: ClassVar = ("s",)
    EVENTS: ClassVar = "s"

    def check_parameters(self, name, shape=None):
        if int(self.min_count) > 0 or int(self.max_count) < 1:
            raise ValueError(f"input {name!r}: values in [{self.min_count}, {self.max_count}]: "
                             f"min_count must be at most 0 and max_count at least 1")

    def output_shape(self, name, inputs):
        return tuple(self.shape)


@dataclass
class Conv(NodeBase):
    """2-D convolution: ``a[o] = sum_{i,ky,kx} weight[o,i,ky,kx] · s[i, y·stride+ky−pad, ...]``.

    ``weight``: int, ``(out, in, kh, kw)``, each in [-128, 127] (8-bit mantissa). No
    exponent: Lava's stock Conv ignores ``weight_exp``, so a conv layer's scale lives in
    its neuron. Output: wrapped to signed 24 bits, ``((a + 2²³) mod 2²⁴) − 2²³`` (Lava's
    ``signed_clamp`` in ``lava/proc/conv/utils.py`` is a modulo wrap, not a saturation);
    the quantizer keeps sums inside 24 bits so that the wrap never fires in practice.
    ``in_shape``/``out_shape``: ``(C, H, W)``.
    """
    weight: np.ndarray = param("weight", *signed(WEIGHT_BITS), per="any")
    stride: tuple[int, int]
    padding: tuple[int, int]
    in_shape: tuple[int, int, int]
    out_shape: tuple[int, int, int]
    DELAY: ClassVar = 1
    TRACE: ClassVar = ("a",)

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.in_shape))
        _expect(name, "weight", self.weight.shape[:2], (self.out_shape[0], self.in_shape[0]))
        return tuple(self.out_shape)


@dataclass
class Dense(NodeBase):
    """Fully connected synapses: ``a = (weight @ s) << weight_exp`` (``>>`` if negative).

    ``weight``: int, ``(out, in)``, each in [-128, 127]. ``num_message_bits``: 0 for binary
    input spikes, > 0 for graded (integer-payload) input.

    ``delay``: the synaptic (axonal) delay of each synapse in extra steps, a scalar (every
    synapse; 0, the default: none) or ``(out, in)`` ints in [0, :data:`DELAY_MAX`]. With
    ``W_d`` the weights of the synapses whose delay is ``d`` (``W_d = where(delay == d,
    weight, 0)``; :meth:`delay_groups`) and ``shift`` the exponent's shift::

        a[t] = wrap32( Σ_d shift(W_d @ s[t − 1 − d], weight_exp) )     (s[t] = 0 for t < 0)

    each delay's sum is shifted on its own (for a negative exponent, floored on its own) and
    the total is stored in Lava's int32 port: Lava's ``DelayDense``
    (``PyDelayDenseModelBitAcc``): an input at Lava step ``t`` through a synapse of delay
    ``d`` reaches the output at step ``t + 1 + d``. With every delay 0 this is the rule
    above. The node's ``DELAY`` stays 1: the *minimum* delay of its synapses (what
    :meth:`IntNetwork.latency` counts and a :class:`Concat` aligns); a delayed Dense may not
    sit on a recurrent edge.
    """
    weight: np.ndarray = param("weight", *signed(WEIGHT_BITS), per="any")
    weight_exp: int = param("exponent", -23, 23, default=0)
    num_message_bits: int = param("config", 0, PAYLOAD_BITS_MAX, default=0)
    delay: np.ndarray = param("config", 0, DELAY_MAX, per="any", zero_array=True)
    DELAY: ClassVar = 1
    TRACE: ClassVar = ("a",)

    def max_delay(self) -> int:
        """The largest synaptic delay (0: an undelayed Dense)."""
        d = np.asarray(self.delay)
        return int(d.max()) if d.size else 0

    def delays(self) -> np.ndarray:
        """``delay`` as an ``(out, in)`` int64 array (a scalar broadcast)."""
        w = np.asarray(self.weight)
        return np.broadcast_to(np.asarray(self.delay, dtype=np.int64), w.shape)

    def delay_groups(self) -> dict[int, np.ndarray]:
        """``{d: W_d}`` for every delay ``d`` some synapse has: ``W_d = where(delay == d,
        weight, 0)`` (int64 ``(out, in)``); their sum is ``weight``."""
        w, d = np.asarray(self.weight, dtype=np.int64), self.delays()
        return {int(k): np.where(d == k, w, 0) for k in np.unique(d)}

    def check_parameters(self, name, shape=None):
        super().check_parameters(name, shape)
        d, w = np.asarray(self.delay), np.asarray(self.weight)
        if d.ndim and d.shape != w.shape:
            raise ValueError(f"node {name!r}: delay has shape {d.shape}, expected a scalar or "
                             f"the weight's {w.shape} (out, in)")

    def output_shape(self, name, inputs):
        _expect(name, "input width", inputs[0], (self.weight.shape[1],))
        return (self.weight.shape[0],)


@dataclass
class Flatten(NodeBase):
    """``(C, H, W)`` -> ``(C·H·W,)`` in C order (channel slowest). Pure wiring, no delay."""
    in_shape: tuple[int, int, int]

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.in_shape))
        return (int(np.prod(self.in_shape)),)


@dataclass
class Concat(NodeBase):
    """Concatenates 1-D inputs in the order of the edges into this node. Pure wiring."""
    ARITY: ClassVar = None

    def output_shape(self, name, inputs):
        if any(len(s) != 1 for s in inputs):
            raise ValueError(f"concat {name!r} needs flat inputs, got {inputs}")
        return (sum(s[0] for s in inputs),)


@dataclass
class LIF(NodeBase):
    """Lava's stock LIF (``PyLifModelBitAcc``), one process per layer; PLIF maps onto it.

    Per step, with ``a`` the synaptic input (signed integer)::

        u = wrap24(sign(u)·((|u|·(4096 − (du+1))) >> 12) + (a << 6))
        v = clip(sign(v)·((|v|·(4096 − dv)) >> 12) + u + (bias_mant << bias_exp), ±(2²³−1))
        s = v > (vth << 6);   v = 0 where s

    ``du``, ``dv``: 12-bit scalars. ``vth``: 17-bit. ``bias_mant``: 13-bit signed, one per
    channel (``(C,)``, broadcast over H, W) or per neuron; ``bias_exp``: 3-bit scalar.
    ``shape``: ``(C, H, W)`` or ``(N,)``. PLIF uses ``du = 4095`` (u = this step's input).
    ``v_init``: ``v`` before the first step (0, or one per channel or neuron; 24-bit): the
    quantizer uses it to cancel the bias the layer integrates while its first input is still
    in the pipeline (``docs/design.md``, "Start-up").

    ``reset_interval`` ``I`` (0: none, the default; up to 2³¹ − 1) and ``reset_offset``
    ``K`` (``0 ≤ K < I``; 0 when ``I = 0``): a periodic reset, netx's (lava-dl feeds one
    sample per ``I`` steps)::

        after the step t (from 0) where t mod I = K:   u = 0;  v = 0

    so step ``t + 1`` starts from zero; the trace at ``t`` holds the states before it
    (:func:`resets_after`; Lava: ``io.reset.Reset(interval=I, offset=K)`` on ``u`` and
    ``v``).
    """
    shape: tuple[int, ...]
    du: int = param("decay", *unsigned(DECAY_BITS))
    dv: int = param("decay", *unsigned(DECAY_BITS))
    vth: int = param("threshold", *unsigned(VTH_BITS))
    bias_mant: np.ndarray = param("bias", *signed(BIAS_MANT_BITS), per="channel")
    bias_exp: int = param("exponent", *unsigned(BIAS_EXP_BITS), default=0)
    v_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="channel", zero_array=True)
    state_bits: int = state_bits_field()
    reset_interval: int = param("config", 0, RESET_INTERVAL_MAX, default=0)
    reset_offset: int = param("config", 0, RESET_INTERVAL_MAX - 1, default=0)
    TRACE: ClassVar = ("u", "v", "s")
    STATE_WORDS: ClassVar = (2, "u, v (Lava's LIF)")
    DECAY_FIELDS: ClassVar = ("du", "dv")
    THRESHOLD_FIELD: ClassVar = "vth"
    EVENTS: ClassVar = "s"

    def check_parameters(self, name, shape=None):
        super().check_parameters(name, shape)
        interval, offset = int(self.reset_interval), int(self.reset_offset)
        if offset >= max(interval, 1):
            raise ValueError(f"node {name!r}: reset_offset {offset} must be below "
                             f"reset_interval {interval}" + (" (0: no reset, offset 0)"
                                                             if interval == 0 else ""))

    def firing_level(self):
        return (int(self.vth) << VTH_SHIFT) + 1   # fires where v > vth << 6

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.shape))
        return tuple(self.shape)


@dataclass
class LIReadout(NodeBase):
    """Per-class-decay leaky integrator with the early-recognition accumulators.

    Per step, for class ``c`` (integers; states signed 24-bit unless noted)::

        v_c = clip(sign(v_c)·((|v_c|·(4096 − dv_c)) >> 12) + (a_c << 6) + bias_c, ±(2²³−1))
        S_c = S_c + v_c                         (64-bit running sum; mean = S_c / t)
        M   = M + vth_mean                      (= vth_mean · t, t = steps so far)
        early_c = early_on and v_c > (vth_early << 6)   (fast, approximate trigger)
        mean_c  = mean_on and S_c > M                   (slow, accurate trigger)

    With ``rest_steps = N > 0`` the readout is a *trigger* that re-arms on an untrimmed
    stream (three more states, one per recording: ``armed`` 0/1, ``early_sent`` 0/1 and
    the quiet counter ``q``, 16-bit)::

        over_c  = v_c > (vth_early << 6)                 (the class is "active")
        early_c = early_on and armed and not early_sent and over_c   (first crossing only)
        mean_c  = mean_on and armed and S_c > M          (the final trigger)
        early_sent |= any_c early_c
        q = 0 if any_c over_c else min(q + 1, N)
        if any_c mean_c:  armed, q, S, M = 0, 0, 0, M_rest   (fired: wait for rest)
        elif q == N:      armed, early_sent, S, M = 1, 0, 0, M_rest   (at rest: re-armed, the
                                                          running mean restarts)

    so the mean of a trigger is over the steps since the readout last rested, and an action
    triggers once. ``M_rest`` (≥ 0, 40-bit) is evidence the mean must gather first: the final
    trigger fires when ``Σ v > M_rest + vth_mean·t`` over the ``t`` steps since the restart
    (``M_rest = vth_mean·W``: the mean over ``t + W`` steps, ``W`` of them at 0, above
    ``vth_mean``). ``rest_steps = 0`` (the default, and every artifact written before the
    field): no arming, the two outputs are the level comparisons above at every step.

    ``dv``: ``(n_classes,)`` 12-bit. ``bias``: ``(n_classes,)``, already scaled (fits 24
    bits). ``vth_early`` (17-bit) and ``vth_mean`` (23-bit unsigned): thresholds in state
    units. ``early_on`` / ``mean_on`` (0 or 1) switch a trigger off entirely: a trigger
    level alone cannot, since a saturated membrane (2²³ − 1) exceeds every 17-bit
    ``vth_early << 6``. The mean-membrane prediction at step t is ``argmax_c S_c``.
    ``v_init``, ``S_init`` (per class) and ``M_init``: the states before the first step (0
    unless the quantizer cancels the pipeline's start-up with them; ``S_init``, ``M_init``
    within ±2⁴⁰).
    """
    n_classes: int
    dv: np.ndarray = param("decay", *unsigned(DECAY_BITS), per="unit")
    bias: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    vth_early: int = param("threshold", *unsigned(VTH_BITS))
    vth_mean: int = param("threshold", 0, STATE_MAX)
    early_on: int = param("config", 0, 1, default=1)
    mean_on: int = param("config", 0, 1, default=1)
    v_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="channel", zero_array=True)
    S_init: np.ndarray = param("initial", -(1 << 40), 1 << 40, per="channel", zero_array=True)
    M_init: int = param("initial", -(1 << 40), 1 << 40, default=0)
    rest_steps: int = param("config", 0, REST_STEPS_MAX, default=0)
    M_rest: int = param("config", 0, 1 << 40, default=0)
    state_bits: int = state_bits_field()
    TRACE: ClassVar = ("v", "S", "early", "mean")
    STATE_WORDS: ClassVar = (4, "v, and the 64-bit running sum S as 3 words; M and the "
                                "trigger states are per layer")
    DECAY_FIELDS: ClassVar = ("dv",)

    def n_units(self):
        return int(self.n_classes)

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], (self.n_classes,))
        return (self.n_classes,)


#: adLIF's coupling coefficient ``ka`` is a signed 12-bit number in units of 2⁻¹⁵.
KA_BITS = 12
KA_SHIFT = 15
#: A gate (σ of the EGU/EGRU) is an unsigned number in [0, 4096]: 4096 is 1.
GATE_SHIFT = 12
GATE_ONE = 1 << GATE_SHIFT


@dataclass
class ADLIF(NodeBase):
    """Adaptive LIF layer (our own Process): two 24-bit states ``v`` (membrane), ``w``
    (adaptation), per-channel parameters. With ``mulshift(x, k, n) = sign(x·k)·(|x·k| >> n)``
    (rounds toward zero, as Lava's decays) and ``a`` the synaptic input::

        v̂ = clip(mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + (a << 6) + bias, ±(2²³−1))
        s  = v̂ > (vth << 6)
        c  = v̂ if same_step else v                       (the coupling membrane)
        w' = clip(mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15) + kb·s, ±(2²³−1))
        v' = 0 where s, else v̂

    the integer form of ``v̂ = α·v + (1−α)·(x − w)``, ``w' = β·w + (1−β)·(a·c + b·s)``
    with ``v_int ≈ scale·v`` and ``w_int ≈ scale·w``: ``dv = rint((1−α)·4096)`` and
    ``dw = rint((1−β)·4096)`` (12-bit, per channel), ``ka = rint((1−β)·a·2¹⁵)`` (signed
    12-bit: |(1−β)·a| ≤ 0.033 in the float unit's clamped ranges, so |ka| ≤ 1075; 2¹⁵ is the
    largest scale whose values still fit 12 signed bits), ``kb = rint((1−β)·b·scale)`` (signed 24-bit, state units added on a spike),
    ``bias`` signed 24-bit in state units, ``vth`` 17-bit (compared as ``vth << 6``, as
    Lava's LIF). ``same_step``: 0 for the paper's order (``c = v[t−1]``), 1 for the adLIF
    authors' (``c = v̂[t]``). Per-channel parameters are ``(C,)`` for a ``(C, H, W)`` layer
    or one per neuron. Outputs binary spikes ``s``. ``v_init``, ``w_init``: ``v`` and ``w``
    before the first step (0, or one per channel or neuron; 24-bit): the quantizer uses them
    to cancel the bias the layer integrates while its first input is still in the pipeline
    (``docs/design.md``, "Start-up").
    """
    shape: tuple[int, ...]
    dv: np.ndarray = param("decay", *unsigned(DECAY_BITS), per="channel")
    dw: np.ndarray = param("decay", *unsigned(DECAY_BITS), per="channel")
    ka: np.ndarray = param("decay", *signed(KA_BITS), per="channel")
    kb: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="channel")
    bias: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="channel")
    vth: int = param("threshold", *unsigned(VTH_BITS))
    same_step: int = param("config", 0, 1, default=0)
    v_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="channel", zero_array=True)
    w_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="channel", zero_array=True)
    state_bits: int = state_bits_field()
    TRACE: ClassVar = ("v", "w", "s")
    STATE_WORDS: ClassVar = (2, "v, w")
    DECAY_FIELDS: ClassVar = ("dv", "dw")
    THRESHOLD_FIELD: ClassVar = "vth"
    EVENTS: ClassVar = "s"

    def firing_level(self):
        return (int(self.vth) << VTH_SHIFT) + 1   # fires where v > vth << 6

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.shape))
        return tuple(self.shape)


#: Widths of the sigma-delta neurons' fields (Lava's ``lava.proc.sdn`` Vars): ``spike_exp``
#: and ``state_exp`` are 3-bit (``precision=3``), the bias is a 16-bit mantissa.
SDN_EXP_BITS = 3
SDN_BIAS_BITS = 16
#: ``act_mode`` values (Lava's ``lava.proc.sdn.process.ActivationMode``).
SDN_UNIT, SDN_RELU = 0, 1
#: Why the report's narrowing leaves the sigma-delta neurons as they are.
SDN_NOT_NARROWED = ("no decays, and vth is a delta encoder's smallest change to send, not a "
                    "firing level in a 17-bit field: a netx network's own value")

#: The delta encoder both :class:`Delta` and :class:`SigmaDelta` end with (Lava's
#: ``AbstractDeltaModel.delta_dynamics``); ``x`` is the value encoded, ``E = spike_exp +
#: state_exp`` and ``θ = vth << E``.
DELTA_RULE = """::

        d  = x − act + residue
        without cum_error:  s' = d where |d| ≥ θ, else 0
        with cum_error:     error = error + d;  s' = d where |error| ≥ θ, else 0;
                            error = 0 where s' ≠ 0
        residue = d − s';   act = x
        s  = s' >> state_exp                      (the graded payload sent; floor)

    All in Lava's int32 arithmetic (its ``precision=24`` annotations are not enforced by the
    CPU model: nothing saturates)."""


def _sdn_check(node, name: str) -> None:
    """``vth << E`` and (for a SigmaDelta) ``bias << E`` must stay within Lava's int32 Vars."""
    e = int(node.spike_exp) + int(node.state_exp)
    for key in ("vth", "bias"):
        if hasattr(node, key):
            big = int(np.max(np.abs(np.asarray(getattr(node, key))), initial=0)) << e
            if big > STATE_MAX:
                raise ValueError(f"node {name!r}: {key} << (spike_exp + state_exp) = {big} "
                                 f"exceeds 2^23 - 1")


class _SigmaDeltaNode(NodeBase):
    """What the three sigma-delta node types share: a ``shape`` their input has too, graded
    events ``s``, and (with a delta encoder) ``vth``, ``bias`` that fit Lava's Vars once
    scaled by ``2^(spike_exp + state_exp)``."""
    EVENTS: ClassVar = "s"
    GRADED: ClassVar = True

    def check_parameters(self, name, shape=None):
        super().check_parameters(name, shape)
        if hasattr(self, "spike_exp"):
            _sdn_check(self, name)

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], tuple(self.shape))
        return tuple(self.shape)


@dataclass
class Delta(_SigmaDeltaNode):
    """Lava's stock delta encoder (``lava.proc.sdn.process.Delta``, ``PyDeltaModelFixed``):
    netx's SDNN input layer. Graded input ``a`` (a synapse's output, or the recording's
    values themselves when it reads the :class:`Input`), ``x = a << E`` with ``E =
    spike_exp + state_exp``, then the delta rule (:data:`DELTA_RULE`)::

        x = a << E;   d = x − act + residue;   s' = d where |d| ≥ vth << E, else 0
        residue = d − s';   act = x;   s = s' >> state_exp

    so a payload ``s`` carries ``spike_exp`` fractional bits (``s = Δa · 2^spike_exp``).
    ``vth``: the unscaled threshold (netx's ``vThMant``); ``cum_error`` 0/1; ``spike_exp``,
    ``state_exp``: 3-bit (netx: ``spike_exp`` its argument, 6 by default; ``state_exp``
    6). ``shape``: ``(C, H, W)`` or ``(N,)``.
    """
    shape: tuple[int, ...]
    vth: int = param("threshold", *unsigned(VTH_BITS))
    cum_error: int = param("config", 0, 1, default=0)
    spike_exp: int = param("exponent", *unsigned(SDN_EXP_BITS), default=0)
    state_exp: int = param("exponent", *unsigned(SDN_EXP_BITS), default=0)
    TRACE: ClassVar = ("act", "residue", "error", "s")
    STATE_WORDS: ClassVar = (3, "act, residue, error (the Vars of Lava's CPU model; the "
                                "chip's sigma-delta microcode may keep fewer)")
    NOT_NARROWED: ClassVar = SDN_NOT_NARROWED


@dataclass
class SigmaDelta(_SigmaDeltaNode):
    """Lava's stock sigma-delta neuron (``lava.proc.sdn.process.SigmaDelta``,
    ``PySigmaDeltaModelFixed``): netx's SDNN layer. Graded input ``a``, ``E = spike_exp +
    state_exp``::

        sigma = sigma + a                                   (the sigma decoder)
        x = max(sigma + (bias << E), 0)                     (act_mode 1, ReLU; 0: no max)
        then the delta rule (DELTA_RULE) on x, θ = vth << E:
        d = x − act + residue;   s' = d where |d| ≥ θ, else 0
        residue = d − s';   act = x;   s = s' >> state_exp

    ``sigma`` integrates the payloads, which carry ``spike_exp`` fractional bits, times the
    weights; ``bias``: the unscaled bias, one per channel or neuron (16-bit); ``vth``: the
    unscaled threshold (netx's ``vThMant``); ``act_mode``: :data:`SDN_RELU` (netx's only
    one) or :data:`SDN_UNIT`; ``cum_error``, ``spike_exp``, ``state_exp`` as in
    :class:`Delta`. All in int32, unsaturated, as Lava's CPU model computes.
    """
    shape: tuple[int, ...]
    vth: int = param("threshold", *unsigned(VTH_BITS))
    bias: np.ndarray = param("bias", *signed(SDN_BIAS_BITS), per="channel", zero_array=True)
    act_mode: int = param("config", SDN_UNIT, SDN_RELU, default=SDN_RELU)
    cum_error: int = param("config", 0, 1, default=0)
    spike_exp: int = param("exponent", *unsigned(SDN_EXP_BITS), default=0)
    state_exp: int = param("exponent", *unsigned(SDN_EXP_BITS), default=0)
    TRACE: ClassVar = ("sigma", "act", "residue", "error", "s")
    STATE_WORDS: ClassVar = (4, "sigma, act, residue, error (Lava's CPU model's Vars)")
    NOT_NARROWED: ClassVar = SDN_NOT_NARROWED


@dataclass
class Sigma(_SigmaDeltaNode):
    """Lava's stock sigma decoder (``lava.proc.sdn.process.Sigma``, ``PySigmaModelFixed``):
    netx's SDNN output layer (``sigma_output``)::

        sigma = sigma + a;   s = sigma

    the running sum of its graded input, sent every step (int32, unsaturated)."""
    shape: tuple[int, ...]
    TRACE: ClassVar = ("sigma", "s")
    STATE_WORDS: ClassVar = (1, "sigma")
    NOT_NARROWED: ClassVar = SDN_NOT_NARROWED


#: How EGU and EGRU compute their sigmoid and tanh (both interpreters; docs/units.md).
PWL_RULE = """A piecewise-linear function ``f(x)`` of an integer ``x`` is given by ``lo`` (the
    first knot), ``shift`` (knots every ``2^shift``) and ``table`` (``K + 1`` values at the
    knots ``lo + k·2^shift``)::

        r = x − lo;   k = r >> shift  (floor)
        f = table[0]                                     where k < 0
        f = table[K]                                     where k ≥ K
        f = table[k] + ((table[k+1] − table[k])·(r − (k << shift))) >> shift   otherwise (floor)

    the same integers as the branch-free ``table[0] + Σ_k ((Δ_k·clamp(r − k·2^shift, 0,
    2^shift)) >> shift)``, which needs no table lookup on a neuron core."""


@dataclass
class EGU(NodeBase):
    """Event-based gated unit layer (our own Process), ``n`` units, graded events.

    Its one synapse sends ``a`` of ``2n`` values: ``a[:n]`` the update gate's pre-activation
    (gate units), ``a[n:]`` the candidate (entering as ``<< 6``, as a LIF's input). With
    ``σ`` the piecewise-linear sigmoid of ``gate_lo``, ``gate_shift``, ``gate_table``
    (values in [0, 4096]; the rule is :data:`PWL_RULE`)::

        g  = σ(a[:n] + bias_u)                                 ∈ [0, 4096]
        z  = (a[n:] << 6) + bias_z
        c' = clip(((g·c + (4096 − g)·z + 2048) >> 12) − e, ±(2²³−1))   (rounds half up)
        e' = c' where c' ≥ vth, else 0                         (the event, state units)
        s  = e' >> event_shift                                 (the payload sent)

    the integer form of ``c = u·c + (1−u)·z − e[t−1]``, ``e = c·H(c − ϑ)``, with
    ``c_int ≈ scale·c``. ``bias_u`` (gate units), ``bias_z`` (state units), ``vth``
    (``rint(ϑ·scale)``, in [0, 2²³−1]): one per unit. ``event_shift`` narrows the payload
    so that the next graded Dense cannot overflow Lava's int32 accumulator; the state keeps
    full precision (the reset subtracts ``e``, not the payload). ``c_init``: ``c`` before the
    first step (0, or one per unit; 24-bit; ``e`` starts at 0), set by the quantizer to cancel
    the pipeline's start-up (``docs/design.md``, "Start-up").
    """
    n: int
    gate_lo: int = param("table", -(1 << 31), (1 << 31) - 1)
    gate_shift: int = param("exponent", 0, 23)
    gate_table: np.ndarray = param("table", 0, GATE_ONE, per="table")
    bias_u: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    bias_z: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    vth: np.ndarray = param("threshold", 0, STATE_MAX, per="unit")
    event_shift: int = param("exponent", 0, 23, default=0)
    c_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="unit", zero_array=True)
    state_bits: int = state_bits_field()
    TRACE: ClassVar = ("c", "e", "s")
    STATE_WORDS: ClassVar = (2, "c, e (the event the reset subtracts)")
    THRESHOLD_FIELD: ClassVar = "vth"
    EVENTS: ClassVar = "s"
    GRADED: ClassVar = True

    def n_units(self):
        return int(self.n)

    def firing_level(self):
        return int(np.max(np.asarray(self.vth), initial=0))   # fires where c ≥ vth

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], (2 * self.n,))
        return (self.n,)


@dataclass
class EGRU(NodeBase):
    """Event-based GRU layer (our own Process), ``n`` units, graded events, recurrent.

    Two synapses: the forward one sends ``a`` (``3n``: update, reset, candidate
    pre-activations of the input), the recurrent one (on a recurrent edge, reading this
    node's own payloads) sends ``h`` (``3n``, the same three parts from the unit's events of
    the previous step). ``σ`` (gate_*: values in [0, 4096]) and ``tanh`` (tanh_*: values in
    state units, ±scale) are piecewise-linear (:data:`PWL_RULE`)::

        g_u = σ(a_u + h_u + bias_u),   g_r = σ(a_r + h_r + bias_r)          ∈ [0, 4096]
        z   = tanh(a_z + bias_z + ((g_r·(h_z + bias_hz) + 2048) >> 12))
        ĉ   = clip((g_u·c + (4096 − g_u)·z + 2048) >> 12, ±(2²³−1))
        o   = ĉ ≥ vth;   e' = ĉ where o, else 0;   c' = ĉ − vth where o, else ĉ
        s   = e' >> event_shift                                           (the payload)

    the integer form of the EGRU with the EvNN reset (``c = ĉ − ϑ·o``). ``a_*``, ``h_*`` and
    the biases are in their gate's pre-activation units; ``bias_hz`` is the recurrent
    candidate bias, which the reset gate multiplies. ``vth = rint(ϑ·scale)``. ``c_init``:
    ``c`` before the first step (0, or one per unit; 24-bit), set by the quantizer to cancel
    the pipeline's start-up (``docs/design.md``, "Start-up").
    """
    n: int
    gate_lo: int = param("table", -(1 << 31), (1 << 31) - 1)
    gate_shift: int = param("exponent", 0, 23)
    gate_table: np.ndarray = param("table", 0, GATE_ONE, per="table")
    tanh_lo: int = param("table", -(1 << 31), (1 << 31) - 1)
    tanh_shift: int = param("exponent", 0, 23)
    tanh_table: np.ndarray = param("table", -STATE_MAX, STATE_MAX, per="table")
    bias_u: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    bias_r: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    bias_z: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    bias_hz: np.ndarray = param("bias", -STATE_MAX, STATE_MAX, per="unit")
    vth: np.ndarray = param("threshold", 0, STATE_MAX, per="unit")
    event_shift: int = param("exponent", 0, 23, default=0)
    c_init: np.ndarray = param("initial", -STATE_MAX, STATE_MAX, per="unit", zero_array=True)
    state_bits: int = state_bits_field()
    TRACE: ClassVar = ("c", "e", "s")
    STATE_WORDS: ClassVar = (2, "c, e")
    THRESHOLD_FIELD: ClassVar = "vth"
    EVENTS: ClassVar = "s"
    GRADED: ClassVar = True
    RECURRENT_INPUT: ClassVar = True

    def n_units(self):
        return int(self.n)

    def firing_level(self):
        return int(np.max(np.asarray(self.vth), initial=0))   # fires where c ≥ vth

    def output_shape(self, name, inputs):
        _expect(name, "input", inputs[0], (3 * self.n,))
        return (self.n,)

    def check_recurrent_shape(self, name, shape):
        _expect(name, "recurrent input", shape, (3 * self.n,))


Node = Union[Input, Conv, Dense, Flatten, Concat, LIF, LIReadout, ADLIF, EGU, EGRU, Delta,
             SigmaDelta, Sigma]
NODE_TYPES: dict[str, type] = {}
SYNAPSES: tuple[type, ...] = ()


def register_node_type(cls: type) -> type:
    """Adds a node type to :data:`NODE_TYPES` (the artifact reads types by name) and, if it
    delays, to :data:`SYNAPSES`. Node types defined outside this module register themselves."""
    global SYNAPSES
    if not issubclass(cls, NodeBase):
        raise TypeError(f"{cls.__name__} is not a NodeBase")
    if not callable(getattr(cls, "output_shape", None)):
        raise TypeError(f"{cls.__name__} declares no output_shape(name, input_shapes)")
    NODE_TYPES[cls.__name__] = cls
    if cls.DELAY and cls not in SYNAPSES:
        SYNAPSES = SYNAPSES + (cls,)
    return cls


for _cls in (Input, Conv, Dense, Flatten, Concat, LIF, LIReadout, ADLIF, EGU, EGRU, Delta, SigmaDelta,
             Sigma):
    register_node_type(_cls)


@dataclass
class IntNetwork:
    """An integer network: named nodes, directed edges, and what a deployment needs to know.

    ``edges``: the forward graph, a DAG of ``(source, target)``; the order of the edges into a
    :class:`Concat` is the order of concatenation. ``recurrent_edges``: edges that close a
    cycle, ``(source, target)`` with ``source`` a synapse node that reads (through forward
    edges) the output of ``target``: ``target`` receives at step t what that synapse sent at
    step t, which its one-step delay computed from step t − 1 (an EGRU's own events feed
    its gates one step later). ``scales`` maps a neuron node's name to the float→integer
    factor of its state (``v_int ≈ scale · v_float``), kept for reports and debugging only;
    interpreters never read it.
    """
    nodes: dict[str, Node]
    edges: list[tuple[str, str]]
    dt_us: int
    class_names: list[str]
    encoding: dict = field(default_factory=dict)
    scales: dict[str, float] = field(default_factory=dict)
    metadata: dict = field(default_factory=dict)
    recurrent_edges: list[tuple[str, str]] = field(default_factory=list)

    # --- graph queries -------------------------------------------------------------
    def predecessors(self, name: str) -> list[str]:
        """Forward inputs of ``name``, in edge order."""
        return [s for s, t in self.edges if t == name]

    def successors(self, name: str) -> list[str]:
        return [t for s, t in self.edges if s == name]

    def recurrent_input(self, name: str) -> str | None:
        """The synapse node feeding ``name`` through a recurrent edge, if any."""
        found = [s for s, t in self.recurrent_edges if t == name]
        return found[0] if found else None

    @property
    def input_name(self) -> str:
        (name,) = [n for n, node in self.nodes.items() if isinstance(node, Input)]
        return name

    @property
    def output_name(self) -> str:
        (name,) = [n for n, node in self.nodes.items() if isinstance(node, LIReadout)]
        return name

    def topological_order(self) -> list[str]:
        """Node names, every node after all of its forward predecessors (stable w.r.t.
        insertion); recurrent edges are not part of the order."""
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
            raise ValueError("the integer network has a cycle in its forward edges "
                             "(a cycle must be closed by a recurrent edge)")
        return order

    def latency(self) -> dict[str, int]:
        """Steps of delay from the input to each node's output (``DELAY`` per node)."""
        lat: dict[str, int] = {}
        for n in self.topological_order():
            preds = self.predecessors(n)
            base = max((lat[p] for p in preds), default=0)
            lat[n] = base + type(self.nodes[n]).DELAY
        return lat

    def validate(self) -> None:
        """Checks structure and integer ranges; raises ValueError naming the offending node."""
        for s, t in list(self.edges) + list(self.recurrent_edges):
            for n in (s, t):
                if n not in self.nodes:
                    raise ValueError(f"edge ({s!r}, {t!r}) names unknown node {n!r}")
        self.input_name, self.output_name  # exactly one of each
        lat = self.latency()
        for name, node in self.nodes.items():
            preds = self.predecessors(name)
            arity = type(node).ARITY
            if arity == 0 and preds:
                raise ValueError(f"input node {name!r} has predecessors")
            if arity != 0 and not preds:
                raise ValueError(f"node {name!r} has no input")
            if arity is None:
                if len({lat[p] for p in preds}) != 1:
                    raise ValueError(f"concat {name!r} joins streams of different latency "
                                     f"{[lat[p] for p in preds]}")
            elif len(preds) != arity:
                raise ValueError(f"node {name!r} of type {type(node).__name__} has {len(preds)} inputs")
        self._check_recurrent()
        shapes = self.output_shapes()
        for name, node in self.nodes.items():
            preds = self.predecessors(name)
            node.check_parameters(name, shapes[preds[0]] if preds else None)
        if len(self.class_names) != self.nodes[self.output_name].n_classes:
            raise ValueError(f"{len(self.class_names)} class names for "
                             f"{self.nodes[self.output_name].n_classes} readout classes")

    def _check_recurrent(self) -> None:
        seen = set()
        for src, dst in self.recurrent_edges:
            if not type(self.nodes[dst]).RECURRENT_INPUT:
                raise ValueError(f"recurrent edge ({src!r}, {dst!r}): {type(self.nodes[dst]).__name__} "
                                 f"takes no recurrent input")
            if dst in seen:
                raise ValueError(f"node {dst!r} has more than one recurrent input")
            seen.add(dst)
            if not type(self.nodes[src]).DELAY:
                raise ValueError(f"recurrent edge ({src!r}, {dst!r}) must start at a synapse "
                                 f"(its one-step delay makes the cycle causal)")
            if isinstance(self.nodes[src], Dense) and self.nodes[src].max_delay():
                raise ValueError(f"recurrent edge ({src!r}, {dst!r}) starts at a Dense with "
                                 f"synaptic delays (a recurrent synapse delays by one step)")
            if dst not in self.ancestors(src):
                raise ValueError(f"recurrent edge ({src!r}, {dst!r}) closes no cycle: {src!r} "
                                 f"does not read {dst!r}")

    def ancestors(self, name: str) -> set[str]:
        """Every node that reaches ``name`` through forward edges."""
        out, todo = set(), [name]
        while todo:
            for p in self.predecessors(todo.pop()):
                if p not in out:
                    out.add(p)
                    todo.append(p)
        return out

    def output_shapes(self) -> dict[str, tuple[int, ...]]:
        """Each node's output shape, derived from the graph (raises ValueError on a mismatch)."""
        out: dict[str, tuple[int, ...]] = {}
        for name in self.topological_order():
            ins = [out[p] for p in self.predecessors(name)]
            out[name] = tuple(self.nodes[name].output_shape(name, ins))
        for src, dst in self.recurrent_edges:
            self.nodes[dst].check_recurrent_shape(dst, out[src])
        return out

    def parameter_count(self) -> int:
        """Integer parameters the network stores: weights, biases and decays."""
        return sum(node.parameter_count() for node in self.nodes.values())


def _expect(name: str, what: str, got, want) -> None:
    if tuple(got) != tuple(want):
        raise ValueError(f"node {name!r}: {what} shape {tuple(got)} does not match {tuple(want)}")


def _in_range(name: str, what: str, value, lo: int, hi: int) -> None:
    arr = np.asarray(value)
    if arr.size and (arr.min() < lo or arr.max() > hi):
        raise ValueError(f"node {name!r}: {what} outside [{lo}, {hi}] "
                         f"(min {arr.min()}, max {arr.max()})")


def node_fields(node: Node) -> dict:
    """The node's fields as a dict (arrays unchanged); used by serialisers."""
    return {f.name: getattr(node, f.name) for f in fields(node)}
