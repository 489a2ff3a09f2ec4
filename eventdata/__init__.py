"""eevact.eventdata: event arrays, dataset formats and readers, encoding, augmentation, the synthetic benchmark and ``eevact data``."""
