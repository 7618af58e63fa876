"""bin/evaluate and bin/predict on a tiny checkpoint trained on procedural data."""

import importlib.util
import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest

from compose_jax.evaluators import score_results_dir

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CACHE = os.environ.get(
    "COMPOSE_JAX_TEST_CACHE", os.path.join(os.path.expanduser("~"), ".cache", "compose_jax_jit")
)
ENV = dict(os.environ, JAX_COMPILATION_CACHE_DIR=CACHE, JAX_PLATFORMS="cpu")


def _runlocal_config():
    spec = importlib.util.spec_from_file_location(
        "cfg", os.path.join(ROOT, "configs", "default.py")
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    config = module.get_config("runlocal")
    config.num_devices = 1
    config.train.num_steps, config.train.checkpoint_every = 2, 2
    config.train.eval_every, config.train.progress = 0, False
    return config


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    """A runlocal checkpoint trained for 2 steps by `train_and_evaluate`, as `bin/train` writes it."""
    from compose_jax.train import train_and_evaluate

    wd = str(tmp_path_factory.mktemp("tiny_run"))
    state = train_and_evaluate(_runlocal_config(), wd)
    assert int(state.step) == 2
    return wd


def _run(*args):
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=600,
                          env=ENV, cwd=ROOT, check=False)  # fmt: skip


