"""Segmentation stage: labels, loss, masks and boxes of the objects, mean IoU.

Classes: 0 is the background, ``k + 1`` the object of index ``k`` (its position
in the model's object list). The network (:class:`~ctxpose_jax.models.segmenter.Segmenter`)
sees the colour image downscaled by ``scale`` to a size divisible by 16 (32 with
``stem=2``); its
class probabilities are resized back (bilinear) to the full image. The scenes of LineMOD,
LM-O and YCB-V hold each known object at most once, and the pose pipeline
estimates one pose per object: by default (:func:`one_region_per_object`) each
object's class keeps only its most confident connected region, the rest of its
pixels become background (scattered false positives are what a segmenter
trained on synthetic images gets wrong most on real ones:
``docs/sim_to_real.md``). Per object, as the reference DenseFusion's evaluation:
the mask is every remaining pixel of its class, the bounding box that of its
largest connected component (the crop then keeps only mask pixels inside that
box's crop window).

The functions live in private modules by job: ``_network`` (configuration, parameters, stored
weights), ``_loss`` (training loss), ``_inference`` (image to labels, masks and boxes) and
``_iou`` (confusion and IoU); the segmenter's training step is
:mod:`ctxpose_jax.segmentation.training_step`.
"""

from ctxpose_jax.segmentation._inference import (
    ObjectRegion,
    ensemble_labeller,
    ensemble_outputs,
    final_labels,
    labeller,
    masks_from_labels,
    one_region_per_object,
    prepare_image,
    probabilities,
    resize_image,
    resize_labels,
    resize_logits,
    segment,
)
from ctxpose_jax.segmentation._iou import confusion_matrix, intersection_over_union
from ctxpose_jax.segmentation._loss import balanced_class_weights, segmentation_loss
from ctxpose_jax.segmentation._network import (
    SegmenterConfig,
    init_params,
    loaded_params,
    network,
    network_size,
    stored_params,
)

__all__ = [
    "SegmenterConfig",
    "ObjectRegion",
    "network",
    "init_params",
    "stored_params",
    "loaded_params",
    "network_size",
    "resize_image",
    "prepare_image",
    "resize_labels",
    "segmentation_loss",
    "balanced_class_weights",
    "probabilities",
    "resize_logits",
    "segment",
    "one_region_per_object",
    "final_labels",
    "labeller",
    "ensemble_labeller",
    "ensemble_outputs",
    "masks_from_labels",
    "confusion_matrix",
    "intersection_over_union",
]
