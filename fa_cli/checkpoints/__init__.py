"""Checkpoints: their SQL rows and resume point, the pickle-free codec, and the legacy converter."""
