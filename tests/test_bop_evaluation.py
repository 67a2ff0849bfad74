import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from ctxpose_jax.data import bop
from ctxpose_jax.evaluation import bop_results

ROOT = pathlib.Path(__file__).resolve().parents[1]


def write_results(path, gt_entries, skip=(), shift_mm=None):
    lines = ["scene_id,im_id,obj_id,score,R,t,time"]
    for e in gt_entries:
        if e["obj_id"] in skip:
            continue
        t = np.array(e["cam_t_m2c"], float)
        if shift_mm and e["obj_id"] in shift_mm:
            t = t + shift_mm[e["obj_id"]]
        lines.append(f"2,3,{e['obj_id']},1.0,{' '.join(map(str, e['cam_R_m2c']))},{' '.join(map(str, t))},-1")
    path.write_text("\n".join(lines) + "\n")


def test_reader_converts_to_metres(lmo_gt_dataset):
    lmo_path = lmo_gt_dataset
    infos = bop.load_models_info(lmo_path / "models_eval")
    assert set(infos) == {1, 5, 6, 8, 9, 10, 11, 12}
    assert infos[1].diameter == pytest.approx(0.102099)
    assert infos[10].symmetric and infos[11].symmetric and not infos[1].symmetric
    assert infos[10].sym_R.shape == (2, 3, 3) and abs(infos[10].sym_t[1, 1] - 0.694388e-3) < 1e-9
    gt = bop.load_scene_gt(lmo_path / "test" / "000002")
    assert gt[3][0]["t"][2] == pytest.approx(1.11283112737)
    cam = bop.load_scene_camera(lmo_path / "test" / "000002")
    assert cam[3]["K"][0, 0] == pytest.approx(572.4114)
    pts = bop.load_model_points(lmo_path / "models_eval", 1)
    np.testing.assert_allclose(pts.max(axis=0) - pts.min(axis=0), [0.0758686, 0.0775992, 0.091769], rtol=1e-6)


def test_scores_count_lost_and_wrong_estimates(lmo_gt_dataset, tmp_path):
    lmo_path = lmo_gt_dataset
    gt = json.loads((lmo_path / "test" / "000002" / "scene_gt.json").read_text())["3"]
    csv = tmp_path / "est.csv"
    # Object 1 lost, object 5 off by 5 cm (> 0.1 x 201 mm? no: 50 mm > 20.1 mm -> wrong).
    write_results(csv, gt, skip={1}, shift_mm={5: np.array([50.0, 0, 0])})
    scores = bop_results.score_estimates(lmo_path, bop.load_results_csv(csv))
    objects = scores["objects"]
    assert objects[1]["lost"] == 1 and objects[1]["add_accuracy"] == 0.0
    assert objects[5]["add_accuracy"] == 0.0
    for obj_id in (6, 8, 9, 10, 11, 12):
        assert objects[obj_id]["add_accuracy"] == 1.0 and objects[obj_id]["ar_mssd"] == 1.0
    assert scores["all"]["instances"] == 8 and scores["all"]["lost"] == 1
    assert scores["mean"]["add_accuracy"] == pytest.approx(6 / 8)


@pytest.mark.slow
def test_evaluate_cli(lmo_gt_dataset, tmp_path):
    lmo_path = lmo_gt_dataset
    gt = json.loads((lmo_path / "test" / "000002" / "scene_gt.json").read_text())["3"]
    csv = tmp_path / "est.csv"
    write_results(csv, gt)
    out = tmp_path / "out"
    subprocess.run(
        [
            sys.executable,
            str(ROOT / "evaluate.py"),
            "--dataset",
            str(lmo_path),
            "--results",
            str(csv),
            "--out",
            str(out),
        ],
        check=True,
        capture_output=True,
        timeout=600,
    )
    scores = json.loads((out / "results.json").read_text())
    assert scores["mean"]["add_accuracy"] == 1.0
    assert "| mean |" in (out / "results.md").read_text()


def test_bad_files_name_the_problem(tmp_path):
    with pytest.raises(bop.BopFormatError, match="models_info.json: file not found"):
        bop.load_models_info(tmp_path)
    (tmp_path / "models_info.json").write_text('{"1": {"min_x": 0}}')
    with pytest.raises(bop.BopFormatError, match="object 1 has no field 'diameter'"):
        bop.load_models_info(tmp_path)
    scene = tmp_path / "scene"
    scene.mkdir()
    (scene / "scene_gt.json").write_text('{"0": [{"obj_id": 1, "cam_R_m2c": [1, 0, 0], "cam_t_m2c": [0, 0, 1]}]}')
    with pytest.raises(bop.BopFormatError, match="image 0 instance 0 field 'cam_R_m2c' must be 9"):
        bop.load_scene_gt(scene)
    bad_csv = tmp_path / "bad.csv"
    bad_csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n2,3,1,1.0,1 0 0,0 0 0,-1\n")
    with pytest.raises(bop.BopFormatError, match="line 2"):
        bop.load_results_csv(bad_csv)
    with pytest.raises(bop.BopFormatError, match="missing columns"):
        (tmp_path / "cols.csv").write_text("scene_id,im_id\n")
        bop.load_results_csv(tmp_path / "cols.csv")
    with pytest.raises(bop.BopFormatError, match="model file not found"):
        bop.load_model_points(tmp_path, 3)
