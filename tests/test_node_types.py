"""Every node type declares everything the generic machinery reads, or says why not (issue 21).

A unit's integer side is its IR class (``quantize/ir.py``: fields, ``TRACE``, ``STATE_WORDS``,
what the report narrows, ``firing_level``), its reference rule (``NeuronRule``: the run, the
observer's saturation counts or ``unobserved``) and its Lava mapping (a stock process in
``deploy/graph.py`` or a Process of its own in ``deploy/processes.py``). A node type that lacks
one of these would be silently skipped (a report's "–" without a reason, a threshold left at
full width) or fail from the CLI; :func:`missing` lists what a type lacks, and this file
holds every registered type to it. A toy type missing each piece shows the check fails.
The float units (``eevact.train.units``) are held to theirs by :func:`float_missing`: a
quantizer, a fake-quant forward and a NIR mapping or refusal.
"""
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
import pytest

from eevact.deploy.graph import maps_to_lava
from eevact.quantize.ir import (NODE_TYPES, SYNAPSES, Concat, Flatten, Input, NodeBase,
                                parameter_fields, param, signed)
from eevact.quantize.startup import NO_START_UP, START_UPS
from eevact.sim.reference import NEURON_RULES, NeuronRule

WIRING = (Input, Flatten, Concat)


def missing(node_type: type) -> list[str]:
    """What ``node_type`` does not declare of what a node type needs (empty: complete)."""
    out = []
    if not maps_to_lava(node_type):
        out.append("a Lava mapping (deploy/graph.py _Builder.STOCK or deploy/processes.py)")
    if issubclass(node_type, WIRING) or node_type in SYNAPSES:
        return out
    rule = NEURON_RULES.get(node_type)
    if rule is None:
        out.append("a reference rule (register_rule)")
    elif rule.observe is None and not rule.unobserved:
        out.append("an observer (NeuronRule.observe) or the reason it has none (unobserved)")
    if node_type not in START_UPS and not NO_START_UP.get(node_type):
        out.append("a start-up cancellation (quantize/startup.py starts_up) or why it has "
                   "none (NO_START_UP)")
    words = node_type.STATE_WORDS
    if not (isinstance(words, tuple) and len(words) == 2 and int(words[0]) > 0 and words[1]):
        out.append("STATE_WORDS (words per unit, what they are)")
    fields = parameter_fields(node_type)
    narrowed = [*node_type.DECAY_FIELDS] + ([node_type.THRESHOLD_FIELD]
                                             if node_type.THRESHOLD_FIELD else [])
    if not narrowed and not node_type.NOT_NARROWED:
        out.append("what the report narrows (DECAY_FIELDS, THRESHOLD_FIELD) or why not "
                   "(NOT_NARROWED)")
    for name in node_type.DECAY_FIELDS:
        if fields.get(name, {}).get("role") != "decay":
            out.append(f"DECAY_FIELDS names {name!r}, which is no decay field")
    if node_type.THRESHOLD_FIELD and \
            fields.get(node_type.THRESHOLD_FIELD, {}).get("role") != "threshold":
        out.append(f"THRESHOLD_FIELD names {node_type.THRESHOLD_FIELD!r}, which is no "
                   f"threshold field")
    return out


@pytest.mark.parametrize("name", sorted(NODE_TYPES))
def test_every_node_type_declares_what_the_machinery_reads(name):
    assert missing(NODE_TYPES[name]) == [], name


def test_the_neuron_types_are_the_ones_expected():
    """The check above covers every unit eevact has: a type added without its neuron rule
    would otherwise pass as 'not a neuron'."""
    neurons = sorted(n for n, t in NODE_TYPES.items()
                     if not issubclass(t, WIRING) and t not in SYNAPSES)
    assert neurons == sorted(t.__name__ for t in NEURON_RULES)
    assert {"LIF", "ADLIF", "EGU", "EGRU", "LIReadout", "Delta", "SigmaDelta",
            "Sigma"} <= set(neurons)


@dataclass
class _Toy(NodeBase):
    """An integrate-and-fire unit that declares nothing beyond its fields."""
    shape: tuple[int, ...]
    vth: int = param("threshold", *signed(8), default=1)
    TRACE: ClassVar = ("v", "s")
    EVENTS: ClassVar = "s"

    def output_shape(self, name, inputs):
        return tuple(self.shape)


