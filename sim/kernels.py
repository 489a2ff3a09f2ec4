"""Compiled time loops of the integer reference (numba), for what torch cannot batch.

A neuron layer's time loop is inherently sequential; written with torch it costs five
element-wise operations (and their dispatch) per step. Here one compiled pass does it,
parallel over blocks of neurons (:data:`BLOCK`). The arithmetic is exactly that of
:func:`eevact.sim.reference.lif_chunk_in_range` (float64, exact in range), and
``tests/test_reference.py`` checks it against the integer step :func:`lif_step`.
"""
from __future__ import annotations

import numba
import numpy as np

from eevact.quantize.ir import ACT_SHIFT, STATE_BITS

#: neurons per parallel task. Each neuron's time loop depends only on its own past, so the
#: loops run neuron-parallel with time inside: one fork/join per chunk rather than one per
#: step (a per-step barrier stalls every step on the slowest thread, badly so on a loaded
#: machine), and a block of contiguous neurons keeps each step's row in cache.
BLOCK = 512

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
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        for t in range(steps):
            for i in range(lo, hi):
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


# --- integer time loops of our own units (int64, exact) ----------------------------------
#
# Each is the documented rule of its IR node type (quantize/ir.py), step by step, element
# by element, in int64 (every intermediate is far inside it: see each rule module); the
# torch step functions in sim/rules/ are the readable form, and tests/test_kernels.py
# checks the two against each other through saturation, resets and the tables' ends.

_STATE_MAX = (1 << (STATE_BITS - 1)) - 1


@numba.njit(cache=True, nogil=True, inline="always")
def _mulshift(x, k, n):
    """``sign(x·k)·(|x·k| >> n)`` (rounds toward zero)."""
    p = x * k
    return p >> n if p >= 0 else -((-p) >> n)


@numba.njit(cache=True, nogil=True, inline="always")
def _clip24(x):
    return _STATE_MAX if x > _STATE_MAX else (-_STATE_MAX if x < -_STATE_MAX else x)


@numba.njit(cache=True, nogil=True, inline="always")
def _pwl(x, lo, shift, table):
    """The piecewise-linear function of ``PWL_RULE`` at one point (floor shifts)."""
    last = table.shape[0] - 1
    r = x - lo
    k = r >> shift
    if k < 0:
        return table[0]
    if k >= last:
        return table[last]
    return table[k] + (((table[k + 1] - table[k]) * (r - (k << shift))) >> shift)


@numba.njit(parallel=True, cache=True, nogil=True)
def adlif_chunk(a, v, w, keep_v, dv, keep_w, ka, kb, bias, vth, same_step, spikes, v_out, w_out,
                record):
    """The ADLIF rule over ``a (T, N)`` (int64, or float holding exact integers); ``v``,
    ``w`` ``(N,)`` int64 updated in place;
    parameters ``(N,)`` int64 per neuron; ``vth`` = ``vth << 6``; writes ``spikes (T, N)``
    and, with ``record``, ``v_out``, ``w_out`` (the states after each step)."""
    steps, n = a.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        for t in range(steps):
            for i in range(lo, hi):
                vi, wi = v[i], w[i]
                vh = _clip24(_mulshift(vi, keep_v[i], 12) - _mulshift(wi, dv[i], 12)
                             + (np.int64(a[t, i]) << 6) + bias[i])
                fired = vh > vth
                coupling = vh if same_step else vi
                wn = _mulshift(wi, keep_w[i], 12) + _mulshift(coupling, ka[i], 15)
                if fired:
                    wn += kb[i]
                w[i] = _clip24(wn)
                v[i] = 0 if fired else vh
                spikes[t, i] = fired
                if record:
                    v_out[t, i] = v[i]
                    w_out[t, i] = w[i]


@numba.njit(parallel=True, cache=True, nogil=True)
def egu_chunk(g, z, vth, c, e, c_out, e_out):
    """The EGU state recursion over precomputed gates ``g`` and candidates ``z`` ``(T, N)``
    int64: ``c = clip(((g·c + (4096 − g)·z + 2048) >> 12) − e)``, ``e = c where c ≥ vth``;
    ``c``, ``e`` ``(N,)`` updated in place, every step written to ``c_out``, ``e_out``."""
    steps, n = g.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        for t in range(steps):
            for i in range(lo, hi):
                ci = _clip24(((g[t, i] * c[i] + (4096 - g[t, i]) * z[t, i] + 2048) >> 12) - e[i])
                ei = ci if ci >= vth[i] else 0
                c[i] = ci
                e[i] = ei
                c_out[t, i] = ci
                e_out[t, i] = ei


