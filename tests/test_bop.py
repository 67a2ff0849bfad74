"""The BOP reader and results file on a small hand-made dataset: units, ids, orders and messages."""

import json
import shutil

import cv2
import numpy as np
import pytest
import trimesh

from ctxpose_jax.data import bop

H, W = 48, 64
K = [100.0, 0.0, 31.0, 0.0, 101.0, 23.0, 0.0, 0.0, 1.0]  # row-major, no symmetry of its own
R_X90 = [1.0, 0.0, 0.0, 0.0, 0.0, -1.0, 0.0, 1.0, 0.0]  # 90 degrees about x, row-major
BOX_MM = {1: (40.0, 40.0, 40.0), 2: (20.0, 30.0, 50.0), 5: (10.0, 10.0, 10.0)}
MODELS_INFO = {
    "1": {"diameter": 69.28},
    "2": {"diameter": 61.64, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]},
    "5": {"diameter": 17.32, "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 10, 0, 0, 0, 1]]},
}


def write_json(path, data):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data))


def box_mask(t_mm, size_mm):
    """The image pixels a box at ``t_mm`` covers, its front face projected (K above)."""
    x, y, z = t_mm
    half = np.array(size_mm) / 2
    fx, cx, fy, cy = K[0], K[2], K[4], K[5]
    u0, u1 = ((x - half[0]) / (z - half[2])) * fx + cx, ((x + half[0]) / (z - half[2])) * fx + cx
    v0, v1 = ((y - half[1]) / (z - half[2])) * fy + cy, ((y + half[1]) / (z - half[2])) * fy + cy
    mask = np.zeros((H, W), bool)
    mask[int(np.ceil(v0)) : int(np.floor(v1)) + 1, int(np.ceil(u0)) : int(np.floor(u1)) + 1] = True
    return mask


# (scene, image): instances (obj_id, R, t mm, visib_fract); the images' ids out of order in the files.
SCENES = {
    (7, 3): [(5, R_X90, (-15.0, 5.0, 400.0), 0.9)],
    (2, 3): [(1, np.eye(3).ravel().tolist(), (10.0, -5.0, 500.0), 0.25), (2, R_X90, (-20.0, 0.0, 450.0), 0.5)],
    (2, 0): [(2, np.eye(3).ravel().tolist(), (0.0, 0.0, 600.0), 1.0)],
}


@pytest.fixture
def dataset(tmp_path):
    """A BOP dataset: three models, split ``test`` with scenes 2 (images 0 and 3) and 7 (image 3);
    depth stored in 0.1 mm units; colour images whose pixels say their image (BGR on disk)."""
    root = tmp_path / "tiny"
    write_json(root / "models/models_info.json", MODELS_INFO)
    for obj_id, size in BOX_MM.items():
        trimesh.creation.box(extents=size).export(root / f"models/obj_{obj_id:06d}.ply")
    for scene in {s for s, _ in SCENES}:
        images = sorted(i for s, i in SCENES if s == scene)[::-1]
        scene_dir = root / f"test/{scene:06d}"
        gt, cam, info = {}, {}, {}
        for im_id in images:
            entries = SCENES[scene, im_id]
            gt[str(im_id)] = [{"obj_id": o, "cam_R_m2c": R, "cam_t_m2c": list(t)} for o, R, t, _ in entries]
            cam[str(im_id)] = {"cam_K": K, "depth_scale": 0.1}
            masks = [box_mask(t, BOX_MM[o]) for o, _, t, _ in entries]
            info[str(im_id)] = [
                {"bbox_visib": [1 + k, 2, 3, 4 + im_id], "px_count_visib": int(m.sum()), "visib_fract": v}
                for k, (m, (_, _, _, v)) in enumerate(zip(masks, entries, strict=True))
            ]
            bgr = np.zeros((H, W, 3), np.uint8)
            bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10 + scene, 20 + im_id, 200  # B, G, R
            (scene_dir / "rgb").mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(scene_dir / f"rgb/{im_id:06d}.png"), bgr)
            depth = np.full((H, W), 7000 + 100 * im_id, np.uint16)  # 0.7 m + 1 cm per image id
            depth[0, 0] = 0
            (scene_dir / "depth").mkdir(exist_ok=True)
            cv2.imwrite(str(scene_dir / f"depth/{im_id:06d}.png"), depth)
            (scene_dir / "mask_visib").mkdir(exist_ok=True)
            for k, m in enumerate(masks):
                cv2.imwrite(str(scene_dir / f"mask_visib/{im_id:06d}_{k:06d}.png"), m.astype(np.uint8) * 255)
        write_json(scene_dir / "scene_gt.json", gt)
        write_json(scene_dir / "scene_camera.json", cam)
        write_json(scene_dir / "scene_gt_info.json", info)
    (root / "test/notes").mkdir()  # not a scene: ignored
    return root


