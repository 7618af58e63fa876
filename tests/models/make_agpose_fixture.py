"""Writes tests/models/fixtures/agpose/: the public AG-Pose model code (``Leeiieeo/AG-Pose``) run
on CPU with PyTorch on a fixed batch, for test_agpose.py, which checks compose_jax's port
against it without torch.

Run once by hand in a scratch venv (torch and transformers are not project dependencies), with a
copy of the public repository outside this one:

    git clone https://github.com/Leeiieeo/AG-Pose /tmp/agpose_public   # or any checkout
    python3 -m venv /tmp/agpose_venv
    /tmp/agpose_venv/bin/pip install torch==2.13.0 transformers safetensors numpy
    /tmp/agpose_venv/bin/python tests/models/make_agpose_fixture.py /tmp/agpose_public COMMIT [OUT_DIR]

What is replaced, and why (docs/agpose.md, "The equality test"):

- The CUDA point ops of ``model/pointnet2`` (``pointnet2._ext``): plain-torch functions with the
  kernels' semantics (FPS from index 0 skipping points with |p|^2 <= 1e-3, ball query taking the
  first hits in index order and padding with the first, 3-NN with squared distances, gathers).
- ``.cuda()`` is the identity; ``torch.hub`` DINOv2 ViT-S/14 is replaced by the tiny random HF
  DINOv2 of tests/models/fixtures/dinov2/plain (hidden 32, 70 px crops = its stored 5 x 5 grid,
  so no position-embedding interpolation), whose ``x_prenorm`` is its last layer's output before
  the final LayerNorm; ``feature_mlp`` becomes Conv1d(32, 128, 1) to match.
- N = 128 points and SA centres (64, 32, 16, 8) (``npoint`` of the four SA levels, set after
  construction); every width, K = 96, the bins, the blocks and the radii are the public ones.
- The training augmentation (``generate_augmentation``) returns a fixed draw, stored.

Parameters are a function of their names (agpose_fixture_weights.py), not stored; BatchNorm
running statistics are the batch statistics of one training-mode pass on the batch (the public
update with momentum 1), stored, so the eval pass sees well-scaled activations.
"""

from __future__ import annotations

import importlib.util
import json
import pathlib
import sys
import types

import numpy as np
import torch

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import agpose_fixture_weights as fw  # noqa: E402

OUT = HERE / "fixtures" / "agpose"
DINO = HERE / "fixtures" / "dinov2" / "plain"
B, N, IMG = 3, 128, 70
CENTERS = (64, 32, 16, 8)
CATEGORIES = (0, 4, 5)  # bottle (symmetric: canonicalised), laptop, mug


def _fps(xyz, npoint):
    """The furthest_point_sampling kernel: index 0 first, running min of squared distances
    from 1e10, points with |p|^2 <= 1e-3 never chosen, first maximum on ties."""
    b, n, _ = xyz.shape
    out = torch.zeros(b, npoint, dtype=torch.int32)
    for i in range(b):
        p = xyz[i]
        skip = (p * p).sum(-1) <= 1e-3
        dist = torch.full((n,), 1e10)
        last = 0
        for j in range(1, npoint):
            d = ((p - p[last]) ** 2).sum(-1)
            dist = torch.minimum(dist, d)
            cand = torch.where(skip, torch.full_like(dist, -1.0), dist)
            last = int(torch.argmax(cand))
            out[i, j] = last
    return out


def _ball_query(new_xyz, xyz, radius, nsample):
    b, m, _ = new_xyz.shape
    idx = torch.zeros(b, m, nsample, dtype=torch.int32)
    d2 = ((new_xyz[:, :, None, :] - xyz[:, None, :, :]) ** 2).sum(-1)
    for i in range(b):
        for j in range(m):
            hits = torch.nonzero(d2[i, j] < radius * radius).flatten()[:nsample]
            if len(hits):
                idx[i, j, :] = hits[0]
                idx[i, j, : len(hits)] = hits
    return idx


def _three_nn(unknown, known):
    d2 = ((unknown[:, :, None, :] - known[:, None, :, :]) ** 2).sum(-1)
    dist, idx = torch.topk(d2, 3, dim=-1, largest=False, sorted=True)
    return dist, idx.int()


