"""Inference: fast constrained decoding, latency benchmark and export to a plain HF folder."""
