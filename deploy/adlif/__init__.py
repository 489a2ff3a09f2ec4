"""Adaptive LIF (adLIF) layer: Lava Process and fixed-point ProcessModel."""
