"""The reference's rules of the neuron units that have no stock Lava model, one module per
unit; importing this package registers each with :func:`eevact.sim.reference.register_rule`
(``eevact.sim.reference`` imports it at its end). One import line per unit."""
from eevact.sim.rules import adlif  # noqa: F401
from eevact.sim.rules import egu  # noqa: F401
from eevact.sim.rules import egru  # noqa: F401
from eevact.sim.rules import sdnn  # noqa: F401
