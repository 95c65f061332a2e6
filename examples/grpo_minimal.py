"""GRPO with your own policy in one plain loop, CleanRL style: TorchRL parts, nothing hidden.

A ``ProbabilisticActor`` of your own (here: an MLP on the ego status that corrects a constant-velocity
trajectory) is trained on logged scenes with the library's `SceneReplayEnv` (one step: observe a scene,
propose a whole trajectory, get its PDM score), TorchRL's `Collector`, `GroupRelativeAdvantage` and
`GRPOLoss`, as TorchRL's PPO tutorial trains its actor. docs/custom_policy.md walks through it.

    python examples/grpo_minimal.py --scenes runs/grpo_navsim/scenes --steps 50
"""

from __future__ import annotations

import argparse
import copy
import time

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import ProbabilisticActor
from torchrl.modules.distributions import IndependentNormal

from explorevla_rl import schema
from explorevla_rl.envs import SceneReplayEnv
from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.losses import GroupRelativeAdvantage, GRPOLoss
from explorevla_rl.rewards import PDMReward, RewardModule


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenes", default="runs/grpo_navsim/scenes",
                   help="scene dataset (train and test splits)")
    p.add_argument("--steps", type=int, default=50, help="collections, each followed by --epochs updates")
    p.add_argument("--scenes-per-step", type=int, default=8, help="scenes per collection (B)")
    p.add_argument("--group-size", type=int, default=8, help="trajectories sampled per scene (G)")
    p.add_argument("--epochs", type=int, default=2, help="gradient steps on each collection")
    p.add_argument("--learning-rate", type=float, default=1e-4, help="Adam learning rate")
    p.add_argument("--clip-epsilon", type=float, default=0.2, help="clip range of the importance ratio")
    p.add_argument("--kl-coef", type=float, default=0.01, help="weight of the KL to the initial policy")
    p.add_argument("--eval-scenes", type=int, default=40, help="test scenes scored before and after")
    p.add_argument("--seed", type=int, default=0, help="seeds the policy, the scene draws and the samples")
    return p.parse_args(argv)


class Planner(nn.Module):
    """``state [*R, 8] -> (loc, scale) [*R, 8, 3]``: constant velocity plus a learned residual, fixed noise.

    The exploration noise is fixed (std 0.22 m on x and y, 0.05 rad on the heading): GRPO then moves only
    the mean, and the KL to the reference measures how far the mean went.
    """

    def __init__(self, hidden: int = 64, std_xy_m: float = 0.22, std_heading_rad: float = 0.05) -> None:
        super().__init__()
        self.net = nn.Sequential(nn.Linear(schema.STATE_DIM, hidden), nn.Tanh(),
                                 nn.Linear(hidden, schema.NUM_POSES * 3))
        nn.init.zeros_(self.net[-1].weight)  # starts as constant velocity
        nn.init.zeros_(self.net[-1].bias)
        self.register_buffer("time_s", torch.arange(1, schema.NUM_POSES + 1) * schema.POSE_INTERVAL_S)
        self.register_buffer("std", torch.tensor([std_xy_m, std_xy_m, std_heading_rad]))

    def forward(self, state: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        x_m = state[..., :1] * self.time_s  # [*R, P]: v_x * t
        base = torch.stack([x_m, torch.zeros_like(x_m), torch.zeros_like(x_m)], dim=-1)  # [*R, P, 3]
        loc = base + self.net(state).unflatten(-1, (schema.NUM_POSES, 3))
        return loc, self.std.expand_as(loc)


def make_actor() -> ProbabilisticActor:
    """The policy: one Gaussian over the whole [8, 3] trajectory, so one log-prob per row."""
    module = TensorDictModule(Planner(), in_keys=[schema.STATE_KEY], out_keys=["loc", "scale"])
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=[schema.ACTION_KEY],
                              distribution_class=IndependentNormal,
                              distribution_kwargs={"event_dim": 2, "tanh_loc": False},
                              return_log_prob=True, log_prob_key=schema.ACTION_LOG_PROB_KEY)


def main(argv: list[str] | None = None) -> dict[str, float]:
    args = parse_args(argv)
    torch.manual_seed(args.seed)
    env = SceneReplayEnv(args.scenes, split="train", reward=RewardModule([PDMReward("v1")]),
                         num_scenes=args.scenes_per_step, group_size=args.group_size, seed=args.seed)
    actor = make_actor()
    reference = copy.deepcopy(actor).requires_grad_(False)  # the KL anchor: the policy before training
    advantage = GroupRelativeAdvantage()  # (R - group mean) / group std, written as "advantage" [N, 1]
    loss_fn = GRPOLoss(actor, clip_epsilon=args.clip_epsilon, kl_coef=args.kl_coef, reference_actor=reference)
    optimizer = torch.optim.Adam(actor.parameters(), lr=args.learning_rate)
    rows_per_step = args.scenes_per_step * args.group_size
    collector = Collector(env, actor, frames_per_batch=rows_per_step, total_frames=args.steps * rows_per_step,
                          auto_register_policy_transforms=False)
    before = evaluate(actor, args.scenes, split="test", max_scenes=args.eval_scenes)["pdms"]

    start = time.perf_counter()
    for step, batch in enumerate(collector, start=1):
        rows = advantage(batch.reshape(-1))  # [N, 1] -> [N]: B scenes x G trajectories, groups adjacent
        for _ in range(args.epochs):
            out = loss_fn(rows)
            loss = out["loss_objective"] + out["loss_kl"]
            optimizer.zero_grad()
            loss.backward()
            nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
            optimizer.step()
        collector.update_policy_weights_()
        if step % 10 == 0 or step == args.steps:
            print(f"step {step:3d}  reward {rows['next', 'reward'].mean():.3f}  kl {out['kl_ref']:.4f}  "
                  f"clip {out['clip_fraction']:.2f}  {time.perf_counter() - start:.0f} s")
    collector.shutdown()

    after = evaluate(actor, args.scenes, split="test", max_scenes=args.eval_scenes)["pdms"]
    print(f"test PDMS of the mean trajectory: {100 * before:.1f} before, {100 * after:.1f} after")
    return {"pdms_before": before, "pdms_after": after}


if __name__ == "__main__":
    main()
