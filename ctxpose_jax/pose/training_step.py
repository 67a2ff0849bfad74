"""Pure training and evaluation steps (jit them; the state is donated).

Parameter groups and curriculum. The parameters split into groups: the shared
``trunk`` (encoder and fusion), one estimator head and one refiner per object
type (``symmetric`` / ``nonsymmetric`` in context-aware mode, ``shared`` in
densefusion mode). Each group has its own Adam (``optax.partition`` over the labels
tree of :func:`param_labels`; ``optax.inject_hyperparams``, so its learning rate
lives in the optimiser state and can change between steps without recompiling);
the optimiser itself lives in the :class:`TrainState`. Per type, the curriculum
(:mod:`ctxpose_jax.training.curriculum`) switches the
estimator phase (trunk and head learn) and the refiner phase (estimator frozen,
refiner learns on iterated refinement inputs); a group whose phase is off keeps
its parameters *and* its optimiser state unchanged.

Each sample's loss goes through its own type's head: ADD for non-symmetric
objects; for symmetric ones DenseFusion's nearest-point ADD-S or the
symmetry-aware ADD (``symmetric_loss``). Gradients are the mean over the valid
samples of the batch. The reference instead *sums* 8 single-sample gradients
(its "batch_size" is gradient accumulation) at learning rate 1e-4; Adam is
invariant to a constant gradient scale, so our batch mean at the same 1e-4 is the
equivalent setting (up to Adam's epsilon).

A step whose loss or gradients are not finite changes nothing (parameters and
optimiser states are kept) and reports ``finite = False``.
"""

from __future__ import annotations

from typing import NamedTuple

import flax.struct
import jax
import jax.numpy as jnp
import optax

from ctxpose_jax.data.input_pipeline import Batch
from ctxpose_jax.models import ModelConfig, PoseBatch, PoseModel
from ctxpose_jax.models.estimator import OBJECT_TYPES
from ctxpose_jax.models.pose_model import coordinate_pose
from ctxpose_jax.pose import losses

__all__ = [
    "TrainState",
    "Phases",
    "StepMetrics",
    "param_groups",
    "param_labels",
    "make_optimiser",
    "init_state",
    "type_index",
    "train_step",
    "set_learning_rates",
]


@flax.struct.dataclass
class TrainState:
    """What a training step updates; ``tx`` (static) is the optimiser of :func:`make_optimiser`."""

    step: jax.Array  #: () int32
    params: dict
    opt_state: optax.OptState  #: ``optax.partition`` state: one Adam per parameter group
    rng: jax.Array  #: (2,) uint32 PRNG key
    tx: optax.GradientTransformationExtraArgs = flax.struct.field(pytree_node=False)


class Phases(NamedTuple):
    """Per object type (in :data:`~ctxpose_jax.models.estimator.OBJECT_TYPES` order), traced so that
    phase changes do not recompile."""

    confidence_weight: jax.Array  #: (T,) the objective's w, the confidence regulariser's weight
    estimator: jax.Array  #: (T,) bool: estimator phase on
    refiner: jax.Array  #: (T,) bool: refiner phase on


class StepMetrics(NamedTuple):
    loss: jax.Array  #: objective of the batch (estimator + refiner parts)
    estimator_distance: jax.Array  #: mean distance of the most confident hypotheses
    refiner_distance: jax.Array  #: mean refined distance (0 when no refiner trains)
    valid: jax.Array  #: number of valid samples
    finite: jax.Array  #: whether the update was applied


def param_groups(mode: str) -> list[str]:
    """The optimiser groups of a model of ``mode``: ``trunk``, ``heads/TYPE``, ``refiners/TYPE``."""
    return ["trunk"] + [f"heads/{t}" for t in OBJECT_TYPES[mode]] + [f"refiners/{t}" for t in OBJECT_TYPES[mode]]


def param_labels(params) -> dict:
    """The group of every parameter leaf (the labels tree of ``optax.partition``)."""

    def label(path, _):
        top = path[0].key
        return top if top == "trunk" else f"{top}/{path[1].key}"

    return jax.tree_util.tree_map_with_path(label, params)


