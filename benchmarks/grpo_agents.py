"""What does a residual GRPO head gain from knowing the agents ahead? True features, one axis at a time.

The default residual head reads the ego status and the command. This script trains the same head (the
main job's preset, `small_cpu(policy="residual")`) over the same frozen camera-only stage 1, but gives it
five more inputs, the agent features of `explorevla_rl.scenes.privileged`, taken from:

* ``true``: the scenes' logged agents (a privileged upper bound: no camera policy has them);
* ``true_distance``: the true distances and agent count, the closing speeds blanked (0);
* ``true_closing``: the true closing speeds, the distances blanked (60 m, an empty slot) and the count 0;
* ``ridge``: a ridge regression from the stage-1 planner's own features (its plan queries' mean hidden
  state, with the ego status) to the logged agents, fitted on the training scenes: what stage 1 sees.

``--mode readout`` trains nothing: it prints how well each agent feature can be read on the held-out
scenes (R^2) from the ego status alone and from stage 1's features (ridge fits on the training scenes),
and from an `AgentPerception` checkpoint (``--perception DIR``).

The camera perception the library trains (`explorevla_rl.world_model.AgentPerception`) is measured by
``grpo_heldout.py --set '{"policy": "residual", "perception_checkpoint": DIR}'``. Each mode trains one GRPO
run (600 steps) and scores its mean plan on the held-out scenes against stage 1 and stage 1's best of 6
(the share of that gap closed, `explorevla_rl.eval.gap_share`); the run's own test split is scored by the
loop (a record). Nothing here is chosen on the test split.

    OMP_NUM_THREADS=1 python benchmarks/grpo_agents.py --run runs/grpo_navsim --heldout runs/val2 \\
        --out runs/agents --mode true_closing --seed 0
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np
import torch
from sklearn.linear_model import RidgeCV
from torch import nn

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.eval.gap_share import gap_share
from explorevla_rl.eval.tables import paired_difference
from explorevla_rl.policies import ResidualPlanner, make_trajectory_actor
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.privileged import CORRIDOR_LENGTH_M, agent_features
from explorevla_rl.training.builders import load_policy_model
from explorevla_rl.training.config import small_cpu
from explorevla_rl.training.functional import r_squared
from explorevla_rl.training.grpo import train_grpo
from explorevla_rl.training.perception import perception_quality
from explorevla_rl.world_model.checkpoint import load_agent_perception

MODES = ("true", "true_distance", "true_closing", "ridge", "readout")
EGO = schema.STATE_DIM
DISTANCES, CLOSING, COUNT = [0, 2], [1, 3], 4  # columns of schema.PRIVILEGED_AGENT_FEATURES


class _KnownAgents(nn.Module):
    """The camera-only stage 1 declared as a privileged planner, so that the actor hands the residual head
    ``[ego status | agent features]``; it plans from the ego status alone (or returns the plan given)."""

    def __init__(self, model: nn.Module) -> None:
        super().__init__()
        self.model = model
        self.config = dataclasses.replace(model.config, privileged_agents=True)
        self.given: tuple[torch.Tensor, torch.Tensor] | None = None

    def plan(self, image, state, command):
        return self.given if self.given is not None else self.model.plan(image, state[:, :EGO], command)


class AgentsHead(nn.Module):
    """The residual head over ``_KnownAgents``, its agent inputs replaced as ``mode`` says."""

    def __init__(self, model: nn.Module, noise, mode: str, ridge: tuple[torch.Tensor, torch.Tensor] | None):
        super().__init__()
        self.known = _KnownAgents(model)
        self.residual = ResidualPlanner(self.known, noise)
        self.mode = mode
        if ridge is not None:
            self.register_buffer("ridge_weight", ridge[0])  # [D + S, 5]
            self.register_buffer("ridge_bias", ridge[1])  # [5]

    @property
    def config(self):
        return self.known.config

    def plan(self, image, state, command):
        ego = state[:, :EGO]  # [N, S]; state[:, S:] the true agents [N, 5]
        with torch.no_grad():
            loc, log_std, features = plan_with_features(self.known.model, image, ego, command)
            agents = state[:, EGO:].clone()  # [N, 5]
            if self.mode == "true_distance":
                agents[:, CLOSING] = 0
            elif self.mode == "true_closing":
                agents[:, DISTANCES] = CORRIDOR_LENGTH_M
                agents[:, COUNT] = 0
            elif self.mode == "ridge":
                x = torch.cat([features, ego], 1).to(self.ridge_weight.dtype)  # [N, D + S]
                agents = (x @ self.ridge_weight + self.ridge_bias).to(state.dtype)
        self.known.given = (loc, log_std)
        try:
            return self.residual.plan(image, torch.cat([ego, agents], 1), command)
        finally:
            self.known.given = None


def plan_with_features(model: nn.Module, image, state, command):
    """The stage-1 plan and what its trajectory head read: the plan queries' hidden state, averaged.

    Shapes: -> loc, log_std [N, P, 3], features [N, D]
    """
    captured: list[torch.Tensor] = []
    hook = model.traj_head.register_forward_hook(lambda _m, args, _o: captured.append(args[0].mean(1)))
    try:
        loc, log_std = model.plan(image, state, command)
    finally:
        hook.remove()
    return loc, log_std, captured[0]


@torch.no_grad()
def planner_features(model: nn.Module, scenes, batch_size: int = 100) -> torch.Tensor:
    """The stage-1 planner's plan-query features with the ego status. Shapes: scenes [N] -> [N, D + S]."""
    out = []
    for start in range(0, scenes.batch_size[0], batch_size):
        obs = scene_observation(scenes[start:start + batch_size])
        features = plan_with_features(model, obs[schema.IMAGE_KEY], obs[schema.STATE_KEY],
                                      obs[schema.COMMAND_KEY])[2]
        out.append(torch.cat([features, obs[schema.STATE_KEY]], 1))
    return torch.cat(out).double()


