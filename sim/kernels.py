"""Compiled loops of the integer reference (numba), for what torch cannot batch.

A neuron layer's time loop is inherently sequential; written with torch it costs five to
twenty element-wise operations (and their dispatch) per step. Here one compiled pass does
it, parallel over blocks of neurons (:data:`BLOCK`); the event-driven synapses add each
non-zero input's weights into the outputs it reaches. Each is the documented rule of its
IR node type, and ``tests/test_kernels.py`` / ``tests/test_reference.py`` check each
against the torch step function that states the rule.

**Vectorization.** The neuron loops index one block's slices (``v[lo:hi]``) from 0: a loop
over ``range(lo, hi)`` on the whole arrays is not vectorized by numba's LLVM (the negative-
index wraparound it must allow for blocks it), the same loop on slices is (``vroundpd`` on
``ymm`` registers in ``inspect_asm()``; measured in ``docs/design.md``). This machine has AVX2, which
has no 64-bit integer vector multiply, so rules with decay products run in float64, exact
(see each kernel).
"""
from __future__ import annotations

import numba
import numpy as np

from eevact.quantize.ir import ACT_SHIFT

#: neurons per parallel task. Each neuron's time loop depends only on its own past, so the
#: loops run neuron-parallel with time inside: one fork/join per chunk rather than one per
#: step (a per-step barrier stalls every step on the slowest thread, badly so on a loaded
#: machine), and a block of contiguous neurons keeps each step's row in cache.
BLOCK = 512

_DRIVE = float(1 << ACT_SHIFT)                 # a << 6, as a float factor (exact)
# Every kernel takes the node's state limit ``limit = 2^(state_bits − 1) − 1`` (2²³ − 1 at
# Loihi 2's 24 bits, narrower for the report's what-if widths) as its last argument.


@numba.njit(parallel=True, cache=True, nogil=True)
def plif_chunk(a, bias, v, keep_v, vth, spikes, v_out, record, reset, limit):
    """In-range steps of a LIF with ``du = 4095`` (every PLIF), in place.

    ``a``: synaptic input ``(T, N)`` (float32, float64 or int64; integers, ``|a << 6| < 2²³``);
    ``bias``: ``bias_mant << bias_exp`` per neuron ``(N,)`` float64; ``v``: voltage ``(N,)``
    float64, updated; ``keep_v = (4096 − dv) / 4096``; ``vth = vth << 6``; ``spikes``:
    ``(T, N)`` bool, written; with ``record``, ``v_out (T, N)`` float64 gets the voltage after
    each step (after its spike reset); ``reset``: ``(T,)`` bool, the steps after which ``v``
    is set to 0 (the node's periodic reset, ``LIF.reset_interval``: recorded before it). Per
    step and neuron (all values exact integers in float64)::

        v = clip(trunc(v · keep_v) + (a << 6) + bias, ±limit);  s = v > vth;  v = 0 where s
        v = 0 where reset[t]     (after recording; u = a << 6 needs no reset: du = 4095)
    """
    v_limit = float(limit)
    steps, n = a.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        vb, bb = v[lo:hi], bias[lo:hi]
        for t in range(steps):
            at, st = a[t, lo:hi], spikes[t, lo:hi]
            for i in range(vb.shape[0]):
                x = np.trunc(vb[i] * keep_v) + at[i] * _DRIVE + bb[i]
                x = min(max(x, -v_limit), v_limit)
                fired = x > vth
                st[i] = fired
                vb[i] = 0.0 if fired else x
            if record:
                v_out[t, lo:hi] = vb
            if reset[t]:
                vb[:] = 0.0


# --- time loops of our own units (exact integers) ----------------------------------------
#
# Each is the documented rule of its IR node type (quantize/ir.py), step by step, element
# by element, in int64 (every intermediate is far inside it: see each rule module) or, for
# adLIF, in float64 where every value is an exact integer; the torch step functions in
# sim/rules/ are the readable form, and tests/test_kernels.py checks the two against each
# other through saturation, resets and the tables' ends.

@numba.njit(cache=True, nogil=True, inline="always")
def _mulshift(x, k, n):
    """``sign(x·k)·(|x·k| >> n)`` (rounds toward zero)."""
    p = x * k
    return p >> n if p >= 0 else -((-p) >> n)


