"""The fake-quantized forward pass of a float model: the integer network's exact values, the
float units' gradients (straight-through).

``FakeQuantNet(model, widths)(frames)`` returns readout membranes ``(T, B, n)`` in float
membrane units, as ``TwoStreamNet.forward`` does, but every value is the integer network's:

1. **Quantize** the current weights with :func:`eevact.quantize.convert.quantize_model` at
   ``widths``: the very function ``export-lava`` calls, on every forward pass, so the
   integers follow the weights as they train and a model saved at any step exports to the
   integers that step saw.
2. **Run** the batch through the bit-exact integer reference
   (:func:`eevact.sim.reference.run_reference`, traces recorded): every spike, state and
   readout value, as Lava would compute them, with the pipeline's one-step synapse delays.
3. **Differentiate** along that trajectory. Layer by layer, the float synapse acts on the
   layer's delayed input spikes with fake-quantized weights (value ``W_int·64/(s·(1 − α_q))``
   in the float model's units, the folded float weight's gradient: straight-through), and the
   layer's output is a custom Function whose forward returns the integer run's spikes and
   whose backward is the float unit's own backpropagation through time
   (:class:`~eevact.train.neurons.PLIFSequence` / :class:`~eevact.train.neurons.ADLIFSequence`
   ``.backward``) evaluated at the integer states over the layer's scale. The gated fusion
   (EGU, EGRU) and the readout run their float step each step from the previous *integer*
   values and have its value replaced by the integer one (``x + (int − x).detach()``): the
   value is exact, the gradient is the float step's. Gates and PWL tables therefore count
   in the forward pass exactly as on the chip, and their gradient is the float sigmoid's.

So the readout membranes are ``v_int / 2^k`` with ``2^k`` the power of two nearest the
readout's scale ``s_ro`` (float64, exact; the first step also carries the readout's
start-up offset ``S_init / 2^k``, so that their running sum is exactly the readout's
``S / 2^k``, whose argmax is its mean-membrane prediction): the fake-quant model predicts
the integer reference's class at every step, and ``export-lava`` of a saved model writes
node for node the network its forward pass ran (``tests/test_finetune.py`` checks both).
What the gradient approximates: the integer rounding of every decay and product (identity,
straight-through), ``>`` vs ``≥`` at the threshold, the PLIF and adLIF layers' start-up
states (their float backward starts from zero state; the gated fusion's and the readout's
float steps start from the integer initial states), and, in the gated layers and the
readout, the weights' quantization (their gradient uses the float weights). How far each
float value the gradient is taken of lies from the integer one (``record_surrogates``,
:meth:`FakeQuantNet._keep`) is measured and bounded in ``tests/test_finetune.py``. Batch
norm is folded with its running statistics (they do not change while fine-tuning; ``γ``,
``β`` train through the fold); dropout is off (the chip has none).
"""
from __future__ import annotations

import math
from typing import Callable

import torch
import torch.nn.functional as F
from torch import nn

from eevact.quantize.convert import NEURON_QUANTIZERS
from eevact.quantize.ir import ACT_SHIFT, DECAY_SHIFT
from eevact.quantize.widths import Widths
from eevact.sim.rules.adlif import ADLIFConstants, ADLIFState, membrane_before_clip
from eevact.train.gated import EGRU as FloatEGRU, EGU as FloatEGU, EventStep, events
from eevact.train.neurons import ADLIF, ADLIFSequence, PLIF, PLIFSequence

DECAY_ONE = 1 << DECAY_SHIFT


def snap(value: torch.Tensor, exact: torch.Tensor) -> torch.Tensor:
    """``exact`` as the value, ``value``'s gradient (the straight-through estimator)."""
    return value + (exact.to(value.dtype) - value).detach()


def delayed(s: torch.Tensor) -> torch.Tensor:
    """``s[t − 1]`` at step ``t`` (zero at ``t = 0``): a synapse's one-step delay."""
    return torch.cat([torch.zeros_like(s[:1]), s[:-1]])


def fold_batchnorm(conv: nn.Conv2d, bn: nn.BatchNorm2d) -> tuple[torch.Tensor, torch.Tensor]:
    """``BN(Conv(·))`` in eval mode as one conv, differentiable in ``W``, ``γ``, ``β``
    (:func:`eevact.quantize.convert.fold_batchnorm` in torch)."""
    k = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    bias = conv.bias if conv.bias is not None else torch.zeros_like(bn.running_mean)
    return conv.weight * k[:, None, None, None], bn.bias + (bias - bn.running_mean) * k


