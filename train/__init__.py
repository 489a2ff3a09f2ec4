"""eevact.train"""
