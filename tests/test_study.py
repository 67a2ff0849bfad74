"""Studies: named configurations (variants included) trained and scored alike, one table."""

import json

import pytest

from ctxpose_jax import configs
from ctxpose_jax.training import study

CONFIG = """
from ctxpose_jax.config import TrainConfig
from ctxpose_jax.configs import apply_variants



def wide(c):
    return c._replace(segmenter=c.segmenter._replace(network=c.segmenter.network._replace(widths=(8, 8, 8, 8))))


VARIANTS = {"wide": wide}


def get_config(variant=""):
    c = TrainConfig()
    c = c._replace(
        data=c.data._replace(kind="bop", root=ROOT, train_split="train", test_split="train"),
        segmenter=c.segmenter._replace(
            steps=2, batch_size=2, network=c.segmenter.network._replace(widths=(4, 4, 4, 4), scale=0.25)
        ),
        checkpoint_every=2,
        tensorboard=True,
    )
    return apply_variants(c, variant, VARIANTS, "tiny")
"""


def test_variants_are_named_configs_and_their_workdirs_follow_the_name():
    base, densefusion = configs.load_config("lmo8_synth"), configs.load_config("lmo8_synth:densefusion")
    assert densefusion == base._replace(model=base.model._replace(mode="densefusion"))
    both = configs.load_config("lmo8_synth_pretrained:background,photometric")
    assert (both.segmenter.photograph_background, both.segmenter.photometric) == (0.8, 0.8)
    with pytest.raises(ValueError, match="unknown variant 'nope' of lmo8_synth; known"):
        configs.load_config("lmo8_synth:nope")
    assert configs.workdir_name("lmo8_synth_pretrained:background,photometric") == (
        "lmo8_synth_pretrained_background,photometric"
    )
    assert configs.workdir_name("path/to/mine.py:wide") == "mine_wide" and configs.workdir_name("demo") == "demo"


def test_the_table_has_a_row_per_configuration_and_a_column_per_score():
    rows = [
        study.StudyRow("a", "w/a", 1.25, {"iou": 0.5, "detection_rate": 0.25, "mask_ap": None}, None),
        study.StudyRow("a:x", "w/a_x", 2.0, {"iou": 0.125, "detection_rate": 0.5, "mask_ap": 0.1}, {"iou": 0.3}),
    ]
    table = study.study_table(rows, "segmenter", "lmo/test_rgb").splitlines()
    assert table[0].count("|") == 2 + 3 + 3 + 1 and "lmo/test_rgb: IoU" in table[0]
    assert table[2] == "| `a` | 1.2 | 50.0 | 25.0 | - | - | - | - |"
    assert table[3] == "| `a:x` | 2.0 | 12.5 | 50.0 | 10.0 | 30.0 | - | - |"
    with pytest.raises(ValueError, match="stage must be one of"):
        study.run_study(["demo"], "detector")
    with pytest.raises(ValueError, match="each configuration once"):
        study.run_study(["demo", "demo"], "pose")


@pytest.mark.slow
def test_a_study_trains_each_variant_once_and_scores_it_on_the_given_data(synthetic_dataset, tmp_path, monkeypatch):
    from ctxpose_jax.evaluation import segmentation_accuracy
    from ctxpose_jax.training import train_segmenter

    config_file = tmp_path / "tiny.py"
    config_file.write_text(f"ROOT = {str(synthetic_dataset)!r}\n" + CONFIG)
    names = [str(config_file), f"{config_file}:wide"]
    rows = study.run_study(names, "segmenter", tmp_path / "work", synthetic_dataset, "train", progress=False)
    assert [r.workdir for r in rows] == [str(tmp_path / "work" / "tiny"), str(tmp_path / "work" / "tiny_wide")]
    seen = json.loads((tmp_path / "work" / "tiny_wide" / "segmenter_config.json").read_text())
    assert seen["segmenter"]["network"]["widths"] == [8, 8, 8, 8]
    assert list((tmp_path / "work" / "tiny_wide" / "tensorboard" / "segmenter").glob("events.out.tfevents.*"))
    direct = segmentation_accuracy.score_segmenter(rows[1].workdir, synthetic_dataset, "train", progress=False)
    assert rows[1].real["iou"] == pytest.approx(direct["mean"]["iou"])
    assert set(rows[0].held_out) == {"iou", "detection_rate", "mask_ap"} and rows[0].train_minutes >= 0

    def no_training(*args):
        raise AssertionError("a finished run trained again")

    monkeypatch.setattr(train_segmenter, "train_and_evaluate_segmenter", no_training)
    again = study.run_study(names, "segmenter", tmp_path / "work", synthetic_dataset, "train", progress=False)
    assert again == rows
    study.write_study(tmp_path / "out", again, "segmenter", synthetic_dataset, "train")
    written = json.loads((tmp_path / "out" / "study.json").read_text())
    assert [r["name"] for r in written["rows"]] == names and "cpu" in written["machine"]
    assert f"`{config_file}:wide`" in (tmp_path / "out" / "study.md").read_text()
    with pytest.raises(AssertionError, match="trained again"):  # another setting is another run
        study.run_study(names[:1], "segmenter", tmp_path / "work", overrides=["segmenter.steps=3"], progress=False)
