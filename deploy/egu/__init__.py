"""Event-based gated unit (EGU) layer: Lava Process and fixed-point ProcessModel."""
