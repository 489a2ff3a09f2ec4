"""Fixed-point ProcessModel of the EGRU layer (numpy only, never torch).

:func:`egru_step` is the arithmetic, written from the IR's docstring
(:class:`eevact.quantize.ir.EGRU`) to be read side by side with its torch twin
``eevact.sim.rules.egru.egru_step``::

    g_u = σ(a_u + h_u + bias_u),   g_r = σ(a_r + h_r + bias_r)
    z   = tanh(a_z + bias_z + ((g_r·(h_z + bias_hz) + 2048) >> 12))
    ĉ   = clip((g_u·c + (4096 − g_u)·z + 2048) >> 12, ±(2²³−1))
    o   = ĉ ≥ vth;   e' = ĉ where o, else 0;   c' = ĉ − vth where o, else ĉ
    s   = e' >> event_shift

``h`` is what ``r_in`` delivers: the recurrent Dense's output, ``R·s[t−1]``. int64 throughout.
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.model import PyLoihiProcessModel
from lava.magma.core.model.py.ports import PyInPort, PyOutPort
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol

from eevact.deploy.egru.process import EGRU
from eevact.deploy.param_check import check_parameters
from eevact.deploy.pwl import pwl
from eevact.quantize import ir
from eevact.quantize.ir import GATE_ONE, GATE_SHIFT, STATE_MAX

HALF = 1 << (GATE_SHIFT - 1)


def egru_step(a, h, c, gate_lo, gate_shift, gate_table, tanh_lo, tanh_shift, tanh_table,
              bias_u, bias_r, bias_z, bias_hz, vth, event_shift, limit=STATE_MAX):
    """One step: ``a``, ``h`` ``(3n,)``, state ``c`` ``(n,)`` → ``(s, c', e')`` (new int64 arrays)."""
    a = np.asarray(a).astype(np.int64)
    h = np.asarray(h).astype(np.int64)
    c = np.asarray(c).astype(np.int64)
    n = c.shape[0]
    g_u = pwl(a[:n] + h[:n] + bias_u, int(gate_lo), int(gate_shift), gate_table)
    g_r = pwl(a[n:2 * n] + h[n:2 * n] + bias_r, int(gate_lo), int(gate_shift), gate_table)
    reset = np.right_shift(g_r * (h[2 * n:] + bias_hz) + HALF, GATE_SHIFT)
    z = pwl(a[2 * n:] + bias_z + reset, int(tanh_lo), int(tanh_shift), tanh_table)
    c_hat = np.clip(np.right_shift(g_u * c + (GATE_ONE - g_u) * z + HALF, GATE_SHIFT),
                    -limit, limit)
    fired = c_hat >= vth
    e = np.where(fired, c_hat, 0).astype(np.int64)
    c = np.where(fired, c_hat - vth, c_hat).astype(np.int64)
    return np.right_shift(e, int(event_shift)), c, e


@implements(proc=EGRU, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyEGRUModelFixed(PyLoihiProcessModel):
    """Receives ``a_in`` and ``r_in``, sends this step's payloads ``s`` every step."""

    a_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32, precision=32)
    r_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32, precision=32)
    s_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32, precision=24)
    c: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    e: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    gate_lo: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=32)
    gate_shift: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)
    gate_table: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=13)
    tanh_lo: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=32)
    tanh_shift: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)
    tanh_table: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias_u: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias_r: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias_z: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias_hz: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    vth: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    event_shift: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)
    state_bits: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)

    def run_spk(self) -> None:
        check_parameters(self, ir.EGRU)
        a = self.a_in.recv()
        h = self.r_in.recv()
        s, c, e = egru_step(a, h, self.c, self.gate_lo[0], self.gate_shift[0], self.gate_table,
                            self.tanh_lo[0], self.tanh_shift[0], self.tanh_table, self.bias_u,
                            self.bias_r, self.bias_z, self.bias_hz, self.vth,
                            self.event_shift[0], (1 << (int(self.state_bits[0]) - 1)) - 1)
        self.c[:] = c      # in place: the Var arrays are what probes and .get() read
        self.e[:] = e
        self.s_out.send(s)
