"""The comparison systems' run configs: two-stage variants, stage 1, the oracle, the budget."""

import json

import ml_collections
import pytest

from compose_jax.compare.runner import STAGE1_WEIGHTS, system_stages, with_budget
from compose_jax.models import AgPoseConfig, ComPoseConfig
from compose_jax.models.two_stage import TwoStageConfig, completion_points
from compose_jax.train.config import (
    ConfigError,
    apply_variants,
    base_config,
    model_config,
    upgrade_config_dict,
    validate_config,
)


def test_two_stage_joint_at_the_papers_widths():
    c = apply_variants(base_config(), "depth,two_stage_joint")
    validate_config(c)
    m = model_config(c)
    assert isinstance(m, TwoStageConfig) and m.mode == "joint"
    assert isinstance(m.completion, ComPoseConfig) and isinstance(m.pose, AgPoseConfig)
    assert m.completion.feature_dim == m.pose.feature_dim == 128  # depth-only, D = 128
    assert completion_points(m.completion) == m.pose.num_points == 1024  # P_com fed as it is
    assert m.pose.kpt_num == 96 and not m.completion.relation_encoding
    # config.json round trip (lists, nested pose section)
    stored = ml_collections.ConfigDict(upgrade_config_dict(json.loads(json.dumps(c.to_dict()))))
    assert model_config(stored) == m


def test_separate_needs_the_stage1_file_and_matches_stage1():
    c = apply_variants(base_config(), "depth,two_stage_separate")
    with pytest.raises(ConfigError, match="stage1_weights"):
        validate_config(c)
    c.model.stage1_weights = "/somewhere/completion.npz"
    assert model_config(c).mode == "separate"
    stage1 = apply_variants(base_config(), "depth,completion_only")
    validate_config(stage1)
    assert tuple(stage1.loss.weights) == (15.0, 1.0, 0.0, 0.0)  # L_com + L_score only
    # the stage-1 network is exactly the cascade's completion stage (its weights load)
    assert model_config(stage1) == model_config(c).completion


def test_variant_clashes_are_errors():
    for bad in ("two_stage_joint,no_dense", "completion_only,two_stage_joint"):
        with pytest.raises(ValueError, match="combines with no"):
            apply_variants(base_config(), bad)


def test_system_stages_share_the_budget(tmp_path):
    base = with_budget(apply_variants(base_config(), "depth"), steps=40, batch_size=6, seed=3)
    stages = {
        s.name: s.config
        for name in ("agpose", "oracle", "two_stage_separate", "two_stage_joint", "compose")
        for s in system_stages(name, base, str(tmp_path))
    }
    assert list(stages) == ["agpose", "oracle", "two_stage_stage1", "two_stage_separate",
                            "two_stage_joint", "compose"]  # fmt: skip
    for name, c in stages.items():
        assert (c.train.num_steps, c.data.batch_size, c.seed, c.data.seed) == (40, 6, 3, 3), name
        assert c.optim.warmup_steps <= 40 and c.train.checkpoint_every <= 40
        want = "complete" if name == "oracle" else "partial"
        assert c.data.input_cloud == want, name
    assert stages["agpose"].model.arch == stages["oracle"].model.arch == "agpose"
    weights = stages["two_stage_separate"].model.stage1_weights
    assert weights == str(tmp_path / "two_stage_stage1" / STAGE1_WEIGHTS)
    with pytest.raises(ValueError, match="unknown"):
        system_stages("posenet", base, str(tmp_path))
