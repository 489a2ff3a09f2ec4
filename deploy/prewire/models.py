"""ProcessModel of :class:`~eevact.deploy.prewire.process.PreMgmtWire`: Lava's
``PyLoihiVarWireModel`` with its read moved from the post-management phase to the
pre-management one (module docstring of :mod:`eevact.deploy.prewire.process`).

Lava's Loihi protocol runs a pre-management phase in a step when some process asks for it
after its spiking phase (``lrn_guard() and pre_guard()``); the runtime then sends every
process the pre-management, learning and (when asked for) post-management phases in that
order, each completed by all processes before the next. The Var's own process serves
reference-port requests in the pre- and post-management phases, so this read completes
before any post-management write begins.
"""
from __future__ import annotations

from lava.magma.core.decorator import implements, requires, tag
from lava.magma.core.resources import CPU
from lava.magma.core.sync.protocols.loihi_protocol import LoihiProtocol
from lava.proc.io.extractor import PyLoihiVarWireModel

from eevact.deploy.prewire.process import PreMgmtWire


@implements(proc=PreMgmtWire, protocol=LoihiProtocol)
@requires(CPU)
@tag("fixed_pt")
class PyPreMgmtWireModel(PyLoihiVarWireModel):
    """``PyLoihiVarWireModel`` reading in the pre-management phase."""

    # Lava's @implements refuses a subclass of a model that implements another Process
    # unless the subclass says it implements none yet; the parent class keeps its own.
    implements_process = None
    tags: list[str] = []

    def pre_guard(self) -> bool:
        return True

    def lrn_guard(self) -> bool:
        return True  # with pre_guard: asks for the pre-management phase after every step

    def post_guard(self) -> bool:
        return False

    def run_pre_mgmt(self) -> None:
        self._send(self._pm_to_p_src_port, self.wire_tap.read())
