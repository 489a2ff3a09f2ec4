"""eevact: two-stream event-based SNNs for early action recognition, deployed to Loihi 2 style
fixed point and verified bit for bit on Lava."""
__version__ = "0.1.0"