@numba.njit(cache=True, nogil=True, inline="always")
def _clip(x, limit):
    return limit if x > limit else (-limit if x < -limit else x)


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
                record, limit):
    """The ADLIF rule over ``a (T, N)`` (float32, float64 or int64; integers), in float64.

    ``v``, ``w``: ``(N,)`` float64 states (integers), updated in place. Per neuron ``(N,)``
    float64: the decays and the coupling as dyadic fractions, ``keep_v = (4096 − dv)/4096``,
    ``dv = dv/4096``, ``keep_w = (4096 − dw)/4096``, ``ka = ka/2¹⁵``, and ``kb``, ``bias``;
    ``vth = vth << 6``. Writes ``spikes (T, N)`` bool and, with ``record``, ``v_out``,
    ``w_out`` ``(T, N)`` float64 (the states after each step).

    The same integers as the int64 rule (:func:`eevact.sim.rules.adlif.adlif_step`), in a
    form the machine vectorizes (AVX2 has no 64-bit integer multiply; it has float64 ones):
    ``x·(k/2ⁿ)`` of a 24-bit state and a 12-bit ``k`` has at most 36 significant bits, so the
    float64 product is the exact rational and ``trunc`` of it is ``mulshift``'s rounding toward
    zero; every sum stays below 2⁵³ (``|a << 6| < 2³⁸``).
    """
    steps, n = a.shape
    v_limit = float(limit)
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        vb, wb, bb = v[lo:hi], w[lo:hi], bias[lo:hi]
        kvb, dvb, kwb, kab, kbb = keep_v[lo:hi], dv[lo:hi], keep_w[lo:hi], ka[lo:hi], kb[lo:hi]
        for t in range(steps):
            at, st = a[t, lo:hi], spikes[t, lo:hi]
            for i in range(vb.shape[0]):
                vi, wi = vb[i], wb[i]
                vh = np.trunc(vi * kvb[i]) - np.trunc(wi * dvb[i]) + at[i] * _DRIVE + bb[i]
                vh = min(max(vh, -v_limit), v_limit)
                fired = vh > vth
                coupling = vh if same_step else vi
                wn = np.trunc(wi * kwb[i]) + np.trunc(coupling * kab[i]) + (kbb[i] if fired else 0.0)
                wb[i] = min(max(wn, -v_limit), v_limit)
                vb[i] = 0.0 if fired else vh
                st[i] = fired
            if record:
                v_out[t, lo:hi] = vb
                w_out[t, lo:hi] = wb


@numba.njit(parallel=True, cache=True, nogil=True)
def egu_chunk(g, z, vth, c, e, c_out, e_out, limit):
    """The EGU state recursion over precomputed gates ``g`` and candidates ``z`` ``(T, N)``
    int64: ``c = clip(((g·c + (4096 − g)·z + 2048) >> 12) − e)``, ``e = c where c ≥ vth``;
    ``c``, ``e`` ``(N,)`` updated in place, every step written to ``c_out``, ``e_out``."""
    steps, n = g.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        for t in range(steps):
            for i in range(lo, hi):
                ci = _clip(((g[t, i] * c[i] + (4096 - g[t, i]) * z[t, i] + 2048) >> 12) - e[i], limit)
                ei = ci if ci >= vth[i] else 0
                c[i] = ci
                e[i] = ei
                c_out[t, i] = ci
                e_out[t, i] = ei


# serial: one step of a fusion layer is a few thousand units, less work than a fork/join
@numba.njit(cache=True, nogil=True)
def egru_cell(x_u, x_r, x_z, h_z, bias_hz, vth, gate_lo, gate_shift, gate_table, tanh_lo,
              tanh_shift, tanh_table, c, c_out, e_out, limit):
    """One EGRU step for ``N`` units (int64): ``x_u``, ``x_r`` the gate pre-activations
    (input, recurrent and bias summed), ``x_z`` the candidate's input part plus its bias,
    ``h_z`` its recurrent part; ``c`` updated in place; ``c_out``, ``e_out`` written."""
    for i in range(c.shape[0]):
        g_u = _pwl(x_u[i], gate_lo, gate_shift, gate_table)
        g_r = _pwl(x_r[i], gate_lo, gate_shift, gate_table)
        z = _pwl(x_z[i] + ((g_r * (h_z[i] + bias_hz[i]) + 2048) >> 12), tanh_lo, tanh_shift,
                 tanh_table)
        c_hat = _clip((g_u * c[i] + (4096 - g_u) * z + 2048) >> 12, limit)
        if c_hat >= vth[i]:
            e_out[i] = c_hat
            c[i] = c_hat - vth[i]
        else:
            e_out[i] = 0
            c[i] = c_hat
        c_out[i] = c[i]