# serial: one step of a fusion layer is a few thousand units, less work than a fork/join
@numba.njit(cache=True, nogil=True)
def egru_cell(x_u, x_r, x_z, h_z, bias_hz, vth, gate_lo, gate_shift, gate_table, tanh_lo,
              tanh_shift, tanh_table, c, c_out, e_out):
    """One EGRU step for ``N`` units (int64): ``x_u``, ``x_r`` the gate pre-activations
    (input, recurrent and bias summed), ``x_z`` the candidate's input part plus its bias,
    ``h_z`` its recurrent part; ``c`` updated in place; ``c_out``, ``e_out`` written."""
    for i in range(c.shape[0]):
        g_u = _pwl(x_u[i], gate_lo, gate_shift, gate_table)
        g_r = _pwl(x_r[i], gate_lo, gate_shift, gate_table)
        z = _pwl(x_z[i] + ((g_r * (h_z[i] + bias_hz[i]) + 2048) >> 12), tanh_lo, tanh_shift,
                 tanh_table)
        c_hat = _clip24((g_u * c[i] + (4096 - g_u) * z + 2048) >> 12)
        if c_hat >= vth[i]:
            e_out[i] = c_hat
            c[i] = c_hat - vth[i]
        else:
            e_out[i] = 0
            c[i] = c_hat
        c_out[i] = c[i]


# --- event-driven synapses ------------------------------------------------------------------
#
# A spiking layer fires at a few per cent of (step, neuron) pairs and the input frames are
# under 1 % non-zero, so a synapse that adds each non-zero input's weights into the outputs
# it reaches does a few per cent of the multiply-adds of the dense convolution. The sums are
# of integers: in float32 they are exact below 2²⁴ and in int64 always, in any order, so
# these give bit for bit what the dense operator gives (tests/test_kernels.py).


@numba.njit(parallel=True, cache=True, nogil=True)
def scatter_conv(x, w, sy, sx, py, px, out):
    """``out[n] += conv2d(x[n], w)`` (cross-correlation, stride ``(sy, sx)``, zero padding
    ``(py, px)``) by scattering each non-zero ``x[n, c, y, x']`` into the outputs it reaches;
    returns the number of non-zero inputs.

    ``x``: ``(N, C, H, W)`` (bool or integers); ``w``: ``(C, kh, kw, C')``, the weights with
    the output channel last (one contiguous row per input tap); ``out``: ``(N, C', H', W')``
    zeroed, float32 or int64 (one item's output is a few KiB: it stays in L1 however it is
    strided)."""
    n_items, channels, height, width = x.shape
    kh, kw = w.shape[1], w.shape[2]
    co, ho, wo = out.shape[1], out.shape[2], out.shape[3]
    nonzero = 0
    for n in numba.prange(n_items):
        for c in range(channels):
            for y in range(height):
                for xx in range(width):
                    value = x[n, c, y, xx]
                    if value == 0:
                        continue
                    nonzero += 1
                    for ky in range(kh):
                        oy = y + py - ky
                        if oy < 0 or oy % sy != 0 or oy // sy >= ho:
                            continue
                        oy //= sy
                        for kx in range(kw):
                            ox = xx + px - kx
                            if ox < 0 or ox % sx != 0 or ox // sx >= wo:
                                continue
                            ox //= sx
                            for o in range(co):
                                out[n, o, oy, ox] += value * w[c, ky, kx, o]
    return nonzero


@numba.njit(parallel=True, cache=True, nogil=True)
def scatter_dense(x, wt, out):
    """``out[n] += x[n] @ wt`` by adding the row ``wt[i]`` for each non-zero ``x[n, i]``;
    returns the number of non-zero inputs. ``x``: ``(N, in)`` (bool or integers); ``wt``:
    ``(in, out)``; ``out``: ``(N, out)`` zeroed (float32 or int64)."""
    n_items, n_in = x.shape
    n_out = wt.shape[1]
    nonzero = 0
    for n in numba.prange(n_items):
        for i in range(n_in):
            value = x[n, i]
            if value == 0:
                continue
            nonzero += 1
            for o in range(n_out):
                out[n, o] += value * wt[i, o]
    return nonzero
