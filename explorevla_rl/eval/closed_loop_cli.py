"""``explorevla-rl closed-loop``: drive a policy through a synthetic split in closed loop and score it.

``--policy`` is ``expert`` (the world's privileged planner), ``constant_velocity``, ``stop`` or a
checkpoint (a stage-1 directory or a GRPO ``last.pt``). The non-reactive world (the log replayed) always runs;
``--reactive`` also runs the reactive one (IDM agents that see the ego). Prints and writes (``--json``)

    {"num_scenes", "cls_nr", "cls_r", "route_completion", "collision_rate", "offroad_rate",
     "scene_steps_per_s", "non_reactive": {...}, "reactive": {...}}

(``cls_r`` and ``reactive`` are null without ``--reactive``; the rates and the speed are the non-reactive
run's, every mean of both runs is in its block, with the per-scene scores). ``--render OUT.gif`` or
``OUT.png`` draws one episode (``--render-index``, non-reactive) as a bird's-eye animation or filmstrip.

Example:
    >>> import argparse
    >>> from explorevla_rl.eval.closed_loop_cli import register
    >>> parser = argparse.ArgumentParser(); register(parser.add_subparsers())
    >>> args = parser.parse_args(["closed-loop", "--scenes", "d", "--policy", "expert", "--reactive"])
    >>> args.reactive, args.split, args.batch_size, args.duration_s
    (True, 'test', 64, 15.0)
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def _block(result: dict) -> dict:
    from explorevla_rl.eval.closed_loop import SUMMARY_KEYS  # torch: imported when the command runs

    return {**{k: result[k] for k in SUMMARY_KEYS}, "per_scene": result["per_scene"]}


def run_closed_loop(
    *,
    scenes: str,
    policy: str,
    reactive: bool,
    split: str = "test",
    max_scenes: int | None = None,
    batch_size: int = 64,
    duration_s: float = 15.0,
    replan_interval_s: float = 0.5,
    device: str = "cpu",
    render: str | None = None,
    render_index: int = 0,
) -> dict:
    """What the command prints: the summary dict (see the module docstring)."""
    from explorevla_rl.eval.closed_loop import BUILT_IN_POLICIES, evaluate_closed_loop
    from explorevla_rl.sim.source import ScenarioSet

    if policy not in BUILT_IN_POLICIES:  # a checkpoint
        if not Path(policy).exists():
            raise FileNotFoundError(f"--policy {policy!r} is neither one of {BUILT_IN_POLICIES} nor an "
                                    "existing checkpoint (a stage-1 directory or a GRPO checkpoints/last.pt)")
        from explorevla_rl.training.builders import load_policy_model

        policy = load_policy_model(policy, device=device)
    source = ScenarioSet(scenes, split=split, duration_s=duration_s, max_scenarios=max_scenes)
    common = dict(batch_size=batch_size, replan_interval_s=replan_interval_s, device=device)
    nr = evaluate_closed_loop(
        policy, source, reactive=False, keep_world=render_index if render else None, **common
    )
    r = evaluate_closed_loop(policy, source, reactive=True, **common) if reactive else None
    if render:
        if "world" not in nr:
            raise ValueError(
                f"--render-index {render_index} is not a scenario of the split ({nr['num_scenes']} scenarios)"
            )
        from explorevla_rl.sim.bev import save_filmstrip, save_gif

        save = save_gif if str(render).lower().endswith(".gif") else save_filmstrip
        save(nr["world"], nr["world_row"], render)
    return {
        "num_scenes": nr["num_scenes"],
        "cls_nr": nr["cls"],
        "cls_r": r["cls"] if r else None,
        "route_completion": nr["route_completion"],
        "collision_rate": nr["collision_rate"],
        "offroad_rate": nr["offroad_rate"],
        "scene_steps_per_s": nr["scene_steps_per_s"],
        "policy": str(policy),
        "split": split,
        "duration_s": duration_s,
        "replan_interval_s": replan_interval_s,
        "non_reactive": _block(nr),
        "reactive": _block(r) if r else None,
    }


def _run(args: argparse.Namespace) -> int:
    out = run_closed_loop(
        scenes=args.scenes,
        policy=args.policy,
        reactive=args.reactive,
        split=args.split,
        max_scenes=args.max_scenes,
        batch_size=args.batch_size,
        duration_s=args.duration_s,
        replan_interval_s=args.replan_interval_s,
        device=args.device,
        render=args.render,
        render_index=args.render_index,
    )
    brief = {k: v for k, v in out.items() if k not in ("non_reactive", "reactive")}
    print(json.dumps(brief, indent=2))
    if args.json:
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=2))
        print(f"wrote {path}")
    if args.render:
        print(f"wrote {args.render}")
    return 0


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``closed-loop`` command."""
    parser = subparsers.add_parser(
        "closed-loop",
        description=__doc__.splitlines()[0],
        help="closed-loop scores (CLS-NR / CLS-R, route completion) of a policy",
    )
    parser.add_argument("--scenes", required=True, help="a synthetic scene dataset (`scenes generate`)")
    parser.add_argument(
        "--policy",
        required=True,
        help="expert, constant_velocity, stop, a stage-1 checkpoint directory or a GRPO last.pt",
    )
    parser.add_argument("--reactive", action="store_true", help="also run with reactive agents (CLS-R)")
    parser.add_argument("--split", default="test", help="dataset split whose scenes are driven")
    parser.add_argument("--json", default=None, help="write the summary (with per-scene scores) here")
    parser.add_argument(
        "--render", default=None, help="OUT.gif (animation) or OUT.png (filmstrip) of one episode"
    )
    parser.add_argument(
        "--render-index", type=int, default=0, help="which scenario of the split --render draws"
    )
    parser.add_argument("--max-scenes", type=int, default=None,
                        help="drive at most this many scenarios of the split (default: all)")
    parser.add_argument("--batch-size", type=int, default=64, help="scenarios driven together")
    parser.add_argument("--duration-s", type=float, default=15.0, help="episode length")
    parser.add_argument("--replan-interval-s", type=float, default=0.5, help="time executed per policy call")
    parser.add_argument("--device", default="cpu", help="torch device of the world and the policy")
    parser.set_defaults(func=_run)
