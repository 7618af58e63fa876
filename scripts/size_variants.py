"""Scores the ways of reading ComPose's 3-D size off one trained network, on the same predictions.

ComPose's size is not trained (no loss term sees it): it is read off the network's outputs after
the Umeyama fit, so every rule here can be compared on one checkpoint without retraining. The
network runs once per frame; each rule then replaces the predicted size (rotation, translation
and the Umeyama scale stay as predicted) and the frames are scored by the same NOCS evaluator as
`bin/evaluate` (legacy IoU, the dpdn preset, stable tie order).

    python scripts/size_variants.py --workdir runs/compare/compose --num_frames 200
    python scripts/size_variants.py --model pretrained/compose_clutter_800 --split clutter

Prints a markdown table: IoU25/50/75 per rule, and per category the median relative error of
the box diagonal |‖size‖ - ‖size_gt‖| / ‖size_gt‖ (the instances file's `size_err`).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

RULES = ("completion", "nocs", "completion_scaled", "nocs_scaled", "trimmed_scaled")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--workdir")
    p.add_argument("--model")
    p.add_argument("--num_frames", type=int, default=200)
    p.add_argument("--split", default="test", choices=["test", "clutter"])
    p.add_argument("--occlusion", type=float, default=0.0)
    p.add_argument("--batch_size", type=int, default=24)
    args = p.parse_args(argv)
    if bool(args.workdir) == bool(args.model):
        p.error("give exactly one of --workdir or --model")

    import jax
    import jax.numpy as jnp

    from compose_jax.evaluators.nocs import NocsEvaluator
    from compose_jax.inference import predictor as predictor_mod
    from compose_jax.inference.evaluate import frame_result, predict_frames
    from compose_jax.inference.frames import make_frames
    from compose_jax.inference.runs import open_model
    from compose_jax.models.compose import size_from_outputs
    from compose_jax.train import model_config

    run = open_model(args.workdir, model_dir=args.model)
    mcfg = model_config(run.config)
    if getattr(mcfg, "arch", "compose") != "compose":
        raise SystemExit(f"error: {run.workdir} is not a ComPose network (arch {mcfg.arch!r})")
    # o_kpt is not among the Predictor's outputs; the forward reads OUTPUT_KEYS when it traces
    predictor_mod.OUTPUT_KEYS = predictor_mod.OUTPUT_KEYS + ("o_kpt",)
    predictor = predictor_mod.Predictor(run.model, use_rgb=mcfg.use_rgb, batch_size=args.batch_size)
    frames = make_frames(run.config.data, mcfg, occlusion=args.occlusion,
                         num_frames=args.num_frames, split=args.split)  # fmt: skip
    size_fn = jax.jit(size_from_outputs, static_argnames="rule")
    evaluators = {r: NocsEvaluator("dpdn", iou_mode="legacy", tie_order="stable") for r in RULES}
    diag_err: dict[str, dict[int, list[float]]] = {r: {} for r in RULES}
    scale_err: dict[int, list[float]] = {}
    for frame, out in predict_frames(predictor, frames):
        if not frame.inputs:
            continue
        gt_rows = [int(x["gt_index"]) for x in frame.inputs]
        gt_rt = frame.gt["gt_RTs"][gt_rows]
        gt_diag = np.cbrt(np.linalg.det(gt_rt[:, :3, :3])) * np.linalg.norm(
            frame.gt["gt_scales"][gt_rows], axis=1
        )
        cats = [int(x["category"]) for x in frame.inputs]
        for c, s, g in zip(cats, out["scale"], gt_diag):
            scale_err.setdefault(c, []).append(abs(float(s) - g) / g)
        for rule in RULES:
            size = np.asarray(size_fn(rule, jnp.asarray(out["rotation"]),
                                      jnp.asarray(out["translation"]), jnp.asarray(out["scale"]),
                                      jnp.asarray(out["p_com"]), jnp.asarray(out["o_kpt"])))  # fmt: skip
            evaluators[rule].add(frame_result(frame, dict(out, size=size)), where=frame.name)
            for c, d, g in zip(cats, np.linalg.norm(size, axis=1), gt_diag):
                diag_err[rule].setdefault(c, []).append(abs(float(d) - g) / g)

    names = ("bottle", "bowl", "camera", "can", "laptop", "mug")
    print(f"jax {jax.__version__}, {run.workdir} step {run.step}, split {args.split}, "
          f"{args.num_frames} frames, OccAug {args.occlusion}", file=sys.stderr)  # fmt: skip
    head = "| size rule | IoU25 | IoU50 | IoU75 | " + " | ".join(names) + " |"
    print(head)
    print("|---|" + "---:|" * (3 + len(names)))
    for rule in RULES:
        mean = evaluators[rule].compute().table()["mean"]
        med = [np.median(diag_err[rule].get(k, [np.nan])) for k in range(len(names))]
        print(f"| {rule} | {mean['IoU25']:.1f} | {mean['IoU50']:.1f} | {mean['IoU75']:.1f} | "
              + " | ".join(f"{m:.3f}" for m in med) + " |")  # fmt: skip
    med = [np.median(scale_err.get(k, [np.nan])) for k in range(len(names))]
    print("| (Umeyama scale s vs ‖size_gt‖) | | | | " + " | ".join(f"{m:.3f}" for m in med) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
