"""What every dataset offers (``data/dataset.py``): frames grouped and labelled, samples with
their object index and type, the loader's settings, symmetry arrays in metres, and the
readers of images, depth (in units of ``depth_scale`` mm) and object ids."""

import cv2
import numpy as np
import pytest

from ctxpose_jax.data import dataset, input_pipeline
from ctxpose_jax.data.input_pipeline import Frame, Instance, Lost, PipelineConfig
from ctxpose_jax.lib3d import symmetry

H, W = 24, 32
K = np.array([[300.0, 0, 16], [0, 300.0, 12], [0, 0, 1]])
HALF_TURN_Z = [-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 10, 0, 0, 0, 1]  # 180 degrees about z, then 10 mm up


def _mask(rows, cols):
    mask = np.zeros((H, W), bool)
    mask[rows, cols] = True
    return mask


class _Toy(dataset.PoseDataset):
    """Two frames: frame "a" with objects 5 (symmetric) and 7, frame "b" with object 7 and an
    object 9 whose mask is empty; instances listed a, b, a, b."""

    def __init__(self):
        self.object_ids = [7, 5, 9]
        rng = np.random.default_rng(0)
        self.model_vertices = {o: (rng.standard_normal((80, 3)) * 0.02).astype(np.float32) for o in self.object_ids}
        self.diameters = {o: 0.1 for o in self.object_ids}
        self.symmetric_ids = {5}
        self.symmetry_info = {5: {"diameter": 100.0, "symmetries_discrete": [HALF_TURN_Z]}}
        rgb = {f: np.full((H, W, 3), 40 * (k + 1), np.uint8) for k, f in enumerate("ab")}
        self.frames = {f: Frame(rgb[f], np.full((H, W), 0.5, np.float32), K, f"frame {f}") for f in "ab"}
        t = np.array([0.0, 0.0, 0.5])
        mask5, mask7 = _mask(slice(2, 14), slice(2, 20)), _mask(slice(8, 20), slice(10, 30))
        self.items = [
            ("a", Instance(5, mask5, input_pipeline.bbox_of(mask5), np.eye(3), t)),
            ("b", Instance(7, mask7, input_pipeline.bbox_of(mask7), np.eye(3), t)),
            ("a", Instance(7, mask7, input_pipeline.bbox_of(mask7), np.eye(3), t)),
            ("b", Instance(9, np.zeros((H, W), bool), (0, 0, 0, 0), np.eye(3), t)),
        ]
        self.reads = []
        self._init_cache(1)

    def __len__(self):
        return len(self.items)

    def _read_frame(self, name):
        self.reads.append(name)
        return self.frames[name]

    def instance(self, i):
        name, inst = self.items[i]
        return self.cached_frame(name), inst

    def obj_id(self, i):
        return self.items[i][1].obj_id

    def frame_key(self, i):
        return (self.items[i][0],)

    def key(self, i):
        return (self.items[i][0], i)


def test_frames_are_grouped_in_dataset_order_and_labelled_by_object_index():
    data = _Toy()
    assert data.frame_groups() == [[0, 2], [1, 3]]
    frame, instances = data.frame_instances([1, 3])
    assert frame.source == "frame b" and [i.obj_id for i in instances] == [7, 9]
    frame, instances = data.frame_instances([3])  # a frame of one instance
    assert frame.source == "frame b" and [i.obj_id for i in instances] == [9]
    frame, instances, labels = data.frame_labels([0, 2])
    assert frame.source == "frame a" and [i.obj_id for i in instances] == [5, 7]
    assert labels.dtype == np.int32 and labels.shape == (H, W)
    expected = np.zeros((H, W), np.int32)
    expected[instances[0].mask] = 2  # object 5 is index 1
    expected[instances[1].mask] = 1  # object 7, index 0, listed later: on top
    np.testing.assert_array_equal(labels, expected)


def test_frames_are_read_once_while_cached():
    data = _Toy()  # a cache of one frame
    data.instance(0), data.instance(2), data.instance(1), data.instance(0)
    assert data.reads == ["a", "b", "a"]


def test_index_of_is_the_position_in_the_object_list():
    data = _Toy()
    assert [data.index_of(o) for o in (7, 5, 9)] == [0, 1, 2]
    with pytest.raises(ValueError, match=r"unknown object id 4; this dataset has \[7, 5, 9\]"):
        data.index_of(4)


def test_sample_carries_the_object_index_and_type_and_a_lost_one_its_key():
    data, config = _Toy(), PipelineConfig(num_points=40, num_model_points=30, crop_size=16, min_points=10)
    sample = data.sample(0, config, np.random.default_rng(0))
    assert isinstance(sample, input_pipeline.Sample)
    assert sample.obj == 1 and sample.symmetric and sample.points.shape == (40, 3)
    np.testing.assert_allclose(sample.points[:, 2], 0.5, atol=1e-6)
    plain = data.sample(2, config, np.random.default_rng(0))
    assert plain.obj == 0 and not plain.symmetric
    # The model points are the object's own vertices.
    vertices = {tuple(v) for v in data.model_vertices[7]}
    assert all(tuple(p) in vertices for p in plain.model_points)
    lost = data.sample(3, config, np.random.default_rng(0))
    assert lost == Lost(2, "empty mask", key=("b", 3))
    broken = _Toy()
    broken.frames["a"] = broken.frames["a"]._replace(depth=np.zeros((H + 1, W), np.float32))
    with pytest.raises(ValueError, match="frame a"):
        broken.sample(0, config, np.random.default_rng(0))


