"""Lava's ``VarWire`` read in the pre-management phase (the reading is
:mod:`eevact.deploy.prewire.models`).

Why: Lava's ``io.reset.Reset`` writes its Var in the post-management phase of its steps, and
a stock ``VarWire`` reads its Var in that same phase. The two reach the Var's process as
two requests in one phase, served in whichever order they arrive: the value read on a
reset step is sometimes the step's own and sometimes the reset's 0 (seen on netx's
``tiny.net`` with lava-dl's ``test_tinynet`` resets: two runs recorded different values on
the same reset steps). Read in the pre-management phase, which Lava's runtime completes for
every process before it starts the post-management one, the value is always the step's own,
after its spiking phase and before any reset: what the integer reference records
(:func:`eevact.quantize.ir.resets_after`). Without a post-management writer the two phases
read the same value.
"""
from __future__ import annotations

from lava.proc.io.extractor import VarWire


class PreMgmtWire(VarWire):
    """The stock ``VarWire`` (same parameters, ``connect_var``, channel), read in the
    pre-management phase of every step."""
