"""Bird's-eye plots of trajectories on the same scenes (the paper's Figure 4: stage 1 against stage 2).

Uses the project's `explorevla_rl.scenes.render_bev.render_bev` when it is available (map, agents,
expert, reference and camera panels); otherwise draws the map polygons, the agents at t0, the expert
trajectory and each given trajectory with matplotlib.

Example:
    >>> import tempfile, torch
    >>> from pathlib import Path
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.eval.plots import plot_bev_matplotlib
    >>> out = Path(tempfile.mkdtemp()) / "bev.png"
    >>> line = torch.stack([torch.arange(1, 9.0), torch.zeros(8), torch.zeros(8)], -1)
    >>> plot_bev_matplotlib(Scene.blank(num_polygons=1), out, trajectories={"stage 1": line}).exists()
    True
"""

from __future__ import annotations

import importlib
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from explorevla_rl.scenes.scene import Scene

#: colours of the compared trajectories, in order (stage 1 orange, stage 2 blue, ...)
COLOURS = ("tab:orange", "tab:blue", "tab:green", "tab:red", "tab:purple")


def _global(poses_rel: torch.Tensor, scene: Scene) -> torch.Tensor:
    from explorevla_rl.scoring.trajectory import relative_to_global

    return relative_to_global(poses_rel.detach().cpu().double(), scene.ego_pose_global().cpu().double())


def plot_bev_matplotlib(scene: Scene, out_png: str | Path, *, trajectories: Mapping[str, torch.Tensor],
                        title: str | None = None, extent_m: float = 50.0) -> Path:
    """Map polygons, agents at t0, ego, expert (dashed) and each trajectory ``[P, 3]`` (rear-axle frame)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(5, 5))
    try:
        for q in range(scene.polygon_xy.shape[0]):
            n = int(scene.polygon_num_vertices[q])
            if n >= 3:
                xy = scene.polygon_xy[q, :n].cpu()
                ax.fill(xy[:, 0], xy[:, 1], color="0.85", edgecolor="0.6", linewidth=0.5, zorder=0)
        for a in range(scene.agent_pose.shape[0]):
            if bool(scene.agent_valid[a]) and bool(scene.agent_present[a, 0]):
                x, y, _ = scene.agent_pose[a, 0].tolist()
                ax.plot(x, y, "s", color="0.3", markersize=4, zorder=1)
        ego = scene.ego_pose_global().cpu()
        ax.plot(float(ego[0]), float(ego[1]), "k^", markersize=7, zorder=3, label="ego")
        if bool(scene.has_expert):
            expert = _global(scene.expert_poses, scene)
            ax.plot(expert[:, 0], expert[:, 1], "k--", linewidth=1.2, zorder=2, label="expert")
        for (name, traj), colour in zip(trajectories.items(), COLOURS * 4):
            poses = _global(traj, scene)
            ax.plot(poses[:, 0], poses[:, 1], "o-", color=colour, markersize=3, linewidth=1.5, zorder=4,
                    label=name)
        ax.set_xlim(float(ego[0]) - extent_m / 2, float(ego[0]) + extent_m)
        ax.set_ylim(float(ego[1]) - extent_m * 0.75, float(ego[1]) + extent_m * 0.75)
        ax.set_aspect("equal")
        ax.legend(loc="upper left", fontsize=7)
        ax.set_title(title or scene.token, fontsize=9)
        ax.set_xlabel("x (m)")
        ax.set_ylabel("y (m)")
        fig.tight_layout()
        fig.savefig(out_png, dpi=110)
    finally:
        plt.close(fig)
    return out_png


def _render_bev() -> Any:
    try:
        module = importlib.import_module("explorevla_rl.scenes.render_bev")
    except ModuleNotFoundError as err:
        if err.name != "explorevla_rl.scenes.render_bev":
            raise
        return None
    return getattr(module, "render_bev", None)


def plot_comparison(scenes: Scene, trajectories: Mapping[str, torch.Tensor], out_dir: str | Path, *,
                    indices: Sequence[int] | None = None, prefix: str = "bev") -> list[Path]:
    """One PNG per scene comparing the given trajectories (e.g. ``{"stage 1": ..., "stage 2": ...}``).

    Shapes:
        scenes Scene [B]; trajectories: name -> [B, P, 3] (rear-axle frame of each scene)
    """
    for name, traj in trajectories.items():
        if traj.ndim != 3 or traj.shape[0] != scenes.batch_size[0] or traj.shape[-1] != 3:
            raise ValueError(f"trajectories[{name!r}] has shape {tuple(traj.shape)}, expected "
                             f"({scenes.batch_size[0]}, P, 3): one trajectory per scene")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    render = _render_bev()
    paths = []
    for i in indices if indices is not None else range(scenes.batch_size[0]):
        scene = scenes[i]
        per_scene = {name: traj[i].detach().cpu() for name, traj in trajectories.items()}
        path = out_dir / f"{prefix}_{i:03d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', str(scene.token))}.png"
        if render is not None:
            render(scene, path, trajectories=per_scene)
        else:
            plot_bev_matplotlib(scene, path, trajectories=per_scene)
        paths.append(path)
    return paths
