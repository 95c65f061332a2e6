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
import math
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from explorevla_rl.eval.tables import COLUMNS
from explorevla_rl.scenes.render_bev import EGO_BOX_M
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.scoring.scorer import PDMScorer
from explorevla_rl.scoring.trajectory import relative_to_global

#: colours of the compared trajectories, in order (stage 1 orange, stage 2 blue, ...)
COLOURS = ("tab:orange", "tab:blue", "tab:green", "tab:red", "tab:purple")
#: line style, marker and width of the compared trajectories: the first wide and dashed under the second
LINE_STYLES = (("--", "s", 3.0), ("-", "o", 1.4), ("-.", "^", 1.6), (":", "D", 1.6), ("-", "v", 1.2))


def _global(poses_rel: torch.Tensor, scene: Scene) -> torch.Tensor:

    return relative_to_global(poses_rel.detach().cpu().double(), scene.ego_pose_global().cpu().double())


def plot_bev_matplotlib(scene: Scene, out_png: str | Path, *, trajectories: Mapping[str, torch.Tensor],
                        title: str | None = None, extent_m: float = 50.0) -> Path:
    """Map polygons, agents at t0, the ego footprint and heading arrow, the expert (dashed) and each
    trajectory ``[P, 3]`` (rear-axle frame), in the global frame (x east, y north)."""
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
        x0, y0, h0 = (float(v) for v in ego)
        forward = torch.tensor([math.cos(h0), math.sin(h0)])
        left = torch.tensor([-math.sin(h0), math.cos(h0)])
        centre = torch.tensor([x0, y0]) + EGO_BOX_M[0] * forward
        half_l, half_w = EGO_BOX_M[1] / 2 * forward, EGO_BOX_M[2] / 2 * left
        corners = torch.stack([centre + half_l + half_w, centre - half_l + half_w, centre - half_l - half_w,
                               centre + half_l - half_w])  # [4, 2]: the footprint, oriented by the heading
        ax.fill(corners[:, 0], corners[:, 1], color="#17becf", edgecolor="k", linewidth=0.8, zorder=3,
                label="ego (t0)")
        ax.annotate("", xy=(x0 + 9 * math.cos(h0), y0 + 9 * math.sin(h0)), xytext=(x0, y0), zorder=6,
                    arrowprops=dict(arrowstyle="-|>", color="k", lw=1.4))  # the direction of travel
        if bool(scene.has_expert):
            expert = _global(scene.expert_poses, scene)
            ax.plot(expert[:, 0], expert[:, 1], "k--", linewidth=1.2, zorder=2, label="expert")
        for (name, traj), colour, (ls, marker, lw) in zip(trajectories.items(), COLOURS * 4, LINE_STYLES * 4):
            poses = _global(traj, scene)
            ax.plot(poses[:, 0], poses[:, 1], ls=ls, marker=marker, color=colour,
                    markersize=4 if lw > 2 else 3, linewidth=lw, zorder=4 if lw > 2 else 5, label=name,
                    markerfacecolor="none" if lw > 2 else colour)
        ax.set_xlim(x0 - extent_m * 0.75, x0 + extent_m * 0.75)  # centred: the ego may head any way
        ax.set_ylim(y0 - extent_m * 0.75, y0 + extent_m * 0.75)
        ax.set_aspect("equal")
        ax.legend(loc="upper left", fontsize=7)
        ax.set_title(title or scene.token, fontsize=9)
        ax.set_xlabel("x (m, global: east)")
        ax.set_ylabel("y (m, global: north)")
        fig.tight_layout()
        fig.savefig(out_png, dpi=110, bbox_inches="tight")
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


def score_label(name: str, scores: Mapping[str, float], *, version: str = "v1") -> str:
    """``"stage 1: PDMS 83.3, fails Comf. (EP 91)"``: a legend entry with the score and what failed.

    A sub-score fails when it is below 1 (NC and DDC may be 0.5: shown with their value); EP, which is
    continuous, is shown as a value; EC without a previous frame (NaN) is left out.

    Example:
        >>> score_label("stage 2", {"nc": 1, "dac": 0, "ttc": 1, "comfort": 1, "ep": 0.5, "score": 0})
        'stage 2: PDMS 0.0, fails DAC (EP 50)'
    """

    failing = []
    for key, _, header in COLUMNS[version]:
        value = scores.get(key)
        if key in ("score", "ep") or value is None or math.isnan(value) or value >= 1.0:
            continue
        failing.append(header if value == 0.0 else f"{header} {value:g}")
    headline = COLUMNS[version][-1][2]
    text = f"{name}: {headline} {100 * scores['score']:.1f}"
    if failing:
        text += ", fails " + ", ".join(failing)
    if "ep" in scores:
        text += f" (EP {100 * scores['ep']:.0f})"
    return text


def plot_comparison(scenes: Scene, trajectories: Mapping[str, torch.Tensor], out_dir: str | Path, *,
                    indices: Sequence[int] | None = None, prefix: str = "bev",
                    version: str | None = "v1") -> list[Path]:
    """One PNG per scene comparing the given trajectories (e.g. ``{"stage 1": ..., "stage 2": ...}``).

    With ``version`` (``"v1"`` or ``"v2"``) each trajectory is scored (`PDMScorer`) and its legend entry
    reads its PDMS (EPDMS) and the sub-scores it fails (`score_label`); ``None`` draws the names alone.

    Shapes:
        scenes Scene [B]; trajectories: name -> [B, P, 3] (rear-axle frame of each scene)
    """
    for name, traj in trajectories.items():
        if traj.ndim != 3 or traj.shape[0] != scenes.batch_size[0] or traj.shape[-1] != 3:
            raise ValueError(f"trajectories[{name!r}] has shape {tuple(traj.shape)}, expected "
                             f"({scenes.batch_size[0]}, P, 3): one trajectory per scene")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    labels = {name: [name] * scenes.batch_size[0] for name in trajectories}
    if version is not None:

        scorer = PDMScorer(version)
        for name, traj in trajectories.items():
            device = scenes.ego_pose.device
            out = scorer(scenes, traj.detach().to(device, torch.float64)[:, None])[:, 0].cpu()  # [B]
            labels[name] = [score_label(name, {k: float(out[k][b]) for k in out.keys()  # noqa: SIM118
                                               if k not in ("invalid", "invalid_reason")}, version=version)
                            for b in range(scenes.batch_size[0])]
    render = _render_bev()
    paths = []
    for i in indices if indices is not None else range(scenes.batch_size[0]):
        scene = scenes[i]
        per_scene = {labels[name][i]: traj[i].detach().cpu() for name, traj in trajectories.items()}
        path = out_dir / f"{prefix}_{i:03d}_{re.sub(r'[^A-Za-z0-9_.-]', '_', str(scene.token))}.png"
        if render is not None:
            render(scene, path, trajectories=per_scene)
        else:
            plot_bev_matplotlib(scene, path, trajectories=per_scene)
        paths.append(path)
    return paths
