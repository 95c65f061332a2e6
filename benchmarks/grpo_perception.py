"""Can a policy that sees only what ours sees learn what the reward asks for? A perception probe.

GRPO moves the policy's mean towards the samples of each group that scored better. The samples that
score better differ from scene to scene: driving faster pays ego progress on an empty road and costs
time-to-collision behind a slower car. A policy gains from RL only where its input tells those scenes
apart. This script measures how much of the achievable gain each kind of input allows, without RL:

1. For every scene, the stage-1 mean plan is driven at a few constant speed offsets (the kinematic
   noise model's first coefficient: ``--offsets`` m/s at the horizon) and each candidate is scored with
   PDMS v1: the "menu" a speed-exploring policy chooses from.
2. A classifier fitted on the training scenes picks one offset per scene from an input; the held-out
   scenes are scored with its pick. Inputs: nothing (one offset for every scene: the best a blind policy
   can learn), the ego status (``state``), the stage-1 policy's own plan features (its plan queries'
   hidden states: what GRPO can condition on), and the true agents around the ego (``agents``: distance
   and closing speed of the two nearest agents in the ego's corridor, read from the scene's tracks,
   `explorevla_rl.scenes.privileged`; the policy never receives them).
3. The oracle picks each scene's best offset (the menu's best-of-N).

4. The same head trained by GRPO instead (``--grpo-steps``): a Gaussian over the speed offset whose mean
   reads the input, with GRPO's group-scaled advantage and with the batch-scaled one (`grpo_head`).

A gain that only the ``agents`` input reaches is a gain that needs perception the policy does not have.

Usage (the main job's run and a held-out dataset of another dataset seed):
    OMP_NUM_THREADS=1 python benchmarks/grpo_perception.py --run runs/grpo_navsim --heldout runs/val2 \
        --out runs/perception.json
"""

from __future__ import annotations

import argparse
import json
import math
import time
from pathlib import Path

import numpy as np
import torch
from grpo_steering import offset_plans  # this folder is on sys.path when the script runs
from sklearn.ensemble import HistGradientBoostingRegressor

from explorevla_rl import schema
from explorevla_rl.envs.scene_replay import scene_observation
from explorevla_rl.losses.functional import group_advantages
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.privileged import CORRIDOR_LENGTH_M, agent_features
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.training.builders import load_policy_model

INPUTS = ("none", "state", "policy", "agents", "policy+agents")


@torch.no_grad()
def menu(model: torch.nn.Module, scenes: Scene, offsets_mps: torch.Tensor, scorer: PDMScorer,
         batch_size: int = 64) -> dict[str, torch.Tensor]:
    """Each scene's stage-1 plan at every speed offset, scored; and the inputs a picker may read.

    Shapes: -> pdms [N, O]; state [N, 8]; policy [N, D]; agents [N, 5] (`explorevla_rl.scenes.privileged`)
    """
    captured: list[torch.Tensor] = []
    hook = model.traj_head.register_forward_hook(lambda _m, args, _o: captured.append(args[0].mean(1)))
    pdms, state, policy, locs = [], [], [], []
    try:
        n = scenes.batch_size[0]
        for start in range(0, n, batch_size):
            batch = scenes[start:start + batch_size]
            obs = scene_observation(batch)
            loc, _ = model.plan(obs[schema.IMAGE_KEY], obs[schema.STATE_KEY], obs[schema.COMMAND_KEY])
            candidates = offset_plans(loc, offsets_mps, axis="speed")  # [b, O, P, 3]
            out = scorer(scorer.prepare(batch), candidates)  # [b, O]
            pdms.append(out["score"].double())
            locs.append(loc.double())
            state.append(obs[schema.STATE_KEY].double())
            policy.append(captured.pop().double())
    finally:
        hook.remove()
    return {"pdms": torch.cat(pdms), "state": torch.cat(state), "policy": torch.cat(policy),
            "agents": agent_features(scenes).double(), "loc": torch.cat(locs),
            "prepared": scorer.prepare(scenes)}


def offset_pdms(data: dict, index: torch.Tensor, offset_mps: torch.Tensor, scorer: PDMScorer) -> torch.Tensor:
    """PDMS of the stage-1 plans of scenes ``index`` driven at ``offset_mps``.

    Shapes: index [b], offset_mps [b, G] -> [b, G]
    """
    candidates = offset_plans(data["loc"][index], offset_mps, axis="speed")  # [b, G, P, 3]
    return scorer(data["prepared"], candidates, scene_index=index)["score"].double()


