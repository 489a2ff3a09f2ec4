"""Fixed-point ProcessModel of the adaptive LIF layer (numpy only, never torch).

The arithmetic is :func:`adlif_step`, a pure function written to be read side by side with
its torch twin in ``eevact.sim.rules.adlif`` (same names, same order of operations) and
written from the IR's rule (:class:`eevact.quantize.ir.ADLIF`), not from that twin;
:class:`PyADLIFModelFixed` is the thin Lava wrapper around it. With
``mulshift(x, k, n) = sign(x·k)·(|x·k| >> n)`` (rounds toward zero, as Lava's decays)::

    v̂  = clip(mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + (a << 6) + bias, ±(2²³−1))
    s  = v̂ > (vth << 6)
    c  = v̂ if same_step else v
    w' = clip(mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15) + kb·s, ±(2²³−1))
    v' = 0 where s, else v̂

All int64: the widest product is ``|v|·4096 < 2³⁶`` (24 + 12 bits), ``|c·ka| < 2³⁴``.
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.model import PyLoihiProcessModel
from lava.magma.core.model.py.ports import PyInPort, PyOutPort
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol

from eevact.deploy.adlif.process import ADLIF
from eevact.deploy.param_check import check_parameters
from eevact.quantize import ir
from eevact.quantize.ir import ACT_SHIFT, DECAY_SHIFT, KA_SHIFT, STATE_BITS, VTH_SHIFT

DECAY_UNITY = 1 << DECAY_SHIFT          # 4096
V_MAX = (1 << (STATE_BITS - 1)) - 1     # 2²³−1: both states saturate at ±V_MAX


def mulshift(x: np.ndarray, k: np.ndarray, n: int) -> np.ndarray:
    """``sign(x·k)·(|x·k| >> n)`` in int64 (``k`` of either sign)."""
    p = x.astype(np.int64) * k
    return np.sign(p) * np.right_shift(np.abs(p), n)


def adlif_step(a: np.ndarray, v: np.ndarray, w: np.ndarray, dv: np.ndarray, dw: np.ndarray,
               ka: np.ndarray, kb: np.ndarray, bias: np.ndarray, vth: np.ndarray,
               same_step: np.ndarray, limit: int = V_MAX):
    """One ADLIF step: ``(a, state=(v, w), params) -> (s, v, w)``.

    ``a``: synaptic input; ``v``, ``w``: 24-bit states; ``dv``, ``dw`` 12-bit, ``ka`` signed
    12-bit (2⁻¹⁵), ``kb``, ``bias`` 24-bit (all the layer's shape); ``vth`` (1,) 17-bit;
    ``same_step`` (1,) 0 or 1. Returns new arrays (bool ``s``, int64 states); the inputs
    are not modified.
    """
    a = np.asarray(a).astype(np.int64)
    v = v.astype(np.int64)
    w = w.astype(np.int64)
    v_hat = np.clip(mulshift(v, DECAY_UNITY - dv, DECAY_SHIFT) - mulshift(w, dv, DECAY_SHIFT)
                    + np.left_shift(a, ACT_SHIFT) + bias, -limit, limit)
    s = v_hat > np.left_shift(vth, VTH_SHIFT)
    coupling = v_hat if int(same_step.reshape(-1)[0]) else v
    w_new = np.clip(mulshift(w, DECAY_UNITY - dw, DECAY_SHIFT) + mulshift(coupling, ka, KA_SHIFT)
                    + kb * s, -limit, limit)
    v_new = np.where(s, 0, v_hat)
    return s, v_new, w_new


@implements(proc=ADLIF, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyADLIFModelFixed(PyLoihiProcessModel):
    """Fixed-point adLIF: sends this step's spikes each step (no chip has checked it)."""

    a_in: PyInPort = LavaPyType(PyInPort.VEC_DENSE, np.int32, precision=24)
    s_out: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32, precision=1)
    v: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    w: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    dv: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=12)
    dw: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=12)
    ka: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=12)
    kb: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    bias: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=24)
    vth: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=17)
    same_step: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=1)
    state_bits: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)

    def run_spk(self) -> None:
        a = self.a_in.recv()
        check_parameters(self, ir.ADLIF)
        s, v, w = adlif_step(a, self.v, self.w, self.dv, self.dw, self.ka, self.kb,
                             self.bias, self.vth, self.same_step,
                             (1 << (int(self.state_bits[0]) - 1)) - 1)
        # In-place: the Var arrays are what probes and .get() read.
        self.v[:] = v
        self.w[:] = w
        self.s_out.send(s.astype(np.int32))
