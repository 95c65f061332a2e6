"""A bird's-eye picture of one scene (map by layer, agents, trajectories) beside its camera frame and depth.

Example:
    >>> import tempfile, pathlib
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scenes.render_bev import render_bev
    >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(16, 28))
    >>> out = render_bev(scene, pathlib.Path(tempfile.mkdtemp()) / "bev.png")
    >>> out.exists()
    True
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
from matplotlib.patches import Patch
from matplotlib.patches import Polygon as PolygonPatch

from explorevla_rl import schema
from explorevla_rl.schema import EGO_LENGTH_M, EGO_REAR_AXLE_TO_CENTER_M, EGO_WIDTH_M

_LAYER_STYLE = {
    schema.MapLayer.ROADBLOCK: dict(facecolor="#d9d9d9", edgecolor="#9a9a9a", lw=0.6, zorder=1),
    schema.MapLayer.INTERSECTION: dict(facecolor="#cfd8e3", edgecolor="#7f8fa6", lw=0.6, zorder=1),
    schema.MapLayer.CARPARK_AREA: dict(facecolor="#e6dccb", edgecolor="#a89c84", lw=0.6, zorder=1),
    schema.MapLayer.LANE: dict(facecolor="none", edgecolor="#ffffff", lw=0.8, zorder=2),
    schema.MapLayer.LANE_CONNECTOR: dict(facecolor="none", edgecolor="#b0b7c3", lw=0.4, ls=":", zorder=2),
}
_CLASS_COLOUR = {schema.AgentClass.VEHICLE: "#2a5bd7", schema.AgentClass.PEDESTRIAN: "#d73a3a",
                 schema.AgentClass.BICYCLE: "#e69a28", schema.AgentClass.TRAFFIC_CONE: "#f07814",
                 schema.AgentClass.BARRIER: "#c8c83c", schema.AgentClass.CZONE_SIGN: "#f0c800",
                 schema.AgentClass.GENERIC_OBJECT: "#969696"}


def _to_ego(ego: np.ndarray, xy: np.ndarray) -> np.ndarray:
    c, s = np.cos(ego[2]), np.sin(ego[2])
    d = xy - ego[:2]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def _box(center: np.ndarray, yaw: float, length: float, width: float) -> np.ndarray:
    f = np.array([np.cos(yaw), np.sin(yaw)])
    left = np.array([-np.sin(yaw), np.cos(yaw)])
    return np.stack([center + length / 2 * f + width / 2 * left, center - length / 2 * f + width / 2 * left,
                     center - length / 2 * f - width / 2 * left, center + length / 2 * f - width / 2 * left])


#: drawing style of the compared trajectories, in order: (colour, line style, marker, line width); the first
#: (stage 1) is drawn wide and dashed under the second (stage 2), so that identical plans stay both visible
TRAJECTORY_STYLES = (("#ff7f0e", "--", "s", 3.2), ("#1f77b4", "-", "o", 1.4), ("#2ca02c", "-.", "^", 1.6),
                     ("#d62728", ":", "D", 1.6), ("#8c564b", "-", "v", 1.2), ("#e377c2", "--", "P", 1.2))
#: the agents' (and the compared plans') future boxes are drawn at these context frames (t = k * 0.1 s)
FUTURE_FRAMES = (10, 20, 40)
_FUTURE_ALPHA = {0: 0.9, 10: 0.45, 20: 0.3, 40: 0.16}
#: the ego footprint (NAVSIM's vehicle): centre ahead of the rear axle, length, width (m)
EGO_BOX_M = (EGO_REAR_AXLE_TO_CENTER_M, EGO_LENGTH_M, EGO_WIDTH_M)


def _view_radius_m(trajectories: dict[str, np.ndarray]) -> float:
    """How far ahead the view reaches: the farthest planned pose plus a margin, 20 m at least."""
    reach = max((float(np.abs(t[:, 0]).max()) for t in trajectories.values() if len(t)), default=0.0)
    return max(20.0, 1.1 * reach + 6.0)


def render_bev(scene, out_png: str | Path, *, trajectories: dict[str, torch.Tensor] | None = None,
               radius_m: float | None = None) -> Path:
    """Write a PNG: the map around the ego (ego frame, x forward = up, y to the left = left), the agents at
    t0 and, fainter, at +1, +2 and +4 s, the expert and reference trajectories and ``trajectories``
    (rear-axle frame ``[P, 3]``; the legend shows each dict key, e.g. a label with its PDMS), each in its own
    style with its ego footprint at +1, +2 and +4 s, beside the current camera frame and depth map.

    ``radius_m`` is how far ahead the view reaches (default: fitted to the farthest planned pose). The
    lateral axis reads the ego frame's y: positive to the left of the car, drawn on the left.
    Returns the path written.
    """
    if scene.batch_dims != 0:
        raise ValueError("render_bev takes one scene (batch_size []); index the batch first")
    out_png = Path(out_png)
    if scene.device is not None and scene.device.type != "cpu":
        scene = scene.to("cpu")
    ego = scene.ego_pose_global().numpy()
    trajs = {"expert": scene.expert_poses, "reference": scene.reference_poses[scene.reference_valid]}
    trajs.update(trajectories or {})
    trajs = {name: torch.as_tensor(t, dtype=torch.float64).detach().cpu().numpy()
             for name, t in trajs.items()}
    radius_m = _view_radius_m(trajs) if radius_m is None else float(radius_m)
    fig = plt.figure(figsize=(13, 7.2))
    ax = fig.add_axes((0.04, 0.27, 0.40, 0.68))

    # plot in a frame where the ego heads up the page: x_plot = y_ego (the x axis is inverted below, so
    # that the car's left is on the left and the ticks read y itself), y_plot = x_ego
    def page(p: np.ndarray) -> np.ndarray:
        return np.stack([p[..., 1], p[..., 0]], axis=-1)

    lights_red_now = {int(q): bool(r[0]) for q, r, v in zip(scene.light_polygon_index, scene.light_red,
                                                            scene.light_valid) if v}
    order = np.argsort([_LAYER_STYLE[schema.MapLayer(int(layer))]["zorder"] if layer >= 0 else 9
                        for layer in scene.polygon_layer.tolist()], kind="stable")
    for q in order:
        layer = int(scene.polygon_layer[q])
        if layer < 0:
            continue
        ring = page(_to_ego(ego, scene.polygon_xy[q, : int(scene.polygon_num_vertices[q])].numpy()))
        style = dict(_LAYER_STYLE[schema.MapLayer(layer)])
        lit = int(q) in lights_red_now and bool(scene.polygon_on_route[q])
        if layer == schema.MapLayer.LANE_CONNECTOR and lit:
            style.update(edgecolor="#d62728" if lights_red_now[int(q)] else "#2ca02c", lw=1.0, ls="-")
        ax.add_patch(PolygonPatch(ring, closed=True, **style))
    cl = page(_to_ego(ego, scene.centerline[scene.centerline_valid, :2].numpy()))
    ax.plot(cl[:, 0], cl[:, 1], color="#ff9896", lw=0.8, ls="--", zorder=3, label="route centerline")
    for i in range(scene.agent_pose.shape[0]):
        if not bool(scene.agent_valid[i]):
            continue
        cls = schema.AgentClass(int(scene.agent_class[i]))
        size = scene.agent_size_m[i].numpy()
        present = scene.agent_present[i].numpy()
        for k in (0, *FUTURE_FRAMES):
            if k >= len(present) or not present[k]:
                continue
            pose = scene.agent_pose[i, k].numpy()
            box = page(_box(_to_ego(ego, pose[:2]), pose[2] - ego[2], size[0], size[1]))
            ax.add_patch(PolygonPatch(box, closed=True, facecolor=_CLASS_COLOUR[cls], alpha=_FUTURE_ALPHA[k],
                                      edgecolor="k" if k == 0 else _CLASS_COLOUR[cls],
                                      lw=0.5 if k == 0 else 0.6, zorder=4 if k == 0 else 3.5))
    # ego footprint at t0
    centre_m, length_m, width_m = EGO_BOX_M
    ego_box = page(_box(np.array([centre_m, 0.0]), 0.0, length_m, width_m))
    ax.add_patch(PolygonPatch(ego_box, closed=True, facecolor="#17becf", edgecolor="k", lw=0.8, zorder=5))
    fixed = {"expert": ("#111111", "-", "o", 1.2), "reference": ("#9467bd", ":", None, 1.2)}
    styles = iter(TRAJECTORY_STYLES * 4)
    for name, traj in trajs.items():
        colour, ls, marker, lw = fixed[name] if name in fixed else next(styles)
        t = np.concatenate([np.zeros((1, 2)), page(traj[:, :2])])
        ax.plot(t[:, 0], t[:, 1], ls=ls, marker=marker if len(t) <= 12 else None, ms=4 if lw > 2 else 3,
                lw=lw, color=colour, zorder=6 if lw > 2 else 7, label=name,
                markerfacecolor="none" if lw > 2 else colour)
        if name in fixed or len(traj) != schema.NUM_POSES:
            continue
        for k in FUTURE_FRAMES:  # the plan's ego footprint when the agents are at their faded boxes
            pose_index = round(k * schema.CONTEXT_INTERVAL_S / schema.POSE_INTERVAL_S) - 1
            if 0 <= pose_index < len(traj):
                x, y, h = traj[pose_index]
                centre = np.array([x, y]) + centre_m * np.array([np.cos(h), np.sin(h)])
                ax.add_patch(PolygonPatch(page(_box(centre, h, length_m, width_m)), closed=True, fill=False,
                                          edgecolor=colour, ls=ls, lw=0.9, zorder=6))
    ax.set_xlim(radius_m * 0.45, -radius_m * 0.45)  # inverted: the car's left (+y) on the left
    ax.set_ylim(-radius_m * 0.15, radius_m)
    ax.set_aspect("equal")
    ax.set_facecolor("#a8c99a")
    agents = [Patch(facecolor="#2a5bd7", alpha=_FUTURE_ALPHA[k], edgecolor="k" if k == 0 else "none",
                    label="agents at t0" if k == 0 else f"agents at +{k * schema.CONTEXT_INTERVAL_S:.0f} s")
              for k in (0, *FUTURE_FRAMES)]
    handles, _ = ax.get_legend_handles_labels()
    ax.legend(handles=handles + agents, loc="upper center", bbox_to_anchor=(0.5, -0.09), ncol=2, fontsize=7.5,
              frameon=False)
    title = [scene.scene_type, scene.token, f"command: {scene.command_text}" if scene.command_text else ""]
    ax.set_title(" | ".join(part for part in title if part), fontsize=9)
    ax.set_xlabel("y (m, ego frame: left +)")
    ax.set_ylabel("x (m, ego frame: forward +)")
    if scene.camera_image.numel():
        ax_img = fig.add_axes((0.47, 0.55, 0.46, 0.40))
        ax_img.imshow(scene.camera_image[-1].permute(1, 2, 0).numpy())
        ax_img.set_title("front camera, t0", fontsize=9)
        ax_img.axis("off")
        ax_d = fig.add_axes((0.47, 0.10, 0.46, 0.40))
        depth = scene.camera_depth_m[-1].numpy()
        im = ax_d.imshow(depth, cmap="magma_r", vmin=0.0, vmax=max(float(depth.max()), 1e-3))
        fig.colorbar(im, ax=ax_d, fraction=0.035, pad=0.02, label="depth (m)")
        ax_d.set_title("metric depth, t0", fontsize=9)
        ax_d.axis("off")
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110, bbox_inches="tight", pad_inches=0.15)  # nothing clipped at the edges
    plt.close(fig)
    return out_png
