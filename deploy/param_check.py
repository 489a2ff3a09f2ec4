"""The parameter check every ProcessModel of ours runs before its step.

A Process's Vars can be changed with ``.set()`` after it was built, so only the model sees
the values its arithmetic will use; it checks them against the ranges the IR node type
declares for the same names (:func:`eevact.quantize.ir.param`): the widths live in one
place, the IR, for the quantizer, the artifact reader and the Lava models alike.
"""
from __future__ import annotations

import numpy as np

from eevact.quantize.ir import parameter_fields


def check_parameters(model, node_type: type) -> None:
    """Raises ValueError naming the first parameter Var of ``model`` outside the range
    ``node_type`` declares for it."""
    for key, meta in parameter_fields(node_type).items():
        if meta["role"] == "initial":
            continue  # a state's start value: the state's Var holds it, and the state moves
        value = np.asarray(getattr(model, key))
        if value.size and (value.min() < meta["lo"] or value.max() > meta["hi"]):
            raise ValueError(f"{node_type.__name__} {key} outside [{meta['lo']}, {meta['hi']}] "
                             f"(min {value.min()}, max {value.max()})")