class _IntegerPLIF(torch.autograd.Function):
    """Forward: the integer run's spikes. Backward: PLIFSequence's, at the integer states."""

    @staticmethod
    def forward(ctx, x, alpha, theta, spikes, states):
        ctx.save_for_backward(x, states, alpha, theta)
        return spikes.to(x.dtype)

    @staticmethod
    def backward(ctx, grad_spikes):
        grad_x, grad_alpha, _ = PLIFSequence.backward(ctx, grad_spikes)
        return grad_x, grad_alpha, None, None, None


class _IntegerADLIF(torch.autograd.Function):
    """Forward: the integer run's spikes. Backward: ADLIFSequence's, at the integer states."""

    @staticmethod
    def forward(ctx, x, alpha, beta, a, b, theta, spikes, v_pre, adapt, same_step: bool):
        ctx.same_step = same_step
        ctx.save_for_backward(x, v_pre, adapt, alpha, beta, a, b, theta)
        return spikes.to(x.dtype)

    @staticmethod
    def backward(ctx, grad_spikes):
        grads = ADLIFSequence.backward(ctx, grad_spikes)
        return (*grads[:5], None, None, None, None, None)


#: The fake-quantized forward of each float unit module (:mod:`eevact.train.units`):
#: ``forward(unit, x, node, recorded, a, scale) -> s``, the integer run's spikes ``s`` of the
#: IR ``node`` with the float unit's backward at the integer states (``x``: the float
#: synapse's output, the unit's input; ``recorded``: the node's trace; ``a``: its synaptic
#: input, int64; ``scale``: the layer's state scale).
FAKE_QUANT_UNITS: dict[type[nn.Module], Callable] = {}


def fake_quantizes(module: type[nn.Module]):
    """Decorator: registers the function as the fake-quant forward of ``module``."""
    def register(forward: Callable) -> Callable:
        FAKE_QUANT_UNITS[module] = forward
        return forward
    return register


@fake_quantizes(PLIF)
def _plif(unit: PLIF, x, node, recorded, a, scale):
    states = recorded["v"].to(x.dtype) / scale
    return _IntegerPLIF.apply(x, unit.alpha, unit.theta.to(x.dtype), recorded["s"], states)


@fake_quantizes(ADLIF)
def _adlif(unit: ADLIF, x, node, recorded, a, scale):
    """The adLIF backward needs ``v̂`` before its reset, which the trace lacks: recomputed
    from the previous step's states with the reference's own rule."""
    before = ADLIFState.initial(node, x.shape[1])
    v_prev = torch.cat([before.v.unsqueeze(0), recorded["v"][:-1]])
    w_prev = torch.cat([before.w.unsqueeze(0), recorded["w"][:-1]])
    consts = ADLIFConstants.of(node)
    v_pre = membrane_before_clip(a, v_prev, w_prev, consts).clamp_(-consts.limit, consts.limit)
    alpha, beta, ka, kb = unit.clamped(x.dim())
    return _IntegerADLIF.apply(x, alpha, beta, ka, kb, unit.theta.to(x.dtype), recorded["s"],
                               v_pre.to(x.dtype) / scale, recorded["w"].to(x.dtype) / scale,
                               unit.order == "sparch")


