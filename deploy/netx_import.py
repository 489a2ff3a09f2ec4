"""lava-dl netx HDF5 -> the integer network description (IR), with netx's own semantics.

A netx file (``lava.lib.dl.netx.hdf5.Network``, lava-dl 0.6.0) is a sequential list
``/layer/<i>`` of groups with a ``type`` (``input``, ``conv``, ``dense``, ``flatten``, ...)
and, for neuron layers, a ``neuron`` group. :func:`read_netx` reads it with h5py (lava-dl
itself is not imported: its import is slow) and builds the IR that netx's Lava processes
compute, reproducing what ``hdf5.Network`` does with each field:

* shapes are stored ``(C, H, W)`` (netx reverses them to Lava's ``(W, H, C)``), conv
  weights ``(out, in, kh, kw[, 1])`` as a PyTorch cross-correlation (netx flips and
  transposes them for Lava's true convolution: the IR's own convention), stride and
  padding in ``(y, x)`` order, a scalar meaning both;
* weights and biases are read as ``float -> int`` truncations (``NetDict``: ``astype(int)``);
  a dense layer's weights reach Lava's ``Dense`` through ``optimize_weight_bits``, which
  shifts them left by ``k`` with ``weight_exp = −k``: ``(Σ (w << k)·s) >> k = Σ w·s``, so the
  IR keeps ``w`` with exponent 0 when they are within [−128, 127]; beyond that (netx takes
  up to [−256, 254] mixed, 255 single-sign) the IR gets what Lava then computes with,
  ``W = m·2^j`` as ``Dense(m, weight_exp = e + j)`` (:func:`netx_lava_weights`,
  :func:`ir_dense_weights`; lava-dl's ``ntidigits.net``: even weights in [−248, 254] become
  ``m = w / 2`` with exponent 1), refused where no 8-bit mantissa reproduces them;
* a dense layer's ``delay`` (synaptic, "axonal" delays: netx's ``DelayDense``) as netx
  reads it (:func:`netx_delays`): a scalar, one per output neuron, one per input or one per
  synapse, clamped to 62 (netx warns; recorded as ``metadata["netx"]["clamped_delays"]``),
  truncated to int; the IR's ``Dense.delay`` (an input at step ``t`` through a synapse of
  delay ``d`` reaches the neuron at ``t + 1 + d``);
* a ``CUBA``/``LOIHI`` neuron is Lava's ``LIF`` with ``du = iDecay − 1``, ``dv = vDecay``,
  ``vth = vThMant``, ``bias_mant = bias`` (per channel or per neuron) and ``bias_exp = 6``
  fixed; ``refDelay`` and the training fields (``theta``, ``tauRho``, ``scaleRho``) are
  ignored, as netx ignores them;
* an ``SDNN`` neuron (netx's sigma-delta, ``get_neuron_params``) is Lava's stock
  ``Delta`` in the input layer, ``Sigma`` in a ``sigma_output`` layer and ``SigmaDelta``
  (ReLU) elsewhere, ``vth = vThMant``, ``spike_exp`` netx's argument (default 6),
  ``state_exp = 6``; the synapse after it takes graded payloads (``messageBits``, default
  16), and an SDNN input layer takes signed values (``Input.min_count = −max_count``);
* a flatten layer flattens ``(C, H, W)`` in C order before the next dense layer (netx
  transposes Lava's ``(W, H, C)`` output to ``(C, H, W)`` and flattens it);
* the input layer: without a ``neuron`` group the recording's counts go straight into the
  first synapse (netx's ``net.inp``; graded messages when ``max_count > 1``, netx's
  ``input_message_bits``); with one, the counts are the input neurons' ``a_in`` (as
  lava-dl's PilotNet test feeds ``net.in_layer.neuron.a_in``), with no synapse and so no
  delay before them. netx's alternative, driving the input neurons through their bias (one
  ``bias_mant`` per neuron and sample, as lava-dl's ``test_tinynet`` feeds
  ``gts/tinynet/input_bias.npy``), is :func:`with_input_bias`: a copy of the network whose
  input layer of neurons has that bias, run on zero counts;
* netx's periodic reset (``hdf5.Network(reset_interval=I, reset_offset=R)``, arguments of
  netx, not fields of the file): ``reset_interval``/``reset_offset`` of :func:`read_netx`
  give the ``k``-th netx neuron layer (0: the input layer of neurons, when there is one)
  the IR's ``reset_interval = I``, ``reset_offset = (R + k − 1) mod I``
  (:func:`netx_reset_offset`, :func:`eevact.quantize.ir.resets_after`); the decoder has
  none. That is netx's schedule on Lava's CPU simulator; on a Loihi 2 chip
  (``reset_timing="loihi2"``, :data:`RESET_TIMINGS`) the same arguments give the period
  ``I + 1``: measured on lava-dl's chip traces of PilotNet LIF
  (``docs/results/chip-traces``: ``reset_interval=16``; layer ``k`` starts from zero at
  steps ``k`` and ``k + 17``, where Lava's model restarts at ``k + 16``);

The IR needs a readout, netx has none, so the import appends a *decoder* (eevact's own,
after the netx layers, outside the comparison with netx): the last layer's spikes pass an
identity ``Dense`` into an ``LIReadout`` with ``dv = 4095`` and both triggers off, whose
running sum ``S_c`` is then ``64 ×`` the spikes of output neuron ``c`` so far (its membrane
``v_c = (v_c·1 >> 12) + (s_c << 6) = 64·s_c`` each step): the prediction ``argmax_c S_c`` is
netx's usual spike-count (rate) decoding. A final dense layer *without* a neuron group
gets netx's default neuron, a non-leaky integrator that never fires (``iDecay 0`` gives
``du = −1``, Lava's current decay ``4096 − (du + 1) = 4096``: none; ``vThMant 2¹⁷`` is above
every 24-bit ``v``), fields outside Loihi 2's 12-bit decay and 17-bit threshold; the import
makes that dense layer the decoder's synapse instead, so that ``S_c`` accumulates ``64 ×``
its synaptic input: netx's integrated current ``u_c``, up to the decoder membrane's
``|v| >> 12`` carry once ``|v| ≥ 4096``.

Refused, each with a one-line :class:`~eevact.errors.InputError` naming the layer: other
neuron types (RF resonators, ...), an SDNN activation other than ReLU (netx ignores the
field), a reset on SDNN layers (netx drops it), graded LIF spikes, negative or misshapen
delays, recurrent and complex dense layers, groups or dilation other than 1, and the layer types
netx itself does not implement (``pool``, ``convT``, ``unpool``, ``average``, ``concat``);
values outside Loihi 2's fields (8-bit weights: a conv's, or a dense layer's as netx stores them, 12-bit decays, 17-bit thresholds, 13-bit
bias mantissas).
"""
from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np

