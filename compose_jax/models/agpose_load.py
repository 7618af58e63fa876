"""Public AG-Pose weights (``Leeiieeo/AG-Pose`` ``Net`` state dict) onto the NNX ``AgPose``.

``load_agpose(source, *, config=None)``: ``source`` is a ``.pth`` checkpoint (torch is imported
only for that) or a mapping from the public state-dict names to arrays. Layouts: PyTorch
Linear / Conv1d / Conv2d(1x1) weights (out, in[, 1[, 1]]) become (in, out) kernels;
``nn.MultiheadAttention``'s packed ``in_proj_weight`` (q, k, v) splits into the three
projections; BatchNorm ``weight, bias, running_mean, running_var`` become ``scale, bias, mean,
var`` (``num_batches_tracked`` is ignored). The frozen DINOv2 (``rgb_extractor.*``) is not
taken from the checkpoint: it is the released ViT, loaded from ``config.dinov2_weights``.
Every other key must be known, present and of the right shape, else a ValueError names them.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable, Mapping

import jax.numpy as jnp
import numpy as np
from flax import nnx

from compose_jax.models.agpose import AgPose
from compose_jax.models.agpose_config import AgPoseConfig

IGNORED_PREFIXES = ("rgb_extractor.",)
_IGNORED_LEAVES = ("num_batches_tracked",)


def _t(w):
    """(out, in[, 1, 1]) -> (in, out)."""
    w = np.asarray(w)
    return w.reshape(w.shape[0], w.shape[1]).T


def _linear(name, layer: nnx.Linear, table):
    table[f"{name}.weight"] = (layer.kernel, _t)
    if getattr(layer, "bias", None) is not None:
        table[f"{name}.bias"] = (layer.bias, np.asarray)


def _norm(name, norm, table):
    table[f"{name}.weight"] = (norm.scale, np.asarray)
    table[f"{name}.bias"] = (norm.bias, np.asarray)
    if isinstance(norm, nnx.BatchNorm):
        table[f"{name}.running_mean"] = (norm.mean, np.asarray)
        table[f"{name}.running_var"] = (norm.var, np.asarray)


def _seq(name, mlp, indices, table):
    """An ``MLP`` / ``PositionEmbedding`` whose layers are ``nn.Sequential`` entries ``indices``."""
    layers = getattr(mlp, "mlp", mlp).layers
    for i, layer in zip(indices, layers):
        _linear(f"{name}.{i}", layer, table)


def _mha(name, attn, table):
    d = attn.wq.shape[1]
    for j, (w, b) in enumerate(((attn.wq, attn.bq), (attn.wk, attn.bk), (attn.wv, attn.bv))):
        rows = slice(j * d, (j + 1) * d)
        table.setdefault(f"{name}.in_proj_weight", []).append((w, lambda x, r=rows: _t(x[r])))
        table.setdefault(f"{name}.in_proj_bias", []).append((b, lambda x, r=rows: x[r]))
    table[f"{name}.out_proj.weight"] = (attn.wo, _t)
    table[f"{name}.out_proj.bias"] = (attn.bo, np.asarray)


def _ffn(name, ffn, table):
    _seq(f"{name}.ffn", ffn.mlp, (0, 3), table)


def _shared(name, mlp, conv_idx, bn_idx, table):
    for ci, bi, layer, norm in zip(conv_idx, bn_idx, mlp.linears, mlp.norms):
        _linear(f"{name}.{ci}", layer, table)
        _norm(f"{name}.{bi}", norm, table)


def _pointnet(model: AgPose, table):
    pn = model.pts_extractor
    for i, level in enumerate(pn.sa):
        for j, mlp in enumerate(level.mlps):
            for k, (layer, norm) in enumerate(zip(mlp.linears, mlp.norms)):
                base = f"pts_extractor.SA_modules.{i}.mlps.{j}.layer{k}"
                _linear(f"{base}.conv", layer, table)
                _norm(f"{base}.normlayer.bn", norm, table)
    n_fp = len(pn.fp)
    for i, fp in enumerate(pn.fp):  # project fp[0] is the deepest = public FP_modules[-1]
        for k, (layer, norm) in enumerate(zip(fp.mlp.linears, fp.mlp.norms)):
            base = f"pts_extractor.FP_modules.{n_fp - 1 - i}.mlp.layer{k}"
            _linear(f"{base}.conv", layer, table)
            _norm(f"{base}.normlayer.bn", norm, table)


def _heads(model: AgPose, table):
    table["IAKD.kpt_query"] = (model.iakd.kpt_query, np.asarray)
    for i, blk in enumerate(model.iakd.blocks):
        base = f"IAKD.attn_layer.attn_blocks.{i}"
        _mha(f"{base}.multihead_attn", blk.cross, table)
        _mha(f"{base}.self_attn", blk.self_attn, table)
        _norm(f"{base}.norm1", blk.norm_ca, table)
        _norm(f"{base}.norm2", blk.norm_sa, table)
        _norm(f"{base}.norm3", blk.ffn.norm, table)
        _ffn(base, blk.ffn, table)
    for i, blk in enumerate(model.gafa.blocks):
        base = f"GAFA.GAFA_blocks.{i}"
        _shared(f"{base}.fc_in", blk.fc_in, (0,), (1,), table)
        _linear(f"{base}.fc_in.3", blk.fc_in_out, table)
        for name in ("fc_delta", "fc_delta_l", "fc_delta_abs"):
            _seq(f"{base}.{name}", getattr(blk, name), (0, 2, 4), table)
        _seq(f"{base}.fc_delta_1", blk.fc_delta_1, (0, 2), table)
        _shared(f"{base}.fuse_mlp", blk.fuse_mlp, (0, 3), (1, 4), table)
        _seq(f"{base}.out_mlp", blk.out_mlp, (0, 2), table)
    npred = model.nocs_predictor
    _shared("nocs_predictor.nocs_mlp", npred.nocs_mlp, (0, 3, 6), (1, 4, 7), table)
    for i, blk in enumerate(npred.blocks):
        base = f"nocs_predictor.self_attn_layer.attn_blocks.{i}"
        _mha(f"{base}.self_attn", blk.attn, table)
        _norm(f"{base}.norm1", blk.norm, table)
        _norm(f"{base}.norm2", blk.ffn.norm, table)
        _ffn(base, blk.ffn, table)
    _seq("nocs_predictor.atten_mlp", npred.head.mlp, (0, 2, 4), table)
    est = model.estimator
    for name in ("pts_mlp1", "pts_mlp2", "pose_mlp1", "pose_mlp2"):
        _seq(f"estimator.{name}", getattr(est, name), (0, 2), table)
    for name in ("rotation_estimator", "translation_estimator", "size_estimator"):
        _seq(f"estimator.{name}", getattr(est, name), (0, 2, 4), table)
    rec = model.reconstructor
    _seq("reconstructor.pos_enc", rec.pos_enc, (0, 2, 4), table)
    _seq("reconstructor.mlp", rec.mlp, (0, 2), table)
    _seq("reconstructor.shape_decoder", rec.shape_decoder, (0, 2, 4), table)
    if model.config.use_rgb:  # the DINOv2 branch's trainable 1x1 conv
        _linear("feature_mlp.0", model.image_encoder.head, table)


def weight_table(model: AgPose) -> dict[str, object]:
    """public state-dict name -> (variable, transform) or a list of them (packed tensors)."""
    table: dict[str, object] = {}
    _pointnet(model, table)
    _heads(model, table)
    return table


def read_state_dict(path: str | os.PathLike) -> dict[str, np.ndarray]:
    """A public ``.pth`` (a state dict, or a dict holding one under ``model`` / ``state_dict``;
    a DataParallel ``module.`` prefix is removed) as numpy arrays. Needs torch."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"AG-Pose checkpoint {os.fspath(p)!r} does not exist")
    try:
        import torch
    except ImportError as err:
        raise ValueError(f"reading {os.fspath(p)!r} needs torch (pip install torch)") from err
    obj = torch.load(p, map_location="cpu", weights_only=True)
    for key in ("model", "state_dict"):
        if isinstance(obj, Mapping) and key in obj and isinstance(obj[key], Mapping):
            obj = obj[key]
    return {k.removeprefix("module."): v.detach().cpu().numpy() for k, v in obj.items()}