def test_models_info_in_metres_with_symmetries(dataset):
    infos = bop.load_models_info(dataset / "models")
    assert sorted(infos) == [1, 2, 5] and all(infos[k].obj_id == k for k in infos)
    assert infos[1].diameter == pytest.approx(0.06928, rel=1e-12) and type(infos[1].diameter) is float
    assert [infos[k].symmetric for k in (1, 2, 5)] == [False, True, True]
    np.testing.assert_array_equal(infos[1].sym_R, np.eye(3)[None])
    np.testing.assert_array_equal(infos[5].sym_R[1], np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(infos[5].sym_t, [[0, 0, 0], [0, 0, 0.01]], atol=1e-15)
    assert len(infos[2].sym_R) == int(np.ceil(np.pi / 0.01)) and infos[2].symmetric
    assert len(bop.load_models_info(dataset / "models", max_sym_disc_step=0.1)[2].sym_R) == int(np.ceil(np.pi / 0.1))


def test_model_points_in_metres(dataset):
    points = bop.load_model_points(dataset / "models", 2)
    assert points.dtype == np.float64
    np.testing.assert_allclose(np.ptp(points, 0), [0.02, 0.03, 0.05], rtol=1e-12)
    np.testing.assert_array_equal(
        points, trimesh.load(dataset / "models/obj_000002.ply", process=False).vertices * 1e-3
    )
    with pytest.raises(bop.BopFormatError) as e:
        bop.load_model_points(dataset / "models", 3)
    assert str(e.value) == f"{dataset / 'models/obj_000003.ply'}: model file not found"
    (dataset / "models/obj_000004.ply").write_bytes(b"ply\nformat nonsense\n")
    with pytest.raises(bop.BopFormatError, match=r"obj_000004.ply: cannot read PLY \("):
        bop.load_model_points(dataset / "models", 4)


def test_json_and_field_errors_name_file_and_field(tmp_path):
    missing = tmp_path / "none.json"
    with pytest.raises(bop.BopFormatError) as e:
        bop._read_json(missing)
    assert str(e.value) == f"{missing}: file not found"
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    with pytest.raises(bop.BopFormatError, match=r"broken.json: cannot read JSON \(Expecting"):
        bop._read_json(broken)
    path = tmp_path / "f.json"
    for entry, kwargs, message in [
        ({}, {}, "f.json: image 4 has no field 'k'"),
        ([1], {}, "f.json: image 4 has no field 'k'"),
        ({"k": True}, {"integer": True}, "f.json: image 4 field 'k' must be an integer, got True"),
        ({"k": 2.0}, {"integer": True}, "f.json: image 4 field 'k' must be an integer, got 2.0"),
        ({"k": [1, 2]}, {"size": 3}, "f.json: image 4 field 'k' must be 3 finite numbers, got [1, 2]"),
        ({"k": [1, None, 2]}, {"size": 3}, "f.json: image 4 field 'k' must be 3 finite numbers, got [1, None, 2]"),
        ({"k": [1, "inf", 2]}, {"size": 3}, "f.json: image 4 field 'k' must be 3 finite numbers, got [1, 'inf', 2]"),
        ({"k": [1, "x", 2]}, {"size": 3}, "f.json: image 4 field 'k' must be 3 finite numbers, got [1, 'x', 2]"),
        ({"k": {"a": 1}}, {"size": 1}, "f.json: image 4 field 'k' must be 1 finite numbers, got {'a': 1}"),
    ]:
        with pytest.raises(bop.BopFormatError) as e:
            bop._field(entry, "k", path, "image 4", **kwargs)
        assert str(e.value) == f"{tmp_path}/{message}", entry
    assert bop._field({"k": 7}, "k", path, "x", integer=True) == 7
    value = bop._field({"k": [1, 2, 3]}, "k", path, "x", size=3)
    assert value.dtype == np.float64 and value.tolist() == [1, 2, 3]
    assert bop._field({"k": "as is"}, "k", path, "x") == "as is"


def test_cameras_and_poses_row_major_in_metres(dataset):
    scene = dataset / "test/000002"
    cameras = bop.load_scene_camera(scene)
    assert sorted(cameras) == [0, 3]
    np.testing.assert_array_equal(cameras[3]["K"], np.array(K).reshape(3, 3))
    assert cameras[3]["depth_scale"] == 0.1 and type(cameras[3]["depth_scale"]) is float
    gt = bop.load_scene_gt(scene)
    assert sorted(gt) == [0, 3] and [e["obj_id"] for e in gt[3]] == [1, 2]
    np.testing.assert_array_equal(gt[3][1]["R"], [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    np.testing.assert_allclose(gt[3][1]["t"], [-0.02, 0.0, 0.45], rtol=1e-12)
    with pytest.raises(bop.BopFormatError) as e:
        bop.gt_entries({"obj_id": 1}, "a/scene_gt.json", 9)
    assert str(e.value) == "a/scene_gt.json: image 9 must hold a list of ground-truth entries"
    with pytest.raises(bop.BopFormatError) as e:
        bop.gt_entries([{"obj_id": 1, "cam_R_m2c": R_X90}], "a/scene_gt.json", 9)
    assert str(e.value) == "a/scene_gt.json: image 9 instance 0 has no field 'cam_t_m2c'"
    info = bop.load_scene_gt_info(scene)
    assert info[3][1] == {"bbox_visib": (2, 2, 3, 7), "px_count_visib": int(box_mask((-20, 0, 450), BOX_MM[2]).sum()),
                          "visib_fract": 0.5}  # fmt: skip
    assert all(type(v) is int for v in info[3][1]["bbox_visib"]) and type(info[3][1]["px_count_visib"]) is int
    assert bop.load_scene_gt_info(dataset / "models") is None
    write_json(scene / "scene_gt_info.json", {"0": [{"bbox_visib": [0, 0, 1, 1], "visib_fract": 1.0}]})
    with pytest.raises(bop.BopFormatError) as e:
        bop.load_scene_gt_info(scene)
    assert str(e.value) == f"{scene / 'scene_gt_info.json'}: image 0 instance 0 has no field 'px_count_visib'"


def test_results_file_round_trip_in_millimetres(tmp_path):
    R = np.array(R_X90).reshape(3, 3)
    estimates = [
        bop.Estimate(2, 3, 1, 0.123456789, R, np.array([0.01, -0.005, 0.5]), 0.25),
        bop.Estimate(7, 3, 5, 1.0, np.eye(3), np.array([-0.0153, 0.005, 0.4]), -1.0),
    ]
    path = tmp_path / "out" / "results.csv"
    path.parent.mkdir()
    bop.write_results_csv(path, estimates)
    lines = path.read_text().splitlines()
    assert lines[0] == "scene_id,im_id,obj_id,score,R,t,time"
    assert lines[1] == "2,3,1,0.123457,1 0 0 0 0 -1 0 1 0,10.000000 -5.000000 500.000000,0.250000"
    assert lines[2] == "7,3,5,1,1 0 0 0 1 0 0 0 1,-15.300000 5.000000 400.000000,-1.000000"
    back = bop.load_results_csv(path)
    assert [(e.scene_id, e.im_id, e.obj_id, e.time) for e in back] == [(2, 3, 1, 0.25), (7, 3, 5, -1.0)]
    assert back[0].score == 0.123457
    np.testing.assert_array_equal(back[0].R, R)
    np.testing.assert_allclose(back[1].t, [-0.0153, 0.005, 0.4], rtol=1e-12)
    assert back[1].t.dtype == back[1].R.dtype == np.float64 and type(back[0].scene_id) is int
    for bad in (
        estimates[0]._replace(score=float("nan")),
        estimates[0]._replace(t=np.array([0, np.inf, 1.0])),
        estimates[0]._replace(R=np.full((3, 3), np.nan)),
    ):
        with pytest.raises(ValueError) as e:
            bop.write_results_csv(tmp_path / "bad.csv", [bad])
        assert str(e.value) == "estimate of object 1 in image 3: non-finite pose or score"
    assert not (tmp_path / "bad.csv").exists()


def test_results_file_errors_say_where(tmp_path):
    with pytest.raises(bop.BopFormatError) as e:
        bop.load_results_csv(tmp_path / "none.csv")
    assert str(e.value) == f"{tmp_path / 'none.csv'}: results file not found"
    path = tmp_path / "r.csv"
    path.write_text("scene_id,im_id,obj_id,R,t\n")
    with pytest.raises(bop.BopFormatError) as e:
        bop.load_results_csv(path)
    assert str(e.value) == f"{path}: missing columns ['score', 'time']"
    path.write_text("")
    with pytest.raises(bop.BopFormatError, match=r"missing columns \['scene_id', 'im_id', 'obj_id', 'score', 'R'"):
        bop.load_results_csv(path)
    good = "2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n"
    for bad_row in ("2,3,1,0.5,1 0 0 0 1 0 0 0,0 0 500,-1\n", "2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0,-1\n",
                    "2,x,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,-1\n", "2,3,1,high,1 0 0 0 1 0 0 0 1,0 0 500,-1\n",
                    "2,3,1,0.5,1 0 0 0 1 0 0 0 1,0 0 500,soon\n"):  # fmt: skip
        path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + good + bad_row)
        with pytest.raises(bop.BopFormatError, match=f"^{path}: line 3: "):
            bop.load_results_csv(path)
    path.write_text("scene_id,im_id,obj_id,score,R,t,time\n" + good)
    assert len(bop.load_results_csv(path)) == 1


def test_dataset_instances_in_scene_image_and_entry_order(dataset):
    ds = bop.BopDataset(dataset, "test")
    assert len(ds) == 4
    assert [ds.key(i) for i in range(4)] == [(2, 0, 0), (2, 3, 0), (2, 3, 1), (7, 3, 0)]
    assert [ds.frame_key(i) for i in range(4)] == [(2, 0), (2, 3), (2, 3), (7, 3)]
    assert [ds.obj_id(i) for i in range(4)] == [2, 1, 2, 5] and all(type(ds.obj_id(i)) is int for i in range(4))
    assert [ds.visib_fract(i) for i in range(4)] == [1.0, 0.25, 0.5, 0.9]
    assert ds.object_ids == [1, 2, 5] and ds.symmetric_ids == {2, 5}
    assert ds.diameters == {1: pytest.approx(0.06928), 2: pytest.approx(0.06164), 5: pytest.approx(0.01732)}
    assert ds.symmetry_info == {int(k): v for k, v in MODELS_INFO.items()}
    np.testing.assert_allclose(np.ptp(ds.model_vertices[5], 0), [0.01] * 3, rtol=1e-12)
    frame, inst = ds.instance(2)
    assert frame.source == str(dataset / "test/000002/000003")
    assert frame.rgb.dtype == np.uint8 and frame.rgb[5, 5].tolist() == [200, 23, 12]  # RGB
    assert frame.depth.dtype == np.float32 and frame.depth[0, 0] == 0
    np.testing.assert_allclose(frame.depth[1:, 1:], 0.73, rtol=1e-6)  # 7300 units of 0.1 mm
    np.testing.assert_array_equal(frame.K, np.array(K).reshape(3, 3))
    assert inst.obj_id == 2 and inst.bbox == (2, 2, 3, 7)  # scene_gt_info's visible box
    np.testing.assert_array_equal(inst.mask, box_mask((-20, 0, 450), BOX_MM[2]))
    np.testing.assert_array_equal(inst.R, np.array(R_X90).reshape(3, 3))
    np.testing.assert_allclose(inst.t, [-0.02, 0.0, 0.45], rtol=1e-12)
    assert ds.instance(3)[0].rgb[0, 0].tolist() == [200, 23, 17]


def test_dataset_selections(dataset):
    assert [bop.BopDataset(dataset, object_ids=[2]).key(i) for i in range(2)] == [(2, 0, 0), (2, 3, 1)]
    assert bop.BopDataset(dataset, object_ids=[5, 1]).object_ids == [5, 1]
    assert bop.BopDataset(dataset, symmetric_ids=[1]).symmetric_ids == {1}
    assert bop.BopDataset(dataset, symmetric_ids=[]).symmetric_ids == set()
    with pytest.raises(ValueError, match=r"unknown object ids \[4\] in .*models_info.json; available: \[1, 2, 5\]"):
        bop.BopDataset(dataset, object_ids=[1, 4])
    with pytest.raises(ValueError, match=r"unknown object ids \[5\] in symmetric_ids; available: \[1, 2\]"):
        bop.BopDataset(dataset, object_ids=[1, 2], symmetric_ids=[5])
    visible = bop.BopDataset(dataset, min_visib_fract=0.5)  # at least half visible: 0.5 kept
    assert [visible.key(i) for i in range(len(visible))] == [(2, 0, 0), (2, 3, 1), (7, 3, 0)]
    assert len(bop.BopDataset(dataset, min_visib_fract=0.95)) == 1
    three = bop.BopDataset(dataset, image_ids=[3])
    assert [three.key(i) for i in range(len(three))] == [(2, 3, 0), (2, 3, 1), (7, 3, 0)]
    assert len(bop.BopDataset(dataset, image_ids=(0,))) == 1
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset, image_ids=[0, 4, 1])
    assert str(e.value) == f"{dataset / 'test'}: no scene has images [1, 4] (image_ids)"
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset, "train")
    assert str(e.value) == f"{dataset / 'train'}: split directory not found"