from eevact.errors import InputError
from eevact.quantize.ir import (BIAS_MANT_BITS, DECAY_BITS, PAYLOAD_BITS_MAX, RESET_INTERVAL_MAX,
                                SDN_BIAS_BITS, SDN_EXP_BITS, SDN_RELU, STATE_MAX, VTH_BITS,
                                WEIGHT_BITS, Conv, Delta, Dense, Flatten, Input, IntNetwork, LIF,
                                LIReadout, Sigma, SigmaDelta, signed, unsigned)

#: netx's neuron bias exponent (``hdf5.Network.get_neuron_params``: ``'bias_exp': 6``).
NETX_BIAS_EXP = 6
#: netx neuron types that are Lava's LIF.
LIF_TYPES = ("CUBA", "LOIHI")
#: netx's sigma-delta neuron type (``lava.proc.sdn``: Delta, SigmaDelta, Sigma).
SDNN_TYPE = "SDNN"
#: netx's SDNN constants (``hdf5.Network.get_neuron_params``): ``state_exp`` 6, the graded
#: message width 16 unless the file's ``messageBits`` says otherwise, and the default of
#: ``hdf5.Network``'s ``spike_exp`` argument.
NETX_STATE_EXP = 6
NETX_SDNN_MESSAGE_BITS = 16
NETX_SPIKE_EXP = 6
#: Layer types netx 0.6.0 raises NotImplementedError for.
NETX_UNIMPLEMENTED = ("pool", "convT", "unpool", "average", "concat")
#: The decoder's membrane decay: ``4096 − 4095 = 1``, so ``v`` keeps only this step's input.
DECODER_DV = (1 << DECAY_BITS) - 1
#: Default bin time when the file gives none (netx's ``simulation/Ts`` is in ms).
DEFAULT_DT_US = 1000


def _text(value) -> str:
    """A netx string field (a bytes scalar or a length-1 bytes array)."""
    arr = np.asarray(value)
    item = arr.reshape(-1)[0] if arr.ndim else arr[()]
    return item.decode("ascii") if isinstance(item, bytes) else str(item)


def _ints(g: h5py.Group, key: str, where: str) -> np.ndarray:
    """``g[key]`` as netx reads weights and biases: ``float -> int`` truncation."""
    values = np.asarray(g[key][()])
    if not np.all(np.isfinite(values)):
        raise InputError(f"{where}: {key} holds non-finite values")
    return values.astype(np.int64)


def _pair(value) -> tuple[int, int]:
    """A stride/padding field: a scalar means both axes; arrays are ``(y, x)``."""
    arr = np.asarray(value).reshape(-1)
    if arr.size == 1:
        return int(arr[0]), int(arr[0])
    return int(arr[0]), int(arr[1])


def _check_range(where: str, what: str, values, lo: int, hi: int, field: str) -> None:
    arr = np.asarray(values)
    if arr.size and (arr.min() < lo or arr.max() > hi):
        raise InputError(f"{where}: {what} outside Loihi 2's {field} [{lo}, {hi}] "
                         f"(min {arr.min()}, max {arr.max()})")


def _shape(g: h5py.Group, where: str) -> tuple[int, ...]:
    if "shape" not in g:
        raise InputError(f"{where}: no shape")
    return tuple(int(d) for d in np.asarray(g["shape"][()]).reshape(-1))


def _as_chw(shape: tuple[int, ...], where: str) -> tuple[int, int, int]:
    """A layer shape as the IR's ``(C, H, W)``: netx's 1-D ``(N,)`` is ``(N, 1, 1)``."""
    if len(shape) == 1:
        return (shape[0], 1, 1)
    if len(shape) == 3:
        return tuple(shape)
    raise InputError(f"{where}: shape {shape} is neither (N,) nor (C, H, W)")


