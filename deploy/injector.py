"""An integer ProcessModel for Lava's stock ``Injector``: the source of a streamed graph.

Lava's ``PyLoihiInjectorModel`` declares its ``out_port`` as float, so what it sends is a
float array; Lava's Conv casts that to int, but a graded ``Dense`` (``num_message_bits >
0``, e.g. the first layer of a netx import that reads the counts) shifts its accumulator
with ``np.right_shift``, which refuses floats. This model is the stock one with an int32
``out_port``: the counts (non-negative integers below 2^31, exact in the host's float
channel) reach every synapse as the integers a ``RingBuffer`` source sends.
"""
from __future__ import annotations

import numpy as np
from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.model.py.ports import PyOutPort
from lava.magma.core.model.py.type import LavaPyType
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
from lava.proc.io.injector import Injector, PyLoihiInjectorModel


@implements(proc=Injector, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyIntInjectorModel(PyLoihiInjectorModel):
    """``PyLoihiInjectorModel`` sending int32 (module docstring)."""

    # Lava's @implements refuses a subclass of a model that implements a Process unless the
    # subclass says it implements none yet; the parent class keeps its own.
    implements_process = None
    out_port: PyOutPort = LavaPyType(PyOutPort.VEC_DENSE, np.int32)
