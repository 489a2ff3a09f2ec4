"""The neuron rules of the units that Lava has no stock model for; importing a module
registers its rule with :func:`eevact.sim.reference.register_rule` (one line per unit)."""
from eevact.sim.rules import egu  # noqa: F401
from eevact.sim.rules import egru  # noqa: F401
