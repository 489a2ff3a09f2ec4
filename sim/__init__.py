"""eevact.sim"""
