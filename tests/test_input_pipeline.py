import itertools
import json
import shutil

import numpy as np
import pytest

from ctxpose_jax.data import bop, linemod
from ctxpose_jax.data import input_pipeline as ip
from ctxpose_jax.data.loader import Loader
from ctxpose_jax.lib3d import geometry

K = np.array([[572.4114, 0, 325.2611], [0, 573.57043, 242.04899], [0, 0, 1.0]])


def test_crop_window_at_the_image_edges():
    # Boxes end at most at row 479 and column 639 (the reference's clipping), then round up.
    assert ip.crop_window((100, 401, 50, 79)) == (400, 480, 85, 165)  # 401..479: 78 rows -> 80
    assert ip.crop_window((100, 400, 50, 80)) == (399, 479, 85, 165)  # 400..479: 79 rows -> 80
    assert ip.crop_window((561, 100, 79, 50)) == (85, 165, 560, 640)
    assert ip.crop_window((560, 100, 80, 50)) == (85, 165, 559, 639)
    assert ip.crop_window((620, 100, 19, 50)) == (85, 165, 600, 640)  # shifted back left
    assert ip.crop_window((100, 461, 50, 18)) == (440, 480, 85, 165)  # shifted back up
    assert ip.crop_window((0, 0, 41, 41)) == (0, 80, 0, 80)  # shifted back right and down
    assert ip.crop_window((-5, -3, 46, 44)) == (0, 80, 0, 80)  # starts clipped at 0
    assert ip.crop_window((10, 20, 40, 40)) == (20, 60, 10, 50)  # sizes on the list stay
    assert ip.crop_window((10, 200, 100, 30), height=240, width=320) == (195, 235, 0, 120)
    assert ip.crop_window((300, 230, 15, 9), height=240, width=320) == (200, 240, 280, 320)


def test_crop_window_follows_the_reference():
    assert ip.crop_window((100, 50, 45, 70)) == (45, 125, 82, 162)
    assert ip.crop_window((100, 50, 80, 80)) == (50, 130, 100, 180)  # on the list: unchanged
    assert ip.crop_window((600, 450, 30, 25)) == (440, 480, 595, 635)  # shifted back inside
    rmin, rmax, cmin, cmax = ip.crop_window((0, 0, 639, 479))
    assert (rmin, rmax, cmin, cmax) == (0, 480, 0, 640)


def synthetic_frame(mask_pixels=None, depth_value=0.8):
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (480, 640, 3)).astype(np.uint8)
    depth = np.full((480, 640), depth_value, np.float32)
    mask = np.zeros((480, 640), bool)
    if mask_pixels is None:
        mask[200:260, 300:380] = True
    else:
        mask.flat[mask_pixels] = True
    rows, cols = np.nonzero(mask) if mask.any() else (np.array([0]), np.array([0]))
    bbox = (
        (int(cols.min()), int(rows.min()), int(np.ptp(cols) + 1), int(np.ptp(rows) + 1)) if mask.any() else (0, 0, 0, 0)
    )
    frame = ip.Frame(rgb, depth, K, "synthetic")
    inst = ip.Instance(1, mask, bbox, np.eye(3), np.array([0.0, 0.0, 0.8]))
    return frame, inst


MODEL = np.random.default_rng(1).standard_normal((800, 3)) * 0.03


def cv2_resize(image, size):
    import cv2

    return cv2.resize(np.ascontiguousarray(image), (size, size), interpolation=cv2.INTER_LINEAR)


def crop_cells(points, window, size):
    """The cell of the ``size x size`` network crop that each point's pixel falls in (pixel centres
    scaled from the crop window ``(rmin, rmax, cmin, cmax)``)."""
    rmin, rmax, cmin, cmax = window
    u, v = np.asarray(geometry.project_points(points, K)).T
    r, c = np.round(v).astype(int) - rmin, np.round(u).astype(int) - cmin
    return np.floor((r + 0.5) * size / (rmax - rmin)).astype(int) * size + np.floor(
        (c + 0.5) * size / (cmax - cmin)
    ).astype(int)


def test_prepare_sample_geometry_and_shapes():
    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig(num_points=500, crop_size=80)
    s = ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(0))
    assert s.image.shape == (80, 80, 3) and s.points.shape == (500, 3) and s.choose.shape == (500,)
    assert s.choose.min() >= 0 and s.choose.max() < 80 * 80
    # Points are the back-projection of mask pixels at their depth.
    rmin, rmax, cmin, cmax = ip.crop_window(inst.bbox)
    u, v = np.asarray(geometry.project_points(s.points, K)).T
    assert np.all(inst.mask[np.round(v).astype(int), np.round(u).astype(int)])
    np.testing.assert_allclose(s.points[:, 2], 0.8, atol=1e-6)
    np.testing.assert_allclose(s.target, s.model_points + [0, 0, 0.8], atol=1e-6)
    # A random subset, in image order.
    flat = (np.round(v).astype(int) - rmin) * (cmax - cmin) + (np.round(u).astype(int) - cmin)
    assert np.all(np.diff(flat) > 0)


def test_fewer_points_are_repeated_cyclically_and_too_few_are_lost():
    pixels = np.ravel_multi_index((np.full(60, 240), np.arange(300, 360)), (480, 640))
    frame, inst = synthetic_frame(pixels)
    s = ip.prepare_sample(frame, inst, MODEL, 2, True, ip.PipelineConfig(), np.random.default_rng(0))
    np.testing.assert_array_equal(s.points[:60], s.points[60:120])
    assert s.obj == 2 and s.symmetric
    frame, inst = synthetic_frame(pixels[:30])
    lost = ip.prepare_sample(frame, inst, MODEL, 2, True, ip.PipelineConfig(), np.random.default_rng(0))
    assert isinstance(lost, ip.Lost) and lost.kind == "too few points" and "30 valid points" in lost.detail
    frame, inst = synthetic_frame(np.array([], int))
    assert (
        ip.prepare_sample(frame, inst, MODEL, 2, True, ip.PipelineConfig(), np.random.default_rng(0)).kind
        == "empty mask"
    )
    frame, inst = synthetic_frame()
    frame = frame._replace(depth=np.where(inst.mask, 0, frame.depth).astype(np.float32))
    assert (
        ip.prepare_sample(frame, inst, MODEL, 2, True, ip.PipelineConfig(), np.random.default_rng(0)).kind
        == "too few points"
    )


