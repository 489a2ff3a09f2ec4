"""eevact.quantize"""
