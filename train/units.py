"""The float spiking units of the conv and dense layers: one declaration per unit.

A unit is declared once, where it is written (``train/neurons.py`` for PLIF and adLIF),
with :func:`register_unit`; every generic part of the float side reads the declaration
instead of testing the unit's name:

* ``name``: the ``NetworkConfig.neuron`` value and the layer's child name
  (``ConvSpiking.<name>``, so checkpoints keep their state-dict keys);
* ``module``: the ``nn.Module`` class, ``(T, B, C, ...)`` in, spikes out;
* ``step``: its pure step function ``(input, state, params) -> (output, state)`` (norse
  style; the module loops it over time);
* ``build(channels, config)``: a layer of ``channels`` units (one per output channel of a
  conv, one per neuron of a dense layer) for a :class:`~eevact.train.network.NetworkConfig`;
* ``decay(module)``: its membrane's per-step decay ``α`` in (0, 1), a scalar tensor or one
  per channel (what the noise floor folds as ``1 − α``).

The stages above ``train`` declare their part of a unit against ``module``, each in a table
of its own, the way Lava's ProcessModels implement a Process per backend: the quantizer to IR
nodes (:func:`eevact.quantize.convert.quantizes`), the fake-quant forward
(:func:`eevact.analysis.fakequant.fake_quantizes`) and the NIR mapping or refusal
(:func:`eevact.deploy.nir_export.maps_to_nir`). docs/design.md, "Adding a unit", lists
them all.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch
from torch import nn


@dataclass(frozen=True)
class FloatUnit:
    """One float spiking unit (module docstring)."""
    name: str
    module: type[nn.Module]
    step: Callable
    build: Callable[[int, object], nn.Module]
    decay: Callable[[nn.Module], torch.Tensor]


#: Every registered unit by name, in registration order (the order ``--help`` lists them).
FLOAT_UNITS: dict[str, FloatUnit] = {}


def register_unit(unit: FloatUnit) -> FloatUnit:
    """Adds ``unit`` to :data:`FLOAT_UNITS`; a name or module declared twice is an error
    (a second declaration would silently replace the first)."""
    if unit.name in FLOAT_UNITS or any(u.module is unit.module for u in FLOAT_UNITS.values()):
        raise ValueError(f"float unit {unit.name!r} ({unit.module.__name__}) is declared twice")
    FLOAT_UNITS[unit.name] = unit
    return unit


def unit_names() -> tuple[str, ...]:
    """The registered units' names (the choices of ``NetworkConfig.neuron``)."""
    return tuple(FLOAT_UNITS)


def unit_of(module: nn.Module) -> FloatUnit | None:
    """The declaration whose ``module`` class ``module`` is an instance of (None: not a
    registered unit)."""
    for unit in FLOAT_UNITS.values():
        if type(module) is unit.module:
            return unit
    return None