def features(data: dict[str, torch.Tensor], name: str, n: int) -> np.ndarray:
    if name == "none":
        return np.zeros((n, 1))
    return torch.cat([data[part] for part in name.split("+")], dim=1).numpy()


def pick_scores(train: dict, test: dict, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Held-out PDMS of the offset picked from input ``name``, and the picks. Shapes: -> [N], [N].

    The picker predicts each offset's PDMS from the input (one gradient-boosted regressor per offset,
    fitted on the training scenes) and takes the offset with the highest prediction: the decision rule
    that maximises the expected reward given what the input tells.
    """
    n_train, n_test = train["pdms"].shape[0], test["pdms"].shape[0]
    if name == "none":  # one offset for every scene: the best on average over the training scenes
        pick = np.full(n_test, int(train["pdms"].mean(0).argmax()))
    else:
        x_train, x_test = features(train, name, n_train), features(test, name, n_test)
        predicted = np.stack([
            HistGradientBoostingRegressor(max_iter=200, learning_rate=0.05, random_state=0)
            .fit(x_train, train["pdms"][:, o].numpy()).predict(x_test)
            for o in range(train["pdms"].shape[1])], axis=1)  # [N, O]
        pick = predicted.argmax(1)
    got = test["pdms"].numpy()[np.arange(n_test), pick]
    return got, pick


def grpo_head(train: dict, test: dict, name: str, *, scale: str, seed: int, steps: int,
              scorer: PDMScorer, scenes_per_step: int = 32, group_size: int = 8, std_mps: float = 1.0,
              learning_rate: float = 0.01) -> tuple[np.ndarray, np.ndarray]:
    """Train a head ``input -> speed offset`` with GRPO on the training scenes; held-out PDMS of its
    mean offset and the offsets. Shapes: -> [N], [N] (held-out scenes).

    The head (one hidden layer, last layer zero: it starts at stage 1's plan) is a Gaussian policy over
    the constant speed offset with a fixed std; each step draws ``scenes_per_step`` training scenes, samples
    ``group_size`` offsets per scene, scores the offset plans with PDMS and takes one policy-gradient step
    with the group-relative advantage of ``scale`` (`group_advantages`): GRPO, on a policy whose only
    freedom is how fast to drive and whose only input is ``name``.
    """
    generator = torch.Generator().manual_seed(seed)
    torch.manual_seed(seed)
    n_train = train["pdms"].shape[0]
    x_train = torch.as_tensor(features(train, name, n_train), dtype=torch.float32)
    x_test = torch.as_tensor(features(test, name, test["pdms"].shape[0]), dtype=torch.float32)
    mean, std = x_train.mean(0), x_train.std(0).clamp_min(1e-6)
    x_train, x_test = (x_train - mean) / std, (x_test - mean) / std
    head = torch.nn.Sequential(torch.nn.Linear(x_train.shape[1], 32), torch.nn.Tanh(), torch.nn.Linear(32, 1))
    torch.nn.init.zeros_(head[2].weight)
    torch.nn.init.zeros_(head[2].bias)
    optimizer = torch.optim.Adam(head.parameters(), lr=learning_rate)
    group_ids = torch.arange(scenes_per_step).repeat_interleave(group_size)  # [b * G]
    for _ in range(steps):
        index = torch.randperm(n_train, generator=generator)[:scenes_per_step]  # [b]
        mu = head(x_train[index])[:, 0]  # [b] m/s
        offset = mu.detach()[:, None] + std_mps * torch.randn(len(index), group_size, generator=generator)
        pdms = offset_pdms(train, index, offset.double(), scorer)  # [b, G]
        advantage = group_advantages(pdms.reshape(-1).float(), group_ids, scale=scale).advantage
        log_prob = -0.5 * ((offset - mu[:, None]) / std_mps) ** 2  # [b, G], up to a constant
        loss = -(advantage.view_as(log_prob) * log_prob).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        mu_test = head(x_test)[:, 0].double()  # [N]
    index = torch.arange(test["pdms"].shape[0])
    return offset_pdms(test, index, mu_test[:, None], scorer)[:, 0].numpy(), mu_test.numpy()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", type=Path, required=True, help="a main-job run directory (scenes/, stage1/)")
    p.add_argument("--heldout", type=Path, required=True, help="a dataset none of whose scenes trained")
    p.add_argument("--out", type=Path, required=True, help="results JSON")
    p.add_argument("--offsets", type=float, nargs="+", default=[-3.0, -1.5, 0.0, 1.5, 3.0],
                   help="constant speed offsets (m/s at the horizon); 0 must be one of them")
    p.add_argument("--grpo-steps", type=int, default=200,
                   help="steps of the GRPO-trained offset head per input and scale (0: skip it)")
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2], help="seeds of the GRPO head")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    offsets = torch.tensor(args.offsets, dtype=torch.float64)
    zero = int((offsets == 0).nonzero()[0, 0]) if (offsets == 0).any() else None
    if zero is None:
        raise SystemExit("--offsets must include 0 (the stage-1 plan itself)")
    model = load_policy_model(args.run / "stage1").eval()
    scorer = PDMScorer("v1")
    start = time.perf_counter()
    data = {}
    for split, root, name in (("train", args.run / "scenes", "train"), ("heldout", args.heldout, None)):
        ds = SceneDataset(root, split=name) if name else SceneDataset(root)
        data[split] = menu(model, ds.batch(list(range(len(ds)))), offsets, scorer)
        print(f"{split}: {len(ds)} scenes, menu of {offsets.numel()} offsets scored "
              f"({time.perf_counter() - start:.0f} s)", flush=True)
    test = data["heldout"]
    base = test["pdms"][:, zero].numpy()
    n = base.shape[0]
    rows = {"stage 1 (offset 0)": {"pdms": float(base.mean()), "delta": 0.0, "se": 0.0}}
    for name in INPUTS:
        got, pick = pick_scores(data["train"], test, name)
        diff = got - base
        rows[f"pick from {name}"] = {"pdms": float(got.mean()), "delta": float(diff.mean()),
                                     "se": float(diff.std(ddof=1) / math.sqrt(n)),
                                     "picks": np.bincount(pick, minlength=offsets.numel()).tolist()}
    for name in INPUTS if args.grpo_steps > 0 else ():
        for scale in ("group", "batch"):
            for seed in args.seeds:
                got, mu = grpo_head(data["train"], test, name, scale=scale, seed=seed, steps=args.grpo_steps,
                                    scorer=scorer)
                diff = got - base
                rows[f"GRPO head on {name}, {scale} scale, seed {seed}"] = {
                    "pdms": float(got.mean()), "delta": float(diff.mean()),
                    "se": float(diff.std(ddof=1) / math.sqrt(n)), "mean_offset_mps": float(mu.mean()),
                    "offset_std_mps": float(mu.std())}
                print(f"GRPO head on {name}, {scale} scale, seed {seed}: {100 * diff.mean():+.2f} "
                      f"(mean offset {mu.mean():+.2f} m/s)", flush=True)
    best = test["pdms"].max(1).values.numpy()
    gap = best - base
    rows["oracle (best offset per scene)"] = {"pdms": float(best.mean()), "delta": float(gap.mean()),
                                              "se": float(gap.std(ddof=1) / math.sqrt(n))}
    # what the scenes that need a slower plan look like: the best offset against the agents ahead
    best_offset = offsets[test["pdms"].argmax(1)]
    gain = test["pdms"].max(1).values - test["pdms"][:, zero]
    lead = test["agents"][:, 0] < CORRIDOR_LENGTH_M
    split_rows = {}
    for label, mask in (("agent ahead in the corridor", lead), ("corridor empty", ~lead)):
        m = mask & (gain > 1e-9)
        split_rows[label] = {"scenes": int(mask.sum()), "improvable": int(m.sum()),
                             "best offset mean (m/s)": float(best_offset[m].mean()) if m.any() else None,
                             "slower is best": int((best_offset[m] < 0).sum()),
                             "faster is best": int((best_offset[m] > 0).sum())}
    result = {"offsets_mps": args.offsets, "heldout_scenes": n, "rows": rows, "by_corridor": split_rows,
              "mean_pdms_per_offset": test["pdms"].mean(0).tolist()}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    result["train_mean_pdms_per_offset"] = data["train"]["pdms"].mean(0).tolist()
    args.out.write_text(json.dumps(result, indent=1))
    print("train PDMS per offset: "
          + " / ".join(f"{100 * v:.2f}" for v in result["train_mean_pdms_per_offset"]))
    print(f"held-out PDMS per offset {args.offsets}: "
          + " / ".join(f"{100 * v:.2f}" for v in result["mean_pdms_per_offset"]))
    for name, row in rows.items():
        extra = f"  picks {row['picks']}" if "picks" in row else ""
        if "mean_offset_mps" in row:
            extra = f"  offset {row['mean_offset_mps']:+.2f} +- {row['offset_std_mps']:.2f} m/s"
        print(f"{name:34s} {100 * row['pdms']:6.2f}  {100 * row['delta']:+.2f} +- {100 * row['se']:.2f}"
              f"{extra}")
    for label, row in split_rows.items():
        print(f"{label}: {row}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
