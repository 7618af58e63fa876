"""AG-Pose through the real training loop: `configs/default.py:agpose,runlocal` trains a few
steps with its own objective and in-network augmentation, validates, checkpoints, and the run
loads back as an AgPose."""

import json
import pathlib

import numpy as np
import pytest
from _config_flags import parse_config as parse

from compose_jax import models, train

ROOT = pathlib.Path(__file__).resolve().parents[2]
pytestmark = pytest.mark.filterwarnings("ignore:the load_module:DeprecationWarning")
TERMS = ("pose", "nocs", "cd", "diversity", "recon", "delta")


@pytest.mark.slow
def test_agpose_trains_validates_and_reloads(tmp_path):
    config = parse(
        [
            f"--config={ROOT / 'configs' / 'default.py'}:agpose,runlocal",
            "--config.train.num_steps=2",
            "--config.num_devices=1",
            "--config.train.eval_every=0",
            "--config.train.checkpoint_every=2",
            "--config.train.log_every=1",
            "--config.train.progress=False",
        ]
    )
    assert config.model.arch == "agpose"
    train.train_and_evaluate(config, str(tmp_path))
    rows = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in rows if r.get("split") == "train"]
    assert steps, rows
    for row in steps:
        for term in TERMS:  # AG-Pose's objective, not ComPose's, and finite
            assert np.isfinite(row[term]), (term, row)
        assert "score" not in row
    val = [r for r in rows if r.get("split") == "val"]
    assert val and np.isfinite(val[-1]["rot_err_deg"]) and np.isfinite(val[-1]["cd_x1e3"])
    model, run_config = train.load_model(str(tmp_path))
    assert isinstance(model, models.AgPose)
    assert model.config.kpt_num == models.agpose_tiny_config().kpt_num
    assert run_config.model.arch == "agpose"