def _gated(group: str, inner: optax.GradientTransformation) -> optax.GradientTransformationExtraArgs:
    """``inner`` when ``active[group]`` (an update extra argument) is true; otherwise
    zero updates and an unchanged state, so a frozen group keeps its Adam moments.
    ``lax.cond`` runs only the taken branch: Adam costs nothing for frozen groups."""

    def update(updates, state, params=None, *, active, **extra):
        def run(operands):
            return inner.update(*operands)

        def skip(operands):
            return jax.tree.map(jnp.zeros_like, operands[0]), operands[1]

        return jax.lax.cond(active[group], run, skip, (updates, state, params))

    return optax.GradientTransformationExtraArgs(inner.init, update)


def make_optimiser(mode: str) -> optax.GradientTransformationExtraArgs:
    """One Adam per parameter group (default betas and epsilon), each with its
    learning rate as a hyper-parameter in the state (``optax.inject_hyperparams``:
    changed between steps without recompiling), partitioned by :func:`param_labels`.
    ``update`` takes ``active``: group name -> bool, the groups that learn."""
    adam = optax.inject_hyperparams(optax.adam)
    return optax.partition({g: _gated(g, adam(learning_rate=1e-4)) for g in param_groups(mode)}, param_labels)


def init_state(params, mode: str, seed: int) -> TrainState:
    tx = make_optimiser(mode)
    return TrainState(jnp.zeros((), jnp.int32), params, tx.init(params), jax.random.PRNGKey(seed), tx)


def set_learning_rates(
    state: TrainState, rates: dict[str, float], reset: tuple[str, ...] = (), placement=None
) -> TrainState:
    """New learning rates per group; groups in ``reset`` get a fresh Adam state
    (the reference builds a new optimiser when it decays and when the refiner starts).

    ``placement`` (a ``jax.sharding.Sharding``, e.g. the replicated sharding of a
    training loop's state) is where the new arrays go: a jitted step given arrays
    placed unlike its last call's retraces and recompiles. ``None``: JAX's default.
    """
    place = (lambda tree: tree) if placement is None else (lambda tree: jax.device_put(tree, placement))
    fresh = place(state.tx.init(state.params).inner_states) if reset else {}
    inner = dict(state.opt_state.inner_states)
    for g, rate in rates.items():
        masked = fresh[g] if g in reset else inner[g]
        hyper = dict(masked.inner_state.hyperparams, learning_rate=place(jnp.asarray(rate, jnp.float32)))
        inner[g] = masked._replace(inner_state=masked.inner_state._replace(hyperparams=hyper))
    return state.replace(opt_state=state.opt_state._replace(inner_states=inner))


def type_index(symmetric: jax.Array, mode: str) -> jax.Array:
    """Index into :data:`OBJECT_TYPES` of each sample's type."""
    if mode == "densefusion":
        return jnp.zeros(symmetric.shape, jnp.int32)
    return jnp.where(symmetric, 0, 1).astype(jnp.int32)


def _sym_targets(batch: Batch, sym_R, sym_t):
    return losses.symmetric_targets(batch.R_gt, batch.t_gt, batch.model_points, sym_R[batch.obj], sym_t[batch.obj])


def _per_sample(fn, *args):
    """``fn`` over the batch one sample at a time (so ``lax.cond`` in it runs one branch)."""
    return jax.lax.map(lambda a: fn(*a), args)