def test_dataset_format_errors_name_the_file(dataset):
    scene = dataset / "test/000002"
    info = json.loads((scene / "scene_gt_info.json").read_text())
    (scene / "scene_gt_info.json").unlink()
    assert bop.BopDataset(dataset).visib_fract(0) is None
    assert bop.BopDataset(dataset).instance(1)[1].bbox == bop.bbox_of(box_mask((10, -5, 500), BOX_MM[1]))
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset, min_visib_fract=0.1)
    assert str(e.value) == f"{scene}: min_visib_fract needs scene_gt_info.json"
    info["3"].pop()
    write_json(scene / "scene_gt_info.json", info)
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset)
    assert str(e.value) == f"{scene / 'scene_gt_info.json'}: image 3 has 1 entries, scene_gt.json 2"
    assert len(bop.BopDataset(dataset, image_ids=[0])) == 1  # only the images asked for are checked
    info.pop("3")
    write_json(scene / "scene_gt_info.json", info)
    with pytest.raises(bop.BopFormatError, match="image 3 has 0 entries, scene_gt.json 2"):
        bop.BopDataset(dataset)
    (scene / "scene_gt_info.json").unlink()
    cameras = json.loads((scene / "scene_camera.json").read_text())
    cameras.pop("0")
    write_json(scene / "scene_camera.json", cameras)
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset)
    assert str(e.value) == f"{scene / 'scene_camera.json'}: no camera for image 0"
    assert len(bop.BopDataset(dataset, image_ids=[3])) == 3
    info = dict(MODELS_INFO)
    info.pop("5")
    write_json(dataset / "models/models_info.json", info)
    with pytest.raises(bop.BopFormatError) as e:
        bop.BopDataset(dataset, image_ids=[3])
    assert str(e.value) == (
        f"{dataset / 'test/000007/scene_gt.json'}: image 3 has object 5, "
        f"which {dataset / 'models/models_info.json'} does not list"
    )


