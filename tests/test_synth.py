import json

import cv2
import numpy as np
import pytest
import trimesh

from ctxpose_jax.data import bop, photographs
from ctxpose_jax.lib3d import geometry, render, symmetry
from ctxpose_jax.synth import appearance, catalogue, scenes, views, writer
from ctxpose_jax.synth.scenes import SceneConfig

K = scenes.LINEMOD_K


@pytest.fixture(scope="module")
def builtin():
    return catalogue.builtin_catalogue()


def test_builtin_catalogue_matches_the_spec(builtin):
    assert len(builtin) >= 8
    symmetric = [o for o in builtin if "symmetries_discrete" in o.info or "symmetries_continuous" in o.info]
    assert len(symmetric) >= 3 and len(builtin) - len(symmetric) >= 5
    assert any("symmetries_continuous" in o.info for o in symmetric)
    assert any(len(o.info.get("symmetries_discrete", [])) == 1 for o in symmetric)
    for o in builtin:
        assert 80 <= o.info["diameter"] <= 300, o.name
        assert o.mesh.visual.kind == "vertex"
        assert len(o.rest_poses) >= 1 and np.isclose(o.rest_probabilities.sum(), 1)
    names = {o.name for o in builtin}
    assert len(names) == len(builtin)


def test_symmetric_objects_look_the_same_under_their_symmetry(builtin):

    for o in builtin:
        if "symmetries_discrete" not in o.info and "symmetries_continuous" not in o.info:
            continue
        sym_R, sym_t = symmetry.symmetry_transformations(o.info, max_sym_disc_step=0.2, unit_scale=1e-3)
        rng = np.random.default_rng(0)
        pick = rng.choice(len(o.mesh.vertices), 500, replace=False)
        v, colours = o.mesh.vertices[pick], o.mesh.visual.vertex_colors[pick, :3].astype(float)
        surface, _ = trimesh.sample.sample_surface(o.mesh, 40000, seed=0)
        for R, t in zip(sym_R[1:4], sym_t[1:4], strict=True):
            moved = v @ R.T + t
            dist = np.asarray(geometry.nearest_neighbor_distances(moved, surface))
            assert np.percentile(dist, 95) < 0.003, o.name  # the shape maps onto itself
            idx = np.asarray(geometry.nearest_neighbor_indices(moved, o.mesh.vertices))
            colour_change = np.abs(o.mesh.visual.vertex_colors[idx, :3].astype(float) - colours).max(-1)
            assert np.median(colour_change) < 25, o.name  # and so do the colours


def test_bop_models_round_trip(builtin, tmp_path):
    catalogue.write_bop_models(builtin[:2], tmp_path)
    infos = bop.load_models_info(tmp_path)
    assert set(infos) == {1, 2} and infos[1].symmetric
    pts = bop.load_model_points(tmp_path, 1)
    np.testing.assert_allclose(pts.max(0), builtin[0].mesh.vertices.max(0), atol=1e-6)
    again = catalogue.load_bop_catalogue(tmp_path)
    assert again[0].mesh.visual.kind == "vertex"


def analytic_scene_depth(rows, cols):
    """Depth of a plane z = 1 m behind a sphere of radius 0.1 m at (0.05, -0.02, 0.7)."""
    d = render.pixel_rays(K, rows, cols)
    c, r = np.array([0.05, -0.02, 0.7]), 0.1
    b = d @ c
    disc = b**2 - (c @ c - r * r)
    hit = disc > 0
    t = np.where(hit, b - np.sqrt(np.where(hit, disc, 0)), np.inf)
    z_sphere = t * d[:, 2]
    normal = (t[:, None] * d - c) / r
    cos = np.abs(np.sum(normal * d, axis=1))
    return np.where(hit, z_sphere, 1.0), hit, cos


def test_rendered_depth_matches_analytic_scene():
    plane = trimesh.creation.box((3.0, 3.0, 0.01))
    sphere = trimesh.creation.icosphere(6, 0.1)
    out = render.render_depth(
        [plane, sphere], [(np.eye(3), np.array([0, 0, 1.005])), (np.eye(3), np.array([0.05, -0.02, 0.7]))], K, 640, 480
    )
    rows, cols = np.mgrid[0:480, 0:640]
    expected, on_sphere, cos = analytic_scene_depth(rows.ravel().astype(float), cols.ravel().astype(float))
    got = out.depth.ravel()
    assert np.mean((out.instance.ravel() == 1) == on_sphere) > 0.995
    # The polygonal sphere departs from the true one only where rays graze it.
    compare = ((out.instance.ravel() == 1) == on_sphere) & (~on_sphere | (cos > 0.2))
    assert compare.mean() > 0.99 and on_sphere.sum() > 1000
    assert np.abs(got[compare] - expected[compare]).max() < 0.5e-3
    # Planar faces are exact: a box in front of the plane.
    box = trimesh.creation.box((0.2, 0.2, 0.2))
    out = render.render_depth(
        [plane, box], [(np.eye(3), np.array([0, 0, 1.005])), (np.eye(3), np.array([0, 0, 0.6]))], K, 640, 480
    )
    on_box = out.instance == 1
    np.testing.assert_allclose(out.depth[on_box], 0.5, atol=1e-6)
    np.testing.assert_allclose(out.depth[out.instance == 0], 1.0, atol=1e-6)


