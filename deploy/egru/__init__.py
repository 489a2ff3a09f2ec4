"""Event-based GRU (EGRU) layer: Lava Process and fixed-point ProcessModel."""
