"""Reading RGB-D frames from files (ctxpose_jax.io.frames): cameras, masks, BOP scenes and splits
without ground truth, BOP targets; each bad file named in the error."""

import json

import cv2
import numpy as np
import pytest

from ctxpose_jax.io import frames


def _scene(root, image_ids, depth_scale=0.1, size=(12, 16)):
    """A BOP scene of ``image_ids`` with only rgb/, depth/ and scene_camera.json; image ``i`` has
    colour value ``i`` in its red channel and depth ``(i + 1) * 100`` units."""
    for sub in ("rgb", "depth"):
        (root / sub).mkdir(parents=True)
    cameras = {}
    for i in image_ids:
        rgb = np.zeros((*size, 3), np.uint8)
        rgb[..., 0] = i  # red
        cv2.imwrite(str(root / "rgb" / f"{i:06d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(root / "depth" / f"{i:06d}.png"), np.full(size, (i + 1) * 100, np.uint16))
        cameras[str(i)] = {"cam_K": [500 + i, 0, 8, 0, 500, 6, 0, 0, 1], "depth_scale": depth_scale}
    (root / "scene_camera.json").write_text(json.dumps(cameras))
    return root


def test_a_scene_frame_is_rgb_in_metres_with_its_own_camera(tmp_path):
    scene = _scene(tmp_path / "000002", [3, 10])
    assert frames.scene_image_ids(scene) == [3, 10]
    frame = frames.read_scene_frame(scene, 10)
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (12, 16, 3)
    assert (frame.rgb[..., 0] == 10).all() and (frame.rgb[..., 1:] == 0).all()  # red first, not OpenCV's BGR
    np.testing.assert_allclose(frame.depth, 1100 * 0.1e-3, rtol=1e-6)  # 1100 units of 0.1 mm
    assert frame.K[0, 0] == 510
    cv2.imwrite(str(scene / "rgb" / "000004.png"), np.zeros((12, 16, 3), np.uint8))
    with pytest.raises(ValueError, match=r"scene_camera.json: no camera for image 4"):
        frames.read_scene_frame(scene, 4)
    (scene / "rgb" / "000003.png").unlink()
    with pytest.raises(FileNotFoundError, match=r"000002/rgb/000003.png: missing image"):
        frames.read_scene_frame(scene, 3)


def test_a_split_lists_its_scenes_and_a_scene_lists_itself(tmp_path):
    first, second = _scene(tmp_path / "test" / "000001", [0]), _scene(tmp_path / "test" / "000005", [0])
    (tmp_path / "test" / "notes").mkdir()
    assert frames.scene_directories(tmp_path / "test") == [first, second]
    assert frames.scene_directories(second) == [second]
    with pytest.raises(ValueError, match="neither a BOP scene"):
        frames.scene_directories(tmp_path / "test" / "notes")


def test_depth_of_another_size_than_the_colour_is_refused_by_name(tmp_path):
    scene = _scene(tmp_path / "000002", [0])
    cv2.imwrite(str(scene / "depth" / "000000.png"), np.zeros((6, 8), np.uint16))
    with pytest.raises(ValueError, match=r"depth/000000.png"):
        frames.read_scene_frame(scene, 0)


def test_targets_group_objects_by_image_and_name_a_bad_entry(tmp_path):
    path = tmp_path / "test_targets_bop19.json"
    entries = [{"scene_id": 2, "im_id": 3, "obj_id": 5, "inst_count": 1},
               {"scene_id": 2, "im_id": 3, "obj_id": 1, "inst_count": 1},
               {"scene_id": 2, "im_id": 7, "obj_id": 9, "inst_count": 1}]  # fmt: skip
    path.write_text(json.dumps(entries))
    assert frames.read_targets(path) == {(2, 3): [5, 1], (2, 7): [9]}
    path.write_text(json.dumps([{"scene_id": 2, "im_id": 3}]))
    with pytest.raises(ValueError, match=r"test_targets_bop19.json: entry 0 needs"):
        frames.read_targets(path)


def test_read_camera_picks_the_image_of_a_scene_camera_file(tmp_path):
    cameras = {str(i): {"cam_K": [500 + i, 0, 320, 0, 510, 240, 0, 0, 1], "depth_scale": 0.1 * i} for i in (3, 7)}
    (tmp_path / "scene_camera.json").write_text(json.dumps(cameras))
    K, scale = frames.read_camera(tmp_path / "scene_camera.json", image_id=7)
    assert K[0, 0] == 507 and scale == pytest.approx(0.7)
    with pytest.raises(ValueError, match=r"scene_camera.json: holds the cameras of 2 images; give the image id"):
        frames.read_camera(tmp_path / "scene_camera.json")
    with pytest.raises(ValueError, match=r"scene_camera.json: no camera for image 5"):
        frames.read_camera(tmp_path / "scene_camera.json", image_id=5)


@pytest.mark.parametrize(
    "payload, K, scale",
    [
        ({"cam_K": [500, 0, 320, 0, 510, 240, 0, 0, 1], "depth_scale": 0.1}, [[500, 0, 320], [0, 510, 240], [0, 0, 1]],
         0.1),
        ({"K": [[500, 0, 320], [0, 510, 240], [0, 0, 1]]}, [[500, 0, 320], [0, 510, 240], [0, 0, 1]], 1.0),
        ({"fx": 500, "fy": 510, "cx": 320, "cy": 240, "depth_scale": 2}, [[500, 0, 320], [0, 510, 240], [0, 0, 1]],
         2.0),
        ({"3": {"cam_K": [500, 0, 320, 0, 510, 240, 0, 0, 1], "depth_scale": 1.0}},
         [[500, 0, 320], [0, 510, 240], [0, 0, 1]], 1.0),
    ],
    ids=["cam_K", "K", "fx_fy_cx_cy", "one_image_scene_camera"],
)  # fmt: skip
def test_read_camera_formats(tmp_path, payload, K, scale):
    (tmp_path / "camera.json").write_text(json.dumps(payload))
    got_K, got_scale = frames.read_camera(tmp_path / "camera.json")
    np.testing.assert_array_equal(got_K, K)
    assert got_scale == scale


def test_read_camera_names_the_problem(tmp_path):
    bad = tmp_path / "bad.json"
    for payload, message in (({"focal": 500}, "needs 'cam_K'"), ({"cam_K": [1, 2, 3]}, "must have 9 entries")):
        bad.write_text(json.dumps(payload))
        with pytest.raises(ValueError, match=f"{bad}: .*{message}"):
            frames.read_camera(bad)
    bad.write_text("{not json")
    with pytest.raises(ValueError, match="cannot read camera JSON"):
        frames.read_camera(bad)


def test_read_masks_from_a_label_image_per_object_files_and_a_bop_mask_visib_directory(tmp_path):
    labels = np.zeros((12, 16), np.uint8)
    labels[2:5, 3:9], labels[7:11, 10:15] = 5, 9
    cv2.imwrite(str(tmp_path / "labels.png"), labels)
    masks = frames.read_masks(tmp_path / "labels.png")
    assert sorted(masks) == [5, 9] and masks[5].sum() == 18 and masks[9].sum() == 20
    per_object = tmp_path / "frame"
    per_object.mkdir()
    for o in (5, 9):
        cv2.imwrite(str(per_object / f"mask_visib_obj_{o:06d}.png"), (labels == o).astype(np.uint8) * 255)
    by_name = frames.read_masks(per_object)
    assert sorted(by_name) == [5, 9] and all((by_name[o] == (labels == o)).all() for o in (5, 9))
    scene = tmp_path / "000002"
    (scene / "mask_visib").mkdir(parents=True)
    gt = {"4": [{"obj_id": 9, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 500]},
                {"obj_id": 5, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [0, 0, 600]}]}  # fmt: skip
    (scene / "scene_gt.json").write_text(json.dumps(gt))
    cv2.imwrite(str(scene / "mask_visib" / "000004_000000.png"), (labels == 9).astype(np.uint8) * 255)
    cv2.imwrite(str(scene / "mask_visib" / "000004_000001.png"), (labels == 5).astype(np.uint8) * 255)
    for image_id in (None, 4):
        bop_masks = frames.read_masks(scene / "mask_visib", image_id)
        assert sorted(bop_masks) == [5, 9]
        np.testing.assert_array_equal(bop_masks[9], labels == 9)
        np.testing.assert_array_equal(bop_masks[5], labels == 5)
    with pytest.raises(ValueError, match="no ground-truth entries for image 8"):
        frames.read_masks(scene / "mask_visib", 8)
    with pytest.raises(ValueError, match="label image or a directory of mask images"):
        frames.read_masks(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match=r"empty: no masks: neither BOP mask_visib files"):
        frames.read_masks(tmp_path / "empty")


def test_ground_truth_from_a_scene_gt_file_or_one_images_list_in_metres(tmp_path):
    entry = {"obj_id": 5, "cam_R_m2c": np.eye(3).ravel().tolist(), "cam_t_m2c": [10.0, -20.0, 800.0]}
    (tmp_path / "scene_gt.json").write_text(json.dumps({"3": [entry], "4": []}))
    (tmp_path / "gt.json").write_text(json.dumps([entry]))
    for path in (tmp_path / "scene_gt.json", tmp_path / "gt.json"):
        [gt] = frames.read_ground_truth(path, 3)
        assert gt["obj_id"] == 5 and gt["R"].shape == (3, 3)
        np.testing.assert_allclose(gt["t"], [0.01, -0.02, 0.8])
    with pytest.raises(ValueError, match=r"scene_gt.json: no ground truth for image 7"):
        frames.read_ground_truth(tmp_path / "scene_gt.json", 7)
    (tmp_path / "gt.json").write_text(json.dumps([{"obj_id": 5, "cam_R_m2c": [1, 0, 0]}]))
    with pytest.raises(ValueError, match=r"gt.json: image 3 instance 0 field 'cam_R_m2c' must be 9"):
        frames.read_ground_truth(tmp_path / "gt.json", 3)
