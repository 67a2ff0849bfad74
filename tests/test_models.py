import flax.linen
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from xla_cost import flops

from ctxpose_jax.evaluation import metrics
from ctxpose_jax.lib3d import geometry
from ctxpose_jax.models import (
    ModelConfig,
    PoseBatch,
    colour_encoder,
    densefusion_import,
    fusion,
    layers,
    pose_model,
    precision,
)


def random_batch(b=3, h=40, w=48, n=64, num_objects=5, seed=0):
    rng = np.random.default_rng(seed)
    return PoseBatch(
        image=jnp.asarray(rng.standard_normal((b, h, w, 3)), jnp.float32),
        points=jnp.asarray(rng.standard_normal((b, n, 3)) * 0.03 + [0, 0, 0.8], jnp.float32),
        choose=jnp.asarray(rng.integers(0, h * w, (b, n)), jnp.int32),
        obj=jnp.asarray(rng.integers(0, num_objects, b), jnp.int32),
        symmetric=jnp.asarray(np.arange(b) % 2 == 1),
    )


def test_adaptive_pool_bins_overlap_like_pytorch():
    m = layers.adaptive_pool_matrix(15, 2)
    np.testing.assert_allclose(m[0, :8], 1 / 8)
    np.testing.assert_allclose(m[1, 7:], 1 / 8)
    assert m[0, 8] == 0 and m[1, 6] == 0
    six = layers.adaptive_pool_matrix(15, 6)
    assert [tuple(np.flatnonzero(r)[[0, -1]]) for r in six] == [(0, 2), (2, 4), (5, 7), (7, 9), (10, 12), (12, 14)]


def test_bilinear_matrices():
    x = jnp.asarray(np.random.default_rng(0).standard_normal((1, 5, 7, 2)), jnp.float32)
    # align_corners=False upsampling is jax.image.resize's half-pixel convention.
    np.testing.assert_allclose(
        layers.resize_bilinear(x, 10, 14, align_corners=False), jax.image.resize(x, (1, 10, 14, 2), "linear"), atol=1e-5
    )
    # align_corners=True keeps the corners and interpolates linearly between them.
    m = layers.bilinear_matrix(3, 5, align_corners=True)
    np.testing.assert_allclose(m @ np.array([0.0, 1.0, 4.0]), [0, 0.5, 1, 2.5, 4], atol=1e-6)


def test_reference_parity(parity_vectors, reference_weights, mode):
    estimator_state, refiner_state = reference_weights
    config, params = densefusion_import.from_densefusion(estimator_state, refiner_state, mode, image_hw=(120, 160))
    model = pose_model(config)
    estimate = jax.jit(model.estimate)
    estimate_pose = jax.jit(model.estimate_pose, static_argnums=2)
    encoder = jax.jit(colour_encoder.PSPNetEncoder().apply)
    refine = jax.jit(model.refine)
    for case in ("nonsym", "sym"):
        g = lambda key: parity_vectors[f"{case}_{key}"]
        batch = PoseBatch(
            jnp.asarray(g("img").transpose(1, 2, 0))[None],
            jnp.asarray(g("points"))[None],
            jnp.asarray(g("choose"))[None],
            jnp.asarray(g("obj"))[None],
            jnp.asarray([case == "sym"]),
        )
        cnn = encoder({"params": params["trunk"]["params"]["encoder"]}, batch.image)
        np.testing.assert_allclose(np.asarray(cnn[0, ::4, ::4]).transpose(2, 0, 1), g("cnn_out_grid"), atol=1e-4)
        out = estimate(params, batch)
        np.testing.assert_allclose(out.colour[0].T, g("emb"), atol=1e-4)
        np.testing.assert_allclose(out.pred_r[0], g("pred_r"), atol=1e-4)
        np.testing.assert_allclose(out.pred_t[0], g("pred_t"), atol=1e-4)
        np.testing.assert_allclose(out.pred_c[0], g("pred_c")[:, 0], atol=1e-4)
        for i in range(4):
            q, t = refine(params, jnp.asarray(g("refiner_in")[i])[None], out.colour, batch.obj, batch.symmetric)
            np.testing.assert_allclose(q[0] / jnp.linalg.norm(q[0]), g("refiner_r")[i], atol=1e-4)
            np.testing.assert_allclose(t[0], g("refiner_t")[i], atol=1e-4)
        poses = estimate_pose(params, batch, 4)
        expected_R = geometry.quaternion_to_matrix(jnp.asarray(g("pose_iter")[:, :4], jnp.float32))
        np.testing.assert_allclose(poses.rotations[:, 0], expected_R, atol=1e-4)
        np.testing.assert_allclose(poses.translations[:, 0], g("pose_iter")[:, 4:], atol=1e-4)