def test_cast_shadows_fall_where_the_geometry_puts_them():
    plane, box = trimesh.creation.box((3.0, 3.0, 0.01)), trimesh.creation.box((0.1, 0.1, 0.1))
    scene = render.SceneMesh([plane, box], [(np.eye(3), np.array([0, 0, 1.005])), (np.eye(3), np.array([0, 0, 0.7]))])
    small_K = K * np.array([[0.25], [0.25], [1.0]])
    out = scene.render(np.eye(3), np.zeros(3), small_K, 160, 120)
    light = np.array([0.3, 0.0, -1.0])  # towards the light: the camera's side and +x
    lit = render.light_visibility(scene, out, np.eye(3), np.zeros(3), light)
    assert lit.shape == (120, 160) and lit.dtype == bool
    x, y, on_plane = out.point[..., 0], out.point[..., 1], out.instance == 0
    # The box (z 0.65-0.75) shades plane points (z = 1) whose ray to the light passes
    # through it: x in [-0.155, -0.025], |y| <= 0.05; the box hides x in [-0.077, 0.077].
    shadowed = on_plane & (x > -0.14) & (x < -0.04) & (np.abs(y) < 0.04)
    assert shadowed.sum() > 20 and not lit[shadowed].any()
    assert lit[on_plane & ((x > 0.0) | (np.abs(y) > 0.07))].all()
    assert lit[out.instance == 1].all() and lit[out.instance < 0].all()
    np.testing.assert_array_equal(lit, render.light_visibility(scene, out, np.eye(3), np.zeros(3), 5 * light))
    albedo = np.full((120, 160, 3), 0.5, np.float32)
    full = render.shade(out, albedo, light, 0.8, 0.2)
    dimmed = render.shade(out, albedo, light, 0.8, 0.2, lit=lit.astype(np.float32))
    np.testing.assert_array_equal(dimmed[lit], full[lit])
    np.testing.assert_allclose(dimmed[~lit], 0.5 * 0.2, atol=1e-6)  # the ambient only
    with pytest.raises(ValueError, match="lit must have the image's shape"):
        render.shade(out, albedo, light, 0.8, 0.2, lit=np.ones((60, 80), np.float32))


def test_frames_with_shadows_differ_only_in_their_shading(builtin):
    scene = scenes.sample_scene(builtin, np.random.default_rng([0, 1]), SceneConfig(appearance="randomised"))
    camera = views.sample_camera(scene, np.random.default_rng(5))
    small_K = K * np.array([[0.5], [0.5], [1.0]])
    draw = lambda shadows: views.render_frame(
        scene, camera, np.random.default_rng(7), K=small_K, width=320, height=240, noise=False, shadows=shadows
    )
    plain, shadowed = draw(False), draw(True)
    np.testing.assert_array_equal(plain.depth, shadowed.depth)
    for a, b in zip(plain.masks_visib, shadowed.masks_visib, strict=True):
        np.testing.assert_array_equal(a, b)
    assert np.all(shadowed.rgb <= plain.rgb)  # less light, never more
    assert np.mean(shadowed.rgb < plain.rgb) > 0.01


def test_sensor_model():
    plane = trimesh.creation.box((3.0, 3.0, 0.01))
    near = render.render_depth([plane], [(np.eye(3), np.array([0, 0, 0.505]))], K, 160, 120)
    far = render.render_depth([plane], [(np.eye(3), np.array([0, 0, 1.505]))], K, 160, 120)
    rng = np.random.default_rng(0)
    dn = render.sensor_depth(near, rng, holes=0).astype(float)
    df = render.sensor_depth(far, rng, holes=0).astype(float)
    assert dn.dtype == np.float64 and np.all(dn > 0)
    assert 0.5 < dn.std() < 3.0 and df.std() > 1.5 * dn.std()  # mm, noise grows with depth
    assert abs(np.median(df) - 1500) <= 1
    # A step in depth loses measurements along the edge; holes are zeros.
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    step = render.render_depth(
        [plane, box], [(np.eye(3), np.array([0, 0, 1.005])), (np.eye(3), np.array([0, 0, 0.7]))], K, 160, 120
    )
    d = render.sensor_depth(step, rng, holes=3)
    assert (d == 0).sum() > 20


def test_object_depth_is_the_object_rendered_alone_in_its_box():
    # A box turned and moved off the axis: the whole-frame render of it alone against the box-limited one.
    box = trimesh.creation.box((0.12, 0.08, 0.05))
    angle = 0.7
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]]) @ np.array(
        [[1, 0, 0], [0, np.cos(0.4), -np.sin(0.4)], [0, np.sin(0.4), np.cos(0.4)]]
    )
    tracer = render.RayTracer(box)
    for t in (np.array([0.08, -0.05, 0.6]), np.array([-0.3, 0.2, 0.5])):  # the second partly outside the image
        full = render.render_depth([box], [(R, t)], K, 640, 480).depth
        windowed = render.object_depth(tracer, R, t, K, 640, 480)
        assert windowed.shape == (480, 640) and (full > 0).sum() > 500
        np.testing.assert_array_equal(windowed > 0, full > 0)
        np.testing.assert_allclose(windowed, full, atol=1e-6)
    behind = render.object_depth(tracer, R, np.array([0.0, 0.0, -1.0]), K, 320, 240)
    assert not behind.any()


def test_real_frame_depth_agrees_with_rendered_gt(lmo_path):
    """Our pose, camera and unit conventions are those of real BOP data."""
    objects = {o.obj_id: o for o in catalogue.load_bop_catalogue(lmo_path / "models")}
    scene = lmo_path / "test" / "000002"
    gt = bop.load_scene_gt(scene)[3]
    cam = bop.load_scene_camera(scene)[3]
    info = json.loads((scene / "scene_gt_info.json").read_text())["3"]
    out = render.render_depth(
        [objects[g["obj_id"]].mesh for g in gt], [(g["R"], g["t"]) for g in gt], cam["K"], 640, 480
    )
    real = cv2.imread(str(scene / "depth" / "000003.png"), cv2.IMREAD_UNCHANGED).astype(float) * cam["depth_scale"]
    checked = 0
    for k, g in enumerate(gt):
        if info[k]["visib_fract"] < 0.8:
            continue
        both = (out.instance == k) & (real > 0)
        median = np.median(np.abs(out.depth[both] * 1000 - real[both]))
        assert median < 10, (g["obj_id"], median)
        checked += 1
    assert checked >= 5


