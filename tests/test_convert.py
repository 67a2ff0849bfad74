import json

import jax
import numpy as np
import pytest

from ctxpose_jax.cli import convert as convert_command
from ctxpose_jax.io import checkpoints, convert
from ctxpose_jax.models import ModelConfig, PoseBatch, densefusion_import, pose_model


def small_batch():
    rng = np.random.default_rng(0)
    return PoseBatch(
        rng.standard_normal((1, 120, 120, 3)).astype(np.float32),
        (rng.standard_normal((1, 500, 3)) * 0.03 + [0, 0, 0.8]).astype(np.float32),
        rng.integers(0, 120 * 120, (1, 500)).astype(np.int32),
        np.array([3]),
        np.array([False]),
    )


@pytest.mark.parametrize("mode", ["densefusion", "context-aware"])
def test_convert_cli_from_npz_round_trips(reference_weights, tmp_path, mode):
    estimator_state, refiner_state = reference_weights
    np.savez(tmp_path / "est.npz", **estimator_state)
    np.savez(tmp_path / "ref.npz", **refiner_state)
    out = tmp_path / "model"
    argv = ["--estimator", str(tmp_path / "est.npz"), "--refiner", str(tmp_path / "ref.npz"), "--out", str(out)]
    assert convert_command.main([*argv, "--mode", mode]) == 0
    config, params, metadata = checkpoints.load_model(out)
    assert config.mode == mode and config.num_objects == 13 and metadata.image_normalisation == "reference"
    # The loaded model computes what the directly converted densefusion model does.
    df_config, df_params = densefusion_import.from_densefusion(estimator_state, refiner_state)
    batch = small_batch()
    ours = jax.jit(pose_model(config).estimate_pose, static_argnums=2)(params, batch, 2)
    reference = jax.jit(pose_model(df_config).estimate_pose, static_argnums=2)(df_params, batch, 2)
    np.testing.assert_allclose(ours.rotations, reference.rotations, atol=1e-5)
    np.testing.assert_allclose(ours.translations, reference.translations, atol=1e-5)
    with pytest.raises(FileExistsError):
        checkpoints.save_model(out, config, params)


def test_convert_reports_missing_torch_or_file(tmp_path, capsys):
    assert (
        convert_command.main(
            [
                "--estimator",
                str(tmp_path / "none.pth"),
                "--refiner",
                str(tmp_path / "r.pth"),
                "--out",
                str(tmp_path / "o"),
            ]
        )
        == 1
    )
    assert "none.pth: not found" in capsys.readouterr().err
    (tmp_path / "e.pth").write_bytes(b"not a checkpoint")
    try:
        import torch  # noqa: F401
    except ImportError:
        with pytest.raises(RuntimeError, match="needs torch, which is not installed"):
            convert.read_state_dict(tmp_path / "e.pth")


def test_convert_reads_pth_with_torch(reference_weights, tmp_path):
    torch = pytest.importorskip("torch", reason="torch is an optional extra")
    estimator_state, refiner_state = reference_weights
    torch.save({k: torch.from_numpy(v) for k, v in estimator_state.items()}, tmp_path / "est.pth")
    torch.save({k: torch.from_numpy(v) for k, v in refiner_state.items()}, tmp_path / "ref.pth")
    assert (
        convert_command.main(
            [
                "--estimator",
                str(tmp_path / "est.pth"),
                "--refiner",
                str(tmp_path / "ref.pth"),
                "--out",
                str(tmp_path / "m"),
            ]
        )
        == 0
    )
    _, params, _ = checkpoints.load_model(tmp_path / "m")
    np.testing.assert_array_equal(
        params["trunk"]["params"]["fusion"]["conv5"]["bias"], estimator_state["feat.conv5.bias"]
    )


def test_model_metadata_round_trips_through_a_model_directory(tmp_path):
    from ctxpose_jax.io.checkpoints import ModelMetadata

    extents = {5: np.array([[-0.05, -0.04, -0.03], [0.05, 0.04, 0.03]])}
    metadata = ModelMetadata((1, 5), (5,), {1: 0.1, 5: 0.2}, extents, 64, 128, "imagenet", {"note": "x"})
    params = {"params": {"dense": {"kernel": np.ones((2, 2), np.float32)}}}
    checkpoints.save_model(tmp_path / "m", ModelConfig(num_objects=2, encoder="light"), params, metadata)
    stored = json.loads((tmp_path / "m" / "model.json").read_text())["metadata"]
    assert stored["object_ids"] == [1, 5] and stored["diameters"] == {"1": 0.1, "5": 0.2} and stored["note"] == "x"
    _, _, loaded = checkpoints.load_model(tmp_path / "m")
    assert loaded.object_ids == (1, 5) and loaded.symmetric_ids == (5,) and loaded.diameters == {1: 0.1, 5: 0.2}
    np.testing.assert_array_equal(loaded.extents[5], extents[5])
    assert (loaded.crop_size, loaded.num_points, loaded.source) == (64, 128, {"note": "x"})
    assert loaded.object_names == {}
    named = metadata._replace(object_names={1: "ape", 5: "can"})
    assert ModelMetadata.from_json(named.to_json()).object_names == {1: "ape", 5: "can"}
    assert "object_names" not in ModelMetadata.from_json(named.to_json()).source
    with pytest.raises(ValueError, match=r"model.json: field 'metadata' is malformed"):
        ModelMetadata.from_json({"object_ids": ["a"]}, "model.json")