def test_bin_evaluate_checkpoint(workdir, tmp_path):
    out = tmp_path / "eval"
    proc = _run("bin/evaluate", "--workdir", workdir, "--num_frames", "2", "--examples", "2",
                "--out_dir", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "IoU: **legacy**" in proc.stdout and "Drop ↓" in proc.stdout
    for name in ("plain", "occaug"):
        assert sorted(os.listdir(out / f"results_{name}")) == ["results_test_0000.pkl",
                                                               "results_test_0001.pkl"]  # fmt: skip
    for png in ("ap_curves.png", "examples.png"):
        assert (out / png).read_bytes()[:4] == b"\x89PNG"
    summary = json.loads((out / "metrics.json").read_text())
    assert summary["step"] == 2 and set(summary["occaug_drop_percent"]) >= {"5°2cm", "IoU50"}
    # the per-instance errors beside the pickles, one record per prediction, and their tables
    from compose_jax.evaluators.breakdown import read_records

    with open(out / "results_plain" / "results_test_0000.pkl", "rb") as f:
        num_pred = len(pickle.load(f)["pred_class_ids"])
    recs = read_records(str(out / "instances_plain.jsonl"))
    assert sum(r.frame == "results_test_0000.pkl" for r in recs) == num_pred > 0
    assert all(0 < r.visible <= 1 and r.rot_deg >= 0 for r in recs)
    assert "Failures by cause" in (out / "metrics.md").read_text()
    assert set(summary["instances_plain"]) == {"pass_rates", "failure_causes"}
    assert summary["completion_plain"]["mean"]["CD"] > 0
    # The pickles hold the procedural GT (frame 0 of the test split) and score the same with
    # --results, i.e. with any tool that reads the published format.
    from compose_jax.data import ProceduralDataset

    with open(out / "results_plain" / "results_test_0000.pkl", "rb") as f:
        res = pickle.load(f)
    ds = ProceduralDataset(split="test", num_frames=2, max_objects=2, augment=False)
    insts = ds.frame(0).instances
    assert res["gt_class_ids"].tolist() == [i.category + 1 for i in insts]
    np.testing.assert_allclose(res["gt_RTs"][0, :3, 3], insts[0].translation)
    np.testing.assert_allclose(np.linalg.norm(res["gt_scales"], axis=1), 1.0, rtol=1e-6)
    assert len(res["pred_class_ids"]) <= len(insts) and np.all(res["pred_scores"] == 1.0)
    metrics, _ = score_results_dir(out / "results_plain", tie_order="stable")
    assert metrics.to_dict()["table_percent"] == summary["plain"]["table_percent"]


def test_evaluate_checkpoint_on_the_clutter_split(workdir):
    from compose_jax.inference.evaluate import evaluate_checkpoint

    summary = evaluate_checkpoint(workdir, num_frames=1, occlusion=0.0, num_examples=0,
                                  progress=False, split="clutter")  # fmt: skip
    assert summary["split"] == "clutter" and summary["out_dir"].endswith("eval_2_clutter")
    names = os.listdir(os.path.join(summary["out_dir"], "results_plain"))
    assert names == ["results_clutter_0000.pkl"]
    with pytest.raises(ValueError, match="split"):
        evaluate_checkpoint(workdir, num_frames=1, occlusion=0.0, split="val", progress=False)


def test_frames_share_network_calls_and_get_their_own_outputs_bitwise(workdir):
    # bin/evaluate pools consecutive frames' instances into one padded call; every frame must
    # get exactly the outputs a call of its own gives (the padding and the neighbours in the
    # batch change no bit in eval mode), in fewer calls.
    from compose_jax.inference.evaluate import predict_frames
    from compose_jax.inference.frames import make_frames
    from compose_jax.inference.predictor import Predictor
    from compose_jax.inference.runs import open_run
    from compose_jax.train import model_config

    run = open_run(workdir)
    mcfg = model_config(run.config)
    predictor = Predictor(run.model, use_rgb=mcfg.use_rgb, batch_size=5)
    frames = list(make_frames(run.config.data, mcfg, occlusion=0.0, num_frames=8))
    sizes = [len(f.inputs) for f in frames]
    assert sum(sizes) > 5 and max(sizes) < 5  # two pooled calls at least, none split
    alone = [predictor(f.inputs) for f in frames]
    calls = []
    forward = predictor.forward
    predictor.forward = lambda *a: calls.append(1) or forward(*a)
    pooled = list(predict_frames(predictor, frames))
    assert [f.name for f, _ in pooled] == [f.name for f in frames]
    assert 2 <= len(calls) < len(frames)
    for (frame, out), ref in zip(pooled, alone):
        assert set(out) == set(ref)
        for k in ref:
            assert out[k].shape[0] == len(frame.inputs)
            np.testing.assert_array_equal(out[k], ref[k], err_msg=f"{frame.name} {k}")


def _pickle(path):
    with open(path, "rb") as f:
        return pickle.load(f)


def test_evaluate_with_another_size_rule(workdir, tmp_path):
    # the size is read off the outputs after the fit: another rule changes the boxes (and so
    # the IoU columns) and nothing else
    import types

    from compose_jax.inference.evaluate import evaluate_checkpoint, with_size_rule
    from compose_jax.models.config import ComPoseConfig

    kw = dict(num_frames=2, occlusion=0.0, num_examples=0, progress=False)
    a = evaluate_checkpoint(workdir, out_dir=str(tmp_path / "a"), **kw)
    own = ComPoseConfig().size_from  # the run was trained with the default
    other = "completion" if own != "completion" else "nocs"
    b = evaluate_checkpoint(workdir, out_dir=str(tmp_path / "b"), size_from=other, **kw)
    assert (a["size_from"], b["size_from"]) == (own, other)
    for name in ("results_test_0000.pkl", "results_test_0001.pkl"):
        ra, rb = (_pickle(tmp_path / d / "results_plain" / name) for d in "ab")
        np.testing.assert_array_equal(ra["pred_RTs"], rb["pred_RTs"])
        assert not np.allclose(ra["pred_scales"], rb["pred_scales"], rtol=1e-3)
    pose_cols = ("5°2cm", "5°5cm", "10°2cm", "10°5cm")
    ta, tb = a["plain"]["table_percent"]["mean"], b["plain"]["table_percent"]["mean"]
    assert {k: ta[k] for k in pose_cols} == {k: tb[k] for k in pose_cols}
    with pytest.raises(ValueError, match="size_from: expected one of"):
        evaluate_checkpoint(workdir, out_dir=str(tmp_path / "c"), size_from="box", **kw)
    with pytest.raises(ValueError, match="ComPose only"):
        with_size_rule(None, types.SimpleNamespace(arch="agpose"), "nocs")


def test_bin_predict_point_cloud(workdir, tmp_path):
    import trimesh

    rng = np.random.default_rng(0)
    cloud = rng.normal(size=(400, 3)) * [0.04, 0.05, 0.03] + [0.05, -0.02, 0.9]
    trimesh.PointCloud(cloud).export(tmp_path / "mug.ply")
    proc = _run("bin/predict", "--workdir", workdir, "--category", "mug", "--points",
                str(tmp_path / "mug.ply"), "--out", str(tmp_path / "mug.png"))  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    res = json.loads(proc.stdout)
    rot, srt = np.array(res["rotation"]), np.array(res["sRT"])
    np.testing.assert_allclose(rot @ rot.T, np.eye(3), atol=1e-4)
    np.testing.assert_allclose(srt[:3, :3], res["scale"] * rot, rtol=1e-6)
    assert len(res["size"]) == 3 and min(res["size"]) > 0
    assert res["category"] == "mug" and (tmp_path / "mug.png").read_bytes()[:4] == b"\x89PNG"


def test_predict_errors_before_loading_the_model(workdir, tmp_path):
    from compose_jax.inference.predict import predict

    np.save(tmp_path / "few.npy", np.ones((10, 3)))
    np.save(tmp_path / "empty.npy", np.zeros((0, 3)))
    np.save(tmp_path / "ok.npy", np.ones((50, 3)))
    with pytest.raises(ValueError, match="unknown category 'teapot'"):
        predict(workdir, "teapot", points_path=str(tmp_path / "ok.npy"))
    with pytest.raises(ValueError, match="10 valid points"):
        predict(workdir, "mug", points_path=str(tmp_path / "few.npy"))
    with pytest.raises(ValueError, match="0 valid points"):
        predict(workdir, "mug", points_path=str(tmp_path / "empty.npy"))
    with pytest.raises(ValueError, match="does not exist"):
        predict(workdir, "mug", points_path=str(tmp_path / "none.ply"))
    with pytest.raises(ValueError, match="either"):
        predict(workdir, "mug")
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        predict(str(tmp_path), "mug", points_path=str(tmp_path / "ok.npy"))
    proc = _run("bin/predict", "--workdir", str(tmp_path), "--category", "mug", "--points",
                str(tmp_path / "ok.npy"))  # fmt: skip
    assert proc.returncode == 2 and "no checkpoints" in proc.stderr


def test_rgbd_inputs_back_project_the_masked_depth(tmp_path):
    from PIL import Image

    from compose_jax.inference.predict import rgbd_inputs

    depth = np.zeros((48, 64), np.uint16)
    depth[10:30, 20:40] = 800  # 0.8 m
    mask = np.zeros((48, 64), np.uint8)
    mask[12:28, 22:38] = 3
    Image.fromarray(depth).save(tmp_path / "d.png")
    Image.fromarray(mask).save(tmp_path / "m.png")
    ext, color, k = rgbd_inputs(str(tmp_path / "d.png"), str(tmp_path / "m.png"), "60,60,32,24",
                                mask_id=3, num_points=64, crop_size=32, with_rgb=False)  # fmt: skip
    pts = ext["points"]
    assert pts.shape == (64, 3) and color is None and k == (60.0, 60.0, 32.0, 24.0)
    np.testing.assert_allclose(pts[:, 2], 0.8, rtol=1e-6)
    u = pts[:, 0] * 60 / 0.8 + 32
    v = pts[:, 1] * 60 / 0.8 + 24
    assert (
        u.min() >= 22 - 1e-4
        and u.max() <= 37 + 1e-4
        and v.min() >= 12 - 1e-4
        and v.max() <= 27 + 1e-4
    )
    with pytest.raises(ValueError, match="pixels with depth"):
        rgbd_inputs(str(tmp_path / "d.png"), str(tmp_path / "m.png"), "camera25", mask_id=9,
                    num_points=64, crop_size=32, with_rgb=False)  # fmt: skip


def _corrupt_copy(workdir, dest, how):
    import shutil

    shutil.copytree(workdir, dest)
    step_dir = max((p for p in (dest / "checkpoints").iterdir() if p.name.isdigit()),
                   key=lambda p: int(p.name))  # fmt: skip
    if how == "truncate":  # the largest array chunk of the state, cut in half
        chunk = max((p for p in (step_dir / "state").rglob("*") if p.is_file()),
                    key=lambda p: p.stat().st_size)  # fmt: skip
        chunk.write_bytes(chunk.read_bytes()[: chunk.stat().st_size // 2])
    else:  # the stored run config item is gone
        shutil.rmtree(step_dir / "config")
    return str(dest)


@pytest.mark.parametrize("how", ["truncate", "no_config"])
def test_bins_on_a_corrupt_checkpoint_exit_2_with_one_line(workdir, tmp_path, how):
    # Regression (issue 12): a corrupt checkpoint was a TensorStore / Orbax traceback (status 1).
    bad = _corrupt_copy(workdir, tmp_path / "wd", how)
    np.save(tmp_path / "ok.npy", np.random.default_rng(0).normal(size=(200, 3)) * 0.05 + 0.5)
    if how == "truncate":
        proc = _run("bin/predict", "--workdir", bad, "--category", "mug", "--points",
                    str(tmp_path / "ok.npy"))  # fmt: skip
    else:
        proc = _run("bin/evaluate", "--workdir", bad, "--num_frames", "1", "--occlusion", "0")
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert "Traceback" not in proc.stderr and proc.stdout == "", proc.stderr[-3000:]
    errors = [line for line in proc.stderr.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "cannot read the checkpoint in" in errors[0], proc.stderr[-3000:]
    assert os.path.join(bad, "checkpoints") in errors[0]