def test_images_other_formats_and_missing_parts(dataset):
    scene = dataset / "test/000007"
    png = scene / "rgb/000003.png"
    cv2.imwrite(str(scene / "rgb/000003.jpg"), cv2.imread(str(png)))
    png.unlink()
    frame, _ = bop.BopDataset(dataset).instance(3)
    assert np.abs(frame.rgb[5, 5].astype(int) - [200, 23, 17]).max() <= 3  # the JPEG
    (scene / "rgb/000003.jpg").unlink()
    with pytest.raises(FileNotFoundError) as e:
        bop.BopDataset(dataset).instance(3)
    assert str(e.value) == f"{scene / 'rgb/000003.png'}: missing image"
    depth = scene / "depth/000003.png"
    cv2.imwrite(str(scene / "depth/000003.tif"), cv2.imread(str(depth), cv2.IMREAD_UNCHANGED))
    depth.unlink()
    cv2.imwrite(str(png), np.zeros((H, W, 3), np.uint8))  # a colour image again
    assert bop.BopDataset(dataset).instance(3)[0].depth[5, 5] == pytest.approx(0.73)
    shutil.rmtree(scene / "depth")
    with pytest.raises(FileNotFoundError, match="depth/000003.png: missing image"):
        bop.BopDataset(dataset).instance(3)
    optional = bop.BopDataset(dataset, depth_optional=True)
    frame, inst = optional.instance(3)
    assert frame.depth.shape == (H, W) and frame.depth.dtype == np.float32 and not frame.depth.any()
    assert optional.instance(0)[0].depth[5, 5] == pytest.approx(0.70)  # scenes with depth read it
    mask = scene / "mask_visib/000003_000000.png"
    cv2.imwrite(str(mask), np.zeros((H, W - 1), np.uint8))
    with pytest.raises(ValueError) as e:
        bop.BopDataset(dataset, depth_optional=True).instance(3)
    assert (
        str(e.value) == f"{scene}/mask_visib/000003_000000.png: mask ({H}, {W - 1}) and frame ({H}, {W}) differ in size"
    )
    shutil.rmtree(scene / "mask_visib")
    with pytest.raises(FileNotFoundError) as e:
        bop.BopDataset(dataset, depth_optional=True).instance(3)
    assert str(e.value) == (
        f"{scene / 'mask_visib'}: missing (pass render_missing_masks=True to render masks from the GT poses)"
    )