def test_normalisation_switch():
    frame, inst = synthetic_frame()
    proper = ip.prepare_sample(frame, inst, MODEL, 0, False, ip.PipelineConfig(), np.random.default_rng(0))
    ref = ip.prepare_sample(
        frame, inst, MODEL, 0, False, ip.PipelineConfig(reference_normalisation=True), np.random.default_rng(0)
    )
    assert -2.2 < proper.image.min() and proper.image.max() < 2.7
    assert ref.image.max() > 100  # mean/std applied to 0..255, as the reference
    np.testing.assert_allclose(
        ref.image * [0.229, 0.224, 0.225] + [0.485, 0.456, 0.406],
        255 * (proper.image * [0.229, 0.224, 0.225] + [0.485, 0.456, 0.406]),
        atol=1e-3,
    )


def test_augmentation_moves_cloud_and_target_together():
    frame, inst = synthetic_frame()
    plain = ip.prepare_sample(frame, inst, MODEL, 0, False, ip.PipelineConfig(), np.random.default_rng(5))
    cfg = ip.PipelineConfig(augment=True, occlusion_probability=0.0)
    aug = ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(5))
    noise = aug.t_gt - np.array([0, 0, 0.8])
    assert np.all(np.abs(noise) <= 0.03) and np.any(noise != 0)
    np.testing.assert_allclose(aug.target, aug.model_points @ aug.R_gt.T + aug.t_gt, atol=1e-6)
    np.testing.assert_allclose(aug.points[:, 2].mean(), 0.8 + noise[2], atol=1e-5)
    assert not np.allclose(aug.image, plain.image)  # colour jitter
    occluded = ip.prepare_sample(
        frame,
        inst,
        MODEL,
        0,
        False,
        ip.PipelineConfig(augment=True, occlusion_probability=1.0),
        np.random.default_rng(5),
    )
    assert isinstance(occluded, ip.Sample)


def test_bop_dataset_reads_synthetic_output(synthetic_dataset):
    ds = bop.BopDataset(synthetic_dataset, "train")
    assert len(ds) >= 8 and ds.symmetric_ids == {1, 2, 3}
    cfg = ip.PipelineConfig()
    samples = [ds.sample(i, cfg, np.random.default_rng(i)) for i in range(len(ds))]
    good = [s for s in samples if isinstance(s, ip.Sample)]
    assert len(good) >= len(ds) // 2
    for s in good[:5]:
        # The cloud lies on the GT-posed model: within 1 cm (sensor noise is a few mm).
        posed = ds.model_vertices[ds.object_ids[s.obj]] @ s.R_gt.T + s.t_gt
        assert np.median(np.asarray(geometry.nearest_neighbor_distances(s.points, posed))) < 0.01
    sym_R, sym_t = ds.symmetry_arrays(0.1)
    assert sym_R.shape[0] == len(ds.object_ids) and sym_R.shape[1] > 2
    np.testing.assert_allclose(sym_R[ds.index_of(4), 1], np.eye(3))  # padding of a non-symmetric object


def test_real_frame_clouds_lie_on_the_gt_models(lmo_path):
    """Masks rendered from the GT poses keep only what the real depth agrees with:
    the bench vise (not annotated) in front of the eggbox and the glue stays out."""
    ds = bop.BopDataset(lmo_path, "test", render_missing_masks=True)
    checked = 0
    for i in range(len(ds)):
        s = ds.sample(i, ip.PipelineConfig(), np.random.default_rng(0))
        if isinstance(s, ip.Lost):
            continue
        posed = ds.model_vertices[ds.object_ids[s.obj]] @ s.R_gt.T + s.t_gt
        distances = np.asarray(geometry.nearest_neighbor_distances(s.points, posed))
        # Before the visibility test: eggbox median 7.7 mm, 90th percentile 45 mm.
        assert np.median(distances) < 0.005 and np.percentile(distances, 90) < 0.02, ds.object_ids[s.obj]
        checked += 1
    assert checked >= 7
    with pytest.raises(FileNotFoundError, match="mask_visib"):
        bop.BopDataset(lmo_path, "test").instance(0)


def test_bad_datasets_name_the_problem(synthetic_dataset, tmp_path):
    with pytest.raises(ValueError, match="unknown object ids \\[99\\]"):
        bop.BopDataset(synthetic_dataset, "train", object_ids=[99])
    broken = tmp_path / "broken"
    shutil.copytree(synthetic_dataset, broken)
    (broken / "train/000000/rgb/000001.png").unlink()
    ds = bop.BopDataset(broken, "train")
    scene_ids = [ds.key(i) for i in range(len(ds))]
    i = scene_ids.index(next(k for k in scene_ids if k[:2] == (0, 1)))
    with pytest.raises(FileNotFoundError, match="000000/rgb/000001.png"):
        ds.instance(i)
    gt_path = broken / "train/000001/scene_gt.json"
    gt = json.loads(gt_path.read_text())
    gt["0"][0]["obj_id"] = 42
    gt_path.write_text(json.dumps(gt))
    with pytest.raises(bop.BopFormatError, match="has object 42"):
        bop.BopDataset(broken, "train")