def _gather(features, idx):  # (B, C, N), (B, M) -> (B, C, M)
    return torch.gather(features, 2, idx.long()[:, None, :].expand(-1, features.shape[1], -1))


def _group(features, idx):  # (B, C, N), (B, M, K) -> (B, C, M, K)
    b, m, k = idx.shape
    return _gather(features, idx.reshape(b, m * k)).reshape(b, features.shape[1], m, k)


def _interp(features, idx, weight):  # (B, C, M), (B, N, 3), (B, N, 3) -> (B, C, N)
    b, n, _ = idx.shape
    g = _gather(features, idx.reshape(b, n * 3)).reshape(b, features.shape[1], n, 3)
    return (g * weight[:, None]).sum(-1)


def install_stubs():
    ext = types.ModuleType("pointnet2._ext")
    ext.furthest_point_sampling = _fps
    ext.gather_points = _gather
    ext.ball_query = _ball_query
    ext.three_nn = _three_nn
    ext.three_interpolate = _interp
    ext.group_points = _group
    pkg = types.ModuleType("pointnet2")
    pkg._ext = ext
    sys.modules.update({"pointnet2": pkg, "pointnet2._ext": ext})
    import transformers  # noqa: F401  (before the stubs: it imports tqdm)

    for name in ("cv2", "tqdm"):  # imported by utils/*, unused by the model
        if importlib.util.find_spec(name) is None:
            sys.modules[name] = types.ModuleType(name)
    if importlib.util.find_spec("scipy") is None:
        scipy, stats = types.ModuleType("scipy"), types.ModuleType("scipy.stats")
        stats.t = None
        scipy.stats = stats
        sys.modules.update({"scipy": scipy, "scipy.stats": stats})
    torch.Tensor.cuda = lambda self, *a, **k: self


class TinyDino(torch.nn.Module):
    """``forward_features(rgb)["x_prenorm"]`` of the hub ViT, from the HF tiny DINOv2."""

    def __init__(self):
        super().__init__()
        from transformers import Dinov2Model

        self.model = Dinov2Model.from_pretrained(DINO).eval()

    def forward_features(self, rgb):
        out = self.model(pixel_values=rgb, output_hidden_states=True)
        return {"x_prenorm": out.hidden_states[-1]}


def ns(**kw):
    return types.SimpleNamespace(**kw)


def public_config():
    """camera_real.yaml's pose_net and loss sections."""
    attn4 = ns(block_num=4, d_model=256, dim_ffn=256, num_head=4)
    attn2 = ns(block_num=2, d_model=256, dim_ffn=256, num_head=4)
    net = ns(
        rgb_backbone="dino",
        cat_num=6,
        IAKD=ns(kpt_num=96, query_dim=256, AttnLayer=attn4),
        GAFA=ns(block_num=2, K=[16, 32], d_model=256),
        NOCS_Predictor=ns(cat_num=6, bins_num=64, AttnLayer=attn2),
        Reconstructor=ns(pts_per_kpt=10, ndim=256),
    )
    loss = ns(cd=2.0, nocs=2.0, recon=15.0, delta=1.0, diversity=10.0, pose=0.3, th=0.01)
    loss.obj_aware = True
    return net, loss


def euler(a):
    c, s = np.cos(a), np.sin(a)
    rx = np.array([[1, 0, 0], [0, c[0], -s[0]], [0, s[0], c[0]]])
    ry = np.array([[c[1], 0, s[1]], [0, 1, 0], [-s[1], 0, c[1]]])
    rz = np.array([[c[2], -s[2], 0], [s[2], c[2], 0], [0, 0, 1]])
    return rx @ ry @ rz


