"""Which trajectory changes does the world model's prediction follow? A per-counterfactual breakdown.

`eval-world-model` reports one action sensitivity: how often the predicted future for a changed
trajectory T' is closer to the render of T' than to the render of the expert's trajectory. This script
says why a kind of change scores what it scores. For each counterfactual of the evaluation (1.5 m left
and right, 0.5x and 1.5x speed), on the first ``--max-scenes`` test scenes:

* **render gap**: RGB mean squared error between the true futures of T' and of the expert: how much the
  change changes the frame at all;
* **tokenized render closer**: the share of scenes where the tokenizer's reconstruction of the render of
  T' is closer to it than to the expert's render: whether the tokens can hold the difference;
* **changed tokens**: the share of RGB tokens whose code differs between the two renders (what the loss
  of a counterfactual row asks to change);
* **logit KL**: the mean per-token KL divergence (nats) from the model's one-pass token distribution for
  the expert's trajectory to the one for T' (every future token masked): whether the model's
  distribution reads the change at all, before decoding;
* **embedding change**: how far the model's trajectory embedding of T' is from the expert's, at the first
  pose (the one 0.5 s ahead, where the future frame is) and over all poses (L2 per pose token);
* **prediction moves**: RGB mean squared error between the predictions for T' and for the expert: how
  much the model's prediction follows the change (compare it with the render gap);
* **closer**: the action sensitivity of that counterfactual (as `eval-world-model`).

``--state-speed`` adds a probe of a shortcut: the prediction for the expert's trajectory with the ego
status's longitudinal velocity and acceleration scaled by 0.5 and 1.5. A model that read forward motion
from the ego status instead of the trajectory would move there.

``--horizon-s`` renders the futures that far ahead (for a model trained on futures at that horizon;
the scenes' own future frame is then replaced by the render along the expert's trajectory).

Usage (a stage-1 checkpoint and its synthetic scenes):
    python benchmarks/world_model_motion.py --scenes runs/grpo_navsim/scenes \
        --checkpoint runs/grpo_navsim/stage1 --max-scenes 100 --state-speed
"""

from __future__ import annotations

import argparse
import functools
import json
from pathlib import Path

import torch

from explorevla_rl.scenes import SceneDataset
from explorevla_rl.scenes.synthetic.render import render_future
from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.checkpoint import load_checkpoint
from explorevla_rl.world_model.counterfactuals import render_counterfactuals
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.entropy import decode_future
from explorevla_rl.world_model.evaluation import COUNTERFACTUALS, counterfactual_set

#: ego-status scalings of the --state-speed probe
STATE_SPEED_FACTORS = (0.5, 1.5)