def test_rendered_masks_keep_what_the_depth_does_not_hide(dataset):
    """Scene 2, image 3 without masks: the masks rendered at the GT poses, less the pixels
    where the measured depth lies more than 15 mm in front of the rendered surface."""
    scene = dataset / "test/000002"
    given = bop.BopDataset(dataset)
    truth = [given.instance(i)[1].mask for i in (1, 2)]
    shutil.rmtree(scene / "mask_visib")
    # Box 1's front face lies at 480 mm. Measured: 470 mm on its left columns (10 mm in front: visible),
    # 460 mm on its top rows (20 mm in front: hidden), none at one pixel (visible).
    rows, cols = np.nonzero(truth[0])
    depth = np.full((H, W), 7300, np.uint16)
    depth[:, cols.min() : cols.min() + 2] = 4700
    depth[rows.min() : rows.min() + 2, :] = 4600
    depth[rows.max(), cols.max()] = 0
    cv2.imwrite(str(scene / "depth/000003.png"), depth)
    ds = bop.BopDataset(dataset, render_missing_masks=True)
    frame, inst = ds.instance(1)
    hidden = np.zeros((H, W), bool)
    hidden[rows.min() : rows.min() + 2, :] = True
    expected = truth[0] & ~hidden
    assert np.sum(inst.mask ^ expected) <= 0.1 * expected.sum() and not np.any(inst.mask & hidden)
    assert inst.mask[rows.max(), cols.max()] and inst.mask[rows.max(), cols.min()]
    assert inst.bbox == bop.bbox_of(inst.mask)  # from the rendered mask, not scene_gt_info
    other = ds.instance(2)[1].mask  # box 2, turned 90 degrees about x: 20 x 50 mm seen from the camera
    assert 0.8 < other.sum() / box_mask((-20, 0, 450), (20, 50, 30)).sum() < 1.2 and not np.any(other & inst.mask)
    mesh = ds.model_mesh(1)
    np.testing.assert_allclose(mesh.extents, [0.04] * 3, rtol=1e-12)
    assert ds.model_mesh(1) is mesh


