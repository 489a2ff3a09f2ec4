"""eevact.early: the early-recognition framework (Top-K over observation time, the Table I layout, SynOps, plots)."""
