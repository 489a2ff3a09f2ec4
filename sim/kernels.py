"""Compiled time loops of the integer reference (numba), for what torch cannot batch.

A neuron layer's time loop is inherently sequential; written with torch it costs five
element-wise operations (and their dispatch) per step. Here one pass per step does it,
parallel over neurons. The arithmetic is exactly that of
:func:`eevact.sim.reference.lif_chunk_in_range` (float64, exact in range), and
``tests/test_reference.py`` checks it against the integer step :func:`lif_step`.
"""
from __future__ import annotations

import numba
import numpy as np

from eevact.quantize.ir import ACT_SHIFT, STATE_BITS

_DRIVE = float(1 << ACT_SHIFT)                 # a << 6, as a float factor (exact)
_V_LIMIT = float((1 << (STATE_BITS - 1)) - 1)  # ±(2²³ − 1)


@numba.njit(parallel=True, cache=True, nogil=True)
def plif_chunk(a, bias, v, keep_v, vth, spikes):
    """In-range steps of a LIF with ``du = 4095`` (every PLIF), in place.

    ``a``: synaptic input ``(T, N)`` (float32, float64 or int64; integers, ``|a << 6| < 2²³``);
    ``bias``: ``bias_mant << bias_exp`` per neuron ``(N,)`` float64; ``v``: voltage ``(N,)``
    float64, updated; ``keep_v = (4096 − dv) / 4096``; ``vth = vth << 6``; ``spikes``:
    ``(T, N)`` bool, written. Per step and neuron (all values exact integers in float64)::

        v = clip(trunc(v · keep_v) + (a << 6) + bias, ±(2²³ − 1));  s = v > vth;  v = 0 where s
    """
    steps, n = a.shape
    for t in range(steps):
        for i in numba.prange(n):
            x = np.trunc(v[i] * keep_v) + a[t, i] * _DRIVE + bias[i]
            if x > _V_LIMIT:
                x = _V_LIMIT
            elif x < -_V_LIMIT:
                x = -_V_LIMIT
            if x > vth:
                spikes[t, i] = True
                v[i] = 0.0
            else:
                spikes[t, i] = False
                v[i] = x
