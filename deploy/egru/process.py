"""The EGRU layer as a Lava Process (the interface; the arithmetic is in
:mod:`eevact.deploy.egru.models`). It implements the IR node :class:`eevact.quantize.ir.EGRU`.

* ``a_in``: InPort ``(3n,)`` from the forward Dense (update, reset, candidate parts).
* ``r_in``: InPort ``(3n,)`` from the recurrent Dense, which reads this Process's own
  ``s_out``; Lava's Dense sends last step's result first, so ``r_in`` at step t carries
  ``R·s[t−1]`` (zero at the first step) and the cycle cannot deadlock.
* ``s_out``: OutPort ``(n,)``, payloads ``e >> event_shift`` every step.
* ``c`` ``(n,)`` state (after the reset), starting at ``c_init`` (the IR field; a scalar is
  broadcast); ``e`` ``(n,)`` this step's event, state units, starting at 0.
* ``gate_*`` / ``tanh_*``: the piecewise-linear sigmoid ([0, 4096]) and tanh (state units);
  ``bias_u``, ``bias_r``, ``bias_z``, ``bias_hz``, ``vth``: ``(n,)``; ``event_shift`` ``(1,)``.

* ``state_bits``: ``(1,)``, the width its states saturate at (24, Loihi 2's; narrower only
  for the report's what-if sweep, ``eevact.quantize.ir.state_limit``).
"""
from __future__ import annotations

import typing as ty

import numpy as np
from lava.magma.core.process.ports.ports import InPort, OutPort
from lava.magma.core.process.process import AbstractProcess, LogConfig
from lava.magma.core.process.variable import Var

PER_UNIT = ("bias_u", "bias_r", "bias_z", "bias_hz", "vth")
SCALARS = ("gate_lo", "gate_shift", "tanh_lo", "tanh_shift", "event_shift")


class EGRU(AbstractProcess):
    """A layer of ``n`` event-based GRUs with graded output events and a recurrent input."""

    def __init__(self, *, shape: tuple[int], gate_lo: int, gate_shift: int, gate_table,
                 tanh_lo: int, tanh_shift: int, tanh_table, bias_u, bias_r, bias_z, bias_hz,
                 vth, event_shift: int = 0, c_init: ty.Union[int, np.ndarray] = 0,
                 state_bits: int = 24,
                 name: ty.Optional[str] = None,
                 log_config: ty.Optional[LogConfig] = None) -> None:
        shape = tuple(int(n) for n in shape)
        if len(shape) != 1:
            raise ValueError(f"EGRU shape must be (n,), got {shape}")
        (n,) = shape
        given = dict(gate_lo=gate_lo, gate_shift=gate_shift, tanh_lo=tanh_lo,
                     tanh_shift=tanh_shift, event_shift=event_shift, bias_u=bias_u,
                     bias_r=bias_r, bias_z=bias_z, bias_hz=bias_hz, vth=vth)
        super().__init__(shape=shape, name=name, log_config=log_config)
        self.state_bits = Var(shape=(1,), init=np.array([int(state_bits)], dtype=np.int64))
        self.a_in = InPort(shape=(3 * n,))
        self.r_in = InPort(shape=(3 * n,))
        self.s_out = OutPort(shape=shape)
        self.c = Var(shape=shape, init=np.broadcast_to(np.asarray(c_init, dtype=np.int64),
                                                       shape).copy())
        self.e = Var(shape=shape, init=np.zeros(shape, dtype=np.int64))
        for key in SCALARS:
            setattr(self, key, Var(shape=(1,), init=np.array([int(given[key])], dtype=np.int64)))
        for key in PER_UNIT:
            setattr(self, key, Var(shape=shape, init=np.broadcast_to(
                np.asarray(given[key], dtype=np.int64), shape).copy()))
        for key, table in (("gate_table", gate_table), ("tanh_table", tanh_table)):
            table = np.asarray(table, dtype=np.int64).reshape(-1)
            setattr(self, key, Var(shape=table.shape, init=table))
