"""The segmenter's pure training step (jit it; the state is donated), in the shape of the pose
stage's (:mod:`ctxpose_jax.pose.training_step`): a :class:`TrainState` that carries its
optimiser, :func:`init_state`, :func:`train_step`.

A pretrained backbone's parameters are split off the trainable ones (:func:`split_trainable`):
frozen, they are an argument of the step that no gradient is computed for; with
``finetune_blocks`` its last blocks learn, at their own multiple of the decoder's step size
(:func:`make_optimiser`). Adam on a warm-up and cosine decay
(:func:`learning_rate_schedule`); the loss is
:func:`~ctxpose_jax.segmentation.semantic.segmentation_loss` with per-class pixel weights.
"""

from __future__ import annotations

import flax.struct
import flax.traverse_util
import jax
import jax.numpy as jnp
import optax

from ctxpose_jax.models import backbones
from ctxpose_jax.segmentation import semantic

__all__ = [
    "TrainState",
    "learning_rate_schedule",
    "make_optimiser",
    "split_trainable",
    "merge_params",
    "init_state",
    "state_tree",
    "from_tree",
    "train_step",
]


@flax.struct.dataclass
class TrainState:
    """What a segmenter training step updates; ``tx`` (static) is the optimiser of :func:`make_optimiser`."""

    step: jax.Array  #: () int32
    params: dict  #: the trainable parameters (:func:`split_trainable`)
    opt_state: optax.OptState
    tx: optax.GradientTransformation = flax.struct.field(pytree_node=False)


def learning_rate_schedule(learning_rate: float, steps: int, warmup_steps: int = 0) -> optax.Schedule:
    """The step size at each step: a linear warm-up from 0 over ``warmup_steps``, then a cosine
    decay from ``learning_rate`` to 0 at ``steps`` (without warm-up the decay starts at step 0)."""
    steps = max(steps, 1)
    if not 0 <= warmup_steps < steps:
        raise ValueError(f"warmup_steps must be in [0, steps={steps}), got {warmup_steps}")
    if warmup_steps == 0:
        return optax.cosine_decay_schedule(learning_rate, steps)
    return optax.warmup_cosine_decay_schedule(0.0, learning_rate, warmup_steps, steps)


def make_optimiser(schedule: optax.Schedule, backbone_rate: float | None = None) -> optax.GradientTransformation:
    """Adam on ``schedule``; with ``backbone_rate`` the pretrained backbone's layers that learn
    (``params["params"]["backbone"]``) have their own Adam at ``backbone_rate`` times its step size."""
    if backbone_rate is None:
        return optax.adam(schedule)
    labels = lambda params: jax.tree_util.tree_map_with_path(
        lambda path, _: "backbone" if jax.tree_util.keystr(path).startswith("['params']['backbone']") else "decoder",
        params,
    )  # fmt: skip
    backbone_schedule = lambda step: backbone_rate * schedule(step)
    return optax.multi_transform({"decoder": optax.adam(schedule), "backbone": optax.adam(backbone_schedule)}, labels)


def split_trainable(params: dict, finetune_blocks: int, backbone: str = "none") -> tuple[dict, dict]:
    """``(trainable, frozen)`` parts of a segmenter's parameters: everything but a pretrained
    ``backbone`` (one of :data:`~ctxpose_jax.models.backbones.BACKBONES`) learns, and of the
    backbone its last ``finetune_blocks`` blocks (its ``block_of``). :func:`merge_params` joins
    them again."""
    flat = flax.traverse_util.flatten_dict(params)
    in_backbone = [k for k in flat if k[:2] == ("params", "backbone")]
    learning = set()
    if finetune_blocks > 0:
        block_of = backbones.backbone(backbone).block_of
        block = {k: block_of(k[2]) for k in in_backbone}
        blocks = sorted(set(block.values()))
        learning = {k for k, b in block.items() if b in blocks[len(blocks) - finetune_blocks :]}
    frozen = set(in_backbone) - learning
    unflatten = flax.traverse_util.unflatten_dict
    return unflatten({k: v for k, v in flat.items() if k not in frozen}), unflatten({k: flat[k] for k in frozen})


def merge_params(trainable: dict, frozen: dict) -> dict:
    """The inverse of :func:`split_trainable`."""
    flat = flax.traverse_util.flatten_dict
    return flax.traverse_util.unflatten_dict({**flat(frozen), **flat(trainable)})


def init_state(trainable: dict, tx: optax.GradientTransformation) -> TrainState:
    """The state at step 0 of the trainable parameters (:func:`split_trainable`) and optimiser ``tx``."""
    return TrainState(jnp.zeros((), jnp.int32), trainable, tx.init(trainable), tx)


def state_tree(state: TrainState) -> dict:
    """What a checkpoint stores of ``state`` (the optimiser is rebuilt from the configuration)."""
    return {"step": state.step, "params": state.params, "opt_state": state.opt_state}


def from_tree(state: TrainState, tree: dict) -> TrainState:
    """``state`` with the arrays of a restored :func:`state_tree`."""
    return state.replace(step=tree["step"], params=tree["params"], opt_state=tree["opt_state"])


def train_step(state: TrainState, images, labels, frozen=None, *, net, class_weights) -> tuple[TrainState, jax.Array]:
    """One optimiser step: ``(state, loss)``. ``images`` ``(B, h, w, 3)`` network-size,
    ``labels`` ``(B, h, w)``, ``frozen`` the parameters that do not learn (no gradient is
    computed for them), ``net`` the network
    (:func:`~ctxpose_jax.segmentation.semantic.network`), ``class_weights`` ``(C,)`` each class's
    pixel weight. Pure; jit it with ``net`` and ``class_weights`` bound (the loop donates ``state``)."""
    frozen = {} if frozen is None else frozen
    loss, grads = jax.value_and_grad(
        lambda p: semantic.segmentation_loss(
            net.apply(merge_params(p, frozen), images), labels, class_weights=class_weights
        )
    )(state.params)
    updates, opt_state = state.tx.update(grads, state.opt_state, state.params)
    params = optax.apply_updates(state.params, updates)
    return state.replace(step=state.step + 1, params=params, opt_state=opt_state), loss
