"""The two-stage completion-then-pose pipeline of the ComPose paper (§4.3, Fig. 2).

ComPose's completion module, with what ComPose runs in front of it (PointNet++ MSG, the
self-attention encoder: ``ComPose.complete``), recovers the dense complete cloud P_com of the
partial input; P_com then *replaces* AG-Pose's partial input ("the completed dense shape P_com
replaces the original partial input P of AG-Pose", paper §4.3), and AG-Pose
(``models.agpose.AgPose``, unchanged) estimates the pose from it. Depth-only, D = 128, as in the
paper's Fig. 2, which reports the jointly trained variant (71.0 10°2cm at 21.5 FPS).

Input size of the pose stage: the paper does not say how P_com is sized for AG-Pose. At the
paper's widths P_com has N_kpt · S = 64 · 16 = 1024 points, exactly AG-Pose's N = 1024, so it is
fed as it is; a larger P_com is reduced to AG-Pose's ``num_points`` by farthest point sampling
(from index 0, as everywhere in the project), a smaller one is a configuration error.

Two ways of training (``TwoStageConfig.mode``):

- ``"separate"``: the completion stage is trained alone first (a ComPose run with the
  ``completion_only`` variant: L_com and the keypoint-score loss L_score, the two losses of the
  completion module; the pose weights are zero), its weights saved by ``save_completion_weights``
  to an ``.npz`` that ``stage1_weights`` names; here they are loaded and frozen
  (``FrozenParam``: no gradient, no optimiser state, not in the checkpoints, re-loaded from the
  file whenever the model is built, like the frozen DINOv2), the completion runs with its
  BatchNorm in inference mode even while AG-Pose trains, and only AG-Pose learns, on P_com.
- ``"joint"``: the cascade is trained end to end, L_com + L_score of the completion plus
  AG-Pose's losses, gradients flowing from AG-Pose through P_com into the completion.
"""

from __future__ import annotations

import dataclasses
import os
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from compose_jax.models.agpose import AgPose
from compose_jax.models.compose import ComPose
from compose_jax.models.config import ComPoseConfig
from compose_jax.models.image_encoder import freeze
from compose_jax.ops import sample_farthest_points

TWO_STAGE_ARCH = "two_stage"
TWO_STAGE_MODES = ("separate", "joint")


@dataclasses.dataclass(frozen=True)
class TwoStageConfig:
    """The cascade: ``completion`` (ComPose's front; only its completion path runs),
    ``pose`` (an ``AgPoseConfig``), the training ``mode`` and, for "separate", the stage-1 file."""

    completion: ComPoseConfig
    pose: Any  # AgPoseConfig
    mode: str = "joint"
    stage1_weights: str = ""  # "separate": .npz of `save_completion_weights`

    def __post_init__(self):
        if self.mode not in TWO_STAGE_MODES:
            raise ValueError(f"two_stage_mode must be one of {TWO_STAGE_MODES}, got {self.mode!r}")
        c, p = self.completion, self.pose
        if c.use_rgb or p.use_rgb:
            raise ValueError(
                "the two-stage pipeline is depth-only (paper Fig. 2): use_rgb must be False for "
                f"both stages, got completion.use_rgb={c.use_rgb}, pose.use_rgb={p.use_rgb}"
            )
        if c.num_categories != p.num_categories:
            raise ValueError(
                f"num_categories differ: completion {c.num_categories}, pose {p.num_categories}"
            )
        if completion_points(c) < p.num_points:
            raise ValueError(
                f"P_com has {completion_points(c)} points (num_keypoints x points_per_keypoint) "
                f"but AG-Pose takes num_points={p.num_points}: P_com must have at least as many"
            )
        if self.mode == "separate" and not self.stage1_weights:
            raise ValueError(
                "two_stage_mode='separate' needs stage1_weights: the .npz of the trained "
                "completion stage (models.two_stage.save_completion_weights)"
            )

    @property
    def arch(self) -> str:
        return TWO_STAGE_ARCH

    @property
    def num_points(self) -> int:
        return self.completion.num_points

    @property
    def num_categories(self) -> int:
        return self.completion.num_categories

    @property
    def use_rgb(self) -> bool:
        return False

    @property
    def image_size(self) -> int:  # read by the data readers (no image is used)
        return self.completion.image_size


def completion_points(config: ComPoseConfig) -> int:
    """Points of P_com for a ComPose config (N_kpt x S, or N_kpt without dense completion)."""
    per = config.points_per_keypoint if config.dense_completion else 1
    return config.num_keypoints * per