@torch.no_grad()
def motion_breakdown(model, arrays: SceneArrays, scenes, *, horizon_s: float, chunk: int = 10,
                     state_speed: bool = False) -> dict[str, dict[str, float]]:
    """The numbers of the module docstring, per counterfactual name (and per state scaling)."""
    render_fn = functools.partial(render_future, horizon_s=horizon_s)
    cf = counterfactual_set(arrays.expert)  # [N, C, P, 3]
    expert_rgb, _ = render_counterfactuals(scenes, arrays.expert[:, None], render_fn=render_fn)
    cf_rgb, _ = render_counterfactuals(scenes, cf, render_fn=render_fn)  # [N, C, 3, H, W]
    truth = expert_rgb.float() / 255.0  # [N, 1, 3, H, W]
    render = cf_rgb.float() / 255.0
    tok = model.tokenizer
    codes = torch.stack([tok.encode_rgb(cf_rgb[:, j]) for j in range(cf.shape[1])], 1)  # [N, C, M]
    rec = torch.stack([tok.decode_rgb(codes[:, j]) for j in range(cf.shape[1])], 1)
    changed = (codes != tok.encode_rgb(expert_rgb[:, 0])[:, None]).double().mean(-1)  # [N, C]
    expert_embedding = model.embed_trajectory(arrays.expert.float())  # [N, P, D]
    embedding_change = torch.stack([(model.embed_trajectory(cf[:, j].float()) - expert_embedding).norm(dim=-1)
                                    for j in range(cf.shape[1])], 1)  # [N, C, P]
    preds, kls, probes = [], [], {f: [] for f in STATE_SPEED_FACTORS}
    for start in range(0, len(arrays), chunk):
        sl = slice(start, start + chunk)
        image, state, command = arrays.image[sl], arrays.state[sl], arrays.command[sl]
        traj = torch.cat([arrays.expert[sl, None], cf[sl]], dim=1).float()  # [b, 1 + C, P, 3]
        preds.append(decode_future(model, image, state, command, traj)[0])  # [b, 1 + C, 3, H, W]
        logp = model.future_logits(image, state, command, traj)[0].float().log_softmax(-1)  # [b, 1+C, M, K]
        kl = (logp[:, 1:].exp() * (logp[:, 1:] - logp[:, :1])).sum(-1).mean(-1)  # [b, C] nats per token
        kls.append(kl)
        if state_speed:
            for factor in STATE_SPEED_FACTORS:
                scaled = state.clone()
                scaled[:, [0, 2]] *= factor  # v_x (m/s) and a_x (m/s^2), `schema.STATE_FEATURES`
                probes[factor].append(decode_future(model, image, scaled, command, traj[:, :1])[0][:, 0])
    pred, kl = torch.cat(preds), torch.cat(kls)
    out: dict[str, dict[str, float]] = {}
    for j, (name, _, _) in enumerate(COUNTERFACTUALS):
        own, expert = WF.image_mse(pred[:, 1 + j], render[:, j]), WF.image_mse(pred[:, 1 + j], truth[:, 0])
        out[name] = {
            "render_gap": float(WF.image_mse(render[:, j], truth[:, 0]).mean()),
            "tokenized_render_closer": float((WF.image_mse(rec[:, j], render[:, j])
                                              < WF.image_mse(rec[:, j], truth[:, 0])).double().mean()),
            "changed_tokens": float(changed[:, j].mean()),
            "embedding_change_first_pose": float(embedding_change[:, j, 0].mean()),
            "embedding_change_mean": float(embedding_change[:, j].mean()),
            "logit_kl_nats": float(kl[:, j].mean()),
            "prediction_moves": float(WF.image_mse(pred[:, 1 + j], pred[:, 0]).mean()),
            "closer": float((own < expert).double().mean()),
        }
    for factor, parts in probes.items():
        if parts:
            moved = WF.image_mse(torch.cat(parts), pred[:, 0])  # [N]
            out[f"ego status v_x x{factor}"] = {"prediction_moves": float(moved.mean())}
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scenes", type=Path, required=True, help="a synthetic scene dataset")
    p.add_argument("--checkpoint", type=Path, required=True, help="a stage-1 checkpoint directory")
    p.add_argument("--split", default="test")
    p.add_argument("--max-scenes", type=int, default=100)
    p.add_argument("--horizon-s", type=float, default=0.5, help="how far ahead the futures are rendered")
    p.add_argument("--state-speed", action="store_true", help="also probe the ego-status shortcut")
    p.add_argument("--json", type=Path, default=None, help="write the numbers here")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    ds = SceneDataset(args.scenes, split=args.split)
    rows = list(range(min(args.max_scenes, len(ds))))
    arrays = SceneArrays.from_scenes(ds.batch(rows), torch.tensor(rows))
    model, _ = load_checkpoint(args.checkpoint)
    model.eval()
    result = motion_breakdown(model, arrays, [ds[i] for i in rows], horizon_s=args.horizon_s,
                              state_speed=args.state_speed)
    print(f"{len(rows)} {args.split} scenes, futures {args.horizon_s} s ahead (RGB MSE, images in [0, 1])")
    columns = {"render_gap": "render gap", "tokenized_render_closer": "tokenized render closer",
               "changed_tokens": "changed tokens", "embedding_change_first_pose": "embedding change, pose 1",
               "embedding_change_mean": "embedding change, mean", "logit_kl_nats": "logit KL (nats)",
               "prediction_moves": "prediction moves", "closer": "closer (sensitivity)"}
    print("| change | " + " | ".join(columns.values()) + " |")
    print("|---" * (len(columns) + 1) + "|")
    for name, row in result.items():
        cells = [f"{row[k]:.4f}" if k in row else "" for k in columns]
        print(f"| {name} | " + " | ".join(cells) + " |")
    if args.json is not None:
        args.json.write_text(json.dumps({"command": vars(args) | {"scenes": str(args.scenes),
                                                                 "checkpoint": str(args.checkpoint),
                                                                 "json": str(args.json)},
                                         "rows": result}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