def _objective(
    params,
    model: PoseModel,
    config: ModelConfig,
    batch: Batch,
    phases: Phases,
    rng,
    sym_arrays,
    symmetric_loss: str,
    train_estimator: bool,
    train_refiner: bool,
    refine_iterations: int,
    coordinate_weight: float,
):
    kind = type_index(batch.symmetric, config.mode)
    inputs = PoseBatch.from_batch(batch)
    out = model.estimate(params, inputs, train=train_estimator, rng=rng if train_estimator else None)
    targets = _sym_targets(batch, *sym_arrays) if symmetric_loss == "symmetry_aware" else None
    w = phases.confidence_weight[kind]

    def estimator_one(pred_r, pred_t, pred_c, points, model_points, target, w, symmetric, sym_targets=None):
        return losses.estimator_loss(
            pred_r, pred_t, pred_c, points, model_points, target, w, symmetric, sym_targets=sym_targets
        )

    args = (out.pred_r, out.pred_t, out.pred_c, batch.points, batch.model_points, batch.target, w, batch.symmetric)
    est = _per_sample(estimator_one, *(args + ((targets,) if targets is not None else ())))
    valid = batch.valid.astype(jnp.float32)
    count = jnp.maximum(valid.sum(), 1.0)
    est_weight = valid * phases.estimator[kind] if train_estimator else jnp.zeros_like(valid)
    total = jnp.sum(est_weight * est.loss) / count
    est_distance, points, target = est.distance, est.new_points, est.new_target
    if config.dense_coordinates:
        sym_R, sym_t = sym_arrays[0][batch.obj], sym_arrays[1][batch.obj]
        coord = jax.vmap(losses.coordinate_loss)(out.coordinates, batch.points, batch.R_gt, batch.t_gt, sym_R, sym_t)
        total = total + coordinate_weight * jnp.sum(est_weight * coord) / count
        # Non-symmetric objects' pose is the fit of the coordinates (as at inference).
        R_fit, t_fit = coordinate_pose(out.coordinates, batch.points, out.pred_c)
        fit = ~batch.symmetric
        est_distance = jnp.where(fit, losses.add_distance(R_fit, t_fit, batch.model_points, batch.target), est_distance)
        points = jnp.where(fit[:, None, None], losses.to_pose_frame(R_fit, t_fit, batch.points), points)
        target = jnp.where(fit[:, None, None], losses.to_pose_frame(R_fit, t_fit, batch.target), target)
    refined = jnp.zeros_like(valid)
    if train_refiner:
        context = model.refiner_context(params, jax.lax.stop_gradient(out.colour), batch.symmetric)
        ref_weight = valid * phases.refiner[kind]
        for _ in range(refine_iterations):
            dq, dt = model.refine_from_context(params, points, context, batch.obj, batch.symmetric)
            ref = _per_sample(
                lambda q, t_, p, m, tg, s: losses.refiner_loss(q, t_, p, m, tg, s),
                dq,
                dt,
                points,
                batch.model_points,
                target,
                batch.symmetric,
            )
            total = total + jnp.sum(ref_weight * ref.distance) / count
            refined = ref.distance
            points, target = ref.new_points, ref.new_target
    aux = (est_distance, refined, valid)
    return total, aux


def train_step(
    state: TrainState,
    batch: Batch,
    phases: Phases,
    sym_arrays,
    *,
    model: PoseModel,
    config: ModelConfig,
    symmetric_loss: str = "nearest",
    train_estimator: bool = True,
    train_refiner: bool = False,
    refine_iterations: int = 2,
    coordinate_weight: float = 1.0,
):
    """One update on a batch. Bind the keyword arguments with ``functools.partial``
    and jit with ``donate_argnums=0``; ``train_estimator`` and ``train_refiner``
    are static (at most three compiled variants).

    Args:
      state: the training state (donated).
      batch: a :class:`~ctxpose_jax.data.input_pipeline.Batch`.
      phases: per-type phase switches and ``w``.
      sym_arrays: ``(sym_R (O, S, 3, 3), sym_t (O, S, 3))`` per object index
        (used by the symmetry-aware loss and the dense coordinate loss).
      coordinate_weight: weight of the dense coordinate loss (models with
        ``dense_coordinates``), relative to the confidence-weighted objective.

    Returns:
      ``(new_state, StepMetrics)``.
    """
    rng, step_rng = jax.random.split(state.rng)
    grad_fn = jax.value_and_grad(_objective, has_aux=True)
    (loss, (est_dist, ref_dist, valid)), grads = grad_fn(
        state.params,
        model,
        config,
        batch,
        phases,
        step_rng,
        sym_arrays,
        symmetric_loss,
        train_estimator,
        train_refiner,
        refine_iterations,
        coordinate_weight,
    )
    finite = jnp.isfinite(loss) & jnp.all(jnp.array([jnp.all(jnp.isfinite(g)) for g in jax.tree.leaves(grads)]))
    active = {"trunk": jnp.any(phases.estimator) & train_estimator & finite}
    for k, t in enumerate(OBJECT_TYPES[config.mode]):
        active[f"heads/{t}"] = phases.estimator[k] & train_estimator & finite
        active[f"refiners/{t}"] = phases.refiner[k] & train_refiner & finite
    updates, opt_state = state.tx.update(grads, state.opt_state, state.params, active=active)
    n = jnp.maximum(valid.sum(), 1.0)
    step_metrics = StepMetrics(loss, jnp.sum(valid * est_dist) / n, jnp.sum(valid * ref_dist) / n, valid.sum(), finite)
    new_state = state.replace(
        step=state.step + 1, params=optax.apply_updates(state.params, updates), opt_state=opt_state, rng=rng
    )
    return new_state, step_metrics
