"""Ego areas, box contacts, centerline queries, the per-scene context and the simulation: CPU seconds per
call, side by side.

Runs the scorer's per-row metric functions (`explorevla_rl.scoring.metrics`) and the LQR / bicycle
simulation (`explorevla_rl.scoring.simulation.simulate`, tracking the simulated poses from their first
state) on B x G = 4096 (``--size``) simulated proposals of the public parity cases (8 x 0.5 s, G = 8)
for the working tree and for a baseline git revision of the package (extracted with ``git archive`` into
a temporary folder), alternating the two in separate processes, and checks that both give identical
outputs.

    python benchmarks/bench_areas.py [--baseline REV] [--size 4096] [--repeats 5] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

STAGES = (
    "build_context",
    "ego_areas",
    "no_at_fault_collision",
    "time_to_collision",
    "progress_raw",
    "lane_keeping_far",
    "traffic_light_compliance",
    "simulate",
)

_WORKER = r"""
import json, os, statistics, sys, time
import torch
torch.set_num_threads(1)
from explorevla_rl.scoring import metrics as M  # first: the package under test, not the tree's
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.scoring.simulation import simulate
from benchmarks.bench_pdm import build_inputs

size, repeats, out_path = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
scenes, poses = build_inputs(size)
B, G = poses.shape[:2]
states = PDMScorer("v1", return_internals=True)(scenes, poses)["states"].reshape(B * G, 41, 11)
si = torch.arange(B).repeat_interleave(G)
ctx = M.build_context(scenes, version="v1")
ctx2 = M.build_context(scenes, version="v2")
local = states.clone()
local[..., :2] = local[..., :2] - ctx.origin[si][:, None, :]  # x, y relative to the scene origin
areas, c_in, r_in = M.ego_areas(local, si, ctx)
center, _ = M.center_steps(local)
calls = {
    "build_context": lambda: M.build_context(scenes, version="v1"),
    "ego_areas": lambda: M.ego_areas(local, si, ctx),
    "no_at_fault_collision": lambda: M.no_at_fault_collision(local, areas, si, ctx),
    "time_to_collision": lambda: M.time_to_collision(local, areas, r_in, si, ctx),
    "progress_raw": lambda: M.progress_raw(center, si, ctx),
    "lane_keeping_far": lambda: M.lane_keeping_far(center, si, ctx2),
    "traffic_light_compliance": lambda: M.traffic_light_compliance(local, si, ctx2),
    "simulate": lambda: simulate(states[..., :3].contiguous(), states[:, 0].contiguous()),
}
times, outputs = {}, {}
for name, fn in calls.items():
    fn()
    cpu = []
    for _ in range(repeats):
        c0 = time.process_time()
        res = fn()
        cpu.append(time.process_time() - c0)
    times[name] = statistics.median(cpu)
    if name != "build_context":
        outputs[name] = res if isinstance(res, tuple) else (res,)
times["_file"] = M.__file__
torch.save(outputs, out_path + ".pt")
with open(out_path, "w") as fh:
    json.dump(times, fh)
"""


def _run(package_root: str, size: int, repeats: int, out: str) -> dict:
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=os.pathsep.join([package_root, ROOT]))
    subprocess.run(
        [sys.executable, "-c", _WORKER, str(size), str(repeats), out], check=True, env=env, cwd=package_root
    )
    with open(out) as fh:
        return json.load(fh)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="7974600", help="git revision of the baseline package")
    parser.add_argument("--size", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--rounds", type=int, default=2, help="alternations baseline / working tree")
    args = parser.parse_args()
    import torch

    with tempfile.TemporaryDirectory() as tmp:
        base = os.path.join(tmp, "base")
        os.makedirs(base)
        archive = subprocess.run(
            ["git", "-C", ROOT, "archive", args.baseline, "explorevla_rl"], check=True, capture_output=True
        ).stdout
        subprocess.run(["tar", "-x", "-C", base], input=archive, check=True)
        best = {"baseline": {}, "current": {}}
        for _ in range(args.rounds):
            for label, root in (("baseline", base), ("current", ROOT)):
                t = _run(root, args.size, args.repeats, os.path.join(tmp, f"{label}.json"))
                print(f"{label}: {t.pop('_file')}", flush=True)
                for k, v in t.items():
                    best[label][k] = min(v, best[label].get(k, float("inf")))
        a = torch.load(os.path.join(tmp, "baseline.json.pt"))
        b = torch.load(os.path.join(tmp, "current.json.pt"))
    same = all(len(a[k]) == len(b[k]) and all(torch.equal(x, y) for x, y in zip(a[k], b[k])) for k in a)
    print(
        f"B x G = {args.size}, 1 thread, CPU s / call (best of {args.rounds} rounds x median of "
        f"{args.repeats}); baseline {args.baseline}"
    )
    print("| stage | baseline s | now s | speed-up |")
    print("|---|---|---|---|")
    for k in STAGES:
        x, y = best["baseline"][k], best["current"][k]
        print(f"| {k} | {x:.4f} | {y:.4f} | {x / y:.2f} x |")
    tb, tc = sum(best["baseline"].values()), sum(best["current"].values())
    print(f"| sum | {tb:.4f} | {tc:.4f} | {tb / tc:.2f} x |")
    print("outputs identical:", same)
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
