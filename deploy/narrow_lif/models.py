"""Fixed-point ProcessModel of :class:`~eevact.deploy.narrow_lif.process.NarrowLIF`: Lava's
``PyLifModelBitAcc``, unchanged, with its state width taken from the ``state_bits`` Var.

Lava's model keeps the width in ``uv_bitwidth = 24`` and derives ``max_uv_val = 2²³`` from it,
and its dynamics read only ``max_uv_val`` (the current's wrap at ``±max_uv_val`` and the
voltage's clip at ``±(max_uv_val − 1)``). Setting ``max_uv_val = 2^(state_bits − 1)`` before
each step therefore gives Lava's own rule at the narrower width; everything else (decays,
bias, threshold, reset, the int32 ports) is the stock model's code.
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
from lava.proc.lif.models import PyLifModelBitAcc

from eevact.deploy.narrow_lif.process import NarrowLIF
from eevact.quantize.ir import STATE_BITS, STATE_BITS_MIN


@implements(proc=NarrowLIF, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyNarrowLifModelBitAcc(PyLifModelBitAcc):
    """``PyLifModelBitAcc`` at ``state_bits``. Tagged ``fixed_pt`` only, not
    ``bit_accurate_loihi``: a LIF narrower than 24 bits is no Loihi 2 setting, and no chip has
    checked this model."""

    # Lava's @implements refuses a subclass of a model that implements another Process
    # unless the subclass says it implements none yet; the parent class keeps its own.
    implements_process = None
    # Lava's @tag appends to the tags a model inherits: without this own (empty) list the
    # model would keep PyLifModelBitAcc's "bit_accurate_loihi"
    tags: list[str] = []
    state_bits: np.ndarray = LavaPyType(np.ndarray, np.int64, precision=5)

    def run_spk(self) -> None:
        bits = int(self.state_bits[0])
        if not STATE_BITS_MIN <= bits <= STATE_BITS:
            raise ValueError(f"NarrowLIF state_bits {bits} outside [{STATE_BITS_MIN}, {STATE_BITS}]")
        self.uv_bitwidth = bits
        self.max_uv_val = 2 ** (bits - 1)
        super().run_spk()
