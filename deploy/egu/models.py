"""Fixed-point ProcessModel of the EGU layer (numpy only, never torch).

:func:`egu_step` is the arithmetic, written from the IR's docstring
(:class:`eevact.quantize.ir.EGU`) to be read side by side with its torch twin
``eevact.sim.rules.egu.egu_step``::

    g  = σ(a[:n] + bias_u)                         piecewise-linear (eevact.deploy.pwl), [0, 4096]
    z  = (a[n:] << 6) + bias_z
    c' = clip(((g·c + (4096 − g)·z + 2048) >> 12) − e, ±(2²³−1))
    e' = c' where c' ≥ vth, else 0
    s  = e' >> event_shift

All int64 (``a`` arrives as int32 and is widened before the shift: the rule does not wrap).
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.model import PyLoihiProcessModel
from lava.magma.core.model.py.ports import PyInPort, PyOutPort
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol

from eevact.deploy.egu.process import EGU
from eevact.deploy.param_check import check_parameters
from eevact.deploy.pwl import pwl
from eevact.quantize import ir
from eevact.quantize.ir import ACT_SHIFT, GATE_ONE, GATE_SHIFT, STATE_MAX

HALF = 1 << (GATE_SHIFT - 1)


def egu_step(a, c, e, gate_lo, gate_shift, gate_table, bias_u, bias_z, vth, event_shift,
             limit=STATE_MAX):
    """One step: ``a (2n,)``, state ``c``, ``e`` ``(n,)`` → ``(s, c', e')`` (new int64 arrays)."""
    a = np.asarray(a).astype(np.int64)
    n = c.shape[0]
    g = pwl(a[:n] + bias_u, int(gate_lo), int(gate_shift), gate_table)
    z = np.left_shift(a[n:], ACT_SHIFT) + bias_z
    blend = np.right_shift(g * c.astype(np.int64) + (GATE_ONE - g) * z + HALF, GATE_SHIFT)
    c = np.clip(blend - e.astype(np.int64), -limit, limit)
    e = np.where(c >= vth, c, 0).astype(np.int64)
    s = np.right_shift(e, int(event_shift))
    return s, c, e


@implements(proc=EGU, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyEGUModelFixed(PyLoihiProcessModel):
    """Sends this step's payloads ``s`` every step."""

    a_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32, precision=32)
    s_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32, precision=24)
    c: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    e: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    gate_lo: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=32)
    gate_shift: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)
    gate_table: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=13)
    bias_u: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias_z: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    vth: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    event_shift: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)
    state_bits: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)

    def run_spk(self) -> None:
        check_parameters(self, ir.EGU)
        a = self.a_in.recv()
        s, c, e = egu_step(a, self.c, self.e, self.gate_lo[0], self.gate_shift[0],
                           self.gate_table, self.bias_u, self.bias_z, self.vth,
                           self.event_shift[0], (1 << (int(self.state_bits[0]) - 1)) - 1)
        self.c[:] = c      # in place: the Var arrays are what probes and .get() read
        self.e[:] = e
        self.s_out.send(s)
