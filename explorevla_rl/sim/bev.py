"""Bird's-eye pictures of closed-loop episodes: a filmstrip (PNG) or an animation (GIF) of one row.

Each panel is centred on the ego at one replanning step: the map by layer (drivable area grey, lanes
outlined, the route's lanes tinted), the route centerline, every agent's box (blue vehicles, red
pedestrians, orange cyclists, yellow static objects; lighter when not present), the ego's box (black) with
the path it has driven (black line) and the plan it chose at that step (green dots: its 8 poses), the
traffic lights on the route coloured by their state. The title gives the time, speed and what ended the
episode.

Example:
    >>> import tempfile, os, torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.world import ClosedLoopWorld
    >>> from explorevla_rl.sim.expert import expert_actions
    >>> from explorevla_rl.sim.bev import save_filmstrip
    >>> world = ClosedLoopWorld([build_scenario(seed=1, road_type="straight", duration_s=1.0)], image_hw=None)
    >>> while not bool(world.done.all()):
    ...     _ = world.step(expert_actions(world))
    >>> path = save_filmstrip(world, 0, os.path.join(tempfile.mkdtemp(), "strip.png"), panels=2)
    >>> os.path.getsize(path) > 0
    True
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from explorevla_rl import schema
from explorevla_rl.scoring import geometry
from explorevla_rl.scoring.simulation import StateIndex
from explorevla_rl.sim.world import ClosedLoopWorld, EndReason

__all__ = ["draw_step", "save_filmstrip", "save_gif"]

_CLASS_COLOUR = {
    int(schema.AgentClass.VEHICLE): "tab:blue",
    int(schema.AgentClass.PEDESTRIAN): "tab:red",
    int(schema.AgentClass.BICYCLE): "tab:orange",
}
_STATIC_COLOUR = "gold"
_VIEW_M = 45.0


def _box(cx: float, cy: float, h: float, length: float, width: float) -> np.ndarray:
    c, s = np.cos(h), np.sin(h)
    pts = np.array(
        [
            [length / 2, width / 2],
            [-length / 2, width / 2],
            [-length / 2, -width / 2],
            [length / 2, -width / 2],
        ]
    )
    return np.stack([cx + c * pts[:, 0] - s * pts[:, 1], cy + s * pts[:, 0] + c * pts[:, 1]], -1)


def draw_step(ax, world: ClosedLoopWorld, row: int, step: int) -> None:
    """Draw ``row`` at the start of replanning step ``step`` (its pose then, the plan it chose) on ``ax``."""
    from matplotlib.patches import Polygon

    sc = world.scenarios[int(world.row_scenario[row])]
    frame = min(step * world.substeps, int(world.frame[row]))
    ego = world.ego[row, frame].cpu().numpy()
    cx, cy = ego[0], ego[1]
    layer = sc.polygon_layer
    for q, ring in enumerate(sc.polygons):
        lay = int(layer[q])
        if lay in (schema.MapLayer.ROADBLOCK, schema.MapLayer.INTERSECTION, schema.MapLayer.CARPARK_AREA):
            colour = "#d9d2c5" if lay == schema.MapLayer.CARPARK_AREA else "#cfcfcf"
            ax.add_patch(Polygon(ring, closed=True, facecolor=colour, edgecolor="none", zorder=0))
    for q, ring in enumerate(sc.polygons):
        if int(layer[q]) == schema.MapLayer.LANE:
            face = "#bcd4ec" if sc.polygon_on_route[q] else "none"
            ax.add_patch(Polygon(ring, closed=True, facecolor=face, edgecolor="white", lw=0.6, zorder=1))
    for li, q in enumerate(sc.light_polygon_index):
        if sc.polygon_on_route[q]:
            red = bool(sc.light_red[li, min(frame, sc.num_frames - 1)])
            ax.add_patch(
                Polygon(
                    sc.polygons[q],
                    closed=True,
                    facecolor="none",
                    lw=1.5,
                    zorder=2,
                    edgecolor="tab:red" if red else "tab:green",
                )
            )
    ax.plot(sc.route_xy[:, 0], sc.route_xy[:, 1], color="tab:purple", lw=0.8, ls="--", zorder=2)
    pose = world.agent_pose[row, : sc.num_agents, frame].cpu().numpy()
    present = world.agent_present[row, : sc.num_agents, frame].cpu().numpy()
    for a in range(sc.num_agents):
        cls = int(sc.agent_class[a])
        colour = _CLASS_COLOUR.get(cls, _STATIC_COLOUR)
        corners = _box(*pose[a], sc.agent_size_m[a, 0], sc.agent_size_m[a, 1])
        ax.add_patch(
            Polygon(
                corners,
                closed=True,
                facecolor=colour,
                edgecolor="k",
                lw=0.4,
                zorder=3,
                alpha=0.9 if present[a] else 0.15,
            )
        )
    corners, _ = geometry.ego_footprint(world.ego[row, frame, :3])
    ax.add_patch(
        Polygon(corners.cpu().numpy(), closed=True, facecolor="black", edgecolor="k", zorder=4, alpha=0.85)
    )
    driven = world.ego[row, : frame + 1, :2].cpu().numpy()
    ax.plot(driven[:, 0], driven[:, 1], color="black", lw=1.2, zorder=4)
    if step < int(world.steps[row]):
        plan = world.plans[row, step].double().cpu().numpy()
        c, s = np.cos(ego[2]), np.sin(ego[2])
        gx = ego[0] + c * plan[:, 0] - s * plan[:, 1]
        gy = ego[1] + s * plan[:, 0] + c * plan[:, 1]
        ax.plot(gx, gy, "o-", color="tab:green", ms=3, lw=1.0, zorder=5)
    ax.set_xlim(cx - _VIEW_M, cx + _VIEW_M)
    ax.set_ylim(cy - _VIEW_M, cy + _VIEW_M)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    title = f"t = {frame * 0.1:.1f} s, v = {ego[StateIndex.VELOCITY_X]:.1f} m/s"
    if frame == int(world.frame[row]) and bool(world.done[row]):
        title += f"\n{EndReason(int(world.end_reason[row])).name.lower().replace('_', ' ')}"
    ax.set_title(title, fontsize=8)


def _steps_to_show(world: ClosedLoopWorld, row: int, panels: int) -> list[int]:
    last = int(world.steps[row])
    return sorted({round(x) for x in np.linspace(0, last, panels)})


def save_filmstrip(world: ClosedLoopWorld, row: int, path: str | os.PathLike, *, panels: int = 6) -> Path:
    """A PNG of ``panels`` evenly spaced replanning steps of ``row`` (first to last), left to right."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = _steps_to_show(world, row, panels)
    fig, axes = plt.subplots(1, len(steps), figsize=(3.0 * len(steps), 3.4), squeeze=False)
    for ax, step in zip(axes[0], steps):
        draw_step(ax, world, row, step)
    sc = world.scenarios[int(world.row_scenario[row])]
    mode = "reactive" if world.reactive else "non-reactive"
    fig.suptitle(f"{sc.token} ({sc.road_type}, {mode})", fontsize=9)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def save_gif(
    world: ClosedLoopWorld, row: int, path: str | os.PathLike, *, seconds_per_step: float = 0.5
) -> Path:
    """An animated GIF of every replanning step of ``row`` (Pillow)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image

    images = []
    for step in range(int(world.steps[row]) + 1):
        fig, ax = plt.subplots(figsize=(4.0, 4.2))
        draw_step(ax, world, row, step)
        fig.tight_layout()
        buffer = io.BytesIO()
        fig.savefig(buffer, format="png", dpi=90)
        plt.close(fig)
        buffer.seek(0)
        images.append(Image.open(buffer).convert("P", palette=Image.ADAPTIVE))
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    images[0].save(
        out, save_all=True, append_images=images[1:], duration=int(seconds_per_step * 1000), loop=0
    )
    return out