class TwoStageOutput(NamedTuple):
    """Camera frame, metres. The completion's fields (named as in ``ComPoseOutput``, for L_com
    and the completion metrics) and AG-Pose's output ``pose`` with its input ``pose_points``."""

    c_miss: jax.Array  # (B, N_miss, 3)
    candidates: jax.Array  # (B, N_cand, 3)
    scores: jax.Array  # (B, N_cand)
    c_kpt: jax.Array  # (B, M, 3)
    p_kpt: jax.Array  # (B, M, 3)
    p_com: jax.Array  # (B, M * S, 3) dense completion
    pose_points: jax.Array  # (B, N_pose, 3) AG-Pose's input (P_com, FPS-reduced when larger)
    pose: Any  # AgPoseOutput
    rotation: jax.Array  # (B, 3, 3)
    translation: jax.Array  # (B, 3)
    scale: jax.Array  # (B,) ||size||, the NOCS -> camera scale
    size: jax.Array  # (B, 3)


class TwoStage(nnx.Module):
    """``model(points, category, *, key=None) -> TwoStageOutput``; ``model.train()`` /
    ``model.eval()`` (a frozen completion stays in inference mode)."""

    def __init__(self, config: TwoStageConfig, *, rngs: nnx.Rngs):
        if not isinstance(config, TwoStageConfig):
            raise ValueError(f"config must be a TwoStageConfig, got {type(config).__name__}")
        self.config = config
        self.completion = ComPose(config.completion, rngs=rngs)
        self.pose = AgPose(config.pose, rngs=rngs)
        if config.mode == "separate":
            load_completion_weights(self.completion, config.stage1_weights)
            freeze(self.completion)

    def train(self, **attributes):
        """Training mode; a frozen (separate) completion stays in inference mode (BatchNorm
        with its loaded statistics), as a trained stage 1 is run."""
        super().train(**attributes)
        if self.config.mode == "separate":
            self.completion.eval()

    def __call__(self, points, category, *, rgb=None, choose=None, image_features=None,
                 **pose_kwargs):  # fmt: skip
        """points (B, N, 3) partial cloud, camera frame; category (B,) int32 -> TwoStageOutput.
        ``pose_kwargs`` (``key``, ``augmentation``) go to AG-Pose (its training augmentation)."""
        if rgb is not None or choose is not None or image_features is not None:
            raise ValueError(
                "the two-stage pipeline is depth-only: rgb/choose/image_features must be None"
            )
        cfg = self.config
        with jax.named_scope("completion_stage"):
            centroid, _, _, comp = self.completion.complete(points)
        c = centroid[:, None, :]
        p_com = comp.p_com + c
        pose_in = p_com
        if cfg.mode == "separate":
            pose_in = jax.lax.stop_gradient(pose_in)
        if pose_in.shape[1] > cfg.pose.num_points:
            _, pose_in = sample_farthest_points(pose_in, cfg.pose.num_points)
        with jax.named_scope("pose_stage"):
            out = self.pose(pose_in, category, **pose_kwargs)
        return TwoStageOutput(
            c_miss=comp.c_miss + c,
            candidates=comp.candidates + c,
            scores=comp.scores,
            c_kpt=comp.c_kpt + c,
            p_kpt=comp.p_kpt + c,
            p_com=p_com,
            pose_points=pose_in,
            pose=out,
            rotation=out.rotation,
            translation=out.translation,
            scale=jnp.linalg.norm(out.size, axis=-1),
            size=out.size,
        )


def _flat_state(module: nnx.Module) -> dict[str, Any]:
    """{"a/b/c": array} of every variable of ``module`` (params and BatchNorm statistics)."""
    flat = nnx.to_flat_state(nnx.state(module))
    return {"/".join(str(k) for k in path): v for path, v in flat}


def save_completion_weights(model: ComPose, path: str) -> str:
    """Writes every variable of a trained stage-1 ``ComPose`` (parameters and BatchNorm
    statistics) to ``path`` (.npz); returns the absolute path."""
    if not isinstance(model, ComPose):
        raise ValueError(f"model must be a ComPose (the stage-1 run), got {type(model).__name__}")
    arrays = {k: np.asarray(v.get_value()) for k, v in _flat_state(model).items()}
    path = os.path.abspath(path)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def load_completion_weights(module: ComPose, path: str) -> None:
    """Loads a `save_completion_weights` file into ``module`` (in place).

    Raises:
      ValueError: the file is missing, or its names or shapes are not those of ``module``
        (a stage-1 run trained with other widths), naming the first difference.
    """
    if not os.path.isfile(path):
        raise ValueError(
            f"stage1_weights: no file {path!r} (train the completion stage first, then "
            "models.two_stage.save_completion_weights; bin/compare does both)"
        )
    with np.load(path) as data:
        stored = {k: data[k] for k in data.files}
    own = _flat_state(module)
    missing, extra = sorted(set(own) - set(stored)), sorted(set(stored) - set(own))
    if missing or extra:
        raise ValueError(
            f"stage1_weights {path!r} does not match the completion config: missing "
            f"{missing[:3]}, unexpected {extra[:3]}"
        )
    for name, var in own.items():
        value = stored[name]
        if value.shape != var.get_value().shape:
            raise ValueError(
                f"stage1_weights {path!r}: {name} has shape {value.shape}, the completion config "
                f"needs {var.get_value().shape}"
            )
        var.set_value(jnp.asarray(value, var.get_value().dtype))
