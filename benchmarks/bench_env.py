"""Scene-replay env benchmark: baseline policies' rewards, and trajectories per second through env.step.

1. Baselines: a TorchRL `Collector` over synthetic scenes with a random policy (the action spec's
   random trajectories), a constant-velocity policy and the logged expert; mean PDMS and sub-scores.
2. Throughput: ``env.step`` at N = 64 and 512 rows (G = 8 candidates per scene) with the reward
   PDMS only, and PDMS + exploration bonus (safety-gated, the world model at its default CPU-scale
   config, untrained weights: the cost does not depend on the weights); the share of step time spent
   in each term, measured side by side in one run.

Usage:
    python benchmarks/bench_env.py [--scenes DIR] [--num-scenes 64] [--repeats 3] \
        [--out benchmarks/results/env.md]
"""

from __future__ import annotations

import argparse
import datetime
import logging
import os
import platform
import tempfile
import time

import torch
from tensordict import is_non_tensor
from torchrl.collectors import Collector, RandomPolicy
from torchrl.envs.utils import check_env_specs

from explorevla_rl import schema
from explorevla_rl.envs import SceneReplayEnv
from explorevla_rl.envs.baseline_policies import ConstantVelocityPolicy, ExpertPolicy
from explorevla_rl.rewards import ExplorationBonus, PDMReward, RewardModule, RewardTerm, SafetyGatedReward
from explorevla_rl.rewards.base import evaluate_term, term_name, term_outputs
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.synthetic.generate import generate_dataset
from explorevla_rl.world_model.config import ModelConfig
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer


class Timed(RewardTerm):
    """Wraps a reward term and accumulates its process CPU time (benchmark only)."""

    def __init__(self, term: object) -> None:
        self.term = term
        self.name = term_name(term)
        self.extra_outputs = {k: v for k, v in term_outputs(term).items() if k != self.name}
        self.seconds = 0.0

    def evaluate(self, td, scenes):
        start = time.process_time()
        out = evaluate_term(self.term, td, scenes)
        self.seconds += time.process_time() - start
        return out