def test_loader_is_deterministic_resumable_and_counts_lost(synthetic_dataset):
    ds = bop.BopDataset(synthetic_dataset, "train")
    cfg = ip.PipelineConfig(augment=True)
    first = ds.loader(cfg, batch_size=4, seed=3, workers=1)
    batches = list(itertools.islice(first, 3))
    assert batches[0].image.shape == (4, 80, 80, 3) and batches[0].obj.dtype == np.int32
    assert all(b.valid.all() for b in batches)
    other = ds.loader(cfg, batch_size=4, seed=3, workers=3)
    for a, b in zip(batches, itertools.islice(other, len(batches)), strict=True):
        np.testing.assert_array_equal(a.points, b.points)
    resumed = ds.loader(cfg, batch_size=4, seed=3, position=first.position, workers=2)
    fresh = ds.loader(cfg, batch_size=4, seed=3, workers=2)
    after = list(itertools.islice(fresh, 4))[3]
    np.testing.assert_array_equal(next(iter(resumed)).points, after.points)
    # Lost samples are skipped and counted.
    strict = ds.loader(cfg._replace(min_points=10**6), batch_size=2, seed=0, workers=1)
    with pytest.raises(RuntimeError, match="a whole epoch of instances is unusable"):
        next(iter(strict))
    assert strict.lost["too few points"] >= len(ds)
    with pytest.raises(ValueError, match="no instances"):
        Loader(lambda i, rng: None, 0, 2, cfg)


def test_grouped_loader_gives_one_type_per_batch_and_resumes():
    # A stand-in dataset: instance i is of group i % 3 == 0, "lost" when i % 7 == 6.
    cfg = ip.PipelineConfig(num_points=4, num_model_points=4, crop_size=8)
    groups = (np.arange(23) % 3 == 0).astype(np.int32)

    def load(i, rng):
        if i % 7 == 6:
            return ip.Lost(i % 5, "too few points")
        return ip.Sample(
            np.zeros((8, 8, 3), np.float32),
            np.full((4, 3), i, np.float32),
            np.zeros(4, np.int32),
            np.zeros((4, 3), np.float32),
            np.zeros((4, 3), np.float32),
            np.eye(3, dtype=np.float32),
            np.zeros(3, np.float32),
            i % 5,
            bool(groups[i]),
        )

    loader = Loader(load, 23, 4, cfg, seed=1, workers=2, groups=groups)
    batches = list(itertools.islice(loader, 12))
    seen = set()
    for b in batches:
        ids = b.points[b.valid, 0, 0].astype(int)
        assert len(set(groups[ids])) <= 1  # one group per batch
        assert len(set(b.symmetric)) == 1  # invalid rows take the batch's type
        seen.update(ids.tolist())
    assert loader.lost["too few points"] > 0 and not all(b.valid.all() for b in batches)
    # One epoch (ceil(8/4) + ceil(15/4) = 6 batches) visits every usable instance.
    first_epoch = set()
    for b in batches[:6]:
        first_epoch.update(b.points[b.valid, 0, 0].astype(int).tolist())
    assert first_epoch == {i for i in range(23) if i % 7 != 6}
    resumed = Loader(load, 23, 4, cfg, seed=1, position=4 * 5, workers=1, groups=groups)
    np.testing.assert_array_equal(next(iter(resumed)).points, batches[5].points)
    with pytest.raises(ValueError, match="one entry per instance"):
        Loader(load, 23, 4, cfg, groups=groups[:5])
    with pytest.raises(ValueError, match="multiple of the batch size"):
        Loader(load, 23, 4, cfg, position=3, groups=groups)


def test_stack_marks_lost_samples():
    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig()
    s = ip.prepare_sample(frame, inst, MODEL, 1, False, cfg, np.random.default_rng(0))
    batch = ip.stack_samples([s, ip.Lost(3, "empty mask")], cfg)
    np.testing.assert_array_equal(batch.valid, [True, False])
    np.testing.assert_array_equal(batch.obj, [1, 3])


def test_linemod_layout_round_trip(synthetic_dataset, tmp_path):
    counts = linemod.export_linemod(synthetic_dataset, tmp_path / "lm")
    assert sum(counts.values()) >= 8
    train = linemod.LinemodDataset(tmp_path / "lm", "train", symmetric_ids=(1, 2, 3))
    test = linemod.LinemodDataset(tmp_path / "lm", "test", symmetric_ids=(1, 2, 3))
    evaluation = linemod.LinemodDataset(tmp_path / "lm", "eval", symmetric_ids=(1, 2, 3))
    assert len(train) + len(test) == sum(counts.values()) and len(evaluation) == len(test)
    # The pose of every sequence frame is that object's GT (gt.yml lists several objects).
    bop_ds = bop.BopDataset(synthetic_dataset, "train")
    bop_poses = {
        (bop_ds.instance(i)[1].obj_id, tuple(np.round(bop_ds.instance(i)[1].t, 6))) for i in range(len(bop_ds))
    }
    for i in range(len(train)):
        _, inst = train.instance(i)
        assert (inst.obj_id, tuple(np.round(inst.t, 6))) in bop_poses
    samples = [train.sample(i, ip.PipelineConfig(), np.random.default_rng(i)) for i in range(len(train))]
    assert sum(isinstance(s, ip.Sample) for s in samples) >= len(train) // 2
    frame, inst = evaluation.instance(0)
    x, y, w, h = inst.bbox
    assert inst.mask[y : y + h, x : x + w].any()
    with pytest.raises(ValueError, match="split must be"):
        linemod.LinemodDataset(tmp_path / "lm", "val")
    with pytest.raises(FileNotFoundError, match="Linemod_preprocessed"):
        linemod.LinemodDataset(tmp_path, "train")


