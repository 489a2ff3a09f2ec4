"""The adaptive LIF layer as a Lava Process (the interface; the arithmetic is in
:mod:`eevact.deploy.adlif.models`).

Lava's stock LIF has one state besides its current, scalar decays and no adaptation, so the
adLIF is our own Process. It implements the IR node :class:`eevact.quantize.ir.ADLIF`; per
step and neuron, with ``mulshift(x, k, n) = sign(x·k)·(|x·k| >> n)``::

    v̂  = clip(mulshift(v, 4096 − dv, 12) − mulshift(w, dv, 12) + (a << 6) + bias, ±(2²³−1))
    s  = v̂ > (vth << 6)
    c  = v̂ if same_step else v
    w' = clip(mulshift(w, 4096 − dw, 12) + mulshift(c, ka, 15) + kb·s, ±(2²³−1))
    v' = 0 where s, else v̂

Ports and variables (all integers, ``shape`` in Lava's layout: ``(W, H, C)`` behind a conv,
``(N,)`` behind a dense):

* ``a_in``: InPort ``shape``, synaptic input (signed, an int32 port value).
* ``s_out``: OutPort ``shape``, binary spikes sent every step.
* ``v``, ``w``: ``shape``, signed 24-bit membrane (after its reset) and adaptation; they
  start at ``v_init``, ``w_init`` (the IR's fields of those names).
* ``dv``, ``dw``: ``shape``, unsigned 12-bit decays (units of 2⁻¹²).
* ``ka``: ``shape``, signed 12-bit coupling (units of 2⁻¹⁵). ``kb``, ``bias``: ``shape``,
  signed 24-bit, in state units.
* ``vth``: ``(1,)`` unsigned 17-bit, compared as ``vth << 6``. ``same_step``: ``(1,)``, 0 or 1.

* ``state_bits``: ``(1,)``, the width its states saturate at (24, Loihi 2's; narrower only
  for the report's what-if sweep, ``eevact.quantize.ir.state_limit``).
"""
from __future__ import annotations

import typing as ty

import numpy as np
from lava.magma.core.process.ports.ports import InPort, OutPort
from lava.magma.core.process.process import AbstractProcess, LogConfig
from lava.magma.core.process.variable import Var


class ADLIF(AbstractProcess):
    """A layer of adaptive LIF neurons with per-neuron parameters (a scalar is broadcast).

    Parameters
    ----------
    shape: the layer's shape (Lava layout).
    dv, dw, ka, kb, bias: one value per neuron, or a scalar.
    vth, same_step: scalars.
    v_init, w_init: the states ``v``, ``w`` before the first step (default 0; per neuron or
    a scalar).
    """

    def __init__(self, *,
                 shape: tuple[int, ...],
                 dv: ty.Union[int, np.ndarray],
                 dw: ty.Union[int, np.ndarray],
                 ka: ty.Union[int, np.ndarray],
                 kb: ty.Union[int, np.ndarray],
                 bias: ty.Union[int, np.ndarray],
                 vth: int,
                 same_step: int = 0,
                 v_init: ty.Union[int, np.ndarray] = 0,
                 w_init: ty.Union[int, np.ndarray] = 0,
                 state_bits: int = 24,
                 name: ty.Optional[str] = None,
                 log_config: ty.Optional[LogConfig] = None) -> None:
        shape = tuple(int(n) for n in shape)
        per_neuron = {k: np.broadcast_to(np.asarray(x, dtype=np.int64), shape).copy()
                      for k, x in (("dv", dv), ("dw", dw), ("ka", ka), ("kb", kb),
                                   ("bias", bias), ("v", v_init), ("w", w_init))}
        super().__init__(shape=shape, name=name, log_config=log_config)
        self.state_bits = Var(shape=(1,), init=np.array([int(state_bits)], dtype=np.int64))
        self.a_in = InPort(shape=shape)
        self.s_out = OutPort(shape=shape)
        for key, value in per_neuron.items():
            setattr(self, key, Var(shape=shape, init=value))
        self.vth = Var(shape=(1,), init=np.array([int(vth)], dtype=np.int64))
        self.same_step = Var(shape=(1,), init=np.array([int(same_step)], dtype=np.int64))