def load_agpose(source, *, config: AgPoseConfig | None = None) -> AgPose:
    """``AgPose(config)`` with the public weights and BatchNorm statistics, in eval mode.

    Args:
      source: a ``.pth`` path or a mapping from public state-dict names to arrays.
      config: the network (default ``AgPoseConfig(use_rgb=True)``, the public model; its
        ``dinov2_weights`` must then name the released ViT-S/14).

    Raises:
      ValueError: unknown, missing or mis-shaped keys (all named), an unreadable file, or an
        RGB-D config whose image branch is not DINOv2.
    """
    config = AgPoseConfig(use_rgb=True) if config is None else config
    if config.use_rgb and config.image_encoder != "dinov2":
        raise ValueError(
            f"config.image_encoder={config.image_encoder!r}: the public AG-Pose checkpoints hold "
            "the DINOv2 branch (feature_mlp), so load them with image_encoder='dinov2'"
        )
    state = read_state_dict(source) if isinstance(source, str | os.PathLike) else dict(source)
    model = AgPose(config, rngs=nnx.Rngs(0))
    table = weight_table(model)
    given = {
        k: v
        for k, v in state.items()
        if not k.startswith(IGNORED_PREFIXES) and k.rsplit(".", 1)[-1] not in _IGNORED_LEAVES
    }
    unknown, missing = sorted(set(given) - set(table)), sorted(set(table) - set(given))
    bad = []
    for name, targets in table.items():
        if name not in given:
            continue
        for var, fn in targets if isinstance(targets, list) else [targets]:
            value = _convert(fn, given[name])
            if value is None or value.shape != tuple(var.shape):
                bad.append(f"{name} {tuple(np.shape(given[name]))}")
                break
            var[...] = jnp.asarray(value, jnp.float32)
    if unknown or missing or bad:
        raise ValueError(
            f"AG-Pose state dict does not fit the {type(config).__name__} given: unknown keys {unknown[:20]}"
            f"{' ...' if len(unknown) > 20 else ''}, missing keys {missing[:20]}"
            f"{' ...' if len(missing) > 20 else ''}, mis-shaped {bad}"
        )
    model.eval()
    return model


def _convert(fn: Callable, value) -> np.ndarray | None:
    try:
        return np.asarray(fn(np.asarray(value, np.float32)))
    except (ValueError, IndexError):
        return None