def make_batch(rng):
    """Box-shaped objects seen from one side, with a few off-surface outliers."""
    pts, models, rots, trans, sizes = [], [], [], [], []
    for _ in range(B):
        ext = rng.uniform(0.5, 1.0, 3)
        ext /= np.linalg.norm(ext)  # unit bbox diagonal (NOCS model scale)
        face = rng.integers(0, 3, 512)
        m = rng.uniform(-0.5, 0.5, (512, 3)) * ext
        m[np.arange(512), face] = np.sign(rng.uniform(-1, 1, 512)) * ext[face] / 2
        scale = rng.uniform(0.15, 0.3)
        rot = euler(rng.uniform(-np.pi, np.pi, 3))
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.5, 0.9)])
        visible = m[m[:, 2] + 0.3 * m[:, 0] > -0.05]
        obs = visible[rng.choice(len(visible), N - 10, replace=False)]
        cloud = scale * obs @ rot.T + t + rng.normal(0, 0.001, (N - 10, 3))
        outl = t + rng.uniform(-1, 1, (10, 3)) * scale * 0.8
        cloud = np.concatenate([cloud, outl])[rng.permutation(N)]
        pts.append(cloud)
        models.append(m)
        rots.append(rot)
        trans.append(t)
        sizes.append(scale * ext)
    f32 = lambda x: np.asarray(x, np.float32)  # noqa: E731
    return {
        "points": f32(pts),
        "model_points": f32(models),
        "rotation": f32(rots),
        "translation": f32(trans),
        "size": f32(sizes),
        "category": np.array(CATEGORIES, np.int32),
        "rgb": f32(rng.normal(0, 1, (B, IMG, IMG, 3))),
        "choose": np.stack([rng.choice(IMG * IMG, N, replace=False) for _ in range(B)]).astype(
            np.int32
        ),
    }


def canonical(rot, cat):
    """nocs_dataset.py's symmetric-category canonicalisation."""
    if cat not in (0, 1, 3):
        return rot
    a, b = rot[0, 0] + rot[2, 2], rot[0, 2] - rot[2, 0]
    r = np.sqrt(a * a + b * b)
    return rot @ np.array([[a / r, 0, -b / r], [0, 1, 0], [b / r, 0, a / r]])


def build_public(public: str):
    """The public ``Net`` (fixture sizes, generated parameters), its module and the loss config."""
    root = pathlib.Path(public).resolve()
    for sub in ("", "model", "model/pointnet2", "utils"):
        sys.path.insert(0, str(root / sub))
    install_stubs()
    torch.hub.load = lambda *a, **k: TinyDino()
    import model.Net as net_module

    net_cfg, loss_cfg = public_config()
    net = net_module.Net(net_cfg)
    net.feature_mlp = torch.nn.Sequential(torch.nn.Conv1d(32, 128, 1))
    for sa, m in zip(net.pts_extractor.SA_modules, CENTERS):
        sa.npoint = m
    shapes = {k: tuple(v.shape) for k, v in net.state_dict().items() if "rgb_extractor" not in k}
    params = fw.generate_all(shapes)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in params.items()}, strict=False)
    return net, net_module, loss_cfg, shapes, params


def fixed_augmentation():
    aug = {
        "rotation": euler(np.deg2rad([12.0, -17.0, 8.0]))[None]
        @ np.stack([euler(np.deg2rad([s * 3.0, 0, -s * 2.0])) for s in range(B)]),
        "shift": np.array([[0.01, -0.015, 0.005], [-0.012, 0.004, 0.019], [0.0, 0.011, -0.007]]),
        "scale": np.array([1.1, 0.9, 1.05]),
    }
    return {k: np.asarray(v, np.float32) for k, v in aug.items()}


def add_inlier_mask(batch):
    """nocs_dataset.py's pc_mask (outlier_th 0.1) and the canonical GT rotations."""
    rot_c = np.stack([canonical(r, c) for r, c in zip(batch["rotation"], CATEGORIES)])
    qo = (
        (batch["points"] - batch["translation"][:, None])
        / (np.linalg.norm(batch["size"], axis=1)[:, None, None] + 1e-8)
        @ rot_c
    )
    d = np.linalg.norm(qo[:, :, None] - batch["model_points"][:, None], axis=-1).min(-1)
    batch["pc_mask"] = d < 0.1
    return rot_c


def _outputs(end_points, captured, keys):
    out = {name: end_points[key] for name, key in keys.items()}
    out["heat_map"] = captured["heat"]
    return out


