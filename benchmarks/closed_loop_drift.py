"""Why open-loop GRPO drives off straight roads in closed loop: the policies' drift and a transplant test.

Reads the output of ``examples/closed_loop_eval.py`` (its policies and test scenes) and, on the straight-road
test scenarios only:

1. drives every learned policy in closed loop (non-reactive) and reports the ego's mean lateral offset
   from its lane centre at 5 s and 10 s, and how the plan's first pose answers the offset and the heading
   error (least-squares slopes: a policy that steers back has a negative slope);
2. measures each stage-2 policy's mean plan minus stage 1's plan per pose at t0 (x, y, heading), then
   drives stage 1 with that difference added (all of it, its heading part only, its x / y part only) and
   the stage-2 policy with it removed.

    python benchmarks/closed_loop_drift.py --eval-dir runs/closed_loop_eval [--seeds stage2_seed0 ...]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch
from tensordict.nn import TensorDictModuleBase


class AddToPlan(TensorDictModuleBase):
    """A policy whose trajectories are another's plus a fixed ``delta [8, 3]``."""

    def __init__(self, base, delta: torch.Tensor) -> None:
        super().__init__()
        self.base, self.delta = base, delta
        self.in_keys, self.out_keys = list(base.in_keys), ["action"]

    def forward(self, td):
        td = self.base(td)
        td.set("action", td["action"] + self.delta.to(td["action"]))
        return td


def drift(policy, scenarios) -> dict[str, float]:
    """Lateral offset at 5 s / 10 s and the slopes of the first pose's y over offset and heading error."""
    from torchrl.envs.utils import ExplorationType, set_exploration_type, step_mdp

    from explorevla_rl.envs.closed_loop import ClosedLoopEnv
    from explorevla_rl.scenes.synthetic.geometry import to_local

    env = ClosedLoopEnv(scenarios, num_scenes=len(scenarios), sampling="sequential")
    td = env.reset()
    lateral, heading, command = [], [], []
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        for _ in range(env.max_steps):
            world = env.world
            state, alive = world.current_state().numpy(), (~world.done).numpy()
            lat, head = np.full(len(state), np.nan), np.full(len(state), np.nan)
            for r in np.nonzero(alive)[0]:
                sc = world.scenarios[int(world.row_scenario[r])]
                s, off = sc.road.route.project(to_local(sc.placement, state[r : r + 1, :2]))
                _, h = sc.road.route.interp(s)
                lat[r] = off[0]
                err = state[r, 2] - sc.placement[2] - h[0]
                head[r] = np.arctan2(np.sin(err), np.cos(err))
            if not alive.any():
                break
            td = policy(td)
            lateral.append(lat)
            heading.append(head)
            command.append(np.where(alive, td["action"][:, 0, 1].numpy(), np.nan))
            td = step_mdp(env.step(td), keep_other=True)
    lat, head, cmd = np.array(lateral), np.array(heading), np.array(command)  # [K, B]
    ok = ~np.isnan(lat)
    return {
        "offset_5s_m": float(np.nanmean(np.abs(lat[10]))) if len(lat) > 10 else float("nan"),
        "offset_10s_m": float(np.nanmean(np.abs(lat[20]))) if len(lat) > 20 else float("nan"),
        "slope_y_per_offset": float(np.polyfit(lat[ok], cmd[ok], 1)[0]),
        "slope_y_per_heading_m_per_rad": float(np.polyfit(head[ok], cmd[ok], 1)[0]),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--eval-dir", required=True, help="the --out of examples/closed_loop_eval.py")
    parser.add_argument(
        "--seeds", nargs="+", default=None, help="stage-2 policies to transplant (default: all)"
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(1)

    from explorevla_rl.eval.closed_loop import evaluate_closed_loop
    from explorevla_rl.eval.evaluate import as_policy, plan_trajectories
    from explorevla_rl.scenes.dataset import SceneDataset
    from explorevla_rl.sim.source import ScenarioSet
    from explorevla_rl.training.builders import load_policy_model

    payload = json.loads((Path(args.eval_dir) / "closed_loop_eval.json").read_text())
    learned = {n: p for n, p in payload["policies"].items() if Path(p).exists()}
    source = ScenarioSet(payload["test_scenes"], split="test")
    index = [i for i in range(len(source)) if source.plans[i].road_type == "straight"]
    straight = ScenarioSet([source[i] for i in index])
    scenes = SceneDataset(payload["test_scenes"], split="test").batch(index)
    policies = {n: as_policy(load_policy_model(p)) for n, p in learned.items()}
    out: dict[str, object] = {"straight_scenarios": len(index), "drift": {}, "transplant": {}}
    for name, policy in policies.items():
        out["drift"][name] = d = drift(policy, straight)
        print(
            f"{name:24s} |lateral offset| {d['offset_5s_m']:.2f} m at 5 s, "
            f"{d['offset_10s_m']:.2f} m at 10 s; first-pose y per offset {d['slope_y_per_offset']:+.3f}, "
            f"per heading error {d['slope_y_per_heading_m_per_rad']:+.2f} m/rad",
            flush=True,
        )
    plans = {n: plan_trajectories(p, scenes) for n, p in policies.items()}
    for name in args.seeds or [n for n in policies if n.startswith("stage2_")]:
        delta = (plans[name] - plans["stage1"]).mean(0)  # [8, 3]
        rows = {"delta_pose1": delta[0].tolist(), "delta_pose8": delta[7].tolist()}
        print(
            f"{name}: mean plan - stage 1's at pose 1 (x, y, heading) "
            f"{[round(v, 4) for v in delta[0].tolist()]}, pose 8 {[round(v, 4) for v in delta[7].tolist()]}",
            flush=True,
        )
        heading_only = delta * torch.tensor([0.0, 0.0, 1.0])
        position_only = delta * torch.tensor([1.0, 1.0, 0.0])
        for label, policy in (
            ("stage1 + all of it", AddToPlan(policies["stage1"], delta)),
            ("stage1 + its heading part", AddToPlan(policies["stage1"], heading_only)),
            ("stage1 + its x, y part", AddToPlan(policies["stage1"], position_only)),
            (f"{name} - all of it", AddToPlan(policies[name], -delta)),
            (f"{name} as it is", policies[name]),
            ("stage1 as it is", policies["stage1"]),
        ):
            r = evaluate_closed_loop(policy, straight, batch_size=len(straight))
            rows[label] = {k: r[k] for k in ("cls", "offroad_rate", "collision_rate", "route_completion")}
            print(
                f"  {label:36s} CLS-NR {r['cls']:.3f}, off-road {r['offroad_rate']:.2f}, "
                f"collision {r['collision_rate']:.2f}",
                flush=True,
            )
        out["transplant"][name] = rows
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
