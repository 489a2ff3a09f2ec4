"""The Lava Process of each IR node type that has one of our own (not a stock Lava process).

One line per unit: the IR node type (``eevact.quantize.ir``) and the Process that implements
it. Such a Process takes ``shape`` (Lava's layout) and the node's parameter fields under
their IR names, receives its synaptic input on ``a_in`` (and a recurrent input on ``r_in``),
sends its events on ``s_out``, and holds each of the node type's ``TRACE`` variables as a
Var or an OutPort ``<var>_out`` (``eevact.sim.lava_runner`` probes them by those names).
"""
from __future__ import annotations

import eevact.deploy  # noqa: F401  (installs the Python 3.11 shim before lava is imported)
from eevact.deploy.adlif.process import ADLIF
from eevact.deploy.egru.process import EGRU
from eevact.deploy.egu.process import EGU
from eevact.deploy.readout.process import LIReadout
from eevact.quantize import ir

OWN_PROCESSES: dict[type, type] = {
    ir.LIReadout: LIReadout,
    ir.ADLIF: ADLIF,
    ir.EGU: EGU,
    ir.EGRU: EGRU,
}