def test_each_numeric_field_names_its_file_and_entry(dataset):
    scene = dataset / "test/000002"
    cases = [
        (dataset / "models/models_info.json", lambda d: d["2"].update(diameter=[61, 1]),
         "object 2 field 'diameter' must be 1 finite numbers, got [61, 1]"),
        (scene / "scene_camera.json", lambda d: d["3"].update(cam_K=K[:8]),
         f"image 3 field 'cam_K' must be 9 finite numbers, got {K[:8]}"),
        (scene / "scene_camera.json", lambda d: d["3"].update(depth_scale=[0.1, 0.1]),
         "image 3 field 'depth_scale' must be 1 finite numbers, got [0.1, 0.1]"),
        (scene / "scene_gt.json", lambda d: d["3"][1].update(obj_id="2"),
         "image 3 instance 1 field 'obj_id' must be an integer, got '2'"),
        (scene / "scene_gt.json", lambda d: d["3"][1].update(cam_R_m2c=R_X90 + [0]),
         f"image 3 instance 1 field 'cam_R_m2c' must be 9 finite numbers, got {R_X90 + [0]}"),
        (scene / "scene_gt.json", lambda d: d["3"][1].update(cam_t_m2c=[1, 2]),
         "image 3 instance 1 field 'cam_t_m2c' must be 3 finite numbers, got [1, 2]"),
        (scene / "scene_gt_info.json", lambda d: d["3"][1].update(bbox_visib=[1, 2, 3]),
         "image 3 instance 1 field 'bbox_visib' must be 4 finite numbers, got [1, 2, 3]"),
        (scene / "scene_gt_info.json", lambda d: d["3"][1].update(px_count_visib=[5, 6]),
         "image 3 instance 1 field 'px_count_visib' must be 1 finite numbers, got [5, 6]"),
        (scene / "scene_gt_info.json", lambda d: d["3"][1].update(visib_fract=[0.5, 1]),
         "image 3 instance 1 field 'visib_fract' must be 1 finite numbers, got [0.5, 1]"),
    ]  # fmt: skip
    for path, edit, message in cases:
        original = path.read_text()
        data = json.loads(original)
        edit(data)
        path.write_text(json.dumps(data))
        with pytest.raises(bop.BopFormatError) as e:
            bop.BopDataset(dataset)
        assert str(e.value) == f"{path}: {message}"
        path.write_text(original)
    assert len(bop.BopDataset(dataset)) == 4