def small_config(**kw):
    """A one-scene generation; ``kw`` sets fields of the generation or of its scenes."""
    scene = dict(min_objects=3, max_objects=4, **{k: kw.pop(k) for k in list(kw) if k in SceneConfig._fields})
    base = {"scenes": 1, "frames_per_scene": 2, "seed": 3, "split": "train", **kw}
    return writer.GenerationConfig(**base, scene=SceneConfig(**scene))


def with_scene(config, **scene):
    """``config`` with the fields ``scene`` of its scenes replaced."""
    return config._replace(scene=config.scene._replace(**scene))


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth")
    writer.generate(out, small_config(), workers=1, progress=False)
    return out


def test_output_is_bop_and_consistent(generated):
    scene = generated / "train" / "000000"
    gt = bop.load_scene_gt(scene)
    cams = bop.load_scene_camera(scene)
    info = json.loads((scene / "scene_gt_info.json").read_text())
    infos = bop.load_models_info(generated / "models")
    assert set(gt) == {0, 1} and len(gt[0]) >= 3
    for im, instances in gt.items():
        depth = cv2.imread(str(scene / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        rgb = cv2.imread(str(scene / "rgb" / f"{im:06d}.png"))
        assert depth.dtype == np.uint16 and depth.shape == (480, 640) and rgb.shape == (480, 640, 3)
        for k, inst in enumerate(instances):
            assert inst["obj_id"] in infos
            full = cv2.imread(str(scene / "mask" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            visib = cv2.imread(str(scene / "mask_visib" / f"{im:06d}_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
            entry = info[str(im)][k]
            # The whole silhouette counts, the part outside the image included.
            assert entry["px_count_all"] >= full.sum() and entry["px_count_visib"] == visib.sum()
            assert entry["px_count_valid"] == (full & (depth > 0)).sum()
            assert not np.any(visib & ~full)
            if visib.any():
                rows, cols = np.flatnonzero(visib.any(1)), np.flatnonzero(visib.any(0))
                # BOP's misc.calc_2d_bbox: the width is x_max - x_min.
                assert entry["bbox_visib"] == [cols[0], rows[0], cols[-1] - cols[0], rows[-1] - rows[0]]
            x, y, w, h = entry["bbox_obj"]
            if full.any() and 0 <= x and x + w < 640 and 0 <= y and y + h < 480:
                rows, cols = np.flatnonzero(full.any(1)), np.flatnonzero(full.any(0))
                assert entry["px_count_all"] == full.sum()
                assert entry["bbox_obj"] == [cols[0], rows[0], cols[-1] - cols[0], rows[-1] - rows[0]]
                # Model vertices under the stored pose fall inside the stored full mask.
                pts = bop.load_model_points(generated / "models", inst["obj_id"])
                uv = np.asarray(geometry.project_points(pts @ inst["R"].T + inst["t"], cams[im]["K"]))
                c, r = np.round(uv[:, 0]).astype(int), np.round(uv[:, 1]).astype(int)
                inside = (c >= 0) & (c < 640) & (r >= 0) & (r < 480)
                # Silhouette vertices fall on the boundary between covered and
                # uncovered pixel centres: within one pixel of the mask.
                grown = cv2.dilate(full.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
                assert grown[r[inside], c[inside]].mean() >= 0.99
            assert np.isclose(entry["visib_fract"], visib.sum() / max(entry["px_count_all"], 1))


def test_objects_cut_by_the_image_border_keep_their_whole_silhouette():
    """As BOP's calc_gt_info.py: px_count_all and bbox_obj come from a canvas three
    times the image size, so a mostly truncated object gets a small visib_fract."""
    objects = catalogue.load_catalogue("builtin")
    rng = np.random.default_rng(5)
    scene = scenes.sample_scene(objects, rng, SceneConfig(min_objects=1, max_objects=1))
    camera = views.sample_camera(scene, np.random.default_rng(6))
    K = scenes.LINEMOD_K
    centred = views.render_frame(scene, camera, np.random.default_rng(7), K=K, noise=False)
    entry = views.gt_info(centred)[0]
    x, y, w, h = entry["bbox_obj"]
    assert entry["visib_fract"] > 0 and 0 <= x and x + w < 640
    # Shift the principal point by a whole number of pixels so that all but the
    # right-most few columns of the object leave the image on the left.
    shift = x + w - 3
    K_shifted = K.copy()
    K_shifted[0, 2] -= shift
    cut = views.render_frame(scene, camera, np.random.default_rng(7), K=K_shifted, noise=False)
    cut_entry = views.gt_info(cut)[0]
    assert cut_entry["px_count_all"] == entry["px_count_all"]
    assert cut_entry["bbox_obj"] == [x - shift, y, w, h] and cut_entry["bbox_obj"][0] < 0
    assert 0 < cut_entry["px_count_visib"] < 0.1 * entry["px_count_visib"]
    assert cut_entry["visib_fract"] < 0.1 * entry["visib_fract"]


def test_generation_is_deterministic_and_resumable(generated, tmp_path):
    result = writer.generate(tmp_path, small_config(), workers=1, progress=False)
    assert result == {"rendered": 2, "kept": 0}
    for name in ("rgb/000001.png", "depth/000000.png", "scene_gt.json", "scene_gt_info.json"):
        assert (tmp_path / "train/000000" / name).read_bytes() == (generated / "train/000000" / name).read_bytes()
    # Interrupted run: frame 1 lost its annotations (the last file written).
    (tmp_path / "train/000000/.frames/000001.json").unlink()
    (tmp_path / "train/000000/rgb/000001.png").unlink()
    assert writer.generate(tmp_path, small_config(), workers=1, progress=False) == {"rendered": 1, "kept": 1}
    assert (tmp_path / "train/000000/rgb/000001.png").read_bytes() == (
        generated / "train/000000/rgb/000001.png"
    ).read_bytes()
    with pytest.raises(ValueError, match="other settings"):
        writer.generate(tmp_path, small_config(seed=4), workers=1, progress=False)


@pytest.mark.slow
def test_cli_with_two_workers(tmp_path):
    import subprocess
    import sys

    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "ctxpose_jax.cli.synth",
            "--scenes",
            "2",
            "--frames-per-scene",
            "1",
            "--out",
            str(tmp_path),
            "--width",
            "320",
            "--height",
            "240",
            "--workers",
            "2",
        ],
        capture_output=True,
        timeout=600,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert "2 frames rendered" in run.stdout
    assert (tmp_path / "train/000001/scene_gt_info.json").is_file()


def test_fallback_without_embree_gives_the_same_depth(monkeypatch):
    pytest.importorskip("rtree", reason="trimesh's own intersector needs rtree")
    plane = trimesh.creation.box((3.0, 3.0, 0.01))
    sphere = trimesh.creation.icosphere(3, 0.1)
    poses = [(np.eye(3), np.array([0, 0, 1.005])), (np.eye(3), np.array([0.05, -0.02, 0.7]))]
    small_K = K * np.array([[0.125], [0.125], [1.0]])
    with_embree = render.render_depth([plane, sphere], poses, small_K, 80, 60)
    monkeypatch.setattr(render, "HAS_EMBREE", False)
    without = render.render_depth([plane, sphere], poses, small_K, 80, 60)
    same = with_embree.instance == without.instance
    assert same.mean() > 0.99
    np.testing.assert_allclose(with_embree.depth[same], without.depth[same], atol=1e-5)


def test_appearance_textures_repeat_and_look_ups_take_any_number_of_points():
    rng = np.random.default_rng(0)
    picture = appearance.dead_leaves(rng, 128)
    assert picture.shape == (128, 128, 3) and picture.dtype == np.float32
    assert 0.0 <= picture.min() and picture.max() <= 1.0 and picture.std() > 0.05
    np.testing.assert_array_equal(picture, appearance.dead_leaves(np.random.default_rng(0), 128))
    table = appearance.table_texture(rng)
    xy = np.random.default_rng(1).uniform(-2, 2, (40000, 2))  # more points than OpenCV's map side
    albedo = appearance.look_up(table, xy)
    assert albedo.shape == (40000, 3)
    np.testing.assert_allclose(albedo, appearance.look_up(table, xy + table.extent), atol=2e-3)
    wrapped = appearance.look_up_wrapped(appearance.distractor_texture(rng), np.zeros((0, 3)))
    assert wrapped.shape == (0, 3)
    image = appearance.camera_effects(np.full((48, 64, 3), 0.5, np.float32), rng)
    assert image.shape == (48, 64, 3) and image.dtype == np.uint8


def test_randomised_appearance_generates_consistent_deterministic_frames(tmp_path):
    config = small_config(frames_per_scene=1, appearance="randomised")
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    writer.generate(tmp_path / "b", config, workers=1, progress=False)
    scene_a, scene_b = tmp_path / "a" / "train" / "000000", tmp_path / "b" / "train" / "000000"
    rgb = cv2.imread(str(scene_a / "rgb" / "000000.png"))
    np.testing.assert_array_equal(rgb, cv2.imread(str(scene_b / "rgb" / "000000.png")))
    info = json.loads((scene_a / "scene_gt_info.json").read_text())["0"]
    for k, entry in enumerate(info):
        visib = cv2.imread(str(scene_a / "mask_visib" / f"000000_{k:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
        assert entry["px_count_visib"] == visib.sum()
    with pytest.raises(ValueError, match="appearance"):
        writer.generate(tmp_path / "a", small_config(frames_per_scene=1), workers=1, progress=False)
    with pytest.raises(ValueError, match="appearance must be one of"):
        writer.generate(tmp_path / "c", small_config(appearance="photographic"), workers=1, progress=False)


def test_object_coloured_distractors_wear_the_objects_colours():
    vertex_colours = np.zeros((50, 4), np.uint8)
    vertex_colours[:25, :3], vertex_colours[25:, :3] = (230, 200, 20), (20, 40, 200)  # yellow, blue
    palette = appearance.object_palette(vertex_colours, np.random.default_rng(0), 64)
    assert palette.shape == (64, 3) and palette.dtype == np.float32
    picture = appearance.dead_leaves(np.random.default_rng(1), 128, palette=palette)
    nearest = np.min(np.linalg.norm(picture.reshape(-1, 1, 3) - np.unique(palette, axis=0)[None], axis=-1), axis=1)
    # Brightness jittered by up to 15 %, antialiased edges: most pixels near a palette colour.
    assert np.median(nearest) < 0.2 and np.mean(nearest < 0.3) > 0.9
    anything = appearance.dead_leaves(np.random.default_rng(1), 128)
    assert np.mean(np.min(np.linalg.norm(anything.reshape(-1, 1, 3) - palette[None], axis=-1), axis=1) < 0.3) < 0.2
    texture = appearance.object_coloured_texture(np.random.default_rng(2), palette)
    assert texture.image.ndim == 3 and texture.image.shape[-1] == 3
    with pytest.raises(ValueError, match=r"palette must have shape \(N, 3\)"):
        appearance.dead_leaves(np.random.default_rng(0), 32, palette=np.zeros((4, 2)))
    with pytest.raises(ValueError, match="vertex_colours"):
        appearance.object_palette(np.zeros((0, 4), np.uint8), np.random.default_rng(0))


def test_object_coloured_distractors_are_a_randomised_setting_of_their_own(builtin, tmp_path):
    rng = lambda: np.random.default_rng([0, 3])
    before = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised"))
    zero = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", object_coloured_distractors=0.0))
    for a, b in zip(before.distractor_textures, zero.distractor_textures, strict=True):  # 0 draws the scenes of before
        np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(before.table.image, zero.table.image)
    coloured = scenes.sample_scene(
        builtin, rng(), SceneConfig(appearance="randomised", object_coloured_distractors=1.0)
    )
    assert len(coloured.distractor_textures) == len(before.distractor_textures)
    with pytest.raises(ValueError, match="object_coloured_distractors needs the randomised appearance"):
        scenes.sample_scene(builtin, rng(), SceneConfig(object_coloured_distractors=0.5))
    with pytest.raises(ValueError, match="probability"):
        scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", object_coloured_distractors=1.5))
    config = small_config(frames_per_scene=1, appearance="randomised", object_coloured_distractors=0.5)
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    with pytest.raises(ValueError, match="object_coloured_distractors"):
        writer.generate(tmp_path / "a", with_scene(config, object_coloured_distractors=0.0), workers=1, progress=False)


def test_directories_written_before_the_appearance_setting_read_as_plain(generated):
    settings = generated / ".synth_settings.json"
    saved = json.loads(settings.read_text())
    legacy = {k: v for k, v in saved.items() if k != "appearance"}
    try:
        settings.write_text(json.dumps(legacy))
        assert writer.generate(generated, small_config(), workers=1, progress=False)["rendered"] == 0
    finally:
        settings.write_text(json.dumps(saved))


def test_photograph_textures_are_crops_of_the_shipped_pictures():
    pictures = photographs.load_photographs()
    assert len(pictures) == len(photographs.PHOTOGRAPHS)
    assert all(p.ndim == 3 and p.shape[2] == 3 and p.dtype == np.float32 and min(p.shape[:2]) >= 128 for p in pictures)
    crop = photographs.photograph(np.random.default_rng(4), 96)
    assert crop.shape == (96, 96, 3) and crop.dtype == np.float32
    assert 0.0 <= crop.min() and crop.max() <= 1.0 and crop.std() > 0.02
    np.testing.assert_array_equal(crop, photographs.photograph(np.random.default_rng(4), 96))
    assert not np.array_equal(crop, photographs.photograph(np.random.default_rng(5), 96))
    # Probability 0 draws the procedural pictures of before the option, 1 a photograph.
    procedural = appearance.dead_leaves(np.random.default_rng(6), 64)
    np.testing.assert_array_equal(appearance.background_picture(np.random.default_rng(6), 64), procedural)
    rng = np.random.default_rng(6)
    rng.uniform()
    np.testing.assert_array_equal(
        appearance.background_picture(np.random.default_rng(6), 64, photographs=1.0), photographs.photograph(rng, 64)
    )


def test_photographs_without_scikit_image_name_the_extra(monkeypatch):
    import sys

    photographs.load_photographs.cache_clear()
    monkeypatch.setitem(sys.modules, "skimage", None)  # the import fails as if it were not installed
    try:
        with pytest.raises(ModuleNotFoundError, match=r"scikit-image.*ctxpose-jax\[photos\]"):
            photographs.load_photographs()
    finally:
        photographs.load_photographs.cache_clear()


def test_photographs_are_a_randomised_setting_of_their_own(builtin, tmp_path):
    rng = lambda: np.random.default_rng([0, 3])
    before = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised"))
    zero = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", photographs=0.0))
    for a, b in zip(before.distractor_textures, zero.distractor_textures, strict=True):
        np.testing.assert_array_equal(a.image, b.image)
    np.testing.assert_array_equal(before.table.image, zero.table.image)
    photo = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", photographs=1.0))
    assert photo.photographs == 1.0 and len(photo.distractor_textures) == len(before.distractor_textures)
    assert any(
        a.image.shape == b.image.shape and not np.array_equal(a.image, b.image)
        for a, b in zip(before.distractor_textures, photo.distractor_textures, strict=True)
    )
    with pytest.raises(ValueError, match="photographs needs the randomised appearance"):
        scenes.sample_scene(builtin, rng(), SceneConfig(photographs=0.5))
    with pytest.raises(ValueError, match="probability"):
        scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", photographs=-0.1))
    config = small_config(frames_per_scene=1, appearance="randomised", photographs=1.0)
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    rgb = cv2.imread(str(writer.frame_dir(tmp_path / "a", config, 0) / "rgb" / "000000.png"))
    assert rgb.shape == (config.scene.height, config.scene.width, 3)
    with pytest.raises(ValueError, match="photographs"):
        writer.generate(tmp_path / "a", with_scene(config, photographs=0.0), workers=1, progress=False)


def test_objects_per_scene_reach_the_generator_and_are_checked(builtin, monkeypatch):
    rng = lambda: np.random.default_rng([0, 5])
    every = len(builtin)
    crowded = scenes.sample_scene(builtin, rng(), SceneConfig(min_objects=every, max_objects=every))
    assert sorted(p.obj_id for p in crowded.objects) == sorted(o.obj_id for o in builtin)
    for low, high in [(0, 2), (4, 3)]:
        with pytest.raises(ValueError, match="min_objects <= max_objects"):
            scenes.sample_scene(builtin, rng(), SceneConfig(min_objects=low, max_objects=high))
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training import datasets

    seen = []
    monkeypatch.setattr(writer, "generate", lambda out, gen, progress=True: seen.append(gen))
    config = config_lib.parse_override(config_lib.TrainConfig(), "data.scene.min_objects=6")
    datasets.generate_synthetic(config_lib.parse_override(config, "data.scene.max_objects=8").data)
    assert [(g.scene.min_objects, g.scene.max_objects) for g in seen] == [(6, 8)] * 3


def _median_saturation(image: np.ndarray) -> float:
    hsv = cv2.cvtColor(np.round(np.clip(image, 0, 1) * 255).astype(np.uint8), cv2.COLOR_RGB2HSV)
    return float(np.median(hsv[..., 1]))


def test_clutter_saturation_bounds_the_clutter_colours_and_leaves_the_rest(builtin, monkeypatch, tmp_path):
    with_saturation = lambda s: {} if s is None else {"saturation": s}
    for draw in [
        lambda rng, s: appearance.table_texture(rng, **with_saturation(s)).image,
        lambda rng, s: appearance.distractor_texture(rng, **with_saturation(s)).image,
        lambda rng, s: appearance.background_picture(rng, 128, **with_saturation(s)),
    ]:
        for seed in range(3):  # 1 draws exactly the pictures of the default (before the option)
            np.testing.assert_array_equal(
                draw(np.random.default_rng(seed), 1.0), draw(np.random.default_rng(seed), None)
            )
        full = np.median([_median_saturation(draw(np.random.default_rng(s), 1.0)) for s in range(12)])
        grey = np.median([_median_saturation(draw(np.random.default_rng(s), 0.3)) for s in range(12)])
        assert grey < 0.6 * full and grey <= 0.3 * 255 + 8  # grain and blending may add a little
        assert _median_saturation(draw(np.random.default_rng(0), 0.0)) <= 8
    rng = lambda: np.random.default_rng([0, 3])
    before = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised"))
    same = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", clutter_saturation=1.0))
    np.testing.assert_array_equal(before.table.image, same.table.image)
    grey = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", clutter_saturation=0.2))
    assert grey.saturation == 0.2 and len(grey.distractor_textures) == len(before.distractor_textures)
    assert [(p.obj_id, p.t.tolist()) for p in grey.objects] == [(p.obj_id, p.t.tolist()) for p in before.objects]
    paint = lambda scene: np.mean([_median_saturation(t.image) for t in scene.distractor_textures])
    assert paint(grey) < 0.6 * paint(before)
    with pytest.raises(ValueError, match="needs the randomised appearance"):
        scenes.sample_scene(builtin, rng(), SceneConfig(clutter_saturation=0.5))
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match="saturation must be in"):
            scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", clutter_saturation=bad))
    config = small_config(frames_per_scene=1, appearance="randomised", clutter_saturation=0.3)
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    with pytest.raises(ValueError, match="clutter_saturation"):
        writer.generate(tmp_path / "a", with_scene(config, clutter_saturation=1.0), workers=1, progress=False)
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training import datasets

    seen = []
    monkeypatch.setattr(writer, "generate", lambda out, gen, progress=True: seen.append(gen))
    override = "data.scene.clutter_saturation=0.45"
    datasets.generate_synthetic(config_lib.parse_override(config_lib.TrainConfig(), override).data)
    assert [g.scene.clutter_saturation for g in seen] == [0.45] * 3


def test_upright_stands_objects_on_their_models_z_axis_and_zero_draws_the_scenes_of_before(
    builtin, monkeypatch, tmp_path
):
    rng = lambda seed=3: np.random.default_rng([0, seed])
    poses = lambda scene: [(p.obj_id, p.R.tolist(), p.t.tolist()) for p in scene.objects]
    assert poses(scenes.sample_scene(builtin, rng(), SceneConfig(upright=0.0))) == poses(
        scenes.sample_scene(builtin, rng())
    )
    for appearance_name in scenes.APPEARANCES:
        standing = scenes.sample_scene(builtin, rng(), SceneConfig(appearance=appearance_name, upright=1.0))
        for p in standing.objects:
            np.testing.assert_allclose(p.R[:, 2], [0.0, 0.0, 1.0], atol=1e-12)  # model z is world up
            assert abs((p.mesh.vertices @ p.R.T + p.t)[:, 2].min()) < 1e-9  # resting on the table

    def upright_share(probability):
        objects = [
            p for s in range(12) for p in scenes.sample_scene(builtin, rng(s), SceneConfig(upright=probability)).objects
        ]
        return np.mean([np.allclose(p.R[:, 2], [0.0, 0.0, 1.0], atol=1e-6) for p in objects])

    assert upright_share(0.0) + 0.2 < upright_share(0.5) < upright_share(1.0) == 1.0
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match="upright must be a probability"):
            scenes.sample_scene(builtin, rng(), SceneConfig(upright=bad))
    _generator_setting_reaches_the_generator_and_is_not_mixed("upright", monkeypatch, tmp_path)


def _layout(scene):
    """Everything ``sample_scene`` drew of a scene but the room: poses, meshes, textures."""
    placed = [(p.obj_id, p.R.tolist(), p.t.tolist(), p.mesh.vertices.tolist()) for p in scene.objects + scene.clutter]
    textures = [t.image.tobytes() for t in scene.distractor_textures] + [scene.table and scene.table.image.tobytes()]
    return placed, textures, scene.table_hues.tolist(), scene.background_seed


def _generator_setting_reaches_the_generator_and_is_not_mixed(setting, monkeypatch, tmp_path):
    config = small_config(frames_per_scene=1, appearance="randomised", **{setting: 0.5})
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    with pytest.raises(ValueError, match=setting):
        writer.generate(tmp_path / "a", with_scene(config, **{setting: 0.0}), workers=1, progress=False)
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.training import datasets

    seen = []
    monkeypatch.setattr(writer, "generate", lambda out, gen, progress=True: seen.append(gen))
    datasets.generate_synthetic(config_lib.parse_override(config_lib.TrainConfig(), f"data.scene.{setting}=0.5").data)
    assert [getattr(g.scene, setting) for g in seen] == [0.5] * 3


def test_compound_distractors_are_shapes_of_several_parts_and_zero_draws_the_scenes_of_before(
    builtin, monkeypatch, tmp_path
):
    rng = lambda seed=3: np.random.default_rng([0, seed])
    for appearance_name in scenes.APPEARANCES:
        default = scenes.sample_scene(builtin, rng(), SceneConfig(appearance=appearance_name))
        assert _layout(
            scenes.sample_scene(builtin, rng(), SceneConfig(appearance=appearance_name, compound_distractors=0.0))
        ) == _layout(default)
        parts = lambda scene: [p.mesh.body_count for p in scene.clutter if p.obj_id == 0]
        assert set(parts(default)) == {1}  # one primitive each
        compound = scenes.sample_scene(
            builtin, rng(), SceneConfig(appearance=appearance_name, compound_distractors=1.0)
        )
        assert min(parts(compound)) >= 2
        for p in compound.clutter[:-1]:
            low = (p.mesh.vertices @ p.R.T + p.t)[:, 2].min()
            assert abs(low) < 1e-9  # resting on the table
            assert 0.02 < np.max(p.mesh.extents) < 0.25  # LineMOD's object sizes, about
    kinds = {len(scenes._compound_distractor(np.random.default_rng(s)).vertices) for s in range(40)}
    assert len(kinds) >= 6  # the six shapes (their part counts and sections differ)
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match="compound_distractors must be a probability"):
            scenes.sample_scene(builtin, rng(), SceneConfig(compound_distractors=bad))
    _generator_setting_reaches_the_generator_and_is_not_mixed("compound_distractors", monkeypatch, tmp_path)


def test_plain_distractors_set_the_share_of_plain_paint_and_the_default_draws_the_scenes_of_before(
    builtin, monkeypatch, tmp_path
):
    rng = lambda seed=3: np.random.default_rng([0, seed])
    is_plain = lambda texture: bool(np.all(texture.image == texture.image[0, 0]))
    for seed in range(3):
        default = scenes.sample_scene(builtin, rng(seed), SceneConfig(appearance="randomised"))
        same = scenes.sample_scene(builtin, rng(seed), SceneConfig(appearance="randomised", plain_distractors=0.25))
        assert _layout(same) == _layout(default)
        every = scenes.sample_scene(builtin, rng(seed), SceneConfig(appearance="randomised", plain_distractors=1.0))
        none = scenes.sample_scene(builtin, rng(seed), SceneConfig(appearance="randomised", plain_distractors=0.0))
        assert all(map(is_plain, every.distractor_textures)) and not any(map(is_plain, none.distractor_textures))
        assert [(p.obj_id, p.t.tolist()) for p in every.objects] == [(p.obj_id, p.t.tolist()) for p in default.objects]
    randomised = lambda plain: SceneConfig(appearance="randomised", plain_distractors=plain)
    share = lambda plain: np.mean(
        [
            is_plain(t)
            for s in range(8)
            for t in scenes.sample_scene(builtin, rng(s), randomised(plain)).distractor_textures
        ]
    )
    assert share(0.25) + 0.2 < share(0.75) < 1.0
    with pytest.raises(ValueError, match="plain_distractors needs the randomised appearance"):
        scenes.sample_scene(builtin, rng(), SceneConfig(plain_distractors=0.5))
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match="plain_distractors must be a probability"):
            scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", plain_distractors=bad))
        with pytest.raises(ValueError, match="plain must be a probability"):
            appearance.distractor_texture(rng(), plain=bad)
    _generator_setting_reaches_the_generator_and_is_not_mixed("plain_distractors", monkeypatch, tmp_path)
    from ctxpose_jax import config as config_lib

    assert config_lib.DataConfig().scene == writer.GenerationConfig().scene == SceneConfig()
    assert SceneConfig().plain_distractors == appearance.PLAIN_DISTRACTORS


def test_room_puts_a_finite_table_on_a_floor_inside_walls_beyond_the_cameras(builtin, monkeypatch, tmp_path):
    rng = lambda seed=3: np.random.default_rng([0, seed])
    default = scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised"))
    assert _layout(scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", room=0.0))) == _layout(
        default
    )
    for seed in range(3):
        without = scenes.sample_scene(
            builtin, rng(seed), SceneConfig(appearance="randomised", compound_distractors=0.5)
        )
        scene = scenes.sample_scene(
            builtin, rng(seed), SceneConfig(appearance="randomised", compound_distractors=0.5, room=1.0)
        )
        assert len(scene.room) == 5 and scene.table_edge is not None  # a floor and four walls
        assert len(scene.clutter) == len(without.clutter) + 5
        placed, textures, hues, background = _layout(without)
        # the same objects, distractors and textures; only the table and what is added differ
        with_room = _layout(scene)
        assert with_room[0][: len(placed) - 1] == placed[:-1] and with_room[1:] == (textures, hues, background)
        table = scene.clutter[-6].mesh
        top = table.vertices[:, 2].max()
        assert abs(top) < 1e-9 and table.extents[0] < 3.0 and table.extents[1] < 3.0
        for p in scene.objects + scene.clutter[:-6]:
            xy = (p.mesh.vertices @ p.R.T + p.t)[:, :2]
            assert np.all(xy >= table.bounds[0, :2]) and np.all(xy <= table.bounds[1, :2])  # all on the table
        floor = scene.clutter[-5].mesh
        assert -0.8 - 1e-9 <= floor.bounds[1, 2] <= -0.65 + 1e-9 and np.isclose(floor.bounds[1, 2], table.bounds[0, 2])
        walls = np.array([w.mesh.bounds for w in scene.clutter[-4:]])
        inner_x, inner_y = walls[0, 1, 0], walls[2, 1, 1]  # the -x and -y walls' inner faces
        camera_rng = np.random.default_rng(seed)
        for _ in range(6):
            R_wc, t_wc = views.sample_camera(scene, camera_rng)
            eye = -R_wc.T @ t_wc
            assert inner_x < eye[0] < walls[1, 0, 0] and inner_y < eye[1] < walls[3, 0, 1]  # inside the room
            rendered = scene.world.render(R_wc, t_wc, K, 160, 120)
            assert np.all(rendered.instance >= 0)  # the room closes every view: no background picture
        frame = views.render_frame(scene, views.sample_camera(scene, camera_rng), camera_rng)
        assert frame.rgb.shape == (480, 640, 3) and len(frame.masks_visib) == len(scene.objects)
    # objects spread wider than any table drawn: the table is their extent, exactly
    spread = [(np.array([-1.0, 0.0]), 0.1), (np.array([1.0, 1.7]), 0.1)]
    for seed in range(5):
        table, _ = scenes._room(np.random.default_rng(seed), spread, np.zeros(3), 0.0, 1.0)
        np.testing.assert_allclose(table.bounds[:, :2], [[-1.13, -0.13], [1.13, 1.83]], atol=1e-9)
    for bad in [-0.1, 1.5]:
        with pytest.raises(ValueError, match="room must be a probability"):
            scenes.sample_scene(builtin, rng(), SceneConfig(appearance="randomised", room=bad))
    with pytest.raises(ValueError, match="randomised appearance"):
        scenes.sample_scene(builtin, rng(), SceneConfig(room=0.5))
    _generator_setting_reaches_the_generator_and_is_not_mixed("room", monkeypatch, tmp_path)


def test_generator_cli_passes_every_setting_and_defaults_to_the_generation_config(monkeypatch, tmp_path):
    from ctxpose_jax.cli import synth as cli

    seen = []
    monkeypatch.setattr(
        cli, "generate", lambda out, config, workers=None: seen.append(config) or {"rendered": 0, "kept": 0}
    )
    cli.main(["--out", str(tmp_path)])
    assert seen[-1] == writer.GenerationConfig()
    cli.main(["--out", str(tmp_path), "--appearance", "randomised", "--upright", "0.5", "--clutter-saturation", "0.4"])
    assert seen[-1] == writer.GenerationConfig(
        scene=SceneConfig(appearance="randomised", upright=0.5, clutter_saturation=0.4)
    )
    cli.main(["--out", str(tmp_path), "--appearance", "randomised", "--compound-distractors", "0.3", "--room", "0.6"])
    assert seen[-1] == writer.GenerationConfig(
        scene=SceneConfig(appearance="randomised", compound_distractors=0.3, room=0.6)
    )
    cli.main(["--out", str(tmp_path), "--appearance", "randomised", "--plain-distractors", "0.75"])
    assert seen[-1] == writer.GenerationConfig(scene=SceneConfig(appearance="randomised", plain_distractors=0.75))


def test_cameras_stay_in_the_distance_and_elevation_ranges_and_the_range_reaches_the_generator(
    builtin, monkeypatch, tmp_path
):
    scene = scenes.sample_scene(builtin, np.random.default_rng(2))
    for distance, elevation in [(scenes.CAMERA_DISTANCE, scenes.CAMERA_ELEVATION), ((0.7, 1.4), (40.0, 85.0))]:
        rng = np.random.default_rng(3)
        for _ in range(50):
            R_wc, t_wc = views.sample_camera(scene, rng, distance, elevation)
            offset = -R_wc.T @ t_wc - scene.centre
            d = np.linalg.norm(offset)
            assert distance[0] - 1e-9 <= d <= distance[1] + 1e-9
            assert elevation[0] - 1e-6 <= np.degrees(np.arcsin(offset[2] / d)) <= elevation[1] + 1e-6
            np.testing.assert_allclose(R_wc @ R_wc.T, np.eye(3), atol=1e-9)
    default, explicit = np.random.default_rng(4), np.random.default_rng(4)
    for _ in range(3):  # the defaults are the ranges of before
        a = views.sample_camera(scene, default)
        b = views.sample_camera(scene, explicit, (0.4, 1.5), (10.0, 70.0))
        np.testing.assert_array_equal(a[0], b[0])
    for distance, elevation, message in [
        ((0.0, 1.0), (10.0, 70.0), "camera distance"),
        ((1.2, 0.8), (10.0, 70.0), "camera distance"),
        ((0.4, 1.5), (10.0, 90.0), "camera elevation"),
        ((0.4, 1.5), (50.0, 40.0), "camera elevation"),
        ((0.4, 1.5, 2.0), (10.0, 70.0), "camera distance must be \\(min, max\\)"),
    ]:
        with pytest.raises(ValueError, match=message):
            views.sample_camera(scene, np.random.default_rng(0), distance, elevation)
        with pytest.raises(ValueError, match=message):
            writer.generate(
                tmp_path / "bad", small_config(camera_distance=distance, camera_elevation=elevation), workers=1
            )
    config = small_config(frames_per_scene=1, camera_distance=(0.7, 1.4), camera_elevation=(40.0, 85.0))
    writer.generate(tmp_path / "a", config, workers=1, progress=False)
    with pytest.raises(ValueError, match="camera_elevation"):
        writer.generate(tmp_path / "a", with_scene(config, camera_elevation=(10.0, 70.0)), workers=1, progress=False)
    assert writer.generate(tmp_path / "a", config, workers=1, progress=False)["rendered"] == 0
    camera = json.loads((tmp_path / "a" / "train" / "000000" / "scene_camera.json").read_text())["0"]
    writer._init_worker(config.objects)  # the frame's camera is the range's draw of its own random stream
    R_wc, t_wc = views.sample_camera(
        writer._scene(writer.MAIN, config, 0), np.random.default_rng([3, 0, 0]), (0.7, 1.4), (40.0, 85.0)
    )
    np.testing.assert_allclose(np.reshape(camera["cam_R_w2c"], (3, 3)), R_wc, atol=1e-9)
    np.testing.assert_allclose(camera["cam_t_w2c"], t_wc * 1000.0, atol=1e-6)
    from ctxpose_jax import config as config_lib
    from ctxpose_jax.cli import synth as cli
    from ctxpose_jax.training import datasets

    seen = []
    monkeypatch.setattr(writer, "generate", lambda out, gen, progress=True: seen.append(gen))
    train_config = config_lib.parse_override(config_lib.TrainConfig(), "data.scene.camera_elevation=(40.0, 85.0)")
    datasets.generate_synthetic(config_lib.parse_override(train_config, "data.scene.camera_distance=(0.7, 1.4)").data)
    assert [(g.scene.camera_distance, g.scene.camera_elevation) for g in seen] == [((0.7, 1.4), (40.0, 85.0))] * 3
    monkeypatch.setattr(cli, "generate", lambda out, gen, workers=None: seen.append(gen) or {"rendered": 0, "kept": 0})
    cli.main(["--out", str(tmp_path), "--camera-distance", "0.7", "1.4", "--camera-elevation", "40", "85"])
    assert seen[-1] == writer.GenerationConfig(
        scene=SceneConfig(camera_distance=(0.7, 1.4), camera_elevation=(40.0, 85.0))
    )