def spec_check(dataset: SceneDataset) -> list[str]:
    """Run `check_env_specs` on the default env (PDMS v1, B = 4, G = 8) and return its log and the keys."""
    records: list[str] = []

    class Keep(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            records.append(record.getMessage())

    logger = logging.getLogger("torchrl")
    handler = Keep()
    logger.addHandler(handler)
    try:
        env = SceneReplayEnv(dataset, num_scenes=4, group_size=8, seed=0)
        check_env_specs(env)
        check_env_specs(env, break_when_any_done="both")
        rollout = env.rollout(1)
    finally:
        logger.removeHandler(handler)
    lines = ["```", *[f"torchrl INFO: {r}" for r in records], "```", "",
             "| key | shape | dtype |", "|---|---|---|"]
    for key in sorted(rollout.keys(include_nested=True), key=str):
        value = rollout.get(key)
        if is_non_tensor(value):
            lines.append(f"| `{key}` | {tuple(value.shape)} | str (NonTensor) |")
        elif isinstance(value, torch.Tensor):
            lines.append(f"| `{key}` | {tuple(value.shape)} | {value.dtype} |")
    print("\n".join(lines), flush=True)
    return lines


def baselines(dataset: SceneDataset, *, frames: int) -> list[str]:
    rows = ["| policy | mean PDMS | NC | DAC | EP | TTC | comfort | trajectories |",
            "|---|---|---|---|---|---|---|---|"]
    env_kwargs = dict(num_scenes=16, group_size=1, seed=0)
    probe = SceneReplayEnv(dataset, reward=RewardModule([PDMReward("v1")]), **env_kwargs)
    policies = {"random (action-spec samples)": RandomPolicy(probe.action_spec),
                "constant velocity": ConstantVelocityPolicy(), "expert (logged)": ExpertPolicy(dataset)}
    for name, policy in policies.items():
        collector = Collector(lambda: SceneReplayEnv(dataset, **env_kwargs), policy, frames_per_batch=16,
                              total_frames=frames, auto_register_policy_transforms=False)
        batches = [b.reshape(-1) for b in collector]
        collector.shutdown()
        data = torch.cat(batches)
        terms = data["next", "reward_terms"]
        mean = {k: terms[k].float().mean().item() for k in ("pdms", "nc", "dac", "ep", "ttc", "comfort")}
        cells = " | ".join(f"{mean[k]:.3f}" for k in ("pdms", "nc", "dac", "ep", "ttc", "comfort"))
        rows.append(f"| {name} | {cells} | {data.shape[0]} |")
        print(rows[-1], flush=True)
    return rows


def timed_step(env: SceneReplayEnv, expert: ExpertPolicy, gen: torch.Generator) -> tuple[float, float]:
    """(wall s, process CPU s) of one ``env.step`` on expert trajectories plus noise (so that the gate
    opens on some rows)."""
    td = expert(env.reset())
    action = td[schema.ACTION_KEY]
    td[schema.ACTION_KEY] = action + 0.3 * torch.randn(action.shape, generator=gen)
    start, start_cpu = time.perf_counter(), time.process_time()
    env.step(td)
    return time.perf_counter() - start, time.process_time() - start_cpu


def throughput(dataset: SceneDataset, *, repeats: int) -> list[str]:
    model = UnifiedModel(ModelConfig())  # default CPU-scale config (64 x 112 images)
    normalizer = EntropyNormalizer(mode="running")
    rows = ["| N (B x G) | reward | step wall s | step CPU s | trajectories/s (wall) | PDMS share "
            "| bonus share | env + gate share |", "|---|---|---|---|---|---|---|---|"]
    group = 8
    for n in (64, 512):
        for label in ("PDMS", "PDMS + bonus"):
            pdm = Timed(PDMReward("v1"))
            parts = [pdm]
            if label == "PDMS":
                reward = RewardModule([pdm])
            else:
                bonus = Timed(ExplorationBonus(model, normalizer))
                parts.append(bonus)
                reward = RewardModule([SafetyGatedReward(quality=pdm, bonus=bonus)])
            env = SceneReplayEnv(dataset, reward=reward, num_scenes=n // group, group_size=group, seed=0)
            expert = ExpertPolicy(dataset)
            gen = torch.Generator().manual_seed(0)
            timed_step(env, expert, gen)  # warm-up (caches, first-call costs)
            for part in parts:
                part.seconds = 0.0
            times = [timed_step(env, expert, gen) for _ in range(repeats)]
            step_s = sum(t[0] for t in times) / repeats
            total_cpu = sum(t[1] for t in times)
            cpu_s = total_cpu / repeats
            pdm_share = pdm.seconds / total_cpu
            bonus_share = parts[1].seconds / total_cpu if len(parts) > 1 else 0.0
            rows.append(f"| {n} ({n // group} x {group}) | {label} | {step_s:.3f} | {cpu_s:.3f} | "
                        f"{n / step_s:.0f} | "
                        f"{100 * pdm_share:.1f}% | {100 * bonus_share:.1f}% | "
                        f"{100 * (1 - pdm_share - bonus_share):.1f}% |")
            print(rows[-1], flush=True)
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", default=None, help="synthetic dataset directory (default: generate one)")
    parser.add_argument("--num-scenes", type=int, default=64,
                        help="scenes to generate when --scenes is not given")
    parser.add_argument("--frames", type=int, default=64, help="trajectories per baseline policy")
    parser.add_argument("--repeats", type=int, default=3, help="timed steps per configuration")
    parser.add_argument("--out", default=None, help="write a markdown report here")
    args = parser.parse_args()
    torch.set_num_threads(max(1, int(os.environ.get("OMP_NUM_THREADS", "2"))))
    torch.manual_seed(0)  # the random policy samples from the global generator
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory() as tmp:
        path = args.scenes or generate_dataset(tmp, num_scenes=args.num_scenes, seed=0, test_fraction=0.0)
        dataset = SceneDataset(path)
        print(f"{len(dataset)} scenes from {path}", flush=True)
        specs = spec_check(dataset)
        base = baselines(dataset, frames=args.frames)
        speed = throughput(dataset, repeats=args.repeats)
    if args.out:
        command = "python benchmarks/bench_env.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None and k != "scenes")
        lines = [
            "# Env benchmark (`benchmarks/bench_env.py`)", "",
            f"- date: {datetime.datetime.now(datetime.timezone.utc):%Y-%m-%d %H:%M} UTC",
            f"- machine: 2-core x86_64 CPU, no GPU ({platform.processor() or platform.machine()}, "
            f"torch threads {torch.get_num_threads()}; shared: 1-min load average {load_before:.1f} at the "
            f"start, {os.getloadavg()[0]:.1f} at the end)",
            f"- command: `{command}`",
            f"- scenes: {len(dataset)} synthetic scenes (seed 0, 64 x 112 images)", "",
            "## `check_env_specs` on the default env (PDMS v1, 4 scenes x 8 candidates)", "", *specs, "",
            "## Baseline policies through a TorchRL Collector (reward = PDMS v1)", "", *base, "",
            "## env.step throughput (G = 8 candidates per scene; mean of the timed steps after a warm-up)",
            "",
            "World model for the bonus: `UnifiedModel(ModelConfig())` (dim 128, 4 layers, 112 tokens per "
            "frame), untrained weights; one batched `token_entropy` call per step. CPU s is the process "
            "CPU time of the step (both torch threads), less sensitive than the wall time to the other jobs "
            "on the machine; the shares are of that CPU time (the rest is the env: scene gather, key copies, "
            "the gate).", "",
            *speed, "",
        ]
        with open(args.out, "w") as f:
            f.write("\n".join(lines))
        print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
