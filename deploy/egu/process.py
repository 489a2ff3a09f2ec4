"""The EGU layer as a Lava Process (the interface; the arithmetic is in
:mod:`eevact.deploy.egu.models`). It implements the IR node :class:`eevact.quantize.ir.EGU`.

Ports and variables (integers; widths as the IR's docstring gives them):

* ``a_in``: InPort ``(2n,)`` from one Dense: ``a[:n]`` update-gate pre-activations (gate
  units), ``a[n:]`` candidates (entering as ``<< 6``).
* ``s_out``: OutPort ``(n,)``, the graded payloads ``e >> event_shift`` sent every step
  (``23 − event_shift`` bits, non-negative; zero where the unit did not fire).
* ``c``: ``(n,)`` signed 24-bit state, starting at ``c_init`` (the IR field; a scalar is
  broadcast); ``e``: ``(n,)`` the last event in state units, starting at 0.
* ``gate_lo`` ``(1,)``, ``gate_shift`` ``(1,)``, ``gate_table`` ``(K+1,)`` values in
  [0, 4096]: the piecewise-linear sigmoid. ``bias_u``, ``bias_z``, ``vth``: ``(n,)``.
  ``event_shift`` ``(1,)``.

* ``state_bits``: ``(1,)``, the width its states saturate at (24, Loihi 2's; narrower only
  for the report's what-if sweep, ``eevact.quantize.ir.state_limit``).
"""
from __future__ import annotations

import typing as ty

import numpy as np
from lava.magma.core.process.ports.ports import InPort, OutPort
from lava.magma.core.process.process import AbstractProcess, LogConfig
from lava.magma.core.process.variable import Var


def _scalar(value) -> np.ndarray:
    return np.array([int(value)], dtype=np.int64)


class EGU(AbstractProcess):
    """A layer of ``n`` event-based gated units with graded output events."""

    def __init__(self, *, shape: tuple[int], gate_lo: int, gate_shift: int,
                 gate_table: np.ndarray, bias_u, bias_z, vth, event_shift: int = 0,
                 c_init: ty.Union[int, np.ndarray] = 0, state_bits: int = 24,
                 name: ty.Optional[str] = None,
                 log_config: ty.Optional[LogConfig] = None) -> None:
        shape = tuple(int(n) for n in shape)
        if len(shape) != 1:
            raise ValueError(f"EGU shape must be (n,), got {shape}")
        (n,) = shape
        per_unit = {k: np.broadcast_to(np.asarray(x, dtype=np.int64), shape).copy()
                    for k, x in (("bias_u", bias_u), ("bias_z", bias_z), ("vth", vth),
                                 ("c", c_init))}
        table = np.asarray(gate_table, dtype=np.int64).reshape(-1)
        super().__init__(shape=shape, name=name, log_config=log_config)
        self.state_bits = Var(shape=(1,), init=np.array([int(state_bits)], dtype=np.int64))
        self.a_in = InPort(shape=(2 * n,))
        self.s_out = OutPort(shape=shape)
        self.c = Var(shape=shape, init=per_unit["c"])
        self.e = Var(shape=shape, init=np.zeros(shape, dtype=np.int64))
        self.gate_lo = Var(shape=(1,), init=_scalar(gate_lo))
        self.gate_shift = Var(shape=(1,), init=_scalar(gate_shift))
        self.gate_table = Var(shape=table.shape, init=table)
        self.bias_u = Var(shape=shape, init=per_unit["bias_u"])
        self.bias_z = Var(shape=shape, init=per_unit["bias_z"])
        self.vth = Var(shape=shape, init=per_unit["vth"])
        self.event_shift = Var(shape=(1,), init=_scalar(event_shift))
