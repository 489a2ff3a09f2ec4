"""Lava's LIF with narrower states (the report's what-if widths): Process and ProcessModel."""
