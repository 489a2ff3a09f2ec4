"""A toy unit added the way docs/design.md's "Adding a unit" says, to prove it (issue 21).

``sublif``: a leaky integrate-and-fire neuron with *subtractive* reset, which no unit of
eevact has (PLIF and adLIF reset to zero)::

    float:    v̂ = α·v + (1 − α)·x,   s = H(v̂ − θ),   v = v̂ − θ·s
    integer:  v̂ = clip(mulshift(v, 4096 − dv, 12) + (a << 6) + bias, ±(2²³ − 1))
              s = v̂ > (vth << 6),   v = v̂ − (vth << 6)·s

Everything it takes lives in this folder: the unit's own files and, here, the one
registration per table that the generic code reads (:func:`register`).
``tests/test_unit_probe.py`` takes it from a float training step through the quantizer,
both interpreters (bit-exact, with spikes), fine-tuning and export.
"""
from contextlib import contextmanager

from eevact.deploy.nir_export import NIR_UNITS, NirMapping, maps_to_nir
from eevact.deploy.processes import OWN_PROCESSES
from eevact.quantize.convert import NEURON_QUANTIZERS, quantizes
from eevact.quantize.ir import NODE_TYPES, register_node_type
from eevact.quantize.startup import NO_START_UP
from eevact.analysis.fakequant import FAKE_QUANT_UNITS, fake_quantizes
from eevact.sim.reference import NEURON_RULES, register_rule
from eevact.train.units import FLOAT_UNITS, FloatUnit, register_unit

from toy_unit import float_unit, node, rule, stages
from toy_unit.lava.process import SubLIF as LavaSubLIF


def register() -> None:
    """The unit's registrations: one line per table the generic code reads."""
    register_unit(FloatUnit(name="sublif", module=float_unit.SubLIF, step=float_unit.sublif_step,
                            build=lambda channels, config: float_unit.SubLIF(config.alpha_init,
                                                                             config.theta),
                            decay=lambda unit: unit.alpha))
    register_node_type(node.SubLIF)
    register_rule(node.SubLIF, rule.RULE)
    OWN_PROCESSES[node.SubLIF] = LavaSubLIF
    quantizes(float_unit.SubLIF, suffix="sublif")(stages.quantize_layer)
    NO_START_UP[node.SubLIF] = "a toy: its start-up is not cancelled"
    fake_quantizes(float_unit.SubLIF)(stages.fake_quant)
    maps_to_nir(float_unit.SubLIF, NirMapping(refusal="sublif's subtractive reset has no NIR "
                                                      "primitive (NIR's LIF resets to v_reset)"))


@contextmanager
def registered():
    """The unit registered for the block, and removed from every table after it (the other
    tests see eevact's own units only)."""
    register()
    try:
        yield
    finally:
        del FLOAT_UNITS["sublif"], NODE_TYPES["SubLIF"], NEURON_RULES[node.SubLIF]
        del OWN_PROCESSES[node.SubLIF], NEURON_QUANTIZERS[float_unit.SubLIF]
        del NO_START_UP[node.SubLIF], FAKE_QUANT_UNITS[float_unit.SubLIF]
        del NIR_UNITS[float_unit.SubLIF]