@numba.njit(cache=True, nogil=True, inline="always")
def _wrap32(x):
    """Two's-complement wrap of an int64 to int32's range (numpy's int32 overflow)."""
    return ((x + 2147483648) & 0xFFFFFFFF) - 2147483648


@numba.njit(parallel=True, cache=True, nogil=True)
def sdn_chunk(a, kind, shift, bias, theta, relu, cum_error, state_exp, sigma, act, residue,
              error, s_out, sigma_out, act_out, residue_out, error_out):
    """A sigma-delta node's rule (:mod:`eevact.sim.rules.sdnn`) over a chunk ``a (T, N)``
    int64: ``kind`` 0 Delta (``x = a << shift``), 1 SigmaDelta (``sigma += a``, ``x = sigma
    + bias``, ReLU when ``relu``), 2 Sigma (``sigma += a``, sent as it is); then the delta
    encoder with threshold ``theta`` (``cum_error``: on the accumulated error), payload
    ``s' >> state_exp``; all int32-wrapped as Lava's models compute. The states ``(N,)`` are
    updated in place; every step's ``s`` and states are written to the ``*_out`` arrays."""
    steps, n = a.shape
    for block in numba.prange((n + BLOCK - 1) // BLOCK):
        lo, hi = block * BLOCK, min(n, block * BLOCK + BLOCK)
        for t in range(steps):
            for i in range(lo, hi):
                if kind == 0:
                    x = _wrap32(a[t, i] << shift)
                else:
                    sigma[i] = _wrap32(sigma[i] + a[t, i])
                    sigma_out[t, i] = sigma[i]
                    if kind == 2:
                        s_out[t, i] = sigma[i]
                        continue
                    x = _wrap32(sigma[i] + bias[i])
                    if relu and x < 0:
                        x = 0
                d = _wrap32(_wrap32(x - act[i]) + residue[i])
                sent = 0
                if cum_error:
                    error[i] = _wrap32(error[i] + d)
                    if abs(error[i]) >= theta:
                        sent = d
                    if sent != 0:
                        error[i] = 0
                elif abs(d) >= theta:
                    sent = d
                residue[i] = _wrap32(d - sent)
                act[i] = x
                s_out[t, i] = sent >> state_exp
                act_out[t, i] = x
                residue_out[t, i] = residue[i]
                error_out[t, i] = error[i]


# --- event-driven synapses ------------------------------------------------------------------
#
# A spiking layer fires at a few per cent of (step, neuron) pairs and the input frames are
# under 1 % non-zero, so a synapse that adds each non-zero input's weights into the outputs
# it reaches does a few per cent of the multiply-adds of the dense convolution. The sums are
# of integers: in float32 they are exact below 2²⁴ and in int64 always, in any order, so
# these give bit for bit what the dense operator gives (tests/test_kernels.py).


@numba.njit(parallel=True, cache=True, nogil=True)
def scatter_conv(x, w, sy, sx, py, px, out):
    """``out[n] = conv2d(x[n], w)`` (cross-correlation, stride ``(sy, sx)``, zero padding
    ``(py, px)``) by scattering each non-zero ``x[n, c, y, x']`` into the outputs it reaches,
    ``out[n, o, (y + py − ky)/sy, (x' + px − kx)/sx] += x[n, c, y, x'] · w[c, ky, kx, o]``
    where both quotients are whole and in range; returns the number of non-zero inputs.

    ``x``: ``(N, C, H, W)`` C-contiguous (bool or integers); ``w``: ``(C, kh, kw, C')``, the
    weights with the output channel last (one contiguous row per input tap); ``out``:
    ``(N, C', H', W')`` float32 or int64, overwritten (zeroed here, item by item, so that each
    item's output is in cache when its events arrive).

    **Scan.** Each item's ``C·H·W`` values are read as one flat run of 64-bit words (8 bool
    or uint8 values per compare, 1 int64), and only a non-zero word is looked into value by
    value; the values after the last whole word are read one by one. At the 0.1–0.5 % firing
    rates of the paper preset nearly every word is zero. (Per image row, as before, a row
    whose length is not a multiple of 8 values — every row of the paper preset: 100, 50,
    25, 13 wide — was read bytewise, a third of the kernel's time.) A non-zero value's
    position ``f`` in the run is ``c·H·W + y·W + x'``."""
    n_items, channels, height, width = x.shape
    kh, kw = w.shape[1], w.shape[2]
    co, ho, wo = out.shape[1], out.shape[2], out.shape[3]
    plane = height * width
    size = channels * plane
    per_word = 8 // x.itemsize
    n_words = size // per_word
    nonzero = 0
    for n in numba.prange(n_items):
        out[n] = 0
        flat = x[n].reshape(size)
        words = flat[:n_words * per_word].view(np.uint64)
        for j in range(n_words + 1):  # the last: the values after the whole words
            if j < n_words and words[j] == 0:
                continue
            for f in range(j * per_word, min(size, (j + 1) * per_word)):
                value = flat[f]
                if value == 0:
                    continue
                nonzero += 1
                c = f // plane
                y = (f - c * plane) // width
                xx = f - c * plane - y * width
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
    """``out[n] = x[n] @ wt`` by adding the row ``wt[i]`` for each non-zero ``x[n, i]``;
    returns the number of non-zero inputs. ``x``: ``(N, in)`` (bool or integers); ``wt``:
    ``(in, out)``; ``out``: ``(N, out)`` float32 or int64, overwritten."""
    n_items, n_in = x.shape
    nonzero = 0
    for n in numba.prange(n_items):
        row = out[n]
        row[:] = 0
        for i in range(n_in):
            value = x[n, i]
            if value == 0:
                continue
            nonzero += 1
            weights = wt[i]
            for o in range(row.shape[0]):
                row[o] += value * weights[o]
    return nonzero


@numba.njit(cache=True, nogil=True)
def _arm(b, any_early, active, fired, rest_steps, M_rest, S, M, armed, sent, q):
    """:func:`eevact.sim.reference.trigger_step`'s state update, for recording ``b``."""
    if any_early:
        sent[b] = 1
    q[b] = 0 if (active or fired) else min(q[b] + 1, rest_steps)
    rest = not fired and q[b] == rest_steps
    if fired or rest:
        S[b, :] = 0
        M[b, :] = M_rest
    if fired:
        armed[b] = 0
    elif rest:
        armed[b] = 1
        sent[b] = 0


# serial: a readout is a few classes per recording, far less work than a fork/join
@numba.njit(cache=True, nogil=True)
def readout_chunk(a, keep, bias, vth_early, vth_mean, early_on, mean_on, rest_steps, M_rest, v, S, M,
                  armed, sent, q, v_out, S_out, early, mean, limit):
    """The LIReadout rule (:func:`eevact.sim.reference.li_readout_step`, with
    :func:`~eevact.sim.reference.trigger_step` when ``rest_steps > 0``) over ``a (T, B, n)``
    int64: ``v``, ``S``, ``M`` ``(B, n)`` and ``armed``, ``sent``, ``q`` ``(B,)`` int64
    updated in place, ``keep = 4096 − dv`` and ``bias`` ``(n,)`` int64, ``vth_early`` =
    ``vth_early << 6``; writes the states after each step (``S`` after a restart, as Lava's
    Var reads) to ``v_out``, ``S_out`` and the triggers (0/1) to ``early``, ``mean``
    ``(T, B, n)``."""
    steps, batch, n = a.shape
    for t in range(steps):
        for b in range(batch):
            active = False
            fired = False
            any_early = False
            gate_early = rest_steps == 0 or (armed[b] != 0 and sent[b] == 0)
            gate_mean = rest_steps == 0 or armed[b] != 0
            for k in range(n):
                vk = _clip(_mulshift(v[b, k], keep[k], 12) + (a[t, b, k] << 6) + bias[k], limit)
                v[b, k] = vk
                S[b, k] += vk
                M[b, k] += vth_mean
                v_out[t, b, k] = vk
                over = vk > vth_early
                e = early_on and gate_early and over
                m = mean_on and gate_mean and S[b, k] > M[b, k]
                active = active or over
                any_early = any_early or e
                fired = fired or m
                early[t, b, k] = 1 if e else 0
                mean[t, b, k] = 1 if m else 0
            if rest_steps != 0:
                _arm(b, any_early, active, fired, rest_steps, M_rest, S, M, armed, sent, q)
            for k in range(n):
                S_out[t, b, k] = S[b, k]