def netx_lava_weights(weight: np.ndarray, where: str = "dense layer") -> tuple[np.ndarray, int]:
    """The weights and exponent Lava's ``Dense``/``DelayDense`` compute with for a netx dense
    layer's integer weights: lava-dl's ``lava.lib.dl.netx.utils.optimize_weight_bits``
    (clip a mixed matrix beyond [−256, 254]; ``scale_bits`` from the largest magnitude;
    ``weight << scale_bits``, ``weight_exp = −scale_bits``, ``num_weight_bits`` from the
    trailing zero bits), then the Lava model's own ``clip_weights(…, num_bits=8)`` and
    ``truncate_weights(…, num_weight_bits)`` (``lava/utils/weightutils.py``) under Lava's
    ``determine_sign_mode`` (netx passes no sign mode to its synapse). Returns int64
    ``(W, e)``: Lava's ``a = shift(W @ s, e)``. Reproduced line by line (lava-dl is not
    imported here; ``tests/test_netx_delays.py`` checks it against lava-dl's own).
    InputError (naming ``where``) where netx's arithmetic is undefined: a negative shift."""
    w = np.asarray(weight, dtype=np.int64)
    if not w.size or (w.max() == 0 and w.min() == 0):
        return np.zeros_like(w), 0   # (netx's own scale is infinite here: it fails)
    max_w, min_w = int(w.max()), int(w.min())
    if max_w > 254 and min_w < 0:          # netx warns, then clips
        w = np.clip(w, -256, 254)
        max_w = int(w.max())
    if min_w < -256 and max_w > 0:
        w = np.clip(w, -256, 254)
        min_w = int(w.min())
    if max_w < 0:
        netx_mode, signed_ = "inhibitory", 0
        scale = -256 / min_w
    elif min_w >= 0:
        netx_mode, signed_ = "excitatory", 0
        scale = 255 / max_w
    else:
        netx_mode, signed_ = "mixed", 1
        scale = min(127 / max_w if max_w > 0 else np.inf, -128 / min_w)
    scale_bits = int(np.floor(np.log2(scale))) + signed_
    n = 8
    while n > 0 and np.sum(np.abs(w / 2 ** n - np.round(w / 2 ** n))) != 0:
        n -= 1
    n -= signed_
    num_weight_bits = 8 - scale_bits - n
    if scale_bits < 0:
        raise InputError(f"{where}: weights in [{min_w}, {max_w}] ({netx_mode}) make netx "
                         f"shift them by {scale_bits} bits (optimize_weight_bits): undefined")
    w = w << scale_bits
    # Lava's model: determine_sign_mode, clip_weights(num_bits=8), truncate_weights
    lava_mode = "excitatory" if w.min() >= 0 else "inhibitory" if w.max() <= 0 else "mixed"
    mixed = int(lava_mode == "mixed")
    mag = -w if lava_mode == "inhibitory" else w
    mag = np.clip(mag, -256 * mixed, 255)
    truncate = 8 - num_weight_bits + mixed
    if truncate < 0:
        raise InputError(f"{where}: weights in [{min_w}, {max_w}] make Lava truncate by "
                         f"{truncate} bits (num_weight_bits {num_weight_bits}): undefined")
    mag = (mag >> truncate) << truncate
    return (-mag if lava_mode == "inhibitory" else mag).astype(np.int64), -scale_bits


def ir_dense_weights(weight: np.ndarray, where: str = "dense layer") -> tuple[np.ndarray, int]:
    """A netx dense layer's weights as the IR's ``Dense(weight, weight_exp)`` computing
    exactly what netx's Lava synapse computes (:func:`netx_lava_weights`: ``shift(W @ s,
    e)``): ``W = m · 2^j`` with ``m`` in [−128, 127] gives ``shift(m @ s, e + j)`` for every
    input, so ``(m, e + j)`` with the exponent nearest 0 (a netx file's weights within
    [−128, 127] come back unchanged with exponent 0). InputError, one line naming
    ``where``, when no such ``m`` exists (netx keeps more than an 8-bit mantissa)."""
    w_lava, e = netx_lava_weights(weight, where)
    lo, hi = signed(WEIGHT_BITS)
    found = []
    for j in range(0, 40):
        if np.any(w_lava % (1 << j)):
            break
        m = w_lava >> j
        if m.min() >= lo and m.max() <= hi and abs(e + j) <= 23:
            found.append((abs(e + j), j, m))
    if not found:
        w = np.asarray(weight)
        raise InputError(f"{where}: weights in [{w.min()}, {w.max()}] reach Lava as "
                         f"[{w_lava.min()}, {w_lava.max()}] with weight_exp {e} "
                         f"(optimize_weight_bits), which no 8-bit mantissa and exponent "
                         f"reproduce exactly")
    _, j, m = min(found, key=lambda c: c[:2])
    return m.astype(np.int64), int(e + j)


def netx_delays(g: h5py.Group, where: str, shape: tuple[int, int]) -> tuple[np.ndarray, bool]:
    """A dense layer's ``delay`` as netx's ``create_dense`` and its ``DelayDense`` take it,
    in the IR's ``(out, in)`` (or a scalar 0 when every delay is 0): above 62 anywhere, the
    whole array clipped to [0, 62] (netx warns); then truncated to int (``astype(int)``); a
    scalar for every synapse, a 1-D array of ``out`` values one per output neuron (netx's
    "axonal delays") or of ``in`` values one per input, or the full ``(out, in)``. Returns
    ``(delay, clamped)``; InputError for a negative delay (Lava's ``DelayDense`` refuses it)
    or another shape."""
    raw = np.asarray(g["delay"][()])
    if raw.dtype.kind not in "iuf" or not np.all(np.isfinite(raw)):
        raise InputError(f"{where}: delay must hold finite numbers, got {raw.dtype}")
    clamped = bool(raw.size and raw.max() > 62)
    if clamped:
        raw = np.clip(raw, 0, 62)
    d = raw.astype(np.int64)
    out, inp = shape
    if d.ndim == 0:
        d = np.full(shape, int(d), dtype=np.int64)
    elif d.ndim == 1 and d.size == out:
        d = np.repeat(d.reshape(-1, 1), inp, axis=1)
    elif d.ndim == 1 and d.size == inp:
        d = np.repeat(d.reshape(1, -1), out, axis=0)
    elif d.shape != shape:
        raise InputError(f"{where}: delay of shape {raw.shape} fits neither the weight "
                         f"{shape} (out, in) nor one per output ({out},) or input ({inp},)")
    if d.size and d.min() < 0:
        raise InputError(f"{where}: negative synaptic delay {int(d.min())} (Lava's DelayDense "
                         f"takes 0..63)")
    if not np.any(d):
        return np.zeros((), dtype=np.int64), clamped
    return d, clamped


