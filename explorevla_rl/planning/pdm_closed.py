"""`PDMClosedPlanner`: NAVSIM's PDM-Closed (its plan: the reference trajectory), batched over scenes.

One call plans every scene of a batch: 3 lateral paths (the route centerline and offsets -1 m, +1 m) x 5
IDM policies (0.2 .. 1.0 of the speed limit) = 15 proposals, unrolled 40 steps of 0.1 s, simulated with the
scorer's tracker, scored by the version's PDM score (progress normalised over the 15), argmax with ties to
the lowest index, then the chosen IDM unroll is extended to 5 s. The output is the unrolled path, not the
simulated states (the evaluator simulates it again). Nothing is kept on the planner between calls.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> from explorevla_rl.planning import PDMClosedPlanner
    >>> s = Scene.blank(num_centerline=2, num_polygons=1)  # one straight road, 10 m wide (a roadblock)
    >>> s.polygon_xy[0] = torch.tensor([[-50.0, -5.0], [350.0, -5.0], [350.0, 5.0], [-50.0, 5.0]])
    >>> s.centerline = torch.tensor([[-50.0, 0.0, 0.0], [350.0, 0.0, 0.0]], dtype=torch.float64)
    >>> s.ego_velocity_mps[:, 0] = 5.0
    >>> out = PDMClosedPlanner().plan(stack_scenes([s]), speed_limit_mps=10.0)
    >>> out["poses"].shape, out["reference_poses"].shape, out["proposal_scores"].shape
    (torch.Size([1, 40, 3]), torch.Size([1, 50, 3]), torch.Size([1, 15]))
    >>> int(out["proposal_index"][0]), out["poses"][0, :2, 0].tolist()  # 1.0 x limit; phantom lead brakes
    (4, [0.5, 0.97])
"""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torch import Tensor

from explorevla_rl.angles import wrap_angle
from explorevla_rl.planning import functional as F
from explorevla_rl.planning.observation import PlannerObservation, build_observation, scoring_scene
from explorevla_rl.planning.selection import score_proposals, select_best
from explorevla_rl.planning.unroll import (
    DT_S,
    OUTPUT_HORIZON_STEPS,
    UnrollState,
    build_corridor,
    init_unroll,
    light_obstacles,
    run_steps,
)
from explorevla_rl.scenes.scene import Scene, stack_scenes

__all__ = [
    "FALLBACK_SPEED_MPS",
    "LATERAL_OFFSETS_M",
    "NUM_PROPOSAL_STEPS",
    "SPEED_FRACTIONS",
    "PDMClosedPlanner",
    "unroll_proposals",
    "with_pdm_closed_reference",
]

LATERAL_OFFSETS_M = (0.0, -1.0, 1.0)  # centerline, then right, then left
SPEED_FRACTIONS = (0.2, 0.4, 0.6, 0.8, 1.0)
FALLBACK_SPEED_MPS = 15.0  # target speed when the lane has no speed limit
NUM_PROPOSAL_STEPS = 40  # proposals: 40 poses at 0.1 s
NUM_OUTPUT_STEPS = OUTPUT_HORIZON_STEPS  # output: 50 poses at 0.1 s


def _to_local(poses: Tensor, origin: Tensor) -> Tensor:
    """Global poses [B, ..., 3] into the rear-axle frame of origin [B, 3]."""
    shape = (origin.shape[0],) + (1,) * (poses.ndim - 2) + (3,)
    o = origin.reshape(shape)
    dx, dy = poses[..., 0] - o[..., 0], poses[..., 1] - o[..., 1]
    c, s = torch.cos(o[..., 2]), torch.sin(o[..., 2])
    return torch.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - o[..., 2])], -1)