def test_models_keep_the_files_vertices(tmp_path):
    """Model points are the PLY's vertices as stored (the BOP toolkit's), duplicates included:
    a mesh with a vertex per face corner is not merged."""
    box = trimesh.creation.box(extents=(10.0, 20.0, 30.0))
    corners = box.vertices[box.faces.ravel()]  # 36 vertices, each corner six times
    unmerged = trimesh.Trimesh(corners, np.arange(len(corners)).reshape(-1, 3), process=False)
    models = tmp_path / "models"
    models.mkdir()
    unmerged.export(models / "obj_000003.ply")
    points = bop.load_model_points(models, 3)
    assert points.shape == (36, 3)
    np.testing.assert_allclose(points, corners * 1e-3, rtol=1e-6)


def test_results_file_takes_column_translations_and_flat_rotations(tmp_path):
    R = np.array(R_X90).reshape(3, 3)
    flat = bop.Estimate(2, 3, 1, 0.5, R, np.array([0.01, -0.005, 0.5]), 1.0)
    column = flat._replace(R=R.ravel().tolist(), t=np.array([[0.01], [-0.005], [0.5]]))
    bop.write_results_csv(tmp_path / "a.csv", [flat])
    bop.write_results_csv(tmp_path / "b.csv", [column])
    assert (tmp_path / "a.csv").read_text() == (tmp_path / "b.csv").read_text()


def test_mask_files_of_ones_and_frames_kept_while_cached(dataset):
    scene = dataset / "test/000002"
    mask = box_mask((10, -5, 500), BOX_MM[1])
    cv2.imwrite(str(scene / "mask_visib/000003_000000.png"), mask.astype(np.uint8))  # 0 and 1, not 255
    np.testing.assert_array_equal(bop.BopDataset(dataset).instance(1)[1].mask, mask)
    # A frame is decoded once while it stays among the last `cached_frames`: an edited file is seen
    # only after the frame has left the cache.
    for cached, seen in ((1, 99), (2, 200)):
        ds = bop.BopDataset(dataset, cached_frames=cached)
        assert ds.instance(0)[0].rgb[5, 5, 0] == 200
        bgr = cv2.imread(str(scene / "rgb/000000.png"))
        bgr[..., 2] = 99
        cv2.imwrite(str(scene / "rgb/000000.png"), bgr)
        ds.instance(1)  # another frame
        assert ds.instance(0)[0].rgb[5, 5, 0] == seen
        bgr[..., 2] = 200
        cv2.imwrite(str(scene / "rgb/000000.png"), bgr)