class _Reader:
    """Builds the IR layer by layer, tracking the current output node and its shape."""

    def __init__(self, max_count: int | None, spike_exp: int = NETX_SPIKE_EXP):
        self.max_count = None if max_count is None else int(max_count)
        self.spike_exp = int(spike_exp)
        self.out_bits = 0      # netx's input_message_bits of the next layer
        self.nodes: dict = {}
        self.edges: list[tuple[str, str]] = []
        self.last: str | None = None
        self.shape: tuple[int, ...] | None = None
        self.flatten_next = False
        self.netx_layers: list[str] = []   # the IR nodes that are netx layers' neurons
        self.clamped_delays: list[str] = []  # layers whose delays netx clamps to 62

    def add(self, name: str, node, *sources: str) -> None:
        self.nodes[name] = node
        self.edges.extend((s, name) for s in sources)

    # --- neurons -------------------------------------------------------------------
    def neuron(self, g: h5py.Group, where: str, shape: tuple[int, ...], bias, first: bool = False):
        """The layer's neuron node: a LIF for CUBA/LOIHI, a sigma-delta node for SDNN
        (``first``: the input layer's, netx's Delta); sets the next synapse's message
        width as netx does (its ``output_message_bits``)."""
        ntype = _text(g["type"]) if "type" in g else "?"
        if ntype == SDNN_TYPE:
            node = self.sdn(g, where, shape, bias, first)
            self.out_bits = int(np.asarray(g["messageBits"][()])) if "messageBits" in g \
                else NETX_SDNN_MESSAGE_BITS
            return node
        self.out_bits = 0
        return self.lif(g, where, shape, bias)

    def sdn(self, g: h5py.Group, where: str, shape: tuple[int, ...], bias, first: bool):
        """netx's SDNN neuron (``get_neuron_params``): the input layer's is a ``Delta``, one
        with ``sigma_output`` a ``Sigma``, every other a ``SigmaDelta`` (ReLU: netx gives no
        other activation), with ``vth = vThMant``, ``spike_exp`` netx's argument and
        ``state_exp = 6``; the bias is the layer's (netx's ``bias`` key)."""
        activation = _text(g["activation"]) if "activation" in g else "relu"
        if activation.lower() != "relu":
            raise InputError(f"{where}: SDNN activation {activation!r}: netx runs every SDNN "
                             f"neuron with ReLU (it ignores this field), so eevact refuses it")
        if "sigma_output" in g and bool(np.asarray(g["sigma_output"][()])):
            if bias is not None:
                raise InputError(f"{where}: a sigma output layer has a bias (netx's Sigma "
                                 f"takes none)")
            return Sigma(shape=shape)
        if "vThMant" not in g:
            raise InputError(f"{where}: neuron has no vThMant")
        vth = int(np.asarray(g["vThMant"][()]))
        _check_range(where, "threshold vThMant", vth, *unsigned(VTH_BITS), "17-bit threshold")
        exps = dict(vth=vth, spike_exp=self.spike_exp, state_exp=NETX_STATE_EXP)
        e = self.spike_exp + NETX_STATE_EXP
        if vth << e > STATE_MAX:
            raise InputError(f"{where}: threshold vThMant {vth} << {e} exceeds Lava's 24-bit "
                             f"states")
        if first:
            return Delta(shape=shape, **exps)
        bias = np.zeros((), dtype=np.int64) if bias is None else bias
        _check_range(where, "bias", bias, *signed(SDN_BIAS_BITS), "16-bit SDNN bias")
        big = int(np.max(np.abs(bias), initial=0)) << e
        if big > STATE_MAX:
            raise InputError(f"{where}: bias {big >> e} << {e} exceeds Lava's 24-bit states")
        return SigmaDelta(shape=shape, bias=bias, act_mode=SDN_RELU, **exps)

    def lif(self, g: h5py.Group, where: str, shape: tuple[int, ...], bias) -> LIF:
        ntype = _text(g["type"]) if "type" in g else "?"
        if ntype not in LIF_TYPES:
            raise InputError(f"{where}: neuron type {ntype} is not eevact's (CUBA/LOIHI "
                             f"neurons, Lava's LIF, and SDNN sigma-delta neurons map onto the "
                             f"integer network; RF resonators and other netx neurons do not)")
        if "gradedSpike" in g and bool(np.asarray(g["gradedSpike"][()])):
            raise InputError(f"{where}: graded spikes are not supported (the IR's LIF sends "
                             f"binary spikes)")
        if "messageBits" in g and int(np.asarray(g["messageBits"][()])) != 0:
            raise InputError(f"{where}: messageBits {int(np.asarray(g['messageBits'][()]))}: "
                             f"graded spikes are not supported")
        for key in ("iDecay", "vDecay", "vThMant"):
            if key not in g:
                raise InputError(f"{where}: neuron has no {key}")
        du = int(np.asarray(g["iDecay"][()])) - 1
        dv = int(np.asarray(g["vDecay"][()]))
        vth = int(np.asarray(g["vThMant"][()]))
        _check_range(where, "current decay iDecay − 1", du, *unsigned(DECAY_BITS), "12-bit decay")
        _check_range(where, "voltage decay vDecay", dv, *unsigned(DECAY_BITS), "12-bit decay")
        _check_range(where, "threshold vThMant", vth, *unsigned(VTH_BITS), "17-bit threshold")
        bias_mant = np.zeros((), dtype=np.int64) if bias is None else bias
        _check_range(where, "bias", bias_mant, *signed(BIAS_MANT_BITS), "13-bit bias mantissa")
        if np.ndim(bias_mant) and bias_mant.size == 1:
            bias_mant = bias_mant.reshape(())
        return LIF(shape=shape, du=du, dv=dv, vth=vth, bias_mant=bias_mant,
                   bias_exp=NETX_BIAS_EXP)

    def bias(self, g: h5py.Group, where: str, shape: tuple[int, ...]):
        """The layer's bias: a scalar or one per channel (netx's per-neuron form is in Lava's
        ``(W, H, C)`` order; only a 1-D layer's per-neuron bias is taken)."""
        if "bias" not in g:
            return None
        b = _ints(g, "bias", where)
        if b.size == 1:
            return b.reshape(())
        if b.ndim == 1 and b.shape[0] == shape[0]:
            return b
        raise InputError(f"{where}: bias of shape {b.shape} is neither a scalar nor one per "
                         f"channel ({shape[0]},)")

    # --- layers --------------------------------------------------------------------
    def input(self, g: h5py.Group, where: str, neurons: bool = True) -> None:
        """The ``Input`` node of the input layer's shape and, unless ``neurons`` is False
        (netx's ``skip_layers = 1``: the counts go straight to the next layer's synapse),
        its layer of neurons."""
        shape = _as_chw(_shape(g, where), where)
        sdnn = "neuron" in g and "type" in g["neuron"] and _text(g["neuron"]["type"]) == SDNN_TYPE
        if sdnn:  # a signed graded input: pixel values, or a skipped Delta's payloads
            top = STATE_MAX if self.max_count is None else self.max_count
            self.add("input", Input(shape=shape, max_count=top, min_count=-top))
        else:
            self.add("input", Input(shape=shape, max_count=self.max_count or 1))
        self.last, self.shape = "input", shape
        if "neuron" in g and neurons:
            # netx's Input block: the neurons get no bias (its `bias` field is a transform it
            # stores and never applies); eevact sends the counts into their a_in
            self.add("layer0", self.neuron(g["neuron"], f"{where} neuron", shape, None,
                                           first=True), "input")
            self.last = "layer0"
            self.netx_layers.append("layer0")
        elif sdnn:  # skipped: the values go straight to the next synapse, graded (netx's)
            self.out_bits = NETX_SDNN_MESSAGE_BITS
        else:
            self.out_bits = 0 if (self.max_count or 1) <= 1 else (self.max_count or 1).bit_length()

    def conv(self, g: h5py.Group, where: str, i: int) -> None:
        if len(self.shape) != 3:
            raise InputError(f"{where}: a conv layer needs a (C, H, W) input, got {self.shape}")
        for key in ("weight", "stride", "padding", "dilation", "groups"):
            if key not in g:
                raise InputError(f"{where}: conv layer has no {key}")
        if _pair(g["dilation"][()]) != (1, 1) or int(np.asarray(g["groups"][()]).reshape(-1)[0]) != 1:
            raise InputError(f"{where}: dilation {_pair(g['dilation'][()])} / groups "
                             f"{int(np.asarray(g['groups'][()]).reshape(-1)[0])}: the IR's conv "
                             f"has neither (1 and 1 only)")
        w = _ints(g, "weight", where)
        if w.ndim == 5 and w.shape[4] == 1:
            w = w[..., 0]
        if w.ndim != 4:
            raise InputError(f"{where}: conv weight has shape {w.shape}, expected (out, in, kh, kw)")
        _check_range(where, "weight", w, *signed(WEIGHT_BITS), "8-bit weight mantissa")
        out_shape = _as_chw(_shape(g, where), where)
        stride, padding = _pair(g["stride"][()]), _pair(g["padding"][()])
        expect = (w.shape[0],) + tuple((n + 2 * p - k) // s + 1 for n, p, k, s in
                                       zip(self.shape[1:], padding, w.shape[2:], stride))
        if w.shape[1] != self.shape[0] or expect != out_shape:
            raise InputError(f"{where}: conv weight {w.shape}, stride {stride}, padding {padding} "
                             f"map {self.shape} to {expect}, but the layer's shape is {out_shape}")
        if "neuron" not in g:
            raise InputError(f"{where}: conv layer without a neuron")
        syn, neuron = f"layer{i}.synapse", f"layer{i}"
        self.add(syn, Conv(weight=w, stride=stride, padding=padding, in_shape=self.shape,
                           out_shape=out_shape), self.last)
        self.add(neuron, self.neuron(g["neuron"], f"{where} neuron", out_shape,
                                     self.bias(g, where, out_shape)), syn)
        self.last, self.shape = neuron, out_shape
        self.netx_layers.append(neuron)

    def dense(self, g: h5py.Group, where: str, i: int, final: bool) -> None:
        if "weight/imag" in g or "weight_rec" in g:
            raise InputError(f"{where}: complex and recurrent dense layers are not in the IR")
        source = self.last
        if len(self.shape) == 3:
            if self.shape[1:] != (1, 1) and not self.flatten_next:
                raise InputError(f"{where}: a dense layer after a {self.shape} layer needs a "
                                 f"flatten layer before it")
            flat = f"layer{i}.flatten"
            self.add(flat, Flatten(in_shape=self.shape), source)
            source, self.shape = flat, (int(np.prod(self.shape)),)
        self.flatten_next = False
        n_out = int(np.prod(_shape(g, where)))
        w = _ints(g, "weight", where)
        w = w.reshape(n_out, -1) if w.ndim == 1 else w
        if w.shape != (n_out, self.shape[0]):
            raise InputError(f"{where}: dense weight has shape {w.shape}, expected "
                             f"({n_out}, {self.shape[0]})")
        w, exp = ir_dense_weights(w, where)
        delay = np.zeros((), dtype=np.int64)
        if "delay" in g:
            delay, clamped = netx_delays(g, where, w.shape)
            if clamped:
                self.clamped_delays.append(f"layer{i}")
        bits = self.out_bits
        syn = f"layer{i}.synapse"
        self.add(syn, Dense(weight=w, weight_exp=exp, num_message_bits=bits, delay=delay), source)
        if "neuron" not in g:
            if not final:
                raise InputError(f"{where}: a dense layer without a neuron is only read as the "
                                 f"network's output (the last layer)")
            self.last, self.shape = syn, (n_out,)
            return
        neuron = f"layer{i}"
        self.add(neuron, self.neuron(g["neuron"], f"{where} neuron", (n_out,),
                                     self.bias(g, where, (n_out,))), syn)
        self.last, self.shape = neuron, (n_out,)
        self.netx_layers.append(neuron)

    def decoder(self) -> None:
        """The readout after the netx layers (see the module docstring)."""
        if isinstance(self.nodes[self.last], Dense):  # a neuron-less final dense layer
            synapse = self.last
        else:
            source = self.last
            if len(self.shape) == 3:
                self.add("decoder.flatten", Flatten(in_shape=self.shape), source)
                source, self.shape = "decoder.flatten", (int(np.prod(self.shape)),)
            n = self.shape[0]
            synapse = "decoder.dense"
            graded = type(self.nodes[self.last]).GRADED
            self.add(synapse, Dense(weight=np.eye(n, dtype=np.int64), weight_exp=0,
                                    num_message_bits=PAYLOAD_BITS_MAX if graded else 0), source)
        n = int(self.nodes[synapse].weight.shape[0])
        self.add("decoder", LIReadout(n_classes=n, dv=np.full(n, DECODER_DV, dtype=np.int64),
                                      bias=np.zeros(n, dtype=np.int64), vth_early=0, vth_mean=0,
                                      early_on=0, mean_on=0), synapse)


