"""The toy unit's part in the stages above train: its quantizer and fake-quant forward."""
import numpy as np
import torch

from eevact.quantize.convert import plif_params, quantize_plif_layer
from eevact.analysis.fakequant import snap

from toy_unit import node
from toy_unit.float_unit import sublif_step


def quantize_layer(unit, layer, weight, bias, *, state_limit, **common):
    """PLIF's scales and decay (the same ``v̂``), into a SubLIF node with a 24-bit bias."""
    alpha, theta = plif_params(unit, f"{layer}.sublif")
    q = quantize_plif_layer(weight, bias, alpha, theta, neuron=f"{layer}.sublif", **common)
    lif = q.lif
    b = np.asarray(lif.bias_mant, dtype=np.int64) << int(lif.bias_exp)
    q.lif = node.SubLIF(shape=lif.shape, dv=lif.dv, vth=lif.vth, bias=b)
    return q


def fake_quant(unit, x, ir_node, recorded, a, scale):
    """The float step from each previous integer state, snapped to the integer spikes
    (the gradient of one step, straight through the state)."""
    v_prev = torch.cat([torch.zeros_like(recorded["v"][:1]), recorded["v"][:-1]]).to(x.dtype) / scale
    s_float, _ = sublif_step(x, v_prev, unit.alpha, unit.theta.to(x.dtype))
    return snap(s_float, recorded["s"])

