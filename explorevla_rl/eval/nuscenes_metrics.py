"""nuScenes open-loop planning metrics: L2 and collision rate at 1, 2, 3 s, ST-P3 and UniAD protocols.

Both protocols (spec data_format.md section 4.3, read from ST-P3's ``stp3/metrics.py`` ``PlanningMetric``
and UniAD's ``nuscenes_e2e_dataset.py``) compute per-step values over the 6 future waypoints at 2 Hz
(0.5 ... 3.0 s), accumulated over samples as ``sum / total``:

* ``L2[t]``: Euclidean (x, y) error of waypoint t, averaged over samples (invalid ground-truth steps
  count as 0 but stay in the total, as UniAD multiplies by ``gt_trajs_mask``);
* ``collision[t]``: the fraction of samples whose ego box at waypoint t overlaps another agent's box at
  that future step; steps where the *ground-truth* ego box already collides are not counted as
  collisions (they stay in the total, as in ``PlanningMetric.evaluate_coll``), nor are steps
  without ground truth (``gt_valid`` False).

They differ only in the temporal aggregation: ``"stp3"`` reports ``mean(value[:i+1])`` (the average up to
the horizon), ``"uniad"`` reports ``value[i]`` (the value at the horizon). "Avg" averages the 1/2/3 s
entries.

Collision geometry, in our ego frame (x forward, y left, metres, waypoints relative to the current
rear-axle pose): the ego box is axis-aligned in the ego frame at every waypoint (length along x, width
along y, no heading rotation, as both protocols place it; ``use_heading=True`` rotates it by the
waypoint heading instead), UniAD's size by default (4.084 m x 1.85 m), its centre
``ego_center_offset_m`` ahead of the waypoint (0.5 m, the shift of the box polygon in both codes'
``evaluate_single_coll``; their waypoints are LiDAR-frame positions, about 0.94 m ahead of the rear
axle on the nuScenes car, so `REAR_AXLE_EGO_CENTER_OFFSET_M` = 1.44 m places the box as they do for
rear-axle waypoints: `evaluate_planning` and ``explorevla-rl eval --metric nuscenes`` use that); each
agent is its oriented box at that future step. ST-P3 and UniAD rasterize the agents on a 0.5 m BEV
grid; here the test is exact (separating axes of the two rectangles), so numbers can differ from theirs
on boxes that only graze. L2 is measured between rear-axle positions, theirs between LiDAR positions:
the two differ only where predicted and true headings differ.

Example:
    >>> import torch
    >>> from explorevla_rl.eval.nuscenes_metrics import planning_metrics
    >>> gt = torch.stack([torch.arange(1, 7) * 2.0, torch.zeros(6)], -1)[None]  # [1, 6, 2], 4 m/s
    >>> pred = gt + torch.tensor([0.0, 1.0])  # 1 m to the left at every step
    >>> agents = torch.zeros(1, 6, 0, 5)  # no other agents
    >>> m = planning_metrics(pred, gt, agents)
    >>> m["stp3"]["l2_1s"], m["uniad"]["collision_3s"]
    (1.0, 0.0)
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch

from explorevla_rl import schema

if TYPE_CHECKING:
    from explorevla_rl.scenes.scene import Scene

__all__ = [
    "AGENT_FIELDS",
    "LIDAR_AHEAD_OF_REAR_AXLE_M",
    "PROTOCOLS",
    "REAR_AXLE_EGO_CENTER_OFFSET_M",
    "UNIAD_EGO_CENTER_OFFSET_M",
    "UNIAD_EGO_LENGTH_M",
    "UNIAD_EGO_WIDTH_M",
    "box_corners",
    "boxes_overlap",
    "ego_collisions",
    "evaluate_planning",
    "l2_per_step",
    "metrics_from_sums",
    "planning_metrics",
    "planning_step_sums",
    "reduce_horizons",
    "scene_planning_inputs",
    "scene_planning_metrics",
    "scene_planning_step_sums",
    "table8",
]

PROTOCOLS = ("stp3", "uniad")
#: the ego box of UniAD's planning metric (``PlanningMetric``: W 1.85 m, L 4.084 m, centre 0.5 m ahead)
UNIAD_EGO_LENGTH_M = 4.084
UNIAD_EGO_WIDTH_M = 1.85
UNIAD_EGO_CENTER_OFFSET_M = 0.5
#: the last axis of the agents tensor: centre x, y (m, ego frame), yaw (rad), length, width (m)
AGENT_FIELDS = ("x_m", "y_m", "yaw_rad", "length_m", "width_m")
NUM_STEPS = 6
STEP_S = 0.5
#: how far the nuScenes ``LIDAR_TOP`` sits ahead of the rear axle (its calibrated x, 0.94 m on every log)
LIDAR_AHEAD_OF_REAR_AXLE_M = 0.94
#: the ego box centre ahead of a rear-axle waypoint where ST-P3 / UniAD place it ahead of the lidar one
REAR_AXLE_EGO_CENTER_OFFSET_M = UNIAD_EGO_CENTER_OFFSET_M + LIDAR_AHEAD_OF_REAR_AXLE_M


def _check(t: torch.Tensor, name: str, ndim: int, last: int | None, hint: str) -> None:
    if t.ndim != ndim or (last is not None and t.shape[-1] < last):
        raise ValueError(f"{name} has shape {tuple(t.shape)}, expected {hint}")


def l2_per_step(pred: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Euclidean (x, y) error of each waypoint, 0 where ``valid`` is False.

    Shapes:
        pred, gt [B, T, >=2] (x, y first), valid bool [B, T] -> [B, T]

    Example:
        >>> l2_per_step(torch.tensor([[[3.0, 4.0]]]), torch.zeros(1, 1, 2)).tolist()
        [[5.0]]
    """
    _check(pred, "pred", 3, 2, "[B, T, 2 or 3] waypoints (x, y[, heading])")
    if gt.shape[:2] != pred.shape[:2]:
        raise ValueError(f"gt has shape {tuple(gt.shape)}, pred {tuple(pred.shape)}: B and T must agree")
    err = torch.linalg.vector_norm(pred[..., :2] - gt[..., :2], dim=-1)  # [B, T]
    return err if valid is None else torch.where(valid, err, torch.zeros_like(err))