def netx_reset_offset(reset_offset: int, block: int, interval: int) -> int:
    """The IR's ``reset_offset`` (:func:`eevact.quantize.ir.resets_after`) of the
    ``block``-th netx block (0: the input layer of neurons, when there is one) of
    ``hdf5.Network(reset_interval=interval, reset_offset=reset_offset)``:
    ``(reset_offset + block − 1) mod interval``. netx's ``LIFReset`` zeroes block ``k``
    before the update of Lava step ``t`` where ``t mod I = (R + 1 + k) mod I`` (its
    ``_create``: ``reset_offset + 1``, "time starts from 1 in hardware", then ``+ 1`` per
    block), which is after the update of reference step ``t − 2``. lava-dl's
    ``test_tinynet`` connects ``io.reset.Reset(interval=17, offset=k − 1)`` to block ``k``:
    ``reset_offset = 0``."""
    return (int(reset_offset) + int(block) - 1) % int(interval)


#: How ``hdf5.Network(reset_interval=I)`` resets, per platform: the IR period for ``I``.
#: ``lava``: Lava's CPU simulator (netx's ``LIFReset`` as Lava's model runs it, and lava-dl's
#: ``io.reset.Reset(interval=I)``: every ``I`` steps). ``loihi2``: the chip, every ``I + 1``
#: steps, read off lava-dl's chip traces of PilotNet LIF (two resets per layer in 24 steps,
#: ``docs/results/chip-traces``; a third is not recorded, so ``k + 17``, ``k + 34``, … is the
#: simplest schedule that fits, also the one lava-dl's CPU twin of its chip tinynet test
#: uses: ``Reset(interval=17)`` where the chip test passes 16).
RESET_TIMINGS = {"lava": lambda interval: interval, "loihi2": lambda interval: interval + 1}


