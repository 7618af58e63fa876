"""Result pickles: round trip, restricted unpickling, and bin/evaluate --results."""

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
from eval_cases import BOX, FAR, image, rt

from compose_jax.evaluators import (
    compute_nocs_metrics,
    read_result_pickle,
    result_filename,
    score_results_dir,
    write_result_pickle,
)

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def _two_images():
    a, b = rt((0, 0, 1)), rt((0.5, 0, 1))
    img1 = image([("camera", a, BOX, 1), ("camera", b, BOX, 1)],
                 [("camera", a, BOX, 0.9), ("camera", rt(FAR), BOX, 0.8)])  # fmt: skip
    img2 = image([("mug", a, BOX, 0)], [("mug", a, BOX, 0.7)])
    img2["image_path"] = "data/real/test/scene_1/0001"
    return img1, img2


def test_round_trip_keeps_arrays_and_metrics(tmp_path):
    img1, img2 = _two_images()
    write_result_pickle(tmp_path / result_filename("test", "scene_1", 0), img1)
    write_result_pickle(tmp_path / result_filename("test", "scene_1", 1), img2)
    assert sorted(os.listdir(tmp_path)) == ["results_test_scene_1_0000.pkl",
                                            "results_test_scene_1_0001.pkl"]  # fmt: skip
    back = read_result_pickle(tmp_path / "results_test_scene_1_0000.pkl")[0]
    for key in ("gt_RTs", "gt_scales", "pred_RTs", "pred_scales", "pred_scores", "gt_class_ids"):
        np.testing.assert_allclose(back[key], img1[key])
    # A published reader uses plain pickle; the file must load with it too.
    with open(tmp_path / "results_test_scene_1_0001.pkl", "rb") as f:
        raw = pickle.load(f)
    assert raw["image_path"] == "data/real/test/scene_1/0001"
    assert raw["gt_class_ids"].dtype == np.int32 and raw["pred_scores"].dtype == np.float32
    metrics, table = score_results_dir(tmp_path)
    direct = compute_nocs_metrics([img1, img2])
    assert metrics.table() == direct.table()
    # camera: TP, FP with 2 GTs -> IoU50 = 50 (see test_nocs_metrics); mug exact -> 100.
    assert metrics.table()["camera"]["IoU50"] == 50.0 and metrics.table()["mug"]["IoU75"] == 100.0
    assert "legacy" in table and "| camera | 2 |" in table


def test_list_of_dicts_in_one_file(tmp_path):
    img1, img2 = _two_images()
    with open(tmp_path / "all.pkl", "wb") as f:
        pickle.dump([img1, img2], f)
    assert len(read_result_pickle(tmp_path / "all.pkl")) == 2


class _Evil:
    def __reduce__(self):
        return (os.system, ("echo pwned",))


def test_restricted_unpickler_refuses_other_globals(tmp_path):
    path = tmp_path / "evil.pkl"
    with open(path, "wb") as f:
        pickle.dump({"gt_class_ids": _Evil()}, f)
    with pytest.raises(pickle.UnpicklingError, match="refusing"):
        read_result_pickle(path)


def test_missing_keys_and_empty_dir(tmp_path):
    with open(tmp_path / "x.pkl", "wb") as f:
        pickle.dump({"gt_class_ids": np.zeros(0)}, f)
    with pytest.raises(ValueError, match="lacks keys"):
        read_result_pickle(tmp_path / "x.pkl")
    with pytest.raises(ValueError, match="no \\*.pkl"):
        score_results_dir(_empty(tmp_path))


def _empty(tmp_path):
    d = tmp_path / "empty"
    d.mkdir()
    return d


def test_bin_evaluate_results(tmp_path):
    img1, img2 = _two_images()
    res = tmp_path / "res"
    res.mkdir()
    write_result_pickle(res / "results_a.pkl", img1)
    write_result_pickle(res / "results_b.pkl", img2)
    out = tmp_path / "m.json"
    proc = subprocess.run(
        [sys.executable, os.path.join(ROOT, "bin", "evaluate"), "--results", str(res),
         "--iou", "aabb", "--json", str(out), "--preset", "agpose"],
        capture_output=True, text=True, timeout=120, check=False,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "IoU: **aabb**" in proc.stdout and "| **mean** |" in proc.stdout
    data = json.loads(out.read_text())
    assert data["iou_mode"] == "aabb" and data["preset"] == "dpdn"
    assert data["table_percent"]["camera"]["IoU50"] == 50.0
    bad = subprocess.run([sys.executable, os.path.join(ROOT, "bin", "evaluate"), "--results",
                          str(tmp_path / "missing")], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert bad.returncode != 0 and "does not exist" in bad.stderr