@pytest.fixture(params=["densefusion", "context-aware"])
def mode(request):
    return request.param


@pytest.fixture(scope="module")
def light_model():
    model = pose_model(ModelConfig(num_objects=5, encoder="light", mode="context-aware"))
    return model, jax.jit(model.init)(jax.random.key(0), random_batch())


def test_mixed_batch_routes_each_sample_through_its_head(light_model):
    model, params = light_model
    batch = random_batch()
    estimate = jax.jit(model.estimate)
    out = estimate(params, batch)
    assert out.pred_r.shape == (3, 64, 4) and out.pred_c.shape == (3, 64) and out.colour.shape == (3, 64, 32)
    # Each sample alone gives the same result as inside the mixed batch.
    for i in range(3):
        single = estimate(params, jax.tree.map(lambda x: x[i : i + 1], batch))
        np.testing.assert_allclose(single.pred_r[0], out.pred_r[i], atol=1e-5)
    # Changing the non-symmetric head changes only the non-symmetric samples.
    p2 = jax.tree.map(lambda x: x, params)
    head = p2["heads"]["nonsymmetric"]["params"]
    head["r_out"] = dict(head["r_out"], bias=head["r_out"]["bias"] + 1.0)
    out2 = estimate(p2, batch)
    sym = np.asarray(batch.symmetric)
    np.testing.assert_allclose(out2.pred_r[sym], out.pred_r[sym], atol=1e-6)
    assert np.all(np.abs(np.asarray(out2.pred_r[~sym] - out.pred_r[~sym])) > 0.5)
    # A batch of one type runs through its head whole, with the same result.
    for kind in (True, False):
        same = batch._replace(symmetric=jnp.full(3, kind))
        whole = estimate(params, same)
        for i in range(3):
            single = estimate(params, jax.tree.map(lambda x: x[i : i + 1], same))
            np.testing.assert_allclose(whole.pred_r[i], single.pred_r[0], atol=1e-5)
    # The non-symmetric head is deeper: two more layers per branch.
    assert "r_hidden4" in head and "r_hidden3" not in params["heads"]["symmetric"]["params"]


@pytest.mark.parametrize("iterations", [0, 2, 10])
def test_estimate_pose_scans_refinement(light_model, iterations):
    model, params = light_model
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, random_batch(), iterations)
    assert poses.rotations.shape == (iterations + 1, 3, 3, 3)
    assert poses.translations.shape == (iterations + 1, 3, 3) and poses.confidence.shape == (3,)
    R = poses.rotations
    np.testing.assert_allclose(R @ jnp.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-4)


def test_untrained_refiner_is_the_identity(light_model):
    model, params = light_model
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, random_batch(), 3)
    for k in range(1, 4):
        np.testing.assert_allclose(poses.rotations[k], poses.rotations[0], atol=1e-6)
        np.testing.assert_allclose(poses.translations[k], poses.translations[0], atol=1e-6)


def test_refinement_composes_on_the_right(light_model):
    model, params = light_model
    # Move the refiners away from their identity start.
    params = jax.tree.map(lambda x: x, params)
    for name in params["refiners"]:
        head = params["refiners"][name]["params"]["head"]
        head["r_out"] = dict(head["r_out"], kernel=head["r_out"]["kernel"] + 0.01)
        head["t_out"] = dict(head["t_out"], bias=head["t_out"]["bias"] + 0.01)
    batch = random_batch()
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, batch, 1)
    out = jax.jit(model.estimate)(params, batch)
    R0, t0 = poses.rotations[0], poses.translations[0]
    local = (batch.points - t0[:, None]) @ R0
    dq, dt = jax.jit(model.refine)(params, local, out.colour, batch.obj, batch.symmetric)
    R1, t1 = geometry.compose_poses(R0, t0, geometry.quaternion_to_matrix(dq), dt)
    np.testing.assert_allclose(poses.rotations[1], R1, atol=1e-5)
    np.testing.assert_allclose(poses.translations[1], t1, atol=1e-5)