def read_netx(path: str | os.PathLike, *, max_count: int | None = None,
              class_names: list[str] | None = None, encoding: dict | None = None,
              dt_us: int | None = None, reset_interval: int | None = None, reset_offset: int = 0,
              reset_timing: str = "lava", num_layers: int | None = None,
              skip_layers: int = 0, spike_exp: int = NETX_SPIKE_EXP) -> IntNetwork:
    """The netx network at ``path`` as an :class:`IntNetwork` (see the module docstring).

    ``max_count``: the largest input count per step and pixel (default 1: binary spikes,
    netx's default ``input_message_bits = 0``; more: graded messages of ``bit_length``
    bits). An SDNN input layer takes signed values, ``±max_count`` (default ``±(2²³ − 1)``,
    Lava's 24-bit messages). ``spike_exp``: ``hdf5.Network``'s (default 6), the fraction
    bits of an SDNN layer's graded payload (``Delta``/``SigmaDelta``).
    ``class_names``: one per output neuron (default ``"0"``, ``"1"``, ...). ``encoding``:
    how recordings become the input frames (a dataset's, for ``evaluate``/``simulate``).
    ``dt_us``: the bin time (default: the file's ``simulation/Ts`` in ms, else 1 ms).
    ``reset_interval``, ``reset_offset``: netx's periodic reset, as
    ``hdf5.Network(reset_interval=…, reset_offset=…)`` takes them (None: no reset, netx's
    default); the file holds neither. ``reset_timing``: whose schedule those arguments
    give (:data:`RESET_TIMINGS`: ``lava``, the default, or ``loihi2``). ``num_layers``,
    ``skip_layers``: ``hdf5.Network``'s: only the file's first ``num_layers`` layers (the
    input layer counted), and the first ``skip_layers`` of them not built, so that the
    input goes straight to the next one's synapse (0 or 1: netx's input layer of neurons;
    lava-dl's ``test_pilotnet_lif_spike_input`` skips it to inject spikes); a skipped
    block takes no reset phase, as in netx. ``metadata["netx"]``
    records the source, which IR node is which netx layer, the reset (``{"interval",
    "offset", "timing", "period"}`` or absent) and, with SDNN layers, ``spike_exp``."""
    path = Path(path)
    if max_count is not None and int(max_count) < 1:
        raise InputError(f"max_count must be at least 1, got {max_count}")
    if not 0 <= int(spike_exp) < (1 << SDN_EXP_BITS):
        raise InputError(f"spike_exp must be in [0, {(1 << SDN_EXP_BITS) - 1}] (Lava's 3-bit "
                         f"field), got {spike_exp}")
    if reset_interval is not None and not 1 <= int(reset_interval) <= RESET_INTERVAL_MAX:
        raise InputError(f"reset_interval must be in [1, {RESET_INTERVAL_MAX}], got {reset_interval}")
    if reset_interval is None and int(reset_offset) != 0:
        raise InputError("a reset offset needs a reset interval")
    if skip_layers not in (0, 1):
        raise InputError(f"skip_layers {skip_layers}: eevact skips netx's input layer of "
                         "neurons (1) or nothing (0)")
    if num_layers is not None and int(num_layers) < 2:
        raise InputError(f"num_layers must be at least 2 (the input and one layer), got {num_layers}")
    if reset_timing not in RESET_TIMINGS:
        raise InputError(f"reset timing must be one of {', '.join(RESET_TIMINGS)}, got {reset_timing!r}")
    if reset_interval is not None:
        period = RESET_TIMINGS[reset_timing](int(reset_interval))
        if period > RESET_INTERVAL_MAX:
            raise InputError(f"reset_interval {reset_interval} gives a {reset_timing} period "
                             f"above {RESET_INTERVAL_MAX}")
    try:
        f = h5py.File(path, "r")
    except FileNotFoundError:
        raise InputError(f"{path}: no such file") from None
    except OSError as exc:
        raise InputError(f"{path}: not an HDF5 file ({exc})") from None
    with f:
        if "layer" not in f or not len(f["layer"]):
            raise InputError(f"{path}: no /layer group: not a lava-dl netx network")
        keys = sorted(f["layer"].keys(), key=lambda k: int(k) if k.isdigit() else -1)
        if not all(k.isdigit() for k in keys):
            raise InputError(f"{path}: /layer holds non-numeric groups {keys}")
        keys = keys[:num_layers]
        reader = _Reader(max_count, spike_exp)
        layer_types = []
        for pos, key in enumerate(keys):
            g = f["layer"][key]
            where = f"{path.name} layer {key}"
            if "type" not in g:
                raise InputError(f"{where}: no type")
            ltype = _text(g["type"][()])
            layer_types.append(ltype)
            if pos == 0:
                if ltype != "input":
                    raise InputError(f"{where}: the first layer is {ltype!r}, eevact needs an "
                                     f"input layer that gives the input shape")
                if skip_layers and "neuron" not in g:
                    raise InputError(f"{where}: skip_layers 1 skips an input layer of neurons, "
                                     "and this one has none")
                reader.input(g, where, neurons=not skip_layers)
            elif ltype == "conv":
                reader.conv(g, where, int(key))
            elif ltype == "dense":
                reader.dense(g, where, int(key), final=pos == len(keys) - 1)
            elif ltype == "flatten":
                reader.flatten_next = True
            elif ltype in NETX_UNIMPLEMENTED:
                raise InputError(f"{where}: netx itself does not implement {ltype!r} layers "
                                 f"(lava-dl 0.6.0 raises NotImplementedError)")
            else:
                raise InputError(f"{where}: layer type {ltype!r} is not supported "
                                 f"(input, conv, dense and flatten are)")
        if len(reader.nodes) == 1 or reader.last == "input":
            raise InputError(f"{path}: no neuron or dense layer after the input")
        netx_layers = list(reader.netx_layers)
        reader.decoder()
        if dt_us is None:
            ts = float(np.asarray(f["simulation/Ts"][()])) if "simulation/Ts" in f else None
            dt_us = int(round(ts * 1000)) if ts else DEFAULT_DT_US
    n = reader.nodes["decoder"].n_classes
    names = [str(c) for c in (class_names or range(n))]
    if len(names) != n:
        raise InputError(f"{len(names)} class names for the network's {n} output neurons")
    meta = {"source": path.name, "layer_types": layer_types, "layers": netx_layers,
            "decoder": "decoder", "num_layers": None if num_layers is None else int(num_layers),
            "skip_layers": int(skip_layers)}
    if any(not isinstance(reader.nodes[n], LIF) for n in netx_layers):
        meta["spike_exp"] = int(spike_exp)
    if reader.clamped_delays:
        meta["clamped_delays"] = reader.clamped_delays
    if reset_interval is not None:
        sdnn = [n for n in netx_layers if not isinstance(reader.nodes[n], LIF)]
        if sdnn:
            raise InputError(f"{path}: a reset interval on SDNN layers ({', '.join(sdnn)}): "
                             f"netx ignores it with a warning, eevact refuses it")
        meta["reset"] = {"interval": int(reset_interval), "offset": int(reset_offset),
                         "timing": reset_timing, "period": period}
        for k, name in enumerate(netx_layers):
            node = reader.nodes[name]
            node.reset_interval = period
            node.reset_offset = netx_reset_offset(reset_offset, k, period)
    net = IntNetwork(nodes=reader.nodes, edges=reader.edges, dt_us=int(dt_us), class_names=names,
                     encoding=dict(encoding or {}), metadata={"netx": meta})
    try:
        net.validate()
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
    return net