def run_public(net, net_module, loss_cfg, batch, rot_c):
    """BN calibration, then the eval and the training forward and the loss, without grad."""
    inputs = {
        "rgb": torch.from_numpy(batch["rgb"]).permute(0, 3, 1, 2).contiguous(),
        "pts": torch.from_numpy(batch["points"]),
        "choose": torch.from_numpy(batch["choose"]).long(),
        "category_label": torch.from_numpy(batch["category"]).long()[:, None],
    }
    captured = {}
    net.IAKD.register_forward_hook(lambda m, i, o: captured.__setitem__("heat", o[1]))
    net.reconstructor.register_forward_hook(lambda m, i, o: captured.__setitem__("recon", o))
    common = {"rotation": "pred_rotation", "translation": "pred_translation", "size": "pred_size"}
    with torch.no_grad():
        # BN statistics: one training pass with momentum 1 (running = this batch's statistics)
        for mod in net.modules():
            if isinstance(mod, torch.nn.modules.batchnorm._BatchNorm):
                mod.momentum = 1.0
        net.train()
        net(inputs)
        buffers = {
            k: v.numpy().copy()
            for k, v in net.state_dict().items()
            if k.endswith(("running_mean", "running_var"))
        }
        net.eval()
        ev = net(inputs)
        eval_out = _outputs(
            ev, captured, {**common, "keypoints": "pred_kpt_3d", "keypoint_nocs": "kpt_nocs"}
        )
        c = torch.from_numpy(batch["points"].mean(1, keepdims=True))
        eval_out["reconstruction"] = captured["recon"][0].transpose(1, 2) + c
        eval_out["recon_delta"] = captured["recon"][1]
        net.train()
        tr = net(inputs)
        keys = {**common, "keypoints": "pred_kpt_3d", "keypoint_nocs": "pred_kpt_nocs",
                "reconstruction": "recon_model", "recon_delta": "recon_delta"}  # fmt: skip
        train_out = _outputs(tr, captured, keys)
        tr.update(
            pts=inputs["pts"],
            translation_label=torch.from_numpy(batch["translation"]),
            rotation_label=torch.from_numpy(rot_c.astype(np.float32)),
            size_label=torch.from_numpy(batch["size"]),
            pc_mask=torch.from_numpy(batch["pc_mask"].astype(np.float32)),
        )
        losses = net_module.Loss(loss_cfg)(tr)
    return buffers, eval_out, train_out, losses


def save(out_dir, batch, aug, buffers, eval_out, train_out, losses, shapes, params, commit):
    out_dir.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(out_dir / "inputs.npz", **batch, **{"aug_" + k: v for k, v in aug.items()})
    np.savez_compressed(out_dir / "buffers.npz", **buffers)
    outs = {"eval_" + k: v.numpy() for k, v in eval_out.items()}
    outs.update({"train_" + k: v.numpy() for k, v in train_out.items()})
    outs.update({k: np.float32(v.item()) for k, v in losses.items()})
    np.savez_compressed(out_dir / "outputs.npz", **outs)
    meta = {
        "shapes": {k: list(v) for k, v in shapes.items()},
        "generated_sha256": fw.digest(params),
        "generated_moments": fw.moments(params),
        "centers": CENTERS,
        "image_size": IMG,
        "dinov2": "tests/models/fixtures/dinov2/plain",
    }
    (out_dir / "params.json").write_text(json.dumps(meta, indent=1) + "\n")
    import transformers

    (out_dir / "VERSIONS.txt").write_text(
        f"Leeiieeo/AG-Pose {commit}\ntorch {torch.__version__}\n"
        f"transformers {transformers.__version__}\nnumpy {np.__version__}\n"
    )


def main(public: str, commit: str, out_dir: str | None = None):
    net, net_module, loss_cfg, shapes, params = build_public(public)
    batch = make_batch(np.random.default_rng(0))
    rot_c = add_inlier_mask(batch)
    aug = fixed_augmentation()
    net_module.generate_augmentation = lambda b: (
        torch.from_numpy(aug["rotation"]),
        torch.from_numpy(aug["shift"])[:, None, :],
        torch.from_numpy(aug["scale"])[:, None],
    )
    results = run_public(net, net_module, loss_cfg, batch, rot_c)
    out = pathlib.Path(out_dir) if out_dir else OUT
    save(out, batch, aug, *results, shapes, params, commit)
    print({k: float(v) for k, v in results[3].items()})


if __name__ == "__main__":
    main(*sys.argv[1:4])
