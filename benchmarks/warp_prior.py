"""The ground-plane warp alone as a world model: how near is the warped current frame to the true future?

For the first ``--max-scenes`` test scenes of a synthetic dataset, the current frame is warped to the
pose of each trajectory at the future frame's time (`explorevla_rl.world_model.warp.ground_plane_warp`)
and compared, in pixels, with the renderer's true future for that trajectory:

* **PSNR** of the warp along the expert's trajectory against the logged future, beside the copy-last
  baseline (the current frame itself), as `eval-world-model` reports them for a trained model;
* for each counterfactual of `eval-world-model` (1.5 m left and right, 0.5x and 1.5x speed) the share of
  scenes whose warp is nearer the render of the changed trajectory than the render of the expert's (the
  action sensitivity of the prior, which no training gave it), and the render gap (the mean squared error
  between the two renders).

No model and no tokenizer: this is what the geometry alone says about where the view goes.

Usage (synthetic scenes, e.g. the main job's):
    python benchmarks/warp_prior.py --scenes runs/grpo_navsim/scenes --max-scenes 100
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from explorevla_rl.scenes import SceneDataset
from explorevla_rl.scenes.synthetic.render import render_future
from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.evaluation import COUNTERFACTUALS, counterfactual_set
from explorevla_rl.world_model.warp import FUTURE_POSE_INDEX, SYNTHETIC_CAMERA, ground_plane_warp


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=Path, required=True, help="synthetic scene dataset directory")
    parser.add_argument("--split", default="test", help="which split (default %(default)s)")
    parser.add_argument("--max-scenes", type=int, default=100, help="first N scenes (default %(default)s)")
    args = parser.parse_args(argv)

    ds = SceneDataset(args.scenes, split=args.split)
    n = min(args.max_scenes, len(ds))
    scenes = [ds[i] for i in range(n)]
    batch = ds.batch(list(range(n)))
    current = batch.camera_image[:, -1].float() / 255  # [N, 3, H, W]
    logged = batch.future_image[:, 0].float() / 255
    expert = batch.expert_poses.double()  # [N, P, 3]
    warped, _ = ground_plane_warp(current, expert[:, FUTURE_POSE_INDEX].float(), camera=SYNTHETIC_CAMERA)
    print(f"{n} {args.split} scenes, futures 0.5 s ahead, the synthetic camera {SYNTHETIC_CAMERA}")
    warp_db, copy_db = float(WF.psnr_db(warped, logged).mean()), float(WF.psnr_db(current, logged).mean())
    print(f"PSNR of the future: the warp along the expert {warp_db:.2f} dB | copy-last {copy_db:.2f} dB")
    print("| change | render gap (MSE) | warp nearer its own render |")
    print("|---|---|---|")
    changed = counterfactual_set(expert)  # [N, C, P, 3]
    for j, (name, _, _) in enumerate(COUNTERFACTUALS):
        render = torch.stack([render_future(scenes[i], changed[i, j])[0] for i in range(n)]).float() / 255
        pose = changed[:, j, FUTURE_POSE_INDEX].float()  # [N, 3]
        warp_j, _ = ground_plane_warp(current, pose, camera=SYNTHETIC_CAMERA)
        nearer = (WF.image_mse(warp_j, render) < WF.image_mse(warp_j, logged)).float().mean()
        print(f"| {name} | {float(WF.image_mse(render, logged).mean()):.4f} | {float(nearer):.2f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
