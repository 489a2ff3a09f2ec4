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

Where the exact start would itself spike (a negative bias needs a positive start that can
cross the threshold) or saturate, the layer keeps ``v_init = 0`` and is counted.
"""
from __future__ import annotations

import math

import numpy as np

from eevact.quantize.ir import DECAY_SHIFT, STATE_MAX, VTH_SHIFT, IntNetwork, LIF, LIReadout

UNITY = 1 << DECAY_SHIFT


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


def cancel_startup(net: IntNetwork) -> dict:
    """Sets the initial states of every ``LIF`` node and of the readout (in place) so that the
    start-up cancels; returns ``{"lif_channels": n, "lif_kept_zero": n, "readout": bool}``."""
    latency = net.latency()
    stats = {"lif_channels": 0, "lif_kept_zero": 0, "readout": False}
    for name, node in net.nodes.items():
        if isinstance(node, LIF) and node.du == UNITY - 1:  # PLIF: u is this step's input only
            steps = latency[name]
            keep = UNITY - int(node.dv)
            bias = (np.asarray(node.bias_mant, dtype=np.int64) << int(node.bias_exp)).reshape(-1)
            threshold = int(node.vth) << VTH_SHIFT
            v_init = np.zeros(bias.shape, dtype=np.int64)
            for i, b in enumerate(bias.tolist()):
                start, path = start_state(int(b), keep, steps)
                if all(v <= threshold and abs(v) <= STATE_MAX for v in [start, *path]):
                    v_init[i] = start
                else:
                    stats["lif_kept_zero"] += 1
            stats["lif_channels"] += int(bias.size)
            node.v_init = v_init if np.asarray(node.bias_mant).ndim else v_init.reshape(())
        elif isinstance(node, LIReadout):
            steps = latency[name]
            keep = UNITY - np.asarray(node.dv, dtype=np.int64).reshape(-1)
            bias = np.asarray(node.bias, dtype=np.int64).reshape(-1)
            v_init = np.zeros(bias.shape, dtype=np.int64)
            s_init = np.zeros(bias.shape, dtype=np.int64)
            for c in range(bias.size):
                start, path = start_state(int(bias[c]), int(keep[c]), steps)
                if all(abs(v) <= STATE_MAX for v in [start, *path]):
                    v_init[c], s_init[c] = start, -sum(path)
            node.v_init, node.S_init = v_init, s_init
            node.M_init = -int(node.vth_mean) * steps
            stats["readout"] = True
    return stats