class _ConcatenatingGlobalFusion(flax.linen.Module):
    """The refiner's fusion in the reference's order: conv5 of the concatenated levels at every call."""

    @flax.linen.compact
    def __call__(self, points, colour):
        dense = lambda f, name: flax.linen.Dense(f, name=name)
        relu = flax.linen.relu
        g1 = relu(dense(64, "conv1")(points))
        g2 = relu(dense(128, "conv2")(g1))
        c1 = relu(dense(64, "e_conv1")(colour))
        c2 = relu(dense(128, "e_conv2")(c1))
        x = relu(dense(512, "conv5")(jnp.concatenate([g1, c1, g2, c2], -1)))
        return jnp.mean(relu(dense(1024, "conv6")(x)), axis=1)


def test_refiner_fusion_from_a_colour_context_is_the_concatenating_fusion():
    points = jax.random.normal(jax.random.key(0), (2, 30, 3))
    colour = jax.random.normal(jax.random.key(1), (2, 30, 32))
    ours = fusion.GlobalFusion()
    variables = ours.init(jax.random.key(2), points, colour)
    variables = jax.tree.map(lambda p: p + 0.05 * jnp.cos(jnp.arange(p.size).reshape(p.shape)), variables)  # biases
    p = variables["params"]
    flat = dict(p["levels"]["geometry"], e_conv1=p["levels"]["e_conv1"], e_conv2=p["levels"]["e_conv2"])
    flat.update(conv5=p["conv5"], conv6=p["conv6"])
    expected = _ConcatenatingGlobalFusion().apply({"params": flat}, points, colour)
    context = jax.jit(lambda v, c: ours.apply(v, c, method=fusion.GlobalFusion.colour_context))(variables, colour)
    from_context = jax.jit(lambda v, p, c: ours.apply(v, p, c, method=fusion.GlobalFusion.from_context))
    np.testing.assert_allclose(from_context(variables, points, context), expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(ours.apply(variables, points, colour), expected, rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="colour features"):
        ours.apply(variables, points, colour[:, :10])


def test_refiner_colour_context_computed_once_gives_the_same_residual(light_model):
    model, params = light_model
    params = jax.tree.map(lambda x: x, params)  # a copy: the fixture is shared
    for name in params["refiners"]:
        head = params["refiners"][name]["params"]["head"]
        head["t_out"] = dict(head["t_out"], kernel=head["t_out"]["kernel"] + 0.01)
    batch = random_batch()  # mixed: samples 0 and 2 non-symmetric, 1 symmetric
    colour = jax.jit(model.estimate)(params, batch).colour
    context = jax.jit(model.refiner_context)(params, colour, batch.symmetric)
    assert context.shape == batch.points.shape[:2] + (512,)
    whole = jax.jit(model.refine)(params, batch.points, colour, batch.obj, batch.symmetric)
    split = jax.jit(model.refine_from_context)(params, batch.points, context, batch.obj, batch.symmetric)
    np.testing.assert_allclose(split[1], whole[1], rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(split[0], whole[0], rtol=1e-5, atol=1e-7)
    assert float(jnp.std(whole[1])) > 1e-4  # the perturbed refiners do move the pose
    # Each sample's context comes from its own type's refiner.
    one = model.refiner_context(params, colour[1:2], batch.symmetric[1:2])
    np.testing.assert_allclose(one[0], context[1], rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="colour context"):
        model.refine_from_context(params, batch.points[:, :10], context, batch.obj, batch.symmetric)


def test_row_block_dense_is_a_dense_layer():
    x = jax.random.normal(jax.random.key(0), (2, 7, 10))
    blocks = fusion.RowBlockDense(6, 10)
    dense_layer = flax.linen.Dense(6)
    variables = blocks.init(jax.random.key(1), x)
    reference = dense_layer.init(jax.random.key(1), x)
    np.testing.assert_array_equal(variables["params"]["kernel"], reference["params"]["kernel"])
    np.testing.assert_allclose(blocks.apply(variables, x), dense_layer.apply(variables, x), rtol=1e-6, atol=1e-6)

    def by_rows(v):
        rows = lambda block, start: blocks.apply(v, block, start, method=fusion.RowBlockDense.rows)
        return rows(x[..., :4], 0) + rows(x[..., 4:], 4) + v["params"]["bias"]

    np.testing.assert_allclose(jax.jit(by_rows)(variables), dense_layer.apply(variables, x), rtol=1e-5, atol=1e-6)
    with pytest.raises(ValueError, match="exceed"):
        blocks.apply(variables, x[..., 4:], 5, method=fusion.RowBlockDense.rows)


@pytest.mark.slow
def test_vmap_and_grad(light_model):
    model, params = light_model
    batches = jax.tree.map(lambda a, b: jnp.stack([a, b]), random_batch(seed=1), random_batch(seed=2))
    stacked = jax.vmap(model.estimate, in_axes=(None, 0))(params, batches)
    single = model.estimate(params, random_batch(seed=2))
    np.testing.assert_allclose(stacked.pred_t[1], single.pred_t, atol=1e-5)

    def loss(p):
        out = model.estimate(p, random_batch(), train=True, rng=jax.random.key(1))
        return jnp.mean(out.pred_t**2) + jnp.mean(out.pred_c)

    grads = jax.jit(jax.grad(loss))(params)
    assert all(np.all(np.isfinite(g)) for g in jax.tree.leaves(grads))
    # The loss reaches the encoder and the fusion through the t and c branches.
    used = grads["trunk"]
    assert all(float(jnp.abs(g).sum()) > 0 for g in jax.tree.leaves(used))


def test_dropout_needs_an_explicit_rng(light_model):
    model, params = light_model
    batch = random_batch()
    with pytest.raises(ValueError, match="explicit rng"):
        model.estimate(params, batch, train=True)
    estimate = jax.jit(model.estimate, static_argnames="train")
    a = estimate(params, batch, train=True, rng=jax.random.key(1))
    b = estimate(params, batch, train=True, rng=jax.random.key(2))
    c = estimate(params, batch)
    d = estimate(params, batch)
    assert not np.allclose(a.pred_t, b.pred_t)
    np.testing.assert_array_equal(c.pred_t, d.pred_t)


def test_wrong_shapes_are_rejected(light_model):
    model, params = light_model
    batch = random_batch()
    with pytest.raises(ValueError, match="multiples of 8"):
        model.estimate(params, batch._replace(image=batch.image[:, :36]))
    with pytest.raises(ValueError, match="points must be"):
        model.estimate(params, batch._replace(points=batch.points[..., :2]))
    with pytest.raises(ValueError, match="choose must be"):
        model.estimate(params, batch._replace(choose=batch.choose[0]))
    with pytest.raises(ValueError, match="mode must be"):
        pose_model(ModelConfig(5, "light", "separate"))


def test_light_encoder_is_far_cheaper():
    image = jnp.zeros((1, 120, 120, 3))
    counted = {}
    for name, cls in colour_encoder.ENCODERS.items():
        module = cls()
        variables = jax.eval_shape(module.init, jax.random.key(0), image)
        counted[name] = flops(module.apply, variables, image)
    # XLA counted 11.8 GFLOP for the PSPNet with the reference's order of operations,
    # 6.4 with the decoder's products before its upsamplings (colour_encoder).
    assert 5e9 < counted["pspnet"] < 8e9, counted
    assert counted["light"] < 0.06 * counted["pspnet"], counted


def test_import_rejects_bad_state_dicts(reference_weights):
    estimator_state, refiner_state = reference_weights
    bad = dict(estimator_state)
    bad.pop("feat.conv5.bias")
    with pytest.raises(densefusion_import.DenseFusionImportError, match="lacks parameters"):
        densefusion_import.from_densefusion(bad, refiner_state)
    bad = dict(estimator_state, **{"conv1_r.weight": np.zeros((640, 1400, 1), np.float32)})
    with pytest.raises(densefusion_import.DenseFusionImportError, match="'conv1_r.weight' has shape"):
        densefusion_import.from_densefusion(bad, refiner_state)
    bad = dict(refiner_state, **{"extra.weight": np.zeros(3, np.float32)})
    with pytest.raises(densefusion_import.DenseFusionImportError, match="unexpected parameter 'extra.weight'"):
        densefusion_import.from_densefusion(estimator_state, bad)


@pytest.fixture(scope="module")
def coordinate_model():
    model = pose_model(ModelConfig(5, "light", "context-aware", centre_points=True, dense_coordinates=True))
    return model, jax.jit(model.init)(jax.random.key(3), random_batch())


def test_dense_coordinates_give_non_symmetric_poses_by_rigid_fit(coordinate_model):
    model, params = coordinate_model
    batch = random_batch()
    out = jax.jit(model.estimate)(params, batch)
    assert out.coordinates.shape == (3, 64, 3)
    poses = jax.jit(model.estimate_pose, static_argnums=2)(params, batch, 0)
    R_fit, t_fit = geometry.fit_rigid_transform(out.coordinates, batch.points, out.pred_c)
    sym = np.asarray(batch.symmetric)
    np.testing.assert_allclose(poses.rotations[0][~sym], R_fit[~sym], atol=1e-4)
    np.testing.assert_allclose(poses.translations[0][~sym], t_fit[~sym], atol=1e-4)
    # Symmetric objects keep the most confident hypothesis.
    best = jnp.argmax(out.pred_c, axis=1)
    i = int(np.flatnonzero(sym)[0])
    hyp_R = geometry.quaternion_to_matrix(out.pred_r[i, best[i]])
    np.testing.assert_allclose(poses.rotations[0][i], hyp_R, atol=1e-5)
    # The coordinate branch belongs to each type's head.
    assert "x_out" in params["heads"]["nonsymmetric"]["params"] and "x_out" in params["heads"]["symmetric"]["params"]


def test_centred_cloud_makes_the_estimate_follow_a_shift(coordinate_model):
    model, params = coordinate_model
    batch = random_batch()
    shift = jnp.array([0.3, -0.2, 0.5])
    estimate_pose = jax.jit(model.estimate_pose, static_argnums=2)
    a = estimate_pose(params, batch, 2)
    b = estimate_pose(params, batch._replace(points=batch.points + shift), 2)
    np.testing.assert_allclose(b.rotations, a.rotations, atol=1e-4)
    np.testing.assert_allclose(b.translations, a.translations + shift, atol=1e-4)


@pytest.mark.slow
def test_bfloat16_products_match_float32_closely():
    x = jnp.asarray(np.random.default_rng(7).standard_normal((2, 16, 24)), jnp.float32)
    k = jnp.asarray(np.random.default_rng(8).standard_normal((24, 8)), jnp.float32)
    np.testing.assert_allclose(jax.jit(precision.bfloat16_matmul)(x, k), x @ k, rtol=3e-2, atol=5e-2)
    f32 = jax.grad(lambda a, b: jnp.sum(jnp.sin(a @ b)), argnums=(0, 1))(x, k)
    bf16 = jax.grad(lambda a, b: jnp.sum(jnp.sin(precision.bfloat16_matmul(a, b))), argnums=(0, 1))(x, k)
    for a, b in zip(f32, bf16, strict=True):
        assert a.dtype == b.dtype == jnp.float32
        assert float(jnp.linalg.norm(a - b) / jnp.linalg.norm(a)) < 2e-2
    # Same parameters, poses within bfloat16's precision of the float32 model's.
    config = ModelConfig(5, "light", "context-aware", centre_points=True, dense_coordinates=True)
    batch = random_batch()
    params = pose_model(config).init(jax.random.key(3), batch)
    a = pose_model(config).estimate_pose(params, batch, 2)
    b = jax.jit(pose_model(config._replace(compute_dtype="bfloat16")).estimate_pose, static_argnums=2)(params, batch, 2)
    np.testing.assert_allclose(b.translations, a.translations, atol=1e-2)
    assert b.rotations.dtype == jnp.float32
    # Rotations of these random networks' poses agree to a few degrees (5.4 at most when
    # measured; two unrelated rotations differ by 126 degrees on average).
    angles = np.asarray(metrics.rotation_error(b.rotations, a.rotations))
    assert angles.max() < 10.0, angles
    per_point_a, per_point_b = (
        pose_model(config).estimate(params, batch),
        pose_model(config._replace(compute_dtype="bfloat16")).estimate(params, batch),
    )
    for x, y in ((per_point_a.pred_r, per_point_b.pred_r), (per_point_a.pred_c, per_point_b.pred_c)):
        assert float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(x))) < 2e-2
    with pytest.raises(ValueError, match="compute_dtype must be"):
        pose_model(config._replace(compute_dtype="float16"))