def box_corners(
    center_xy: torch.Tensor, yaw_rad: torch.Tensor, length_m: torch.Tensor, width_m: torch.Tensor
) -> torch.Tensor:
    """Corners of oriented rectangles, counter-clockwise from front-left.

    Shapes:
        center_xy [..., 2], yaw_rad / length_m / width_m [...] -> [..., 4, 2]

    Example:
        >>> box_corners(torch.zeros(2), torch.tensor(0.0), torch.tensor(4.0), torch.tensor(2.0)).tolist()
        [[2.0, 1.0], [-2.0, 1.0], [-2.0, -1.0], [2.0, -1.0]]
    """
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=center_xy.dtype, device=center_xy.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=center_xy.dtype, device=center_xy.device)
    dx = 0.5 * length_m[..., None] * sx  # [..., 4] along the box's own x
    dy = 0.5 * width_m[..., None] * sy
    c, s = torch.cos(yaw_rad)[..., None], torch.sin(yaw_rad)[..., None]
    x = center_xy[..., :1] + c * dx - s * dy
    y = center_xy[..., 1:2] + s * dx + c * dy
    return torch.stack([x, y], dim=-1)


def boxes_overlap(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """True where two rectangles overlap with positive area (separating-axis test; touching is no overlap).

    Shapes:
        a, b [..., 4, 2] corners in order (broadcast) -> bool [...]

    Example:
        >>> one = torch.tensor(1.0)
        >>> a = box_corners(torch.zeros(2), 0 * one, 2 * one, 2 * one)
        >>> b = box_corners(torch.tensor([1.5, 1.5]), torch.tensor(0.785), 2 * one, 2 * one)
        >>> bool(boxes_overlap(a, b)), bool(boxes_overlap(a, a + 2.0))
        (True, False)
    """
    a, b = torch.broadcast_tensors(a, b)
    edges = torch.cat(
        [a[..., 1:3, :] - a[..., 0:2, :], b[..., 1:3, :] - b[..., 0:2, :]], dim=-2
    )  # [..., 4, 2]
    axes = torch.stack([-edges[..., 1], edges[..., 0]], dim=-1)  # edge normals [..., 4, 2]
    pa = torch.einsum("...kd,...cd->...kc", axes, a)  # [..., 4 axes, 4 corners]
    pb = torch.einsum("...kd,...cd->...kc", axes, b)
    separated = (pa.amax(-1) <= pb.amin(-1)) | (pb.amax(-1) <= pa.amin(-1))  # [..., 4]
    return ~separated.any(-1)


def ego_collisions(
    traj: torch.Tensor,
    agents: torch.Tensor,
    agents_valid: torch.Tensor | None = None,
    *,
    ego_length_m: float = UNIAD_EGO_LENGTH_M,
    ego_width_m: float = UNIAD_EGO_WIDTH_M,
    ego_center_offset_m: float = UNIAD_EGO_CENTER_OFFSET_M,
    use_heading: bool = False,
) -> torch.Tensor:
    """Does the ego box at waypoint t overlap any valid agent box at future step t.

    ``agents[..., :]`` holds `AGENT_FIELDS` (centre x, y, yaw, length, width) in the ego frame at each of
    the T future steps; padded agents have ``agents_valid`` False (default: all valid).

    Shapes:
        traj [B, T, 2 or 3], agents [B, T, A, 5], agents_valid bool [B, T, A] -> bool [B, T]
    """
    _check(traj, "traj", 3, 2, "[B, T, 2 or 3] waypoints (x, y[, heading])")
    _check(agents, "agents", 4, 5, f"[B, T, A, 5] ({', '.join(AGENT_FIELDS)}) per future step")
    B, T = traj.shape[:2]
    if agents.shape[:2] != (B, T):
        raise ValueError(
            f"agents has shape {tuple(agents.shape)}: its first two axes must be the "
            f"trajectory's (B, T) = ({B}, {T})"
        )
    if agents_valid is not None and agents_valid.shape != agents.shape[:3]:
        raise ValueError(
            f"agents_valid has shape {tuple(agents_valid.shape)}, expected {tuple(agents.shape[:3])}"
        )
    dtype = torch.promote_types(traj.dtype, agents.dtype)
    traj, agents = traj.to(dtype), agents.to(dtype)
    if use_heading and traj.shape[-1] < 3:
        raise ValueError("use_heading=True needs waypoints with a heading: traj [B, T, 3]")
    yaw = traj[..., 2] if use_heading else torch.zeros_like(traj[..., 0])
    forward = torch.stack([torch.cos(yaw), torch.sin(yaw)], dim=-1)  # [B, T, 2]
    ego = box_corners(
        traj[..., :2] + ego_center_offset_m * forward,
        yaw,
        torch.full_like(yaw, ego_length_m),
        torch.full_like(yaw, ego_width_m),
    )  # [B, T, 4, 2]
    other = box_corners(agents[..., :2], agents[..., 2], agents[..., 3], agents[..., 4])  # [B, T, A, 4, 2]
    hit = boxes_overlap(ego[:, :, None], other)  # [B, T, A]
    if agents_valid is not None:
        hit = hit & agents_valid.to(torch.bool)
    return hit.any(-1)


def reduce_horizons(
    per_step: torch.Tensor,
    *,
    protocol: str,
    horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
    step_s: float = STEP_S,
) -> list[float]:
    """The values reported at each horizon: ``"stp3"`` averages the steps up to it, ``"uniad"`` takes it.

    Shapes:
        per_step [T] (step t at (t+1) * step_s seconds) -> one float per horizon

    Example:
        >>> v = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
        >>> reduce_horizons(v, protocol="stp3"), reduce_horizons(v, protocol="uniad")
        ([1.5, 2.5, 3.5], [2.0, 4.0, 6.0])
    """
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
    out = []
    for h in horizons_s:
        i = round(h / step_s) - 1
        if not 0 <= i < per_step.shape[-1] or abs((i + 1) * step_s - h) > 1e-6:
            raise ValueError(
                f"horizon {h} s is not a waypoint time of {per_step.shape[-1]} steps of {step_s} s"
            )
        value = per_step[: i + 1].mean() if protocol == "stp3" else per_step[i]
        out.append(float(value))
    return out


def planning_step_sums(
    pred: torch.Tensor,
    gt: torch.Tensor,
    agents: torch.Tensor,
    agents_valid: torch.Tensor | None = None,
    *,
    gt_valid: torch.Tensor | None = None,
    ego_length_m: float = UNIAD_EGO_LENGTH_M,
    ego_width_m: float = UNIAD_EGO_WIDTH_M,
    ego_center_offset_m: float = UNIAD_EGO_CENTER_OFFSET_M,
    use_heading: bool = False,
) -> dict[str, torch.Tensor]:
    """Per-step sums over a batch: ``"l2"`` (m) and ``"collision"`` (count), float64 ``[T]``, and ``"count"``.

    Sums of several batches add up; `metrics_from_sums` turns the total into the reported metrics.

    Shapes:
        pred, gt [B, T, 2 or 3], agents [B, T, A, 5], agents_valid [B, T, A], gt_valid bool [B, T]
    """
    B = pred.shape[0]
    l2 = l2_per_step(pred, gt, gt_valid).to(torch.float64).sum(0)  # [T]
    kw = dict(
        ego_length_m=ego_length_m,
        ego_width_m=ego_width_m,
        ego_center_offset_m=ego_center_offset_m,
        use_heading=use_heading,
    )
    gt_hit = ego_collisions(gt, agents, agents_valid, **kw)  # [B, T]
    hit = ego_collisions(pred, agents, agents_valid, **kw) & ~gt_hit
    if gt_valid is not None:
        hit = hit & gt_valid.to(torch.bool)
    collision = hit.to(torch.float64).sum(0)  # [T]
    return {"l2": l2, "collision": collision, "count": torch.tensor(B, dtype=torch.int64)}


def metrics_from_sums(
    sums: Mapping[str, torch.Tensor],
    *,
    horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
    step_s: float = STEP_S,
) -> dict[str, dict]:
    """`planning_metrics`' output from `planning_step_sums` (of one batch or added over batches)."""
    B = int(sums["count"])
    if B == 0:
        raise ValueError("planning_metrics needs at least one sample")
    l2, collision = sums["l2"] / B, sums["collision"] / B  # [T]
    out: dict[str, dict] = {"per_step": {"l2": l2.tolist(), "collision": collision.tolist()}}
    for protocol in PROTOCOLS:
        row: dict[str, float] = {}
        for name, values in (("l2", l2), ("collision", collision)):
            at = reduce_horizons(values, protocol=protocol, horizons_s=horizons_s, step_s=step_s)
            for h, v in zip(horizons_s, at):
                row[f"{name}_{h:g}s"] = v
            row[f"{name}_avg"] = sum(at) / len(at)
        row["num_samples"] = B
        out[protocol] = row
    return out


def planning_metrics(
    pred: torch.Tensor,
    gt: torch.Tensor,
    agents: torch.Tensor,
    agents_valid: torch.Tensor | None = None,
    *,
    gt_valid: torch.Tensor | None = None,
    horizons_s: Sequence[float] = (1.0, 2.0, 3.0),
    step_s: float = STEP_S,
    **box: float | bool,
) -> dict[str, dict[str, float]]:
    """L2 (m) and collision rate (fraction) at each horizon, for both protocols, over a batch of samples.

    Returns ``{"per_step": {"l2": [...], "collision": [...]}, "stp3": {...}, "uniad": {...}}`` where each
    protocol dict has ``l2_1s, l2_2s, l2_3s, l2_avg, collision_1s, ..., collision_avg`` and ``num_samples``.
    The metrics are sums over samples / total: accumulate batches with `planning_step_sums` and
    `metrics_from_sums`. ``box`` takes ``ego_length_m``, ``ego_width_m``, ``ego_center_offset_m``,
    ``use_heading`` (see `ego_collisions`).

    Shapes:
        pred, gt [B, T, 2 or 3], agents [B, T, A, 5], agents_valid [B, T, A], gt_valid bool [B, T]
    """
    if pred.shape[0] == 0:
        raise ValueError("planning_metrics needs at least one sample")
    sums = planning_step_sums(pred, gt, agents, agents_valid, gt_valid=gt_valid, **box)
    return metrics_from_sums(sums, horizons_s=horizons_s, step_s=step_s)


def scene_planning_inputs(
    scenes: Scene,
    *,
    num_steps: int = NUM_STEPS,
    step_s: float = STEP_S,
    classes: Sequence[int] = schema.AGENT_CLASSES,
) -> dict[str, torch.Tensor]:
    """Ground truth and agent boxes at the waypoint times of a batch of scenes, in the ego frame.

    The human trajectory (``expert_poses``) is the ground truth; each agent's box at waypoint t is its
    10 Hz pose at ``(t + 1) * step_s`` moved into the current rear-axle frame (x forward, y left), valid
    where the agent is valid, present at that frame and of one of ``classes`` (default: vehicles,
    pedestrians and bicycles, as ST-P3's vehicle and pedestrian occupancy; no static objects).

    Shapes:
        scenes Scene [B] -> gt [B, T, 3], gt_valid [B, T], agents [B, T, A, 5] (`AGENT_FIELDS`),
        agents_valid [B, T, A]; float64
    """
    if scenes.batch_dims != 1:
        raise ValueError(
            f"scene_planning_inputs needs a batch of scenes (Scene [B], use stack_scenes), got "
            f"batch_size {tuple(scenes.batch_size)}"
        )
    if num_steps > scenes.expert_poses.shape[-2]:
        raise ValueError(f"num_steps={num_steps} exceeds the {scenes.expert_poses.shape[-2]} expert poses")
    frames = [round((t + 1) * step_s / schema.CONTEXT_INTERVAL_S) for t in range(num_steps)]
    if frames[-1] >= scenes.agent_pose.shape[-2]:
        raise ValueError(
            f"waypoint time {num_steps * step_s} s is past the agents' "
            f"{scenes.agent_pose.shape[-2]} frames at {schema.CONTEXT_INTERVAL_S} s"
        )
    origin = scenes.ego_pose[:, -1].to(torch.float64)  # [B, 3] current rear axle, global
    pose = scenes.agent_pose[:, :, frames].to(torch.float64).transpose(1, 2)  # [B, T, A, 3]
    c, s = torch.cos(origin[:, 2])[:, None, None], torch.sin(origin[:, 2])[:, None, None]
    dx, dy = pose[..., 0] - origin[:, None, None, 0], pose[..., 1] - origin[:, None, None, 1]
    size = scenes.agent_size_m.to(torch.float64)[:, None].expand(-1, num_steps, -1, -1)  # [B, T, A, 3]
    agents = torch.stack(
        [
            c * dx + s * dy,
            -s * dx + c * dy,
            pose[..., 2] - origin[:, None, None, 2],
            size[..., 0],
            size[..., 1],
        ],
        dim=-1,
    )  # [B, T, A, 5]
    wanted = torch.zeros_like(scenes.agent_valid)
    for cls in classes:
        wanted |= scenes.agent_class == int(cls)
    valid = (scenes.agent_valid & wanted)[:, None] & scenes.agent_present[:, :, frames].transpose(1, 2)
    gt = scenes.expert_poses[:, :num_steps].to(torch.float64)
    gt_valid = scenes.has_expert.to(torch.bool)[:, None].expand(-1, num_steps)
    return {"gt": gt, "gt_valid": gt_valid, "agents": agents, "agents_valid": valid}


def scene_planning_step_sums(
    pred: torch.Tensor,
    scenes: Scene,
    *,
    ego_center_offset_m: float = REAR_AXLE_EGO_CENTER_OFFSET_M,
    **box: float | bool,
) -> dict[str, torch.Tensor]:
    """`planning_step_sums` of predicted trajectories ``pred [B, P >= 6, 3]`` (rear-axle frame) on scenes.

    Scene waypoints are rear-axle positions, so the ego box centre defaults to
    `REAR_AXLE_EGO_CENTER_OFFSET_M` ahead of them; ``box`` holds the other `ego_collisions` options.
    """
    inputs = scene_planning_inputs(scenes)
    T = inputs["gt"].shape[1]
    if pred.ndim != 3 or pred.shape[0] != inputs["gt"].shape[0] or pred.shape[1] < T:
        raise ValueError(f"pred has shape {tuple(pred.shape)}, expected [{inputs['gt'].shape[0]}, >= {T}, 3]")
    pred = pred[:, :T].to(device=inputs["gt"].device, dtype=torch.float64)
    return planning_step_sums(pred, inputs["gt"], inputs["agents"], inputs["agents_valid"],
                              gt_valid=inputs["gt_valid"], ego_center_offset_m=ego_center_offset_m, **box)


def scene_planning_metrics(
    pred: torch.Tensor, scenes: Scene, **box: float | bool
) -> dict[str, dict[str, float]]:
    """`planning_metrics` of predicted trajectories ``pred [B, P >= 6, 3]`` (rear-axle frame) on scenes.

    Keyword arguments go to `scene_planning_step_sums` (``ego_length_m``, ``ego_width_m``,
    ``ego_center_offset_m`` (default `REAR_AXLE_EGO_CENTER_OFFSET_M`), ``use_heading``).
    """
    return metrics_from_sums(scene_planning_step_sums(pred, scenes, **box))


def evaluate_planning(
    actor_or_policy: Any,
    scenes: Any,
    *,
    split: str | None = None,
    batch_size: int = 16,
    max_scenes: int | None = None,
    ego_center_offset_m: float = REAR_AXLE_EGO_CENTER_OFFSET_M,
    **box: float | bool,
) -> dict[str, Any]:
    """nuScenes open-loop metrics of a policy's deterministic trajectories on a scene split.

    ``actor_or_policy`` and ``scenes`` are as in `explorevla_rl.eval.evaluate.evaluate` (a TorchRL
    actor, a model with ``plan`` or a callable ``td -> td``; a `SceneDataset`, a `Scene` batch or a
    dataset path with ``split``). Our waypoints are rear-axle positions, so the ego box centre sits
    `REAR_AXLE_EGO_CENTER_OFFSET_M` ahead of them by default (where ST-P3 and UniAD put it relative to
    the rear axle); other ``box`` options go to `ego_collisions`.

    Returns:
        `planning_metrics`' output plus ``"num_scenes"``.

    Example:
        >>> import torch
        >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
        >>> scene = Scene.blank(token="s", image_hw=(4, 8))
        >>> scene.expert_poses[:, 0] = torch.arange(1.0, 9.0); scene.has_expert = torch.tensor(True)
        >>> def one_metre_short(td):  # x = 0 .. 7 m where the expert drove 1 .. 8 m
        ...     return td.set("action", torch.stack([torch.arange(8.0), torch.zeros(8), torch.zeros(8)], -1)
        ...                   .expand(td.shape[0], 8, 3))
        >>> m = evaluate_planning(one_metre_short, stack_scenes([scene]))
        >>> m["uniad"]["l2_3s"], m["num_scenes"]
        (1.0, 1)
    """
    from explorevla_rl.eval.evaluate import as_policy, planned_batches

    sums: dict[str, torch.Tensor] | None = None
    total = 0
    for index, batch, plan in planned_batches(as_policy(actor_or_policy), scenes, split=split,
                                              batch_size=batch_size, max_scenes=max_scenes):
        part = scene_planning_step_sums(plan, batch, ego_center_offset_m=ego_center_offset_m, **box)
        sums = part if sums is None else {k: sums[k] + part[k].to(sums[k].device) for k in sums}
        total += len(index)
    if sums is None:
        raise ValueError("evaluate_planning needs at least one scene (max_scenes >= 1)")
    return {**metrics_from_sums(sums), "num_scenes": total}


def table8(
    results: Mapping[str, Mapping[str, Mapping[str, float]]], *, horizons_s: Sequence[float] = (1.0, 2.0, 3.0)
) -> tuple[dict[str, dict[str, float]], str]:
    """The paper's Table 8 layout: one row per (method, protocol), L2 in metres, collision ("Col") in %.

    ``results`` maps a method name to `planning_metrics`' output. Returns the rows as a dict (keys
    ``"<method> (<protocol>)"``, values in the table's units) and the markdown table.

    Example:
        >>> r = {"ours": {"stp3": {"l2_1s": 0.3, "l2_2s": 0.6, "l2_3s": 1.0, "l2_avg": 0.6333,
        ...                        "collision_1s": 0.0, "collision_2s": 0.001, "collision_3s": 0.002,
        ...                        "collision_avg": 0.001}}}
        >>> rows, md = table8(r)
        >>> print(md)
        | Method | Protocol | L2 1s | L2 2s | L2 3s | L2 Avg | Col 1s | Col 2s | Col 3s | Col Avg |
        |---|---|---|---|---|---|---|---|---|---|
        | ours | ST-P3 | 0.30 | 0.60 | 1.00 | 0.63 | 0.00 | 0.10 | 0.20 | 0.10 |
    """
    names = {"stp3": "ST-P3", "uniad": "UniAD"}
    hs = [f"{h:g}s" for h in horizons_s] + ["avg"]
    labels = [h.replace("avg", "Avg") for h in hs]
    header = ["Method", "Protocol"] + [f"L2 {h}" for h in labels] + [f"Col {h}" for h in labels]
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    rows: dict[str, dict[str, float]] = {}
    for method, by_protocol in results.items():
        for protocol in PROTOCOLS:
            if protocol not in by_protocol:
                continue
            m = by_protocol[protocol]
            missing = [k for h in hs for k in (f"l2_{h}", f"collision_{h}") if k not in m]
            if missing:
                raise ValueError(
                    f"results[{method!r}][{protocol!r}] lacks {missing}: pass planning_metrics' output"
                )
            row = {f"l2_{h}_m": float(m[f"l2_{h}"]) for h in hs}
            row.update({f"collision_{h}_pct": 100.0 * float(m[f"collision_{h}"]) for h in hs})
            rows[f"{method} ({protocol})"] = row
            cells = [f"{v:.2f}" for v in row.values()]
            lines.append("| " + " | ".join([method, names[protocol], *cells]) + " |")
    return rows, "\n".join(lines)
