"""The public NAVSIM parity cases as tensors, for the trajectory, simulation and comfort tests.

The gz file is parsed once per test session (module-level cache). Only what these tests compare is
extracted: inputs (ego states, trajectories) and the official outputs (resampled and simulated states,
comfort flags, HC and EC).
"""

from __future__ import annotations

import functools
import gzip
import json
import os
from dataclasses import dataclass

import torch
from torch import Tensor

CASES_PATH = os.path.join(os.path.dirname(os.path.dirname(__file__)), "assets", "pdm_cases_public.jsonl.gz")
F64 = torch.float64


def _ego_pose(e: dict) -> list[float]:
    return [e["x"], e["y"], e["heading"]]


@dataclass(frozen=True)
class TrajectoryGroup:
    """Trajectories of one sampling, flattened over (case, slot), with the index of their case."""

    num_poses: int
    interval_s: float
    case_index: Tensor  # [R] int64
    poses: Tensor  # [R, P, 3]


@dataclass(frozen=True)
class Cases:
    """All 200 cases; C cases, J = 8 proposals each."""

    raw: list[dict]
    ego_pose: Tensor  # [C, 3]
    ego_velocity: Tensor  # [C, 2]
    ego_acceleration: Tensor  # [C, 2]
    ego_steering: Tensor  # [C]
    ego_time_us: list[int]
    prev_pose: Tensor  # [C, 3]
    prev_velocity: Tensor  # [C, 2]
    prev_acceleration: Tensor  # [C, 2]
    prev_steering: Tensor  # [C]
    prev_time_us: list[int]
    past_time_us: Tensor  # [C, 4] int64
    past_pose: Tensor  # [C, 4, 3]
    past_velocity: Tensor  # [C, 4, 2]
    past_acceleration: Tensor  # [C, 4, 2]
    proposal_sampling: list[list[tuple[int, float]]]  # [C][J]
    proposal_poses: list[list[Tensor]]  # [C][J] -> [P, 3]
    interp_states: Tensor  # [C, J, 41, 3]
    sim_states: Tensor  # [C, J, 41, 11]
    prev_sampling: list[list[tuple[int, float]]]
    prev_poses: list[list[Tensor]]
    prev_sim_states: Tensor  # [C, J, 41, 11]
    reference_sampling: list[tuple[int, float]]
    reference_poses: list[Tensor]
    reference_sim_states: Tensor  # [C, 41, 11]
    human_sampling: list[tuple[int, float]]
    human_poses: list[Tensor]
    human_sim_states: Tensor  # [C, 41, 11]
    comfort_flags_v1: Tensor  # [C, J, 6] bool
    comfort_v1: Tensor  # [C, J] float
    hc: Tensor  # [C, J] float
    ec: Tensor  # [C, J] float (NaN when undefined)

    @property
    def num_cases(self) -> int:
        return len(self.raw)


def _sampling(t: dict) -> tuple[int, float]:
    return int(t["sampling"]["num_poses"]), float(t["sampling"]["interval_length"])


def _float(v) -> float:
    return float("nan") if v is None else float(v)


@functools.lru_cache(maxsize=1)
def load_cases() -> Cases:
    """Parse the public reference file once."""
    with gzip.open(CASES_PATH, "rt") as fh:
        raw = [json.loads(line) for line in fh if line.strip()]

    def t(x, dtype=F64):
        return torch.tensor(x, dtype=dtype)

    T0 = [c["ego"]["time_us"] for c in raw]
    return Cases(
        raw=raw,
        ego_pose=t([_ego_pose(c["ego"]) for c in raw]),
        ego_velocity=t([[c["ego"]["vx"], c["ego"]["vy"]] for c in raw]),
        ego_acceleration=t([[c["ego"]["ax"], c["ego"]["ay"]] for c in raw]),
        ego_steering=t([c["ego"]["tire_steering_angle"] for c in raw]),
        ego_time_us=T0,
        prev_pose=t([_ego_pose(c["prev_ego"]) for c in raw]),
        prev_velocity=t([[c["prev_ego"]["vx"], c["prev_ego"]["vy"]] for c in raw]),
        prev_acceleration=t([[c["prev_ego"]["ax"], c["prev_ego"]["ay"]] for c in raw]),
        prev_steering=t([c["prev_ego"]["tire_steering_angle"] for c in raw]),
        prev_time_us=[c["prev_ego"]["time_us"] for c in raw],
        past_time_us=t(
            [[t0 + round(e["t"] * 1e6) for e in c["ego_past"]] for t0, c in zip(T0, raw)], dtype=torch.int64
        ),
        past_pose=t([[_ego_pose(e) for e in c["ego_past"]] for c in raw]),
        past_velocity=t([[[e["vx"], e["vy"]] for e in c["ego_past"]] for c in raw]),
        past_acceleration=t([[[e["ax"], e["ay"]] for e in c["ego_past"]] for c in raw]),
        proposal_sampling=[[_sampling(p) for p in c["proposals"]] for c in raw],
        proposal_poses=[[t(p["poses"]) for p in c["proposals"]] for c in raw],
        interp_states=t([[p["interp_states"] for p in c["proposals"]] for c in raw]),
        sim_states=t([[p["sim_states"] for p in c["proposals"]] for c in raw]),
        prev_sampling=[[_sampling(p["prev_frame"]) for p in c["proposals"]] for c in raw],
        prev_poses=[[t(p["prev_frame"]["poses"]) for p in c["proposals"]] for c in raw],
        prev_sim_states=t([[p["v2"]["prev_sim_states"] for p in c["proposals"]] for c in raw]),
        reference_sampling=[_sampling(c["reference"]) for c in raw],
        reference_poses=[t(c["reference"]["poses"]) for c in raw],
        reference_sim_states=t([c["reference"]["sim_states"] for c in raw]),
        human_sampling=[_sampling(c["human"]) for c in raw],
        human_poses=[t(c["human"]["poses"]) for c in raw],
        human_sim_states=t([c["human"]["sim_states"] for c in raw]),
        comfort_flags_v1=t(
            [[p["v1"]["internals"]["comfort_flags"] for p in c["proposals"]] for c in raw], dtype=torch.bool
        ),
        comfort_v1=t([[p["v1"]["comfort"] for p in c["proposals"]] for c in raw]),
        hc=t([[p["v2"]["raw"]["hc"] for p in c["proposals"]] for c in raw]),
        ec=t([[_float(p["v2"]["raw"]["ec"]) for p in c["proposals"]] for c in raw]),
    )


def group_by_sampling(
    sampling: list[list[tuple[int, float]]], poses: list[list[Tensor]]
) -> dict[tuple[int, float], tuple[Tensor, Tensor, Tensor]]:
    """Group per-(case, slot) trajectories by sampling.

    Returns key -> (case_index [R], slot_index [R], poses [R, P, 3]).
    """
    groups: dict[tuple[int, float], list[tuple[int, int, Tensor]]] = {}
    for ci, (samp_row, pose_row) in enumerate(zip(sampling, poses)):
        for j, (s, p) in enumerate(zip(samp_row, pose_row)):
            groups.setdefault(s, []).append((ci, j, p))
    return {
        key: (
            torch.tensor([r[0] for r in rows]),
            torch.tensor([r[1] for r in rows]),
            torch.stack([r[2] for r in rows]),
        )
        for key, rows in groups.items()
    }
