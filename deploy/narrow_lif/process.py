"""Lava's stock LIF Process with states of ``state_bits`` < 24 bits (the interface; the
arithmetic is :mod:`eevact.deploy.narrow_lif.models`).

Loihi 2's LIF states are 24 bits wide, and a 24-bit IR ``LIF`` node is built as the stock
``lava.proc.lif.process.LIF``. The accuracy-vs-quantization report also asks what a
narrower state would cost (``eevact.quantize.ir.state_limit``); such a node is this Process:
the stock LIF's ports and Vars, plus ``state_bits`` ``(1,)``, the width at which its current
wraps and its voltage saturates. No chip has this setting; it exists so that Lava stays the
oracle of the reference at every width the report sweeps.
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.process.variable import Var
from lava.proc.lif.process import LIF


class NarrowLIF(LIF):
    """The stock LIF (every parameter as there) with ``state_bits``-wide states."""

    def __init__(self, *, state_bits: int, **kwargs) -> None:
        super().__init__(**kwargs)
        self.state_bits = Var(shape=(1,), init=np.array([int(state_bits)], dtype=np.int64))
