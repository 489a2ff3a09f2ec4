"""The integer widths as command-line flags: one table that every command taking them reads.

``export-lava`` and ``finetune`` take one value per width (``--decay-bits 8``), ``report``
sweeps a comma-separated list of each (``--decay-bits 12,10,8``); both describe a width with
the same words and check it against the same range, from :data:`WIDTH_FLAGS`. The ranges
are those of :mod:`eevact.quantize.widths` (``tests/test_report.py`` checks that they
agree), spelled out so that building a parser imports no numpy or torch (``--help`` stays
fast).
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class WidthFlag:
    """One width: its single-value ``flag``, the :class:`~eevact.quantize.widths.Widths`
    ``field`` it sets, its ``metavar``, the integer ``bounds`` it must lie in (None: not a
    bit width), what it is (``what``: a phrase for ``--help``) and Loihi 2's value with what
    it means (``loihi2``: the default of a single-value flag)."""
    flag: str
    field: str
    metavar: str
    bounds: tuple[int, int] | None
    what: str
    loihi2: str

    @property
    def span(self) -> str:
        """``"2..8"``: the bounds as ``--help`` and errors print them."""
        return f"{self.bounds[0]}..{self.bounds[1]}" if self.bounds else ""


WEIGHT_BITS = WidthFlag(
    "--weight-bits", "weight_bits", "B", (2, 8),
    "signed weight mantissa width of every synapse layer, readout included; B maps the P-th "
    "percentile |weight| of a layer to 2^(B-1)-1 and clips to [-2^(B-1), 2^(B-1)-1]",
    "8: Loihi 2's full mantissa")
WEIGHT_PERCENTILE = WidthFlag(
    "--weight-percentile", "weight_percentile", "P", None,
    "the |weight| percentile of a layer mapped to the largest mantissa, larger ones clipped, "
    "in (0, 100]", "100: no weight clips")
DECAY_BITS = WidthFlag(
    "--decay-bits", "decay_bits", "D", (2, 12),
    "each 12-bit decay (LIF/adLIF dv, adLIF dw, readout dv) rounded to its D leading bits",
    "12: all of them")
THRESHOLD_BITS = WidthFlag(
    "--threshold-bits", "threshold_bits", "T", (2, 17),
    "the unsigned threshold mantissa width (LIF/adLIF vth fits T bits, the layer's scale "
    "capped so it does; EGU/EGRU thresholds become a T-bit mantissa times a power of two)",
    "each unit's own width, 17 bits for vth")
STATE_BITS = WidthFlag(
    "--state-bits", "state_bits", "W", (12, 24),
    "the state width (every neuron's states saturate at ±(2^(W-1)-1), the LIF current wraps "
    "at 2^(W-1); below 24 no Loihi 2 setting, a what-if that the reference and Lava, a "
    "narrowed stock LIF model, run alike)", "24")

#: The widths a single-value command takes, in ``--help`` order.
WIDTH_FLAGS = (WEIGHT_BITS, WEIGHT_PERCENTILE, DECAY_BITS, THRESHOLD_BITS, STATE_BITS)
