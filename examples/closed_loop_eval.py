"""Stage 1 against stage 2 in closed loop: does open-loop GRPO help or hurt once the world answers?

One command, rerunnable on any finished main job (``examples/grpo_navsim.py``'s output directory):

    python examples/closed_loop_eval.py --run runs/grpo_navsim --out runs/closed_loop_eval

1. writes a closed-loop test set of synthetic scenarios the main job never saw (``--num-test`` scenes of
   dataset seed ``--scenario-seed``, at the stage-1 model's image size), unless it is there already;
2. finds or trains the stage-2 policies: the run's own GRPO checkpoint for its seed, and for every other
   seed of ``--grpo-seeds`` a GRPO run with the run's stored configuration and that seed (resumed if it
   exists); with ``--closed-loop-grpo-seeds``, also closed-loop GRPO runs from the same stage 1 with the
   same configuration (``env="closed_loop"``);
3. drives the expert, constant velocity, stage 1 and every stage-2 policy through every scenario with
   non-reactive and reactive agents (`explorevla_rl.eval.closed_loop`), and scores the learned policies
   open loop (PDMS v1) on the same scenes;
4. writes ``closed_loop_eval.json`` (every number, per scenario too), ``table.md`` and one bird's-eye
   filmstrip per learned policy (``filmstrip_<name>.png``, the first test scenario, non-reactive).

Every stage-2 seed is reported, and their mean and spread; nothing is chosen on the test scenarios.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch


def _model_image_hw(stage1: Path) -> tuple[int, int]:
    config = json.loads((stage1 / "config.json").read_text())
    return tuple(config["model"]["tokenizer"]["image_hw"])


def _test_scenes(out: Path, num_test: int, seed: int, image_hw: tuple[int, int]) -> Path:
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    path = out / f"scenes_s{seed}_{num_test}"
    if (path / "index.json").is_file():
        return path
    total = num_test + num_test // 4  # a small train split beside the test split (never used here)
    print(f"writing {num_test} closed-loop test scenes (dataset seed {seed}) to {path}", flush=True)
    return generate_dataset(
        path, num_scenes=total, seed=seed, test_fraction=num_test / total, image_hw=image_hw, workers=1
    )


def _stage2(run: Path, out: Path, seed: int, *, env: str, steps: int | None) -> Path:
    """The GRPO checkpoint of ``seed`` (the run's own when it matches), trained here if needed."""
    from explorevla_rl.training.checkpoint import read_training_state
    from explorevla_rl.training.config import GRPOConfig
    from explorevla_rl.training.grpo import train_grpo

    own = run / "grpo" / "checkpoints" / "last.pt"
    stored = read_training_state(own)["config"]
    if env == "scene_replay" and int(stored["seed"]) == seed and steps in (None, int(stored["steps"])):
        return own
    name = "grpo" if env == "scene_replay" else "closed_loop_grpo"
    out_dir = out / f"{name}_seed{seed}"
    config = GRPOConfig.from_dict(stored).replace(
        seed=seed,
        env=env,
        out_dir=str(out_dir),
        resume=True,
        progress=False,
        scenes=str(run / "scenes"),
        stage1_checkpoint=str(run / "stage1"),
        device="cpu",
        **({"steps": steps} if steps else {}),
        **({"bc_coef": 0.0} if env == "closed_loop" else {}),  # no logged expert after the first step
    )
    if not (out_dir / "summary.json").is_file():
        print(f"training {name} seed {seed} -> {out_dir}", flush=True)
        start = time.perf_counter()
        train_grpo(config)
        print(f"  done in {time.perf_counter() - start:.0f} s", flush=True)
    return out_dir / "checkpoints" / "last.pt"


def _row(result: dict) -> dict:
    keep = (
        "cls",
        "route_completion",
        "hd_score",
        "collision_rate",
        "offroad_rate",
        "nc",
        "dac",
        "ddc",
        "making_progress",
        "ep",
        "ttc",
        "speed_limit",
        "comfort",
        "scene_steps_per_s",
        "seconds",
        "num_scenes",
    )
    return {k: result[k] for k in keep}


def _fmt(values: list[float], scale: float = 100.0) -> str:
    if len(values) == 1:
        return f"{scale * values[0]:.1f}"
    return f"{scale * statistics.mean(values):.1f} ± {scale * statistics.stdev(values):.1f}"


def _table(results: dict, groups: dict[str, list[str]]) -> str:
    cols = [
        ("CLS-NR", "non_reactive", "cls"),
        ("CLS-R", "reactive", "cls"),
        ("RC-NR", "non_reactive", "route_completion"),
        ("RC-R", "reactive", "route_completion"),
        ("HD-NR", "non_reactive", "hd_score"),
        ("coll.-NR %", "non_reactive", "collision_rate"),
        ("coll.-R %", "reactive", "collision_rate"),
        ("off-road-NR %", "non_reactive", "offroad_rate"),
        ("PDMS (open loop)", "open_loop", "pdms"),
    ]
    lines = ["| policy | " + " | ".join(c[0] for c in cols) + " |", "|---" * (len(cols) + 1) + "|"]
    for label, names in groups.items():
        cells = []
        for _, block, key in cols:
            values = [results[n][block][key] for n in names if results[n].get(block)]
            cells.append(_fmt(values) if values else "")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--run", required=True, help="the main job's output (scenes/, stage1/, grpo/checkpoints/)"
    )
    parser.add_argument("--out", required=True)
    parser.add_argument("--grpo-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--closed-loop-grpo-seeds", type=int, nargs="*", default=[])
    parser.add_argument("--closed-loop-grpo-steps", type=int, default=None, help="default: the run's steps")
    parser.add_argument("--num-test", type=int, default=100)
    parser.add_argument("--scenario-seed", type=int, default=1, help="dataset seed of the test scenes")
    parser.add_argument("--batch-size", type=int, default=50)
    args = parser.parse_args()
    torch.set_num_threads(max(1, min(2, torch.get_num_threads())))

    from explorevla_rl.eval.closed_loop import evaluate_closed_loop
    from explorevla_rl.eval.evaluate import evaluate
    from explorevla_rl.sim.bev import save_filmstrip
    from explorevla_rl.sim.source import ScenarioSet
    from explorevla_rl.training.builders import load_policy_model

    run, out = Path(args.run), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    image_hw = _model_image_hw(run / "stage1")
    scenes = _test_scenes(out, args.num_test, args.scenario_seed, image_hw)
    policies: dict[str, object] = {
        "expert": "expert",
        "constant_velocity": "constant_velocity",
        "stage1": run / "stage1",
    }
    for seed in args.grpo_seeds:
        policies[f"stage2_seed{seed}"] = _stage2(run, out, seed, env="scene_replay", steps=None)
    for seed in args.closed_loop_grpo_seeds:
        policies[f"closed_loop_grpo_seed{seed}"] = _stage2(
            run, out, seed, env="closed_loop", steps=args.closed_loop_grpo_steps
        )
    source = ScenarioSet(scenes, split="test")
    start = time.perf_counter()
    print(f"building {len(source)} scenarios", flush=True)
    source.batch(range(len(source)))
    print(f"  {time.perf_counter() - start:.0f} s", flush=True)
    results: dict[str, dict] = {}
    for name, policy in policies.items():
        entry: dict[str, object] = {"policy": str(policy)}
        model = load_policy_model(policy) if isinstance(policy, Path) else policy
        for block, reactive in (("non_reactive", False), ("reactive", True)):
            result = evaluate_closed_loop(
                model,
                source,
                reactive=reactive,
                batch_size=args.batch_size,
                keep_world=0 if not reactive else None,
            )
            entry[block] = _row(result)
            entry[f"{block}_per_scene"] = result["per_scene"]
            print(
                f"{name:>24} {block:>12}: CLS {result['cls']:.3f} RC {result['route_completion']:.3f} "
                f"collision {result['collision_rate']:.2f} off-road {result['offroad_rate']:.2f} "
                f"({result['scene_steps_per_s']:.1f} scene-steps/s)",
                flush=True,
            )
            if not reactive and isinstance(policy, Path):
                save_filmstrip(result["world"], result["world_row"], out / f"filmstrip_{name}.png")
        if isinstance(policy, Path):
            open_loop = evaluate(model, scenes, split="test", version="v1")
            entry["open_loop"] = {k: v for k, v in open_loop.items() if isinstance(v, float | int)}
            print(f"{name:>24}    open loop: PDMS {open_loop['pdms']:.3f}", flush=True)
        results[name] = entry
    stage2 = [n for n in results if n.startswith("stage2_")]
    closed = [n for n in results if n.startswith("closed_loop_grpo_")]
    groups = {
        "expert (privileged)": ["expert"],
        "constant velocity": ["constant_velocity"],
        "stage 1 (imitation)": ["stage1"],
        **{f"stage 2, {n.split('_')[-1]}": [n] for n in stage2},
    }
    if len(stage2) > 1:
        groups[f"stage 2, mean ± std over {len(stage2)} seeds"] = stage2
    groups.update({f"closed-loop GRPO, {n.split('_')[-1]}": [n] for n in closed})
    table = _table(results, groups)
    deltas = {
        n: {
            block: results[n][block]["cls"] - results["stage1"][block]["cls"]
            for block in ("non_reactive", "reactive")
        }
        for n in stage2 + closed
    }
    payload = {
        "run": str(run),
        "test_scenes": str(scenes),
        "num_test": len(source),
        "image_hw": list(image_hw),
        "policies": {k: str(v) for k, v in policies.items()},
        "results": results,
        "cls_minus_stage1": deltas,
    }
    (out / "closed_loop_eval.json").write_text(json.dumps(payload, indent=2))
    (out / "table.md").write_text(table + "\n")
    print("\n" + table)
    print("\nCLS minus stage 1:", json.dumps(deltas, indent=1))
    print(f"\nwrote {out / 'closed_loop_eval.json'} and {out / 'table.md'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
