"""Batched, jitted inference of a trained ComPose model on lists of per-instance inputs."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import jax
import numpy as np

from compose_jax.models import forward as model_forward
from compose_jax.models import split_model

OUTPUT_KEYS = ("c_kpt", "p_kpt", "p_com", "rotation", "translation", "scale", "size")


class Predictor:
    """Runs `model` (eval mode) on padded batches of a fixed size, so it compiles once.

    Args:
      model: a ComPose nnx.Module (e.g. `compose_jax.inference.open_run(workdir).model`).
      use_rgb: whether the model takes `rgb` / `choose`.
      batch_size: the padded batch size.
    """

    def __init__(self, model: Any, *, use_rgb: bool, batch_size: int = 8):
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        model.eval()
        self.num_categories = int(model.config.num_categories)
        graphdef, params, rest = split_model(model)
        self.graphdef, self.state = graphdef, (params, rest)
        self.use_rgb, self.batch_size = bool(use_rgb), int(batch_size)

        def forward(state, points, category, rgb, choose):
            batch = {"points": points, "category": category, "rgb": rgb, "choose": choose}
            out, _ = model_forward(graphdef, *state, batch, train=False)
            return {k: getattr(out, k) for k in OUTPUT_KEYS}

        self.forward = jax.jit(forward)

    @classmethod
    def from_pretrained(cls, folder: str, *, batch_size: int = 8,
                        dinov2_weights: str | None = None) -> Predictor:  # fmt: skip
        """A Predictor of an exported model folder (bin/export; docs/pretrained.md).

        Args:
          folder: holds model.safetensors and config.json.
          batch_size: the padded batch size.
          dinov2_weights: the DINOv2 file of a network with the frozen DINOv2 (verified against
            its recorded sha256; required there).

        Raises:
          FileNotFoundError / ValueError: see `compose_jax.inference.pretrained.load_pretrained`.
        """
        from compose_jax.inference.runs import open_pretrained

        run = open_pretrained(folder, dinov2_weights=dinov2_weights)
        return cls(run.model, use_rgb=run.model.config.use_rgb, batch_size=batch_size)

    def arrays(self, inputs: Sequence[dict[str, Any]]) -> tuple:
        """(points (B, N, 3) f32, category (B,) i32, rgb or None, choose or None) of `inputs`.

        Raises:
          ValueError: a category that is not an integer id in [0, num_categories) (the jitted
            network cannot check its traced ids; see `ComPose.__call__`).
        """
        points = np.stack([np.asarray(x["points"], np.float32) for x in inputs])
        category = np.array([self._category_id(x["category"]) for x in inputs], np.int32)
        if not self.use_rgb:
            return points, category, None, None
        rgb = np.stack([np.asarray(x["rgb"], np.float32) for x in inputs])
        choose = np.stack([np.asarray(x["choose"], np.int32) for x in inputs])
        return points, category, rgb, choose

    def _category_id(self, value: Any) -> int:
        v = np.asarray(value)
        if v.shape != () or v.dtype.kind not in "iu":
            raise ValueError(
                f"category must be one integer id in [0, {self.num_categories}), got {value!r}"
            )
        if not 0 <= int(v) < self.num_categories:
            raise ValueError(
                f"category id {int(v)} is out of range: valid ids are 0..{self.num_categories - 1}"
            )
        return int(v)

    def __call__(self, inputs: Sequence[dict[str, Any]]) -> dict[str, np.ndarray]:
        """Outputs for every input, as numpy arrays with a leading axis of len(inputs)."""
        if not inputs:
            return {}
        chunks: list[dict[str, np.ndarray]] = []
        for start in range(0, len(inputs), self.batch_size):
            part = list(inputs[start : start + self.batch_size])
            n = len(part)
            part += [part[-1]] * (self.batch_size - n)  # pad with copies, dropped below
            out = self.forward(self.state, *self.arrays(part))
            chunks.append({k: np.asarray(v)[:n] for k, v in out.items()})
        return {k: np.concatenate([c[k] for c in chunks]) for k in chunks[0]}