def test_the_check_names_each_missing_piece():
    """A toy unit that declares none of it is reported for every piece; each declaration
    removes its line; a wrong field name is caught."""
    assert missing(_Toy) == [
        "a Lava mapping (deploy/graph.py _Builder.STOCK or deploy/processes.py)",
        "a reference rule (register_rule)",
        "a start-up cancellation (quantize/startup.py starts_up) or why it has none (NO_START_UP)",
        "STATE_WORDS (words per unit, what they are)",
        "what the report narrows (DECAY_FIELDS, THRESHOLD_FIELD) or why not (NOT_NARROWED)"]
    _Toy.STATE_WORDS, _Toy.THRESHOLD_FIELD = (1, "v"), "vth"
    NEURON_RULES[_Toy] = NeuronRule(prepare=None, zeros=None, run=None)
    NO_START_UP[_Toy] = "a toy"
    try:
        assert missing(_Toy) == [
            "a Lava mapping (deploy/graph.py _Builder.STOCK or deploy/processes.py)",
            "an observer (NeuronRule.observe) or the reason it has none (unobserved)"]
        _Toy.THRESHOLD_FIELD, _Toy.DECAY_FIELDS = "shape", ("vth",)
        assert "THRESHOLD_FIELD names 'shape', which is no threshold field" in missing(_Toy)
        assert "DECAY_FIELDS names 'vth', which is no decay field" in missing(_Toy)
    finally:
        del NEURON_RULES[_Toy], NO_START_UP[_Toy]


def test_firing_level_is_the_rules_threshold_in_state_units():
    """LIF fires where ``v > vth << 6``, so a state of ``(vth << 6) + 1``; EGU fires where
    ``c ≥ vth``, so the largest ``vth`` of its units; the readout has no firing level."""
    from eevact.quantize.ir import EGU, LIF, LIReadout

    lif = LIF(shape=(2,), du=0, dv=0, vth=10, bias_mant=np.zeros(()))
    assert lif.firing_level() == 641
    egu = EGU(n=2, gate_lo=0, gate_shift=1, gate_table=np.array([0, 4096]),
              bias_u=np.zeros(2), bias_z=np.zeros(2), vth=np.array([5, 700]))
    assert egu.firing_level() == 700
    assert LIReadout(n_classes=1, dv=np.array([0]), bias=np.array([0]), vth_early=0,
                     vth_mean=0).firing_level() is None


def float_missing(unit) -> list[str]:
    """What a float unit (:class:`eevact.train.units.FloatUnit`) lacks of the stages' tables."""
    from eevact.deploy.nir_export import NIR_UNITS
    from eevact.quantize.convert import NEURON_QUANTIZERS
    from eevact.analysis.fakequant import FAKE_QUANT_UNITS

    out = []
    if unit.module not in NEURON_QUANTIZERS:
        out.append("a quantizer (quantize/convert.py quantizes)")
    if unit.module not in FAKE_QUANT_UNITS:
        out.append("a fake-quant forward (analysis/fakequant.py fake_quantizes)")
    if unit.module not in NIR_UNITS:
        out.append("a NIR mapping or refusal (deploy/nir_export.py maps_to_nir)")
    return out


def test_every_float_unit_declares_its_stages():
    from eevact.train.units import FLOAT_UNITS

    assert {"plif", "adlif"} <= set(FLOAT_UNITS)
    for name, unit in FLOAT_UNITS.items():
        assert float_missing(unit) == [], name


def test_a_float_unit_declared_twice_or_without_its_stages_is_named():
    import torch

    from eevact.train.neurons import PLIF
    from eevact.train.units import FLOAT_UNITS, FloatUnit, register_unit, unit_of

    class Bare(torch.nn.Module):
        pass

    bare = FloatUnit(name="bare", module=Bare, step=None, build=None, decay=None)
    assert float_missing(bare) == ["a quantizer (quantize/convert.py quantizes)",
                                   "a fake-quant forward (analysis/fakequant.py fake_quantizes)",
                                   "a NIR mapping or refusal (deploy/nir_export.py maps_to_nir)"]
    with pytest.raises(ValueError, match="declared twice"):
        register_unit(FloatUnit(name="plif2", module=PLIF, step=None, build=None, decay=None))
    with pytest.raises(ValueError, match="declared twice"):
        register_unit(FloatUnit(name="plif", module=Bare, step=None, build=None, decay=None))
    assert "plif2" not in FLOAT_UNITS and unit_of(Bare()) is None
    assert unit_of(PLIF()) is FLOAT_UNITS["plif"]