def input_neurons(net: IntNetwork) -> str:
    """The name of ``net``'s input layer of neurons: the ``LIF`` that reads the ``Input``
    directly (a netx input layer with a ``neuron`` group); InputError when it has none."""
    found = [n for n in net.successors(net.input_name) if isinstance(net.nodes[n], LIF)]
    if len(found) != 1 or len(net.successors(net.input_name)) != 1:
        raise InputError("the network has no input layer of neurons (a LIF reading the input "
                         "directly, as a netx input layer with a neuron): nothing for an input "
                         "bias to drive")
    return found[0]


def check_input_bias(net: IntNetwork, bias_mant, batched: bool = False) -> tuple[str, np.ndarray]:
    """``(input neurons' name, bias_mant as int64)`` after checking ``bias_mant`` for
    ``net``'s input layer of neurons (:func:`input_neurons`): integer-valued (a float array
    of integers, as lava-dl ships them, is taken exactly), 13-bit signed, shaped ``(C, H,
    W)`` (the IR's layout; netx's arrays are Lava's ``(W, H, C)``: ``.transpose(2, 1, 0)``),
    ``(C,)`` or a scalar; with ``batched``, one of those per recording, ``(B, ...)``."""
    name = input_neurons(net)
    node = net.nodes[name]
    values = np.asarray(bias_mant)
    if values.dtype.kind not in "iuf" or (values.dtype.kind == "f" and not (
            np.all(np.isfinite(values)) and np.all(values == np.rint(values)))):
        raise InputError(f"input bias must hold integers, got dtype {values.dtype}"
                         + (" with non-integer values" if values.dtype.kind == "f" else ""))
    values = values.astype(np.int64)
    shape = tuple(int(d) for d in node.shape)
    each = values.shape[1:] if batched else values.shape
    if (batched and values.ndim == 0) or (len(each) and each not in (shape, shape[:1])):
        raise InputError(f"input bias has shape {values.shape}, expected "
                         + ("(recordings, ...) with ... " if batched else "")
                         + f"the input layer's {shape} (C, H, W), ({shape[0]},) or a scalar")
    _check_range(f"input layer {name}", "bias", values, *signed(BIAS_MANT_BITS),
                 "13-bit bias mantissa")
    return name, values


