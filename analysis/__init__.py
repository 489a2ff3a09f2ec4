"""eevact.analysis: the quantization analysis (accuracy vs quantization: the report, its noise floor; quantization-aware fine-tuning)."""
