"""The segmenter's training loss: weighted per-pixel cross-entropy and balanced class weights."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def segmentation_loss(
    logits: jax.Array, labels: jax.Array, object_weight: float = 1.0, class_weights: jax.Array | None = None
) -> jax.Array:
    """Weighted mean per-pixel cross-entropy of ``(..., C)`` logits against ``(...)``
    int labels; object pixels (label > 0) weigh ``object_weight`` times a background
    pixel (objects cover a few percent of a frame: without it the background wins).
    ``class_weights`` ``(C,)``, if given, is each class's pixel weight instead
    (:func:`balanced_class_weights`)."""
    if logits.shape[:-1] != labels.shape:
        raise ValueError(f"logits {logits.shape} do not match labels {labels.shape}")
    log_p = jax.nn.log_softmax(logits, axis=-1)
    # A one-hot product rather than a gather: the gradient is then a product too, where a
    # gather's is a scatter into a zeroed full-size array (XLA's CPU backend runs it slowly).
    one_hot = labels[..., None].astype(jnp.int32) == jnp.arange(logits.shape[-1], dtype=jnp.int32)
    nll = -jnp.sum(jnp.where(one_hot, log_p, 0.0), axis=-1)
    if class_weights is None:
        weight = jnp.where(labels > 0, object_weight, 1.0)
    elif class_weights.shape != logits.shape[-1:]:
        raise ValueError(f"class_weights {class_weights.shape} do not match the logits' {logits.shape[-1]} classes")
    else:
        weight = class_weights[labels]
    return jnp.sum(weight * nll) / jnp.sum(weight)


def balanced_class_weights(pixel_counts: np.ndarray, object_weight: float = 1.0) -> np.ndarray:
    """``(C,)`` float32 class weights from each class's pixel count in the training
    labels (class 0 the background): background 1; the objects share
    ``object_weight`` times their pixels' weight equally, so every object class
    present has the same total weight (a rare object's pixels weigh more), and the
    objects together weigh what ``object_weight`` gives them. Absent objects get
    ``object_weight``."""
    counts = np.asarray(pixel_counts, np.float64)
    if counts.ndim != 1 or counts.size < 2 or np.any(counts < 0):
        raise ValueError(f"pixel_counts must be (C,) non-negative counts with C >= 2, got {counts.shape}")
    objects = counts[1:]
    present = objects > 0
    weights = np.full(counts.shape, object_weight, np.float64)
    weights[0] = 1.0
    if present.any():
        weights[1:][present] = object_weight * objects[present].sum() / (present.sum() * objects[present])
    return weights.astype(np.float32)
