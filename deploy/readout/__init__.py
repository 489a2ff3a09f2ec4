"""Per-class-decay LI early-recognition readout: Lava Process and ProcessModels."""