@pytest.fixture
def broken_copy(synthetic_dataset, tmp_path):
    """A writable copy of the synthetic dataset and the first instance of its image (0, 1)."""
    root = tmp_path / "broken"
    shutil.copytree(synthetic_dataset, root)
    return root


def _instance_of(ds, scene_id, im_id):
    return next(i for i in range(len(ds)) if ds.key(i)[:2] == (scene_id, im_id))


def _edit_json(path, edit):
    data = json.loads(path.read_text())
    edit(data)
    path.write_text(json.dumps(data))


def test_camera_without_depth_scale_is_a_format_error(broken_copy):
    _edit_json(broken_copy / "train/000000/scene_camera.json", lambda d: d["1"].pop("depth_scale"))
    with pytest.raises(bop.BopFormatError, match=r"000000/scene_camera.json: image 1 has no field 'depth_scale'"):
        bop.BopDataset(broken_copy, "train")


@pytest.mark.parametrize(
    "bad_depth,message",
    [
        (lambda d: (d // 256).astype(np.uint8), "depth must be 16-bit"),
        (lambda d: np.dstack([d, d, d]), "depth must be a one-channel image"),
        (lambda d: d[:-8], r"depth \(472, 640\) and colour image \(480, 640\) differ in size"),
    ],
)
def test_bad_depth_images_are_blamed_on_the_depth_file(broken_copy, bad_depth, message):
    import cv2

    path = broken_copy / "train/000000/depth/000001.png"
    cv2.imwrite(str(path), bad_depth(cv2.imread(str(path), cv2.IMREAD_UNCHANGED)))
    ds = bop.BopDataset(broken_copy, "train")
    with pytest.raises(ValueError, match=f"000000/depth/000001.png: {message}"):
        ds.instance(_instance_of(ds, 0, 1))


def test_corrupt_and_missing_images_say_which(broken_copy):
    (broken_copy / "train/000000/rgb/000001.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    (broken_copy / "train/000001/rgb/000000.png").unlink()
    ds = bop.BopDataset(broken_copy, "train")
    with pytest.raises(ValueError, match="000000/rgb/000001.png: corrupt or not an image"):
        ds.instance(_instance_of(ds, 0, 1))
    with pytest.raises(FileNotFoundError, match="000001/rgb/000000.png: missing image"):
        ds.instance(_instance_of(ds, 1, 0))


def test_malformed_annotation_fields_are_format_errors(broken_copy):
    info = broken_copy / "train/000000/scene_gt_info.json"
    original = info.read_text()
    _edit_json(info, lambda d: d["0"][1].pop("bbox_visib"))
    with pytest.raises(bop.BopFormatError, match="scene_gt_info.json: image 0 instance 1 has no field 'bbox_visib'"):
        bop.BopDataset(broken_copy, "train")
    info.write_text(original)
    _edit_json(info, lambda d: d["0"].pop())
    with pytest.raises(bop.BopFormatError, match="scene_gt_info.json: image 0 has .* entries, scene_gt.json"):
        bop.BopDataset(broken_copy, "train")
    info.write_text(original)
    _edit_json(broken_copy / "train/000000/scene_gt.json", lambda d: d["0"][0].update(obj_id="five"))
    with pytest.raises(bop.BopFormatError, match="image 0 instance 0 field 'obj_id' must be an integer, got 'five'"):
        bop.BopDataset(broken_copy, "train")


def test_frames_name_dataset_and_split_and_lost_samples_their_instance(synthetic_dataset):
    ds = bop.BopDataset(synthetic_dataset, "train")
    frame, _ = ds.instance(0)
    scene_id, im_id, _ = ds.key(0)
    assert frame.source == str(synthetic_dataset / "train" / f"{scene_id:06d}" / f"{im_id:06d}")
    strict = ip.PipelineConfig(min_points=10**6)
    lost = ds.sample(3, strict, np.random.default_rng(0))
    assert isinstance(lost, ip.Lost) and lost.key == ds.key(3)
    loader = ds.loader(strict, batch_size=2, seed=0, workers=1)
    with pytest.raises(RuntimeError):
        next(iter(loader))
    assert set(loader.lost_instances) == {ds.key(i) for i in range(len(ds))}
    assert set(loader.lost_instances.values()) == {"too few points"}


def test_rendered_masks_leave_out_unannotated_occluders(synthetic_dataset, tmp_path):
    """Without mask_visib/, masks are rendered from the GT poses; where the measured
    depth lies in front of the rendered object (an occluder nobody annotated), the
    pixels are not the object's."""
    import cv2

    root = tmp_path / "no_masks"
    shutil.copytree(synthetic_dataset, root)
    given = bop.BopDataset(synthetic_dataset, "train")
    i = max(range(len(given)), key=lambda j: given.instance(j)[1].mask.sum())
    scene_id, im_id, k = given.key(i)
    true_mask = given.instance(i)[1].mask
    scene = root / "train" / f"{scene_id:06d}"
    shutil.rmtree(scene / "mask_visib")
    # An occluder 5 cm in front of the object over the left half of its mask.
    depth_path = scene / "depth" / f"{im_id:06d}.png"
    depth = cv2.imread(str(depth_path), cv2.IMREAD_UNCHANGED)
    cols = np.flatnonzero(true_mask.any(0))
    occluder = np.zeros_like(true_mask)
    occluder[:, cols[0] : (cols[0] + cols[-1]) // 2] = True
    occluder &= true_mask & (depth > 0)
    depth[occluder] -= 50
    cv2.imwrite(str(depth_path), depth)
    rendered = bop.BopDataset(root, "train", render_missing_masks=True).instance(i)[1].mask
    assert occluder.sum() > 100 and not np.any(rendered & occluder)
    rest = true_mask & ~occluder
    assert (rendered & rest).sum() / (rendered | rest).sum() > 0.9


def test_each_chosen_pixel_is_the_colour_and_depth_of_its_point():
    # Colours that say where they are: red the row, green the column, blue the high bits of both.
    rows, cols = np.mgrid[0:480, 0:640]
    rgb = np.stack([rows % 256, cols % 256, (rows // 256) * 16 + cols // 256], -1).astype(np.uint8)
    depth = (0.6 + 1e-4 * rows + 2e-4 * cols).astype(np.float32)  # a different depth at every pixel
    mask = np.zeros((480, 640), bool)
    mask[203:257, 311:369] = True
    frame = ip.Frame(rgb, depth, K, "synthetic")
    instance = ip.Instance(1, mask, (311, 203, 58, 54), np.eye(3), np.array([0.0, 0.0, 0.8]))
    rmin, rmax, cmin, cmax = ip.crop_window(instance.bbox)
    size = rmax - rmin  # crop and network image the same size: the resize keeps every pixel
    assert size == cmax - cmin
    cfg = ip.PipelineConfig(num_points=300, crop_size=size)
    s = ip.prepare_sample(frame, instance, None, 0, False, cfg, np.random.default_rng(0))
    colour = np.round(
        (s.image.reshape(-1, 3)[s.choose] * ip.IMAGENET_STD + ip.IMAGENET_MEAN) * 255
    ).astype(int)  # fmt: skip
    row = colour[:, 0] + 256 * (colour[:, 2] // 16)
    col = colour[:, 1] + 256 * (colour[:, 2] % 16)
    assert np.all(mask[row, col])
    # The point of each pixel is that pixel's depth, back-projected.
    np.testing.assert_allclose(s.points[:, 2], depth[row, col], rtol=1e-6)
    np.testing.assert_allclose(s.points[:, 0], (col - K[0, 2]) * depth[row, col] / K[0, 0], atol=1e-6)
    np.testing.assert_allclose(s.points[:, 1], (row - K[1, 2]) * depth[row, col] / K[1, 1], atol=1e-6)


def test_depth_is_read_in_units_of_its_depth_scale(broken_copy, tmp_path):
    import cv2

    from ctxpose_jax.data import dataset

    values = np.array([[0, 800], [1234, 65535]], np.uint16)
    path = tmp_path / "depth.png"
    cv2.imwrite(str(path), values)
    np.testing.assert_allclose(dataset.read_depth(path, 1.0, (2, 2)), values * 1e-3, rtol=1e-6)
    np.testing.assert_allclose(dataset.read_depth(path, 0.1, (2, 2)), values * 1e-4, rtol=1e-6)
    # A BOP scene stored at 0.1 mm a unit (ten times the values) gives the same frames.
    before = bop.BopDataset(broken_copy, "train")
    first = [before.frame_instances(group)[0] for group in before.frame_groups()]
    for scene in (broken_copy / "train").iterdir():
        for png in sorted((scene / "depth").glob("*.png")):
            raw = cv2.imread(str(png), cv2.IMREAD_UNCHANGED).astype(np.float64)
            assert raw.max() * 10 < 65535
            cv2.imwrite(str(png), np.round(raw * 10).astype(np.uint16))
        _edit_json(
            scene / "scene_camera.json", lambda d: [v.update(depth_scale=v["depth_scale"] / 10) for v in d.values()]
        )
    after = bop.BopDataset(broken_copy, "train")
    second = [after.frame_instances(group)[0] for group in after.frame_groups()]
    assert len(first) == len(second) == 6 and all(f.depth.max() > 0.1 for f in first)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_allclose(b.depth, a.depth, rtol=1e-6)


def test_largest_region_bbox_is_the_biggest_8_connected_region_in_frame_coordinates():
    mask = np.zeros((48, 64), bool)
    mask[30:40, 50:60] = True  # 100 pixels
    mask[5:9, 10:14] = True  # 16 pixels, first in raster order
    mask[20, 20] = mask[21, 21] = True  # diagonal neighbours: one 8-connected region of 2
    assert ip.largest_region_bbox(mask) == (50, 30, 10, 10)
    assert ip.largest_region_bbox(np.zeros((48, 64), bool)) == (0, 0, 0, 0)
    tie = np.zeros((48, 64), bool)
    tie[40:42, 3:5] = tie[10:12, 60:62] = True  # equal areas: the one met first row by row
    assert ip.largest_region_bbox(tie) == (60, 10, 2, 2)
    assert ip.largest_region_bbox(mask[20:22, 20:22]) == (0, 0, 2, 2)
    second = np.zeros((20, 20), bool)
    second[0, 0] = second[3, 2:5] = second[18, 18] = True
    second[1:6, 10:16] = True  # the largest, the second region in raster order
    assert ip.largest_region_bbox(second) == (10, 1, 6, 5)
    assert ip.largest_region_bbox(np.pad(np.eye(6, dtype=bool), ((3, 0), (2, 0)))) == (2, 3, 6, 6)


def test_check_frame_messages_name_the_frame_and_the_values():
    frame, _ = synthetic_frame()
    ip.check_frame(frame)  # a good frame passes
    with pytest.raises(ValueError) as e:
        ip.check_frame(frame._replace(rgb=frame.rgb[..., :2]))
    assert str(e.value) == "synthetic: colour image must be (H, W, 3) uint8, got (480, 640, 2) uint8"
    with pytest.raises(ValueError, match=r"^synthetic: colour image must be .* got \(480, 640\) uint8$"):
        ip.check_frame(frame._replace(rgb=frame.rgb[..., 0]))
    with pytest.raises(ValueError, match=r"^synthetic: colour image must be .* got \(480, 640, 3\) float32$"):
        ip.check_frame(frame._replace(rgb=frame.rgb.astype(np.float32)))
    with pytest.raises(ValueError, match=r"^synthetic: depth image \(479, 640\) and colour image .* differ in size$"):
        ip.check_frame(frame._replace(depth=frame.depth[:-1]))
    with pytest.raises(ValueError) as e:
        ip.check_frame(frame._replace(depth=frame.depth[:, :-1]))
    assert str(e.value) == "synthetic: depth image (480, 639) and colour image (480, 640) differ in size"
    ip.check_frame(frame._replace(K=np.array([[0.5, 0, 320], [0, 0.5, 240], [0, 0, 1.0]])))  # small but positive
    fy_zero = np.array([[500.0, 0, 320], [0, 0, 240], [0, 0, 1]])
    fy_negative = np.array([[500.0, 0, 320], [0, -500, 240], [0, 0, 1]])
    for bad in (np.eye(4), np.diag([0.0, 1.0, 1.0]), fy_zero, fy_negative, np.diag([1.0, 1.0, np.inf]),
                np.full((3, 3), np.nan)):  # fmt: skip
        with pytest.raises(ValueError) as e:
            ip.check_frame(frame._replace(K=bad))
        assert str(e.value) == (
            f"synthetic: camera matrix K must be a finite (3, 3) with positive focal lengths, got {bad.tolist()}"
        )
    for no_depth in (np.zeros_like(frame.depth), np.full_like(frame.depth, -1.0)):
        with pytest.raises(ValueError) as e:
            ip.check_frame(frame._replace(depth=no_depth))
        assert str(e.value) == "synthetic: depth image has no valid (non-zero) measurement"
    one = np.zeros_like(frame.depth)
    one[479, 639] = 0.5
    ip.check_frame(frame._replace(depth=one))  # one measurement is enough


def test_bbox_of_counts_pixels():
    mask = np.zeros((40, 60), bool)
    assert ip.bbox_of(mask) == (0, 0, 0, 0)
    mask[7, 11] = True
    assert ip.bbox_of(mask) == (11, 7, 1, 1) and ip.largest_region_bbox(mask) == (11, 7, 1, 1)
    mask[5:9, 20:30] = True
    assert ip.bbox_of(mask) == (11, 5, 19, 4)
    mask[30:40, 50:60] = True
    assert ip.bbox_of(mask) == (11, 5, 49, 35)
    assert all(type(v) is int for v in ip.bbox_of(mask) + ip.largest_region_bbox(mask))


def test_normalise_image_values():
    image = np.array([[[0, 128, 255]]], np.uint8)
    expected = (np.array([0, 128, 255]) / 255 - ip.IMAGENET_MEAN) / ip.IMAGENET_STD
    out = ip.normalise_image(image)
    assert out.dtype == np.float32 and out.shape == (1, 1, 3)
    np.testing.assert_allclose(out[0, 0], expected, rtol=1e-6)
    reference = ip.normalise_image(image, reference=True)
    np.testing.assert_allclose(reference[0, 0], (np.array([0, 128, 255]) - ip.IMAGENET_MEAN) / ip.IMAGENET_STD)


def test_cut_occluder_boxes_part_of_the_object_in_one_colour():
    crop = np.full((60, 80, 3), 7, np.uint8)
    mask = np.zeros((60, 80), bool)
    mask[10:50, 20:60] = True  # the object: 40 x 40 pixels
    heights, widths, tops, lefts, colours_seen = [], [], [], [], []
    for seed in range(1000):
        out, out_mask = ip._cut_occluder(crop, mask, np.random.default_rng(seed))
        assert crop.max() == 7 and mask.sum() == 1600  # the inputs are left alone
        changed = np.any(out != crop, -1) | (mask & ~out_mask)
        rows, cols = np.flatnonzero(changed.any(1)), np.flatnonzero(changed.any(0))
        box = (slice(rows[0], rows[-1] + 1), slice(cols[0], cols[-1] + 1))
        assert changed[box].all()  # one box
        assert not out_mask[box].any() and np.array_equal(out_mask | changed, mask | changed)
        colours = out[box].reshape(-1, 3)
        assert (colours == colours[0]).all() and out_mask.any()
        colours_seen.append(colours[0])
        heights.append(len(rows))
        widths.append(len(cols))
        tops.append(rows[0])
        lefts.append(cols[0])
    # Sides of 0.2 to 0.5 of the object's, plus one pixel; the box reaches into the object.
    for sides in (heights, widths):
        assert min(sides) == 9 and max(sides) == 20  # int(0.2 * 40) + 1 and int(0.5 * 40 - eps) + 1
    # The box's first row (column) is uniform in [first - side // 2, end - side // 2): both ends drawn.
    for starts, sides, first, end in ((tops, heights, 10, 50), (lefts, widths, 20, 60)):
        low = [start - (first - side // 2) for start, side in zip(starts, sides, strict=True)]
        high = [(end - side // 2 - 1) - start for start, side in zip(starts, sides, strict=True)]
        assert min(low) == 0 and min(high) == 0
        assert min(h for h, side in zip(high, sides, strict=True) if side % 2) == 0
        assert min(lo for lo, side in zip(low, sides, strict=True) if side % 2) == 0
    # One colour, its channels drawn apart in 0-255, scaled by 0.6-1: a mean of 127.5 * 0.8, and few
    # channels above 0.8 * 255 (about 4 % of them; 13 % were the scale drawn in 0.6-2).
    colours_seen = np.array(colours_seen, float)
    assert 95 < colours_seen.mean() < 104 and np.mean(np.ptp(colours_seen, 1) > 0) > 0.9
    assert np.mean(colours_seen > 204) < 0.07
    empty = np.zeros_like(mask)
    same_crop, same_mask = ip._cut_occluder(crop, empty, np.random.default_rng(0))
    assert same_crop is crop and same_mask is empty


def test_cut_occluder_is_clipped_at_the_crop_edge():
    crop = np.zeros((30, 30, 3), np.uint8)
    mask = np.zeros((30, 30), bool)
    mask[0:10, 0:10] = True  # the object in the crop's corner: boxes often start above or left of it
    first_rows, first_cols = [], []
    for seed in range(50):
        _, out_mask = ip._cut_occluder(crop, mask, np.random.default_rng(seed))
        removed = mask & ~out_mask
        rows, cols = np.flatnonzero(removed.any(1)), np.flatnonzero(removed.any(0))
        assert len(rows) >= 3 and len(cols) >= 3, seed  # sides of at least 0.2 * 10 + 1 pixels, none cut away
        assert removed[rows[0] : rows[-1] + 1, cols[0] : cols[-1] + 1].all()
        first_rows.append(rows[0])
        first_cols.append(cols[0])
    assert min(first_rows) == 0 and min(first_cols) == 0  # boxes starting above or left start at the edge


def test_occlusion_is_drawn_with_its_probability():
    frame, inst = synthetic_frame()  # 4,800 mask pixels
    cfg = ip.PipelineConfig(num_points=6000, augment=True, occlusion_probability=0.5, colour_jitter=(0, 0, 0, 0))
    # More points than pixels: every chosen pixel is kept, so an occluder shows as fewer distinct points.
    distinct = [
        len(np.unique(ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(seed)).points, axis=0))
        for seed in range(40)
    ]
    occluded = sum(n < 4800 for n in distinct)
    assert 10 <= occluded <= 30
    never = ip.PipelineConfig(augment=True, occlusion_probability=0.0)
    always = ip.PipelineConfig(augment=True, occlusion_probability=1.0)
    small = synthetic_frame(np.ravel_multi_index(np.mgrid[220:230, 330:340].reshape(2, -1), (480, 640)))
    for seed in range(5):
        s = ip.prepare_sample(*small, MODEL, 0, False, never._replace(min_points=100), np.random.default_rng(seed))
        assert isinstance(s, ip.Sample)  # 100 pixels, all kept
        s = ip.prepare_sample(*small, MODEL, 0, False, always._replace(min_points=100), np.random.default_rng(seed))
        assert isinstance(s, ip.Lost) and s.kind == "too few points"


def test_prepare_sample_maps_each_pixel_into_the_resized_crop_and_draws_model_points():
    frame, inst = synthetic_frame()  # the mask: rows 200-259, columns 300-379
    rmin, rmax, cmin, cmax = ip.crop_window(inst.bbox)
    cfg = ip.PipelineConfig(num_points=500, crop_size=40, num_model_points=300)
    s = ip.prepare_sample(frame, inst, MODEL, 4, True, cfg, np.random.default_rng(3))
    np.testing.assert_array_equal(s.choose, crop_cells(s.points, (rmin, rmax, cmin, cmax), 40))
    assert s.choose.dtype == np.int32 and s.obj == 4 and s.symmetric is True
    # The image is the crop resized to 40 x 40.
    resized = cv2_resize(frame.rgb[rmin:rmax, cmin:cmax], 40)
    np.testing.assert_allclose(s.image, ip.normalise_image(resized), atol=1e-6)
    # 300 distinct model vertices (more vertices than asked: no repetition).
    assert len(np.unique(s.model_points, axis=0)) == 300
    assert all(np.any(np.all(np.isclose(MODEL, p, atol=1e-7), 1)) for p in s.model_points[:20])
    few = MODEL[:100]
    s = ip.prepare_sample(frame, inst, few, 4, True, cfg, np.random.default_rng(3))
    assert len(np.unique(s.model_points, axis=0)) <= 100 and s.model_points.shape == (300, 3)
    for field in ("image", "points", "model_points", "target", "R_gt", "t_gt"):
        assert getattr(s, field).dtype == np.float32, field
    # Without model vertices (inference) the model points and target are zeros at the pose's origin.
    s = ip.prepare_sample(frame, inst, None, 4, True, cfg, np.random.default_rng(3))
    np.testing.assert_array_equal(s.model_points, np.zeros((300, 3)))
    np.testing.assert_allclose(s.target, np.tile([0, 0, 0.8], (300, 1)), atol=1e-7)
    assert s.depth_window is None


def test_prepare_sample_lost_reasons_and_threshold():
    frame, inst = synthetic_frame()  # 4,800 mask pixels
    cfg = ip.PipelineConfig(min_points=4800)
    assert isinstance(ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(0)), ip.Sample)
    lost = ip.prepare_sample(frame, inst, MODEL, 5, False, cfg._replace(min_points=4801), np.random.default_rng(0))
    assert lost == ip.Lost(5, "too few points", "4800 valid points, fewer than 4801")
    for bbox in ((300, 200, 0, 60), (300, 200, 80, 0), (300, 200, -1, 60)):
        assert ip.prepare_sample(
            frame, inst._replace(bbox=bbox), MODEL, 5, False, cfg, np.random.default_rng(0)
        ) == ip.Lost(5, "empty mask")


def test_prepare_sample_translation_noise_setting():
    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig(augment=True, occlusion_probability=0.0, translation_noise=0.0)
    s = ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(s.t_gt, np.float32([0, 0, 0.8]))
    np.testing.assert_allclose(s.points[:, 2], 0.8, atol=1e-7)
    shifts = []
    for seed in range(30):
        s = ip.prepare_sample(
            frame, inst, MODEL, 0, False, cfg._replace(translation_noise=0.01), np.random.default_rng(seed)
        )
        shifts.append(s.t_gt - [0, 0, 0.8])
    shifts = np.array(shifts)
    assert np.abs(shifts).max() <= 0.01 and shifts.min() < -0.005 and shifts.max() > 0.005
    assert np.all(np.ptp(shifts, axis=1) > 1e-4)  # drawn per axis (float32 rounding is below 1e-7)


def test_prepare_sample_depth_window_is_the_crop_windows():
    from ctxpose_jax.lib3d.depth_fit import depth_window

    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig(fit_window=12)
    s = ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(0))
    expected = depth_window(frame.depth, inst.mask, K, ip.crop_window(inst.bbox), 12)
    for got, want in zip(s.depth_window, expected, strict=True):
        np.testing.assert_array_equal(got, want)


def test_stack_samples_fills_lost_rows_with_neutral_values():
    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig(num_points=64, num_model_points=32, crop_size=16, fit_window=8)
    a = ip.prepare_sample(frame, inst, MODEL, 1, True, cfg, np.random.default_rng(0))
    b = ip.prepare_sample(frame, inst, MODEL, 2, False, cfg, np.random.default_rng(1))
    batch = ip.stack_samples([a, ip.Lost(6, "empty mask"), b], cfg)
    for field in ip.Sample._fields[:-1]:
        got = getattr(batch, field)
        np.testing.assert_array_equal(got[0], getattr(a, field), err_msg=field)
        np.testing.assert_array_equal(got[2], getattr(b, field), err_msg=field)
    np.testing.assert_array_equal(batch.valid, [True, False, True])
    np.testing.assert_array_equal(batch.obj, [1, 6, 2])
    np.testing.assert_array_equal(batch.symmetric, [True, False, False])
    assert batch.obj.dtype == np.int32 and batch.symmetric.dtype == bool and batch.valid.dtype == bool
    shapes = {"image": (16, 16, 3), "points": (64, 3), "choose": (64,), "model_points": (32, 3), "target": (32, 3)}
    for field, shape in shapes.items():
        row = getattr(batch, field)[1]
        assert row.shape == shape and not row.any(), field
        assert row.dtype == (np.int32 if field == "choose" else np.float32), field
    np.testing.assert_array_equal(batch.R_gt[1], np.eye(3))
    np.testing.assert_array_equal(batch.t_gt[1], np.zeros(3))
    assert batch.R_gt.dtype == batch.t_gt.dtype == np.float32
    windows = batch.depth_window
    for field in windows._fields:
        np.testing.assert_array_equal(getattr(windows, field)[0], getattr(a.depth_window, field), err_msg=field)
        np.testing.assert_array_equal(getattr(windows, field)[2], getattr(b.depth_window, field), err_msg=field)
    for field in ("depth", "near", "mask", "near_mask"):
        row = getattr(windows, field)[1]
        assert row.shape == (8, 8) and row.dtype == np.float32 and not row.any(), field
    np.testing.assert_array_equal(windows.window[1], [0, 0, 1, 1])
    np.testing.assert_array_equal(windows.K[1], np.eye(3))
    assert windows.window.dtype == windows.K.dtype == np.float32
    plain = ip.PipelineConfig(num_points=64, num_model_points=32, crop_size=16)
    batch = ip.stack_samples([ip.Lost(0, "empty mask")], plain)
    assert batch.depth_window is None and batch.image.shape == (1, 16, 16, 3) and batch.obj.tolist() == [0]


def test_prepare_sample_thin_masks_small_frames_and_whole_windows():
    # A mask one column wide is an object (a box of width 1).
    pixels = np.ravel_multi_index((np.arange(200, 260), np.full(60, 330)), (480, 640))
    frame, inst = synthetic_frame(pixels)
    assert inst.bbox == (330, 200, 1, 60)
    s = ip.prepare_sample(frame, inst, MODEL, 0, False, ip.PipelineConfig(num_points=60), np.random.default_rng(0))
    assert isinstance(s, ip.Sample) and len(np.unique(s.points, axis=0)) == 60
    # A mask filling its crop window: the last row and column of the crop reach the image's last cells.
    frame, inst = synthetic_frame(np.ravel_multi_index(np.mgrid[200:280, 300:380].reshape(2, -1), (480, 640)))
    assert ip.crop_window(inst.bbox) == (200, 280, 300, 380)
    cfg = ip.PipelineConfig(num_points=6400, crop_size=40)
    s = ip.prepare_sample(frame, inst, MODEL, 0, False, cfg, np.random.default_rng(0))
    np.testing.assert_array_equal(np.sort(s.choose), np.repeat(np.arange(1600), 4))
    # A 240 x 320 frame: the window is the frame's, not a 480 x 640 one's.
    rgb = np.random.default_rng(0).integers(0, 256, (240, 320, 3)).astype(np.uint8)
    mask = np.zeros((240, 320), bool)
    mask[225:240, 300:320] = True
    small = ip.Frame(rgb, np.full((240, 320), 0.5, np.float32), K, "small")
    inst = ip.Instance(1, mask, (300, 225, 20, 15), np.eye(3), np.array([0.0, 0.0, 0.5]))
    cfg = ip.PipelineConfig(num_points=300, crop_size=40)
    s = ip.prepare_sample(small, inst, MODEL, 0, False, cfg, np.random.default_rng(0))
    rmin, rmax, cmin, cmax = ip.crop_window(inst.bbox, 240, 320)
    np.testing.assert_allclose(s.image, ip.normalise_image(cv2_resize(rgb[rmin:rmax, cmin:cmax], 40)), atol=1e-6)
    np.testing.assert_array_equal(s.choose, crop_cells(s.points, (rmin, rmax, cmin, cmax), 40))


def test_as_many_model_vertices_as_model_points_are_each_drawn_once():
    frame, inst = synthetic_frame()
    cfg = ip.PipelineConfig(num_model_points=200)
    for seed in range(3):
        s = ip.prepare_sample(frame, inst, MODEL[:200], 0, False, cfg, np.random.default_rng(seed))
        assert len(np.unique(s.model_points, axis=0)) == 200
