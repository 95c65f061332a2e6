"""Closed-loop world speed: scene-steps per second with rendering, batched over 64 scenarios.

A scene-step is one replanning step (0.5 s: tracking, agents, checks, the new camera frame) of one
scenario. The policy is constant velocity (no model), so the numbers are the world's own cost; the share
spent in the camera is timed inside it. Printed side by side (same process, same frames):

* non-reactive and reactive worlds, 64 scenarios of 15 s driven to their end;
* the batched torch camera against the synthetic renderer (numpy, one frame at a time) on the same
  poses: the ratio of their per-frame times;
* how long a scenario takes to build (rebuilding the scene, its 20 s log, the render maps).

With ``--check SCENES`` it first compares, on the test split of a dataset written by `scenes generate`,
the world's first step with the PDM scorer's simulation of the same trajectories (the logged expert, a
slower and a bending one per scene) and its first camera frames with the stored ones.

    python benchmarks/bench_closed_loop.py [--num-scenes 64] [--threads 1] [--check SCENES] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import time

import torch


def _drive(world, steps_cap: int | None = None) -> tuple[float, float, int, float]:
    """Constant velocity until every row is done: (wall seconds, wall seconds in the camera, scene-steps,
    process CPU seconds)."""
    from explorevla_rl.sim.render import Renderer

    spent = [0.0]
    render = world.renderer.render if world.renderer is not None else None

    def timed(*args, **kwargs):
        t = time.perf_counter()
        out = render(*args, **kwargs)
        spent[0] += time.perf_counter() - t
        return out

    if world.renderer is not None:
        world.renderer.render = timed  # type: ignore[method-assign]
    t_s = torch.arange(1, 9, dtype=torch.float32) * 0.5
    start, cpu = time.perf_counter(), time.process_time()
    steps = 0
    while not bool(world.done.all()) and (steps_cap is None or steps < steps_cap):
        v = world.observation()["velocity_mps"][:, 0].float()
        action = torch.zeros(world.num_rows, 8, 3)
        action[..., 0] = v[:, None] * t_s
        steps += int((~world.done).sum())
        world.step(action)
    seconds, cpu = time.perf_counter() - start, time.process_time() - cpu
    if world.renderer is not None:
        world.renderer.render = Renderer.render.__get__(world.renderer)  # type: ignore[method-assign]
    return seconds, spent[0], steps, cpu


def check_against_logs(path: str, max_scenes: int = 40) -> dict:
    """First-step states against `PDMScorer` (return_internals) and t0 / t0 - 0.5 s frames against the log."""
    from explorevla_rl.scenes.dataset import SceneDataset
    from explorevla_rl.scenes.scene import stack_scenes
    from explorevla_rl.scoring import PDMScorer
    from explorevla_rl.sim.source import ScenarioSet
    from explorevla_rl.sim.world import ClosedLoopWorld

    dataset, source = SceneDataset(path, split="test"), ScenarioSet(path, split="test")
    n = min(max_scenes, len(source))
    scenes = stack_scenes([dataset[i] for i in range(n)])
    world = ClosedLoopWorld(source.batch(range(n)), rows=torch.arange(n).repeat_interleave(3),
                            image_hw=tuple(scenes.camera_image.shape[-2:]))
    expert = scenes.expert_poses.float()
    k = torch.arange(1, 9, dtype=torch.float32)
    bend = torch.stack([torch.zeros(8), 0.05 * k**2, 0.02 * k], -1)
    actions = torch.stack([expert, expert * torch.tensor([0.7, 1.0, 1.0]), expert + bend], 1)  # [n, 3, 8, 3]
    obs = world.observation()
    frames = obs["image"][::3]  # [n, 2, 3, H, W]
    same = (frames == scenes.camera_image).all(2).float().mean((0, 2, 3))  # [2]: t0 - 0.5 s, t0
    world.step(actions.reshape(-1, 8, 3))
    scorer = PDMScorer("v1", return_internals=True)(scenes, actions.double())["states"].reshape(-1, 41, 11)
    W = world.substeps + 1
    got, want = world.ego[:, :W], scorer[:, :W]
    out = {"scenes": n, "rows": 3 * n, "max_xy_m": float((got[..., :2] - want[..., :2]).abs().max()),
           "max_heading_rad": float((got[..., 2] - want[..., 2]).abs().max()),
           "max_any_state": float((got - want).abs().max()),
           "frame_pixels_identical_past": float(same[0]), "frame_pixels_identical_now": float(same[1])}
    print(f"first step vs the PDM scorer on {n} logged scenes x 3 trajectories: max |xy| "
          f"{out['max_xy_m']:.1e} m, heading {out['max_heading_rad']:.1e} rad, any state column "
          f"{out['max_any_state']:.1e}")
    print(f"camera vs the logged frames: {100 * out['frame_pixels_identical_now']:.2f} % of the pixels "
          f"identical at t0, {100 * out['frame_pixels_identical_past']:.2f} % at t0 - 0.5 s")
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--num-scenes", type=int, default=64)
    parser.add_argument("--duration-s", type=float, default=15.0)
    parser.add_argument("--image-size", type=int, nargs=2, default=[64, 112])
    # one torch thread: the world's ops are small, and on a shared 2-core machine two OpenMP threads
    # spent ten times longer synchronising than computing (benchmarks/results/closed_loop.md)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--check", default=None, help="a synthetic dataset to check the first step against")
    parser.add_argument("--cache", default=None, help="a pickle of the built scenarios (reused)")
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    checks = check_against_logs(args.check) if args.check else None

    from explorevla_rl.scenes.synthetic.generate import plan_dataset
    from explorevla_rl.scenes.synthetic.render import render_camera, scene_map
    from explorevla_rl.sim.builder import build_scenario
    from explorevla_rl.sim.world import ClosedLoopWorld

    plans = [p for p in plan_dataset(num_scenes=5 * args.num_scenes, seed=123) if p.split == "test"][
        : args.num_scenes
    ]
    start = time.perf_counter()
    if args.cache and os.path.exists(args.cache):
        with open(args.cache, "rb") as f:
            scenarios, build_s = pickle.load(f)
    else:
        scenarios = [build_scenario(seed=p.seed, road_type=p.road_type, duration_s=args.duration_s)
                     for p in plans]
        build_s = (time.perf_counter() - start) / len(scenarios)
        if args.cache:
            with open(args.cache, "wb") as f:
                pickle.dump((scenarios, build_s), f)
    image_hw = tuple(args.image_size)
    start = time.perf_counter()
    worlds = {
        mode: ClosedLoopWorld(scenarios, reactive=mode == "reactive", image_hw=image_hw)
        for mode in ("non_reactive", "reactive")
    }
    maps_s = (time.perf_counter() - start) / len(scenarios)  # the first world builds the render maps
    out = {
        "num_scenes": len(scenarios),
        "duration_s": args.duration_s,
        "image_hw": list(image_hw),
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "load_avg_1min": os.getloadavg()[0],
        "build_s_per_scenario": build_s,
        "world_and_maps_s_per_scenario": maps_s,
        "check": checks,
    }
    for mode, world in worlds.items():
        seconds, camera_s, steps, cpu = _drive(world)
        out[mode] = {
            "scene_steps": steps,
            "seconds": seconds,
            "scene_steps_per_s": steps / seconds,
            "cpu_seconds": cpu,
            "scene_steps_per_cpu_s": steps / cpu,
            "render_share": camera_s / seconds,
            "episodes_cls": float(world.scores()["cls"].mean()),
        }
        print(
            f"{mode:>12}: {steps} scene-steps in {seconds:.1f} s = {steps / seconds:.0f} scene-steps/s "
            f"({100 * camera_s / seconds:.0f} % in the camera; {steps / cpu:.0f} per process-CPU second)",
            flush=True,
        )
    # the camera against the synthetic renderer on the same frames (frame 0 of every scenario)
    world = worlds["non_reactive"]
    world.reset()
    rows = torch.arange(world.num_rows)
    pose = world.ego[:, 0, :3]
    agents = world.agent_pose[:, :, 0], world.agent_present[:, :, 0]
    world.renderer.render(world.row_scenario, pose, *agents)  # warm-up
    start = time.perf_counter()
    repeats = 3
    for _ in range(repeats):
        world.renderer.render(world.row_scenario, pose, *agents)
    batched = (time.perf_counter() - start) / (repeats * len(rows))
    maps = [scene_map(sc.scene) for sc in scenarios]
    sample = list(range(min(16, len(scenarios))))
    start = time.perf_counter()
    for i in sample:
        render_camera(scenarios[i].scene, pose[i], 0, image_hw=image_hw, map_data=maps[i])
    numpy_s = (time.perf_counter() - start) / len(sample)
    out["camera"] = {
        "batched_ms_per_frame": 1e3 * batched,
        "numpy_ms_per_frame": 1e3 * numpy_s,
        "speedup": numpy_s / batched,
    }
    print(
        f"camera: {1e3 * batched:.2f} ms/frame batched vs {1e3 * numpy_s:.2f} ms/frame numpy "
        f"({numpy_s / batched:.1f}x)"
    )
    print(
        f"building a scenario: {build_s:.2f} s; its world share and render maps: {maps_s:.2f} s "
        f"(load average {out['load_avg_1min']:.1f} on {out['cpu_count']} cores)"
    )
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