def unroll_proposals(scenes: Scene, obs: PlannerObservation, targets_mps: Tensor) -> UnrollState:
    """The IDM unrolls of all 3 paths x 5 policies: steps 1..40 with the lead record shared by the policies
    of a path (the proposals), then steps 41..50 with one record per proposal (the output's extension,
    which NAVSIM runs for the chosen proposal only; it does not change steps 0..40).

    Shapes:
        scenes [B]; targets_mps [B, 5] -> `UnrollState` with P = 3 paths, K = 5 policies, T = 51 steps
    """
    center = scenes.centerline.to(torch.float64)
    offsets = torch.tensor(LATERAL_OFFSETS_M, dtype=center.dtype, device=center.device)
    valid = scenes.centerline_valid[:, None].expand(-1, len(LATERAL_OFFSETS_M), -1)
    path = F.make_path(F.offset_poses(center, offsets), valid)  # [B, 3]
    state = init_unroll(
        path,
        scenes.ego_pose[:, -1, :2].to(center.dtype),
        scenes.ego_velocity_mps[:, -1, 0].to(center.dtype),
        num_policies=targets_mps.shape[-1],
        num_steps=NUM_OUTPUT_STEPS + 1,
    )
    horizon_m = targets_mps.amax(-1).abs() * NUM_OUTPUT_STEPS * DT_S  # [B]
    corridor = build_corridor(path, state.progress_m[..., 0, 0], horizon_m)
    lights = light_obstacles(path, corridor, obs)
    proposal_steps = range(1, NUM_PROPOSAL_STEPS + 1)
    run_steps(path, corridor, obs, state, targets_mps, proposal_steps, lights=lights, shared=True)
    extension = range(NUM_PROPOSAL_STEPS + 1, NUM_OUTPUT_STEPS + 1)
    run_steps(path, corridor, obs, state, targets_mps, extension, lights=lights, shared=False)
    return state


class PDMClosedPlanner:
    """PDM-Closed for a batch of scenes (NAVSIM's ego-progress reference planner).

    Args:
        version: scorer used for the selection, ``"v1"`` (NAVSIM v1.1) or ``"v2"`` (NAVSIM v2.2).

    Call ``plan(scenes [B], *, speed_limit_mps=None)``; ``speed_limit_mps`` is the starting lane's speed
    limit per scene (a float, a tensor [B], or None for NAVSIM's 15 m/s fallback). Scenes need a route
    centerline of at least 2 points.

    Returns:
        TensorDict [B]: ``poses`` [B, 40, 3] (rear-axle frame of t0, t = 0.1 .. 4.0 s), ``reference_poses``
        [B, 50, 3] (t = 0.1 .. 5.0 s, what the metric cache stores), ``start_pose`` [B, 3] (the unrolled
        pose at t0, on the path), ``proposal_index`` int64 [B] (path_idx * 5 + policy_idx),
        ``proposal_scores`` [B, 15], ``proposal_poses`` [B, 15, 41, 3] (rear-axle frame, t = 0 .. 4 s),
        ``proposal_progress_m`` [B, 15] (raw progress of the simulated proposals), ``target_speeds_mps``
        [B, 5] (float64).

    Example:
        >>> from explorevla_rl.scenes.synthetic import generate_scene
        >>> scenes = stack_scenes([generate_scene(seed=0, road_type="straight", image_hw=(8, 8))])
        >>> out = PDMClosedPlanner(version="v2").plan(scenes)  # selected by EPDMS
        >>> out["poses"].shape, out["proposal_scores"].shape, out["proposal_scores"].max().item()
        (torch.Size([1, 40, 3]), torch.Size([1, 15]), 1.0)
    """

    def __init__(self, *, version: str = "v1") -> None:
        if version not in ("v1", "v2"):
            raise ValueError(
                f"PDMClosedPlanner version must be 'v1' or 'v2' (the selection scorer), got {version!r}"
            )
        self.version = version

    # ----------------------------------------------------------------------------------------------
    def _speed_limits(self, speed_limit_mps, B: int, like: Tensor) -> Tensor:
        if speed_limit_mps is None:
            return like.new_full((B,), FALLBACK_SPEED_MPS)
        limit = torch.as_tensor(speed_limit_mps, dtype=like.dtype).to(like.device)
        if limit.ndim == 0:
            limit = limit.expand(B)
        if limit.shape != (B,):
            raise ValueError(
                f"speed_limit_mps must be a float or a tensor [B={B}] (one limit per scene), got shape "
                f"{tuple(limit.shape)}"
            )
        limit = torch.where(torch.isnan(limit), torch.full_like(limit, FALLBACK_SPEED_MPS), limit)
        if bool((limit <= 0).any()) or not bool(torch.isfinite(limit).all()):
            raise ValueError(
                f"speed_limit_mps must be finite and positive (m/s); got {limit.tolist()}; pass NaN or None "
                "for scenes without a limit (NAVSIM's 15 m/s fallback)"
            )
        return limit.clone()

    @staticmethod
    def _check(scenes: Scene) -> None:
        n = scenes.centerline_valid.sum(-1)
        bad = (n < 2).nonzero()[:, 0].tolist()
        if bad:
            tokens = [scenes.token[i] for i in bad[:5]]
            raise ValueError(
                f"PDM-Closed needs a route centerline of >= 2 points per scene; scenes {tokens} (batch "
                f"indices {bad[:5]}) have fewer. Fill Scene.centerline / centerline_valid "
                "(global x, y, heading)"
            )
        finite = {
            "centerline": (scenes.centerline.isfinite().all(-1) | ~scenes.centerline_valid).all(-1),
            "ego_pose": scenes.ego_pose[:, -1].isfinite().all(-1),
            "ego_velocity_mps": scenes.ego_velocity_mps[:, -1].isfinite().all(-1),
            "ego_acceleration_mps2": scenes.ego_acceleration_mps2[:, -1].isfinite().all(-1),
        }
        for name, ok in finite.items():
            bad = (~ok).nonzero()[:, 0].tolist()
            if bad:
                raise ValueError(
                    f"PDM-Closed needs finite Scene.{name} values at t0; scenes "
                    f"{[scenes.token[i] for i in bad[:5]]} (batch indices {bad[:5]}) hold NaN or inf"
                )

    # ----------------------------------------------------------------------------------------------
    def plan(self, scenes: Scene, *, speed_limit_mps: Tensor | float | None = None) -> TensorDict:
        if scenes.batch_dims == 0:
            scenes = stack_scenes([scenes])
        self._check(scenes)
        B = scenes.batch_size[0]
        center = scenes.centerline.to(torch.float64)
        device, dtype = center.device, center.dtype
        limit = self._speed_limits(speed_limit_mps, B, center)
        targets = limit[:, None] * torch.tensor(SPEED_FRACTIONS, dtype=dtype, device=device)  # [B, 5]
        ego = scenes.ego_pose[:, -1].to(dtype)  # [B, 3]
        obs = build_observation(scenes)
        state = unroll_proposals(scenes, obs, targets)
        P, K = state.pose.shape[1:3]
        proposals = state.pose[..., : NUM_PROPOSAL_STEPS + 1, :].reshape(B, P * K, NUM_PROPOSAL_STEPS + 1, 3)
        scored = score_proposals(scoring_scene(scenes, obs), proposals, version=self.version)
        best = select_best(scored["score"])  # [B]
        full = state.pose.reshape(B, P * K, NUM_OUTPUT_STEPS + 1, 3)
        chosen = full[torch.arange(B, device=device), best]  # [B, 51, 3]
        local = _to_local(chosen, ego)
        return TensorDict(
            {
                "poses": local[:, 1 : NUM_PROPOSAL_STEPS + 1],
                "reference_poses": local[:, 1:],
                "start_pose": local[:, 0],
                "proposal_index": best,
                "proposal_scores": scored["score"],
                "proposal_poses": _to_local(proposals, ego),
                "proposal_progress_m": scored["progress_raw"],
                "target_speeds_mps": targets,
            },
            batch_size=[B],
            device=device,
        )


