"""The ComPose network in Flax NNX (used through the functional boundary, see ``functional``).

Public API: ``ComPoseConfig`` (+ ``rgbd_config``, ``tiny_config``, ``ablation_config``),
``ComPose``, ``ComPoseOutput``, the AG-Pose baseline (``AgPoseConfig``, ``AgPose``,
``AgPoseOutput``, ``agpose_tiny_config``, ``load_agpose``; docs/agpose.md), ``create_model``, ``split_model``, ``forward``, ``apply``;
the building blocks (attention functions, layers, PointNet++, image encoders, ``FrozenParam`` for
loaded-and-frozen weights) are re-exported for reuse.
"""

from compose_jax.models.agpose import (
    AgPose,
    AgPoseConfig,
    AgPoseOutput,
    agpose_tiny_config,
    load_agpose,
)
from compose_jax.models.attention import multi_head_attention, scaled_dot_product_attention
from compose_jax.models.completion import Completion, KeypointCompletion
from compose_jax.models.compose import ComPose, ComPoseOutput, NocsHead
from compose_jax.models.config import (
    ABLATIONS,
    COMPLETION_STRATEGIES,
    ComPoseConfig,
    ablation_config,
    rgbd_config,
    tiny_config,
)
from compose_jax.models.dinov2_encoder import Dinov2Encoder, random_weights_for_benchmarks
from compose_jax.models.functional import (
    apply,
    count_params,
    create_model,
    forward,
    split_model,
)
from compose_jax.models.image_encoder import (
    IMAGE_ENCODERS,
    FrozenParam,
    SmallCNN,
    canonical_image_encoder,
    freeze,
    gather_pixel_features,
    register_image_encoder,
)
from compose_jax.models.layers import (
    MLP,
    CrossAttentionBlock,
    FeedForward,
    MultiHeadAttention,
    PositionEmbedding,
    SelfAttentionBlock,
)
from compose_jax.models.pointnet2 import PointNet2MSG, SetAbstractionMSG, SharedMLP
from compose_jax.models.relation import GeometricRelationEncoder, GeometricRelationLayer

__all__ = [
    "ABLATIONS",
    "AgPose",
    "AgPoseConfig",
    "AgPoseOutput",
    "COMPLETION_STRATEGIES",
    "IMAGE_ENCODERS",
    "MLP",
    "ComPose",
    "ComPoseConfig",
    "ComPoseOutput",
    "Completion",
    "CrossAttentionBlock",
    "Dinov2Encoder",
    "FeedForward",
    "FrozenParam",
    "GeometricRelationEncoder",
    "GeometricRelationLayer",
    "KeypointCompletion",
    "MultiHeadAttention",
    "NocsHead",
    "PointNet2MSG",
    "PositionEmbedding",
    "SelfAttentionBlock",
    "SetAbstractionMSG",
    "SharedMLP",
    "SmallCNN",
    "ablation_config",
    "agpose_tiny_config",
    "apply",
    "canonical_image_encoder",
    "count_params",
    "create_model",
    "forward",
    "freeze",
    "gather_pixel_features",
    "load_agpose",
    "multi_head_attention",
    "random_weights_for_benchmarks",
    "register_image_encoder",
    "rgbd_config",
    "scaled_dot_product_attention",
    "split_model",
    "tiny_config",
]