def test_loader_streams_the_samples_with_its_settings():
    data, config = _Toy(), PipelineConfig(num_points=40, num_model_points=30, crop_size=16, min_points=10)
    loader = data.loader(config, batch_size=2)
    assert (loader.batch_size, loader.config, loader.seed, loader.position) == (2, config, 0, 0)
    assert loader._workers == 2 and loader._groups is None
    batch = next(iter(loader))
    # Stream position g is instance plan[g] drawn with the generator seeded [seed, g].
    first = int(loader._plan(0)[0])
    expected = data.sample(first, config, np.random.default_rng([0, 0]))
    np.testing.assert_array_equal(batch.points[0], expected.points)
    moved = data.loader(config, batch_size=2, seed=3, position=2, workers=1)
    assert (moved.seed, moved.position, moved._workers) == (3, 2, 1)
    # By type: a group per instance (symmetric or not), and every batch of one type.
    typed = data.loader(config, batch_size=2, by_type=True)
    np.testing.assert_array_equal(typed._groups, [1, 0, 0, 0])
    stream = iter(typed)
    for _ in range(4):
        batch = next(stream)
        assert len(set(batch.symmetric.tolist())) == 1


def test_symmetry_arrays_are_padded_with_identities_in_metres():
    data = _Toy()
    sym_R, sym_t = data.symmetry_arrays()
    assert sym_R.dtype == np.float32 and sym_t.dtype == np.float32
    assert sym_R.shape == (3, 2, 3, 3) and sym_t.shape == (3, 2, 3)
    np.testing.assert_array_equal(sym_R[1, 1], np.diag([-1.0, -1.0, 1.0]))
    np.testing.assert_allclose(sym_t[1, 1], [0.0, 0.0, 0.01])  # 10 mm
    for k in (0, 2):  # no symmetry: the identity, repeated
        np.testing.assert_array_equal(sym_R[k], np.broadcast_to(np.eye(3), (2, 3, 3)))
        np.testing.assert_array_equal(sym_t[k], 0.0)
    # A continuous symmetry is sampled with the given step (by default 0.05 of the diameter).
    data.symmetry_info[9] = {"diameter": 100.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}
    for step, (sym_R, _) in ((0.05, data.symmetry_arrays()), (0.2, data.symmetry_arrays(0.2))):
        R, _ = symmetry.symmetry_transformations(data.symmetry_info[9], step, 1e-3)
        assert sym_R.shape[1] == len(R) > 2
        np.testing.assert_allclose(sym_R[2], R, atol=1e-6)
        np.testing.assert_array_equal(sym_R[0, 1:], np.broadcast_to(np.eye(3), (len(R) - 1, 3, 3)))


def test_describe_names_the_objects_and_marks_the_symmetric():
    assert _Toy().describe() == "_Toy: 4 instances of objects 7, 5*, 9 (* symmetric)"


def test_read_image_names_a_missing_or_undecodable_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.png: missing image"):
        dataset.read_image(tmp_path / "none.png", cv2.IMREAD_COLOR)
    (tmp_path / "bad.png").write_bytes(b"not a png")
    with pytest.raises(ValueError, match="bad.png: corrupt or not an image"):
        dataset.read_image(tmp_path / "bad.png", cv2.IMREAD_COLOR)
    image = np.arange(24, dtype=np.uint8).reshape(2, 4, 3)
    cv2.imwrite(str(tmp_path / "ok.png"), image)
    np.testing.assert_array_equal(dataset.read_image(tmp_path / "ok.png", cv2.IMREAD_COLOR), image)


def test_read_depth_is_metres_in_units_of_depth_scale_and_refuses_what_is_not_depth(tmp_path):
    values = np.array([[0, 1000], [2500, 65535]], np.uint16)
    cv2.imwrite(str(tmp_path / "d.png"), values)
    for scale in (1.0, 0.1, 2.0):
        depth = dataset.read_depth(tmp_path / "d.png", scale, (2, 2))
        assert depth.dtype == np.float32
        np.testing.assert_allclose(depth, values * scale * 1e-3, rtol=1e-6)
    floats = np.array([[0.0, 812.5], [1000.25, 3.0]], np.float32)
    cv2.imwrite(str(tmp_path / "d.tiff"), floats)
    np.testing.assert_allclose(dataset.read_depth(tmp_path / "d.tiff", 1.0, (2, 2)), floats * 1e-3, rtol=1e-6)
    cv2.imwrite(str(tmp_path / "eight.png"), values.astype(np.uint8))
    with pytest.raises(ValueError, match="eight.png: depth must be 16-bit"):
        dataset.read_depth(tmp_path / "eight.png", 1.0, (2, 2))
    cv2.imwrite(str(tmp_path / "colour.png"), np.zeros((2, 2, 3), np.uint16))
    with pytest.raises(ValueError, match=r"colour.png: depth must be a one-channel image, got shape \(2, 2, 3\)"):
        dataset.read_depth(tmp_path / "colour.png", 1.0, (2, 2))
    with pytest.raises(ValueError, match=r"d.png: depth \(2, 2\) and colour image \(2, 3\) differ in size"):
        dataset.read_depth(tmp_path / "d.png", 1.0, (2, 3))


def test_ensure_ids_keeps_the_given_order_and_names_unknown_ids():
    assert dataset.ensure_ids(None, [9, 2, 5], "x") == [2, 5, 9]
    assert dataset.ensure_ids((5, 2), [9, 2, 5], "x") == [5, 2]
    with pytest.raises(ValueError, match=r"unknown object ids \[1, 4\] in models_info.json; available: \[2, 5, 9\]"):
        dataset.ensure_ids([4, 2, 1], [9, 2, 5], "models_info.json")