class FakeQuantNet(nn.Module):
    """A :class:`~eevact.train.network.TwoStreamNet` seen through its integer network at
    ``widths`` (module docstring). ``model`` is a submodule: its parameters are this module's,
    so an optimizer (or DistributedDataParallel) over this module trains the float model."""

    def __init__(self, model: nn.Module, widths: Widths, class_names: list[str], encoding: dict):
        super().__init__()
        self.model = model
        self.widths = widths
        self.class_names = list(class_names)
        self.encoding = dict(encoding)
        self.last_network = None   # the IntNetwork of the latest forward pass
        #: with ``record_surrogates``, the latest forward pass's surrogates (:meth:`_keep`)
        self.record_surrogates = False
        self.last_surrogates: dict[str, tuple[torch.Tensor, torch.Tensor]] = {}
        self._kept: dict[str, tuple[list, list]] = {}

    def _keep(self, name: str, value: torch.Tensor, exact: torch.Tensor) -> None:
        """With ``record_surrogates``, keeps one surrogate of the forward pass under ``name``
        (a call per step appends a step): ``value`` the float value the gradient is taken of,
        ``exact`` the integer network's value over its scale (float model units, float64).
        Kept: ``{synapse}.weight``, ``{synapse}.bias`` (a spiking layer's folded float
        weight and bias before their snap; exact ``W_int·64/(s·(1 − α_q))``,
        ``bias_int/(s·(1 − α_q))``), ``{neuron}.x`` (the float synapse's output with those
        weights, the input of the float unit's backward; exact ``((a << 6) + bias_int)/
        (s·(1 − α_q))`` from the integer synapse's ``a``), the gated fusion's ``c`` and
        ``e`` and the readout's ``v`` before their snaps (each float step from the previous
        integer values, so a deviation is one step's, not accumulated). ``last_surrogates``
        maps each name to ``(value, exact)`` stacked over its calls."""
        if self.record_surrogates:
            values, exacts = self._kept.setdefault(name, ([], []))
            values.append(value.detach().double())
            exacts.append(torch.as_tensor(exact).double().expand_as(values[-1]))

    def quantize(self):
        from eevact.quantize.convert import quantize_model

        return quantize_model(self.model, class_names=self.class_names, encoding=self.encoding,
                              dt_us=int(self.encoding["bin_us"]), provenance={}, widths=self.widths)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        from eevact.sim.reference import run_reference

        net, _ = self.quantize()
        self.last_network = net
        self._kept = {}
        counts = frames.detach().cpu()
        if counts.is_floating_point():  # the training loop hands event counts over as floats
            counts = counts.to(torch.int64)
        trace = run_reference(net, counts, record=True, count_synops=False).trace
        m = self.model
        s = trace[net.input_name]["s"].to(torch.float32)
        s = self._conv_layer(m.common, "common", s, net, trace)
        flat = []
        for stream in ("ventral", "dorsal"):
            h = s
            for i, block in enumerate(getattr(m, stream)):
                h = self._conv_layer(block, f"{stream}.{i}", h, net, trace)
            if len(getattr(m, stream)):
                flat.append(h.flatten(2))
        fused_in = torch.cat(flat, dim=2) if len(flat) > 1 else flat[0]
        fusion = m.fusion
        if isinstance(fusion, FloatEGU):
            fused = self._egu(fusion, fused_in, net, trace)
        elif isinstance(fusion, FloatEGRU):
            fused = self._egru(fusion, fused_in, net, trace)
        else:
            fused = self._spiking(fusion, "fusion", F.linear(delayed(fused_in), *self._weights(
                fusion.linear.weight, fusion.linear.bias, fusion, "fusion", net)), net, trace)
        out = self._readout(m.readout, fused, net, trace)
        self.last_surrogates = {name: (torch.stack(v), torch.stack(e))
                                for name, (v, e) in self._kept.items()}
        return out

    # --- spiking layers --------------------------------------------------------------------
    def _neuron_name(self, block, layer: str) -> str:
        return f"{layer}.{NEURON_QUANTIZERS[type(block.neuron)].suffix}"

    @staticmethod
    def _drive_and_bias(node) -> tuple[torch.Tensor, torch.Tensor]:
        """A PLIF/adLIF node's ``1 − α_q = dv/4096`` and integer bias (``bias_mant <<
        bias_exp`` or ``bias``), flat float64 (one value, or one per channel)."""
        drive = torch.as_tensor(node.dv, dtype=torch.float64).reshape(-1) / DECAY_ONE
        raw_bias = (torch.as_tensor(node.bias_mant, dtype=torch.float64) * 2.0 ** int(node.bias_exp)
                    if hasattr(node, "bias_mant") else torch.as_tensor(node.bias, dtype=torch.float64))
        return drive, raw_bias.reshape(-1)

    def _weights(self, weight, bias, block, layer, net):
        """The synapse's fake-quantized ``(W, b)`` in the float model's units (pre-``(1 − α)``):
        value ``W_int·64/(s·(1 − α_q))``, ``bias_int/(s·(1 − α_q))``; gradient of ``(W, b)``."""
        name = self._neuron_name(block, layer)
        synapse_name = net.predecessors(name)[0]
        synapse = net.nodes[synapse_name]
        scale = net.scales[name]
        drive, raw_bias = self._drive_and_bias(net.nodes[name])
        per_out = (scale * drive).reshape((-1,) + (1,) * (weight.dim() - 1))
        w_q = torch.as_tensor(synapse.weight, dtype=torch.float64) * (1 << ACT_SHIFT) / per_out
        b_q = torch.broadcast_to(raw_bias, (weight.shape[0],)) / (scale * drive)
        self._keep(f"{synapse_name}.weight", weight, w_q)
        self._keep(f"{synapse_name}.bias", bias, b_q)
        return snap(weight, w_q), snap(bias, b_q)

    def _conv_layer(self, block, layer: str, s, net, trace):
        weight, bias = fold_batchnorm(block.conv, block.bn)
        w, b = self._weights(weight, bias, block, layer, net)
        t, batch = s.shape[:2]
        x = F.conv2d(delayed(s).flatten(0, 1), w, b, stride=block.conv.stride,
                     padding=block.conv.padding).unflatten(0, (t, batch))
        return self._spiking(block, layer, x, net, trace)

    def _spiking(self, block, layer: str, x, net, trace):
        """The layer's integer spikes with the float unit's backward (``x``: its input)."""
        name = self._neuron_name(block, layer)
        rec, scale = trace[name], net.scales[name]
        a = trace[net.predecessors(name)[0]]["a"].to(torch.int64)
        if self.record_surrogates:
            drive, raw_bias = self._drive_and_bias(net.nodes[name])
            per_channel = (-1,) + (1,) * (x.dim() - 3)  # (C, 1, 1) of a conv layer's (C, H, W)
            self._keep(f"{name}.x", x, (a.double() * (1 << ACT_SHIFT) + raw_bias.reshape(per_channel))
                       / (scale * drive.reshape(per_channel)))
        return FAKE_QUANT_UNITS[type(block.neuron)](block.neuron, x, net.nodes[name], rec, a, scale)

    # --- gated fusion and readout: float steps snapped to the integer values -----------------
    @staticmethod
    def _initial_c(net, name: str, like: torch.Tensor) -> torch.Tensor:
        """The gated unit's ``c`` before the first step, the integer one's ``c_init / s``
        (``e`` starts at 0 in both): the first float step starts where the chip does."""
        c_init = torch.as_tensor(net.nodes[name].c_init, dtype=torch.float64).reshape(-1)
        return torch.broadcast_to(c_init / net.scales[name], like.shape).clone()

    def _egu(self, unit, s, net, trace):
        rec, scale = trace["fusion.egu"], net.scales["fusion.egu"]
        c_int, e_int = rec["c"].double() / scale, rec["e"].double() / scale
        pre_u, z = unit.linear(delayed(s)).double().chunk(2, dim=-1)
        u = unit.sigmoid(pre_u)
        theta = unit.threshold.double()
        c, e = self._initial_c(net, "fusion.egu", z[0]), torch.zeros_like(z[0])
        out = []
        for t in range(s.shape[0]):
            c = u[t] * c + (1 - u[t]) * z[t] - e
            self._keep("fusion.egu.c", c, c_int[t])
            c = snap(c, c_int[t])
            e = events(c, theta)
            self._keep("fusion.egu.e", e, e_int[t])
            e = snap(e, e_int[t])
            out.append(e)
        return torch.stack(out)

    def _egru(self, unit, s, net, trace):
        rec, scale = trace["fusion.egru"], net.scales["fusion.egru"]
        c_int, e_int = rec["c"].double() / scale, rec["e"].double() / scale
        proj = unit.linear(delayed(s)).double()
        weight, bias = unit.recurrent.weight.double(), unit.recurrent.bias.double()
        theta = unit.threshold.double()
        e = torch.zeros_like(proj[0, :, :unit.hidden])
        c = self._initial_c(net, "fusion.egru", e)
        out = []
        for t in range(s.shape[0]):
            a_u, a_r, a_z = proj[t].chunk(3, dim=-1)
            h_u, h_r, h_z = F.linear(e, weight, bias).chunk(3, dim=-1)
            u, r = unit.sigmoid(a_u + h_u), unit.sigmoid(a_r + h_r)
            c_hat = u * c + (1 - u) * unit.tanh(a_z + r * h_z)
            fired = EventStep.apply(c_hat - theta)
            e, c = c_hat * fired, c_hat - theta * fired
            self._keep("fusion.egru.e", e, e_int[t])
            self._keep("fusion.egru.c", c, c_int[t])
            e, c = snap(e, e_int[t]), snap(c, c_int[t])
            out.append(e)
        return torch.stack(out)

    def _readout(self, readout, fused, net, trace):
        """Membranes in units of ``2^k`` state units, ``k = round(log2 s_ro)`` (within √2 of
        the float model's units): every value and running sum is then an exact float64, so
        the argmax at every step, first maximum on ties, is the integer readout's."""
        scale = net.scales[net.output_name]
        unit = 2.0 ** round(math.log2(scale))
        v_int = trace[net.output_name]["v"].double()
        y = readout.linear(delayed(fused).to(readout.linear.weight.dtype)).double()
        alpha = readout.li.alpha.double()
        # from the integer readout's start-up membrane v_init / s, as the chip starts
        v_init = torch.as_tensor(net.nodes[net.output_name].v_init, dtype=torch.float64).reshape(-1)
        v = torch.broadcast_to(v_init / scale, y[0].shape).clone()
        out = []
        for t in range(y.shape[0]):
            v = alpha * v + (1 - alpha) * y[t]
            self._keep(f"{net.output_name}.v", v, v_int[t] / scale)
            v = snap(v, v_int[t] / scale)
            out.append(snap(v * (scale / unit), v_int[t] / unit))
        # the readout's running sum starts at S_init (the start-up it cancels): carried by the
        # first step, so that Σ_t of what this returns is the integer readout's S / 2^k
        start = torch.as_tensor(net.nodes[net.output_name].S_init, dtype=torch.float64) / unit
        out[0] = out[0] + start
        return torch.stack(out)