def with_pdm_closed_reference(
    scenes: Scene, *, speed_limit_mps: Tensor | float | None = None, version: str = "v1"
) -> Scene:
    """Scenes whose reference trajectory is PDM-Closed's (as NAVSIM's metric cache stores it).

    ``reference_poses`` becomes the 50 planned poses at 0.1 s (t = 0.1 .. 5.0 s, rear-axle frame of t0),
    ``reference_interval_s`` 0.1 and ``reference_valid`` all True; every other field is unchanged.

    Example:
        >>> import torch
        >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
        >>> s = Scene.blank(num_reference=8)
        >>> s.centerline = torch.tensor([[0.0, 0.0, 0.0], [300.0, 0.0, 0.0]], dtype=torch.float64)
        >>> out = with_pdm_closed_reference(stack_scenes([s]))
        >>> out.reference_poses.shape, float(out.reference_interval_s[0]), bool(out.reference_valid.all())
        (torch.Size([1, 50, 3]), 0.1, True)
    """
    batched = scenes.batch_dims != 0
    batch = scenes if batched else stack_scenes([scenes])
    plan = PDMClosedPlanner(version=version).plan(batch, speed_limit_mps=speed_limit_mps)
    out = batch.clone(recurse=False)
    ref = plan["reference_poses"].to(batch.reference_poses.dtype)
    out.reference_poses = ref
    out.reference_interval_s = torch.full_like(batch.reference_interval_s, DT_S)
    out.reference_valid = torch.ones(ref.shape[:2], dtype=torch.bool, device=ref.device)
    return out if batched else out[0]
