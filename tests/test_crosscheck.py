"""The second renderer: the z-buffer rasteriser against the ray caster, and the
cross-check scenes written as a BOP split."""

import json

import numpy as np
import pytest
import trimesh

from ctxpose_jax.data import bop
from ctxpose_jax.lib3d import render
from ctxpose_jax.synth import catalogue, crosscheck, rasteriser, scenes

K = scenes.LINEMOD_K


def _posed_box():
    mesh = trimesh.creation.box((0.10, 0.08, 0.06))
    R = trimesh.transformations.rotation_matrix(0.6, [1, 2, 0.5])[:3, :3]
    return mesh, R, np.array([0.02, -0.01, 0.5])


def test_rasterised_depth_matches_the_ray_caster():
    mesh, R, t = _posed_box()
    raster = rasteriser.rasterise(mesh.vertices @ R.T + t, mesh.faces, K, 640, 480)
    # The ray caster samples pixel (c, r) at image point (c, r): half a pixel less
    # in cx, cy samples the rasteriser's (c + 0.5, r + 0.5).
    K_shifted = K.copy()
    K_shifted[:2, 2] -= 0.5
    cast = render.SceneMesh([mesh], [(R, t)]).render(np.eye(3), np.zeros(3), K_shifted, 640, 480)
    drawn, hit = raster.face >= 0, cast.instance >= 0
    assert drawn.sum() > 3000
    assert np.sum(drawn != hit) <= 0.002 * drawn.sum()
    both = drawn & hit
    np.testing.assert_allclose(raster.depth[both], cast.depth[both], atol=1e-5)


def test_nearest_triangle_wins_and_barycentrics_are_perspective_correct():
    near = np.array([[-0.05, -0.05, 0.4], [0.05, -0.05, 0.4], [0.0, 0.05, 0.6]])
    far = near * [4, 4, 1] + [0, 0, 0.3]
    vertices = np.concatenate([far, near])
    raster = rasteriser.rasterise(vertices, np.array([[0, 1, 2], [3, 4, 5]]), K, 640, 480)
    assert {0, 1} <= set(np.unique(raster.face))
    rows, cols = np.nonzero(raster.face == 1)
    b = raster.barycentric[rows, cols]
    np.testing.assert_allclose(b.sum(1), 1, atol=1e-9)
    point = b @ near
    # The interpolated 3-D point is the one the pixel centre sees at its depth.
    z = raster.depth[rows, cols]
    np.testing.assert_allclose(point[:, 2], z, atol=1e-9)
    np.testing.assert_allclose(point[:, 0], (cols + 0.5 - K[0, 2]) * z / K[0, 0], atol=1e-7)
    np.testing.assert_allclose(point[:, 1], (rows + 0.5 - K[1, 2]) * z / K[1, 1], atol=1e-7)
    assert np.all(raster.depth[rows, cols] < 0.6 + 1e-9)


def test_triangles_behind_the_camera_are_dropped_and_bad_input_is_named():
    behind = np.array([[-0.1, -0.1, -0.5], [0.1, -0.1, -0.5], [0.0, 0.1, 0.5]])
    raster = rasteriser.rasterise(behind, np.array([[0, 1, 2]]), K, 64, 48)
    assert np.all(raster.face == -1) and np.all(raster.depth == 0)
    with pytest.raises(ValueError, match=r"vertices must have shape \(V, 3\)"):
        rasteriser.rasterise(np.zeros((3, 2)), np.array([[0, 1, 2]]), K, 64, 48)
    with pytest.raises(ValueError, match="faces must be integers"):
        rasteriser.rasterise(np.zeros((3, 3)), np.array([[0.0, 1, 2]]), K, 64, 48)
    with pytest.raises(ValueError, match="faces index vertices 0..2"):
        rasteriser.rasterise(np.zeros((3, 3)), np.array([[0, 1, 3]]), K, 64, 48)
    with pytest.raises(ValueError, match=r"K must have shape \(3, 3\)"):
        rasteriser.rasterise(np.zeros((3, 3)), np.array([[0, 1, 2]]), K[:2], 64, 48)


@pytest.fixture(scope="module")
def cross_frame():
    objects = catalogue.builtin_catalogue()
    scene = crosscheck.sample_cross_scene(objects, np.random.default_rng([0, 0]))
    rng = np.random.default_rng([0, 0, 0])
    camera = crosscheck._sample_view(scene, rng)
    return objects, scene, crosscheck.render_cross_frame(scene, camera, rng)


def test_cross_frame_masks_depth_and_poses_agree(cross_frame):
    objects, scene, frame = cross_frame
    by_id = {o.obj_id: o for o in objects}
    assert frame.rgb.shape == (480, 640, 3) and frame.rgb.dtype == np.uint8
    assert 3 <= len(frame.gt) <= 6
    for g, visib, full in zip(frame.gt, frame.masks_visib, frame.masks_full, strict=True):
        assert not np.any(visib & ~full)
        rows, cols = np.nonzero(visib)
        if len(rows) < 50:
            continue
        # The GT pose puts the object's model where its mask and clean depth are.
        mesh = by_id[g["obj_id"]].mesh
        alone = rasteriser.rasterise(mesh.vertices @ g["R"].T + g["t"], mesh.faces, K, 640, 480)
        np.testing.assert_allclose(alone.depth[rows, cols], frame.clean_depth[rows, cols], atol=1e-9)
        measured = frame.depth[rows, cols].astype(float) / 1000.0
        ok = measured > 0
        assert ok.mean() > 0.5
        assert np.median(np.abs(measured[ok] - frame.clean_depth[rows, cols][ok])) < 0.005
    # The structured-light sensor leaves the projector's shadows empty.
    seen = frame.clean_depth > 0
    assert 0.001 < np.mean(frame.depth[seen] == 0) < 0.2


def test_crosscheck_split_reads_as_a_bop_dataset(tmp_path):
    out = tmp_path / "cross"
    assert crosscheck.generate_crosscheck(out, num_scenes=1, frames_per_scene=1, workers=1) == 1
    scene_dir = out / "test" / "000000"
    gt = json.loads((scene_dir / "scene_gt.json").read_text())["0"]
    ds = bop.BopDataset(out, "test", object_ids=[o["obj_id"] for o in gt], min_visib_fract=0.0)
    assert len(ds) == len(gt)
    frame, instance = ds.instance(0)
    assert frame.depth.shape == (480, 640) and instance.mask.any()
    info = json.loads((scene_dir / "scene_gt_info.json").read_text())["0"]
    assert all(0.0 <= i["visib_fract"] <= 1.0 for i in info)
    # A rerun keeps the frame; other settings in the same directory are refused.
    before = (scene_dir / "rgb" / "000000.png").stat().st_mtime_ns
    crosscheck.generate_crosscheck(out, num_scenes=1, frames_per_scene=1, workers=1)
    assert (scene_dir / "rgb" / "000000.png").stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="was generated with"):
        crosscheck.generate_crosscheck(out, num_scenes=1, frames_per_scene=1, seed=1, workers=1)