def print_readout(model: nn.Module, train, held, perception: Path | None) -> None:
    """R^2 on ``held`` of each agent feature, read by ridge fits on ``train`` and by ``perception``."""
    target_train, target_held = agent_features(train).double(), agent_features(held).double()
    features_train, features_held = planner_features(model, train), planner_features(model, held)
    rows = {"the ego status alone (ridge)": (features_train[:, -EGO:], features_held[:, -EGO:]),
            "stage 1's plan-query features and the ego status (ridge)": (features_train, features_held)}
    print("R^2 on the held-out scenes: " + " | ".join(schema.PRIVILEGED_AGENT_FEATURES))
    for name, (x_train, x_held) in rows.items():
        fit = RidgeCV(alphas=np.logspace(-3, 3, 13)).fit(x_train.numpy(), target_train.numpy())
        r2 = r_squared(torch.tensor(fit.predict(x_held.numpy())), target_held)
        print(f"{name}: " + " | ".join(f"{v:.2f}" for v in r2.tolist()))
    if perception is not None:
        quality = perception_quality(load_agent_perception(perception), held)
        print(f"AgentPerception {perception}: " + " | ".join(f"{v:.2f}" for v in quality.values()))


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--heldout", type=Path, required=True, help="held-out scenes (every split is scored)")
    p.add_argument("--out", type=Path, required=True, help="runs, and MODE_seedS.json / .pt, go here")
    p.add_argument("--mode", choices=MODES, required=True, help="where the head's agent inputs come from")
    p.add_argument("--seed", type=int, default=0, help="the GRPO run's seed")
    p.add_argument("--steps", type=int, default=None, help="GRPO steps (default: the preset's)")
    p.add_argument("--perception", type=Path, default=None,
                   help="with --mode readout: also the R^2 of this AgentPerception checkpoint")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    model = load_policy_model(args.run / "stage1")
    train_ds = SceneDataset(args.run / "scenes", split="train")
    train = train_ds.batch(list(range(len(train_ds))))
    if args.mode == "readout":
        held_ds = SceneDataset(args.heldout)
        print_readout(model, train, held_ds.batch(list(range(len(held_ds)))), args.perception)
        return 0
    ridge = None
    if args.mode == "ridge":
        fit = RidgeCV(alphas=np.logspace(-3, 3, 13)).fit(planner_features(model, train).numpy(),
                                                         agent_features(train).double().numpy())
        ridge = torch.tensor(fit.coef_.T), torch.tensor(fit.intercept_)
        print(f"ridge alpha {fit.alpha_}", flush=True)
    config = small_cpu(policy="residual", scenes=str(args.run / "scenes"),
                       stage1_checkpoint=str(args.run / "stage1"),
                       out_dir=str(args.out / f"{args.mode}_seed{args.seed}"), seed=args.seed, logger="none",
                       progress=False, eval_every=0, checkpoint_every=0, resume=False,
                       **({} if args.steps is None else {"steps": args.steps}))
    torch.manual_seed(args.seed)  # the head's first layer is drawn here, before the loop seeds its own draws
    head = AgentsHead(model, config.noise_model(), args.mode, ridge)
    actor = make_trajectory_actor(head, noise=config.noise_model())
    start = time.perf_counter()
    summary = train_grpo(config, actor=actor)
    wall_s = time.perf_counter() - start
    head.eval()
    held_ds = SceneDataset(args.heldout)
    held = held_ds.batch(list(range(len(held_ds))))
    base = evaluate(make_trajectory_actor(model, noise=config.noise_model()), held, best_of_n=6,
                    return_trajectories=True)
    new = evaluate(actor, held, return_trajectories=True)
    scores = {"base": base["scene_scores"], "oracle": base["best_scene_scores"], "new": new["scene_scores"]}
    torch.save(scores, args.out / f"{args.mode}_seed{args.seed}.pt")
    change = paired_difference(new["scene_scores"], base["scene_scores"])
    share = gap_share(new["scene_scores"], base["scene_scores"], base["best_scene_scores"])
    evals = {k: v.get("pdms") for k, v in summary["evals"].items()}  # the run's test split: step 0, last
    result = dict(mode=args.mode, seed=args.seed, wall_s=wall_s, base=float(base["scene_scores"].mean()),
                  oracle=float(base["best_scene_scores"].mean()), new=float(new["scene_scores"].mean()),
                  delta=change, share=share, test_evals=evals)
    (args.out / f"{args.mode}_seed{args.seed}.json").write_text(json.dumps(result, default=str))
    print(f"{args.mode} seed {args.seed} ({wall_s:.0f} s): held-out {100 * result['new']:.2f}, "
          f"{100 * change['delta']:+.2f} +- {100 * change['se']:.2f} over stage 1 "
          f"({100 * result['base']:.2f}); {100 * share['share']:.0f} % of the gap to its best of 6 "
          f"({100 * result['oracle']:.2f}; 95 % interval over scenes {100 * share['low']:.0f} % to "
          f"{100 * share['high']:.0f} %); the run's test split {100 * evals[str(config.steps)]:.2f} (record)",
          flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
