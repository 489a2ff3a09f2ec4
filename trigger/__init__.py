"""eevact.trigger: the trigger runtime (calibrating the readout as a trigger, streaming camera files at batch 1, stream metrics)."""