def with_input_bias(net: IntNetwork, bias_mant) -> IntNetwork:
    """A copy of ``net`` whose input layer of neurons (:func:`input_neurons`) is driven by
    its bias, as netx's tests feed a sample (lava-dl's ``test_tinynet`` sets
    ``net.in_layer.neuron.bias_mant.init`` to ``gts/tinynet/input_bias.npy``).

    ``bias_mant``: the layer's new bias mantissas (:func:`check_input_bias`). The layer's
    ``bias_exp`` is kept (6 in a netx import), so each step adds ``bias_mant << bias_exp``
    to its ``v`` (``LIF``: ``v = clip(decay(v) + u + (bias_mant << bias_exp))``); run the copy
    on zero counts (``np.zeros((T, B, *Input.shape))``), which the neurons' ``a_in`` then
    adds as 0. Both interpreters run it unchanged: the reference and eevact's Lava graph
    take a per-neuron ``bias_mant`` (the artifact stores it as the layer's full shape). The
    reference also takes one bias per recording in one batched run
    (:func:`eevact.sim.reference.run_reference`'s ``input_bias``)."""
    import copy

    name, values = check_input_bias(net, bias_mant)
    out = copy.deepcopy(net)
    out.nodes[name].bias_mant = values
    return out


def recordings_as_input_bias(frames) -> tuple[np.ndarray, np.ndarray]:
    """Recordings ``(T, B, C, H, W)`` as lava-dl's tests feed a sample: ``(zero counts of
    the same shape, each recording's first frame (B, C, H, W))``, the second to become the
    input neurons' ``bias_mant`` (``simulate``, ``verify`` and ``evaluate`` with
    ``--input-bias``)."""
    frames = np.asarray(frames)
    if frames.ndim != 5 or frames.shape[0] == 0:
        raise InputError(f"recordings have shape {frames.shape}, expected (T, B, C, H, W)")
    return np.zeros(frames.shape, dtype=np.int64), frames[0].astype(np.int64)
