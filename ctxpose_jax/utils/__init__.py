"""Helpers that import nothing of ctxpose-jax: atomic file writes, the PyTorch checkpoint reader, drawings."""
