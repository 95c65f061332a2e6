"""What the world model sees and imagines, measured against the synthetic world's own renders.

The synthetic world can draw any frame with and without its agents and the future for any trajectory
(`explorevla_rl.scenes.synthetic.render`), so three questions get exact answers on a scene split:

* **tokenizer**: encode -> decode of every frame (past, current, future): RGB PSNR (dB), depth AbsRel
  (pixels inside the tokenizer's depth range) and the **agent error ratio**: inside the agents' pixels
  (where the render with agents is nearer than the render without), the reconstruction's absolute error
  over that of the agent-free render (the agents painted with the road, grass or sky behind them). 1 means
  the agents vanished, 0 that they are reproduced exactly; pooled over all frames.
* **future**: the predicted future frame for the expert trajectory (greedy MaskGIT decoding, then the
  tokenizer's decoder) against the true future: RGB PSNR, the same agent error ratio, and the PSNR of
  the copy-last baseline (the current frame as the prediction);
* **action sensitivity**: for counterfactual trajectories T' (the expert's path shifted sideways, and
  driven slower or faster), the share of (scene, T') pairs whose prediction for T' is closer (RGB mean
  squared error) to the render of T' than to the render of the expert's trajectory. Pairs whose two
  renders barely differ (RGB MSE below ``min_render_mse``, e.g. a speed change of a car at rest) tell
  nothing and are left out (their count is reported).

Example:
    >>> import torch
    >>> from explorevla_rl.world_model.evaluation import agent_masks
    >>> depth = torch.full((1, 2, 3), 50.0); depth[0, 1, 2] = 8.0        # an agent 8 m away
    >>> agent_masks(depth, torch.full((1, 2, 3), 50.0)).tolist()
    [[[False, False, False], [False, False, True]]]
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from explorevla_rl.world_model import functional as WF
from explorevla_rl.world_model.data import SceneArrays
from explorevla_rl.world_model.entropy import decode_future
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.perturbations import lateral_shift, speed_change
from explorevla_rl.world_model.tokenizer import ImageTokenizer

__all__ = [
    "COUNTERFACTUALS",
    "agent_masks",
    "counterfactual_set",
    "evaluate_world_model",
    "render_backgrounds",
    "run_eval_world_model",
    "tokenizer_metrics",
]

#: the counterfactuals of the action-sensitivity test: (name, kind, value)
COUNTERFACTUALS = (
    ("shift_left", "shift_m", 1.5),
    ("shift_right", "shift_m", -1.5),
    ("slower", "speed_factor", 0.5),
    ("faster", "speed_factor", 1.5),
)
#: depth margin (m) by which an agent pixel is nearer than the agent-free render
_AGENT_DEPTH_MARGIN_M = 1e-3


def agent_masks(depth_m: torch.Tensor, background_depth_m: torch.Tensor) -> torch.Tensor:
    """The pixels that show an agent: nearer in the render than in the render without agents.

    Shapes:
        depth_m, background_depth_m [..., H, W] -> bool [..., H, W]
    """
    return depth_m < background_depth_m - _AGENT_DEPTH_MARGIN_M


def render_backgrounds(scenes: Sequence) -> tuple[torch.Tensor, torch.Tensor]:
    """The past, current and future (expert) frames of each synthetic scene without its agents.

    Shapes:
        len(scenes) = N unbatched scenes with T+1 camera frames -> rgb uint8 [N, T+2, 3, H, W],
        depth_m [N, T+2, H, W]
    """
    from explorevla_rl.scenes.synthetic.render import render_frames

    rgb, depth = [], []
    for scene in scenes:
        r, d = render_frames(scene, image_hw=tuple(scene.camera_image.shape[-2:]),
                             past_frames=scene.camera_image.shape[0] - 1, draw_agents=False)
        rgb.append(r)
        depth.append(d)
    return torch.stack(rgb), torch.stack(depth)


def counterfactual_set(expert: torch.Tensor) -> torch.Tensor:
    """The `COUNTERFACTUALS` of each expert trajectory, in that order.

    Shapes:
        expert [N, P, 3] -> [N, len(COUNTERFACTUALS), P, 3]
    """
    e = expert.double()
    out = []
    for _, kind, value in COUNTERFACTUALS:
        v = torch.full(e.shape[:1], value, dtype=torch.float64)
        out.append(lateral_shift(e, v) if kind == "shift_m" else speed_change(e, v))
    return torch.stack(out, dim=1).to(expert.dtype)


class _Pool:
    """Running sums of the pooled metrics."""

    def __init__(self) -> None:
        self.values: dict[str, list[torch.Tensor]] = {}
        self.sums: dict[str, float] = {}

    def add(self, name: str, values: torch.Tensor) -> None:
        self.values.setdefault(name, []).append(values.detach().double().cpu().flatten())

    def add_sum(self, name: str, value: torch.Tensor | float) -> None:
        self.sums[name] = self.sums.get(name, 0.0) + float(value)

    def mean(self, name: str) -> float:
        return float(torch.cat(self.values[name]).mean())

    def ratio(self, num: str, den: str) -> float:
        return self.sums.get(num, 0.0) / max(self.sums.get(den, 0.0), 1e-12)


@torch.no_grad()
def tokenizer_metrics(
    tokenizer: ImageTokenizer,
    rgb: torch.Tensor,
    depth_m: torch.Tensor,
    background_rgb: torch.Tensor,
    background_depth_m: torch.Tensor,
    *,
    chunk: int = 64,
) -> dict[str, float]:
    """Encode -> decode quality of frames whose agent-free renders are known (module docstring).

    Returns ``rgb_psnr_db``, ``depth_absrel``, ``agent_error_ratio`` (RGB) and ``depth_agent_error_ratio``
    (in log-normalized depth, the tokenizer's own units), ``rgb_codes_used`` and ``num_frames``.

    Shapes:
        rgb uint8 [N, 3, H, W], depth_m [N, H, W], background_rgb [N, 3, H, W], background_depth_m [N, H, W]
    """
    tokenizer.eval()
    device = next(tokenizer.parameters()).device
    c = tokenizer.config
    pool, used = _Pool(), set()
    for start in range(0, rgb.shape[0], chunk):
        sl = slice(start, start + chunk)
        img, d = rgb[sl].to(device), depth_m[sl].to(device).float()
        codes = tokenizer.encode_rgb(img)
        used.update(codes.unique().tolist())
        rec = tokenizer.decode_rgb(codes)
        truth = img.float() / 255.0
        mask = agent_masks(d, background_depth_m[sl].to(device))
        pool.add("psnr", WF.psnr_db(rec, truth))
        err, ref = WF.agent_error_sums(rec, truth, background_rgb[sl].to(device).float() / 255.0, mask)
        pool.add_sum("rgb_err", err)
        pool.add_sum("rgb_ref", ref)
        d_hat = tokenizer.decode_depth(tokenizer.encode_depth(d))
        valid = (d >= c.depth_min_m) & (d < c.depth_max_m)  # the sky sits at the far bound
        pool.add_sum("absrel", ((d_hat - d).abs() / d.clamp(min=1e-6))[valid].sum())
        pool.add_sum("valid", valid.sum())
        unit = lambda x: WF.log_normalize_depth(x, depth_min_m=c.depth_min_m, depth_max_m=c.depth_max_m)  # noqa: E731
        err, ref = WF.agent_error_sums(unit(d_hat), unit(d), unit(background_depth_m[sl].to(device)), mask)
        pool.add_sum("depth_err", err)
        pool.add_sum("depth_ref", ref)
    return {
        "rgb_psnr_db": pool.mean("psnr"),
        "depth_absrel": pool.ratio("absrel", "valid"),
        "agent_error_ratio": pool.ratio("rgb_err", "rgb_ref"),
        "depth_agent_error_ratio": pool.ratio("depth_err", "depth_ref"),
        "rgb_codes_used": len(used),
        "num_frames": int(rgb.shape[0]),
    }


@torch.no_grad()
def evaluate_world_model(
    model: UnifiedModel,
    arrays: SceneArrays,
    scenes: Sequence,
    *,
    steps: int = 8,
    chunk: int = 8,
    min_render_mse: float = 1e-4,
) -> dict[str, Any]:
    """The ``tokenizer``, ``future`` and action-sensitivity numbers of the module docstring.

    ``scenes[i]`` is the unbatched synthetic scene of row i of ``arrays`` (its map and agents are drawn
    again: without agents, and along the counterfactual trajectories).

    Shapes:
        arrays [N], len(scenes) = N -> {"tokenizer", "future", "num_scenes", "details"}
    """
    from explorevla_rl.world_model.counterfactuals import render_counterfactuals

    if len(scenes) != len(arrays):
        raise ValueError(f"evaluate_world_model got {len(scenes)} scenes for {len(arrays)} rows of arrays")
    model.eval()
    device = next(model.parameters()).device
    tok = model.tokenizer
    bg_rgb, bg_depth = render_backgrounds(scenes)  # [N, 3, 3, H, W], [N, 3, H, W]
    frames_rgb = torch.cat([arrays.image, arrays.future_image[:, None]], dim=1)  # [N, 3, 3, H, W]
    frames_depth = torch.cat([arrays.depth_m, arrays.future_depth_m[:, None]], dim=1)
    tokenizer = tokenizer_metrics(
        tok, *(x.flatten(0, 1) for x in (frames_rgb, frames_depth, bg_rgb, bg_depth))
    )
    cf_traj = counterfactual_set(arrays.expert)  # [N, C, P, 3]
    cf_rgb, _ = render_counterfactuals(scenes, cf_traj)  # [N, C, 3, H, W]
    pool = _Pool()
    n, k = len(arrays), cf_traj.shape[1]
    for start in range(0, n, chunk):
        sl = slice(start, min(start + chunk, n))
        traj = torch.cat([arrays.expert[sl, None], cf_traj[sl]], dim=1).float()  # [b, 1 + C, P, 3]
        rgb, depth = decode_future(
            model,
            arrays.image[sl].to(device),
            arrays.state[sl].to(device),
            arrays.command[sl].to(device),
            traj.to(device),
            steps=steps,
        )  # [b, 1 + C, 3, H, W], [b, 1 + C, H, W]
        rgb, depth = rgb.cpu(), depth.cpu()
        truth = arrays.future_image[sl].float() / 255.0  # [b, 3, H, W]
        current = arrays.image[sl, -1].float() / 255.0
        pool.add("psnr", WF.psnr_db(rgb[:, 0], truth))
        pool.add("copy_last_psnr", WF.psnr_db(current, truth))
        mask = agent_masks(arrays.future_depth_m[sl], bg_depth[sl, -1])
        err, ref = WF.agent_error_sums(rgb[:, 0], truth, bg_rgb[sl, -1].float() / 255.0, mask)
        pool.add_sum("agent_err", err)
        pool.add_sum("agent_ref", ref)
        d = arrays.future_depth_m[sl]
        valid = (d >= tok.config.depth_min_m) & (d < tok.config.depth_max_m)
        pool.add_sum("absrel", ((depth[:, 0] - d).abs() / d.clamp(min=1e-6))[valid].sum())
        pool.add_sum("valid", valid.sum())
        # action sensitivity: prediction for T' against the renders of T' and of the expert trajectory
        pred = rgb[:, 1:]  # [b, C, 3, H, W]
        render = cf_rgb[sl].float() / 255.0
        to_own = WF.image_mse(pred, render)  # [b, C]
        to_expert = WF.image_mse(pred, truth[:, None])
        informative = WF.image_mse(render, truth[:, None]) >= min_render_mse
        pool.add("closer", (to_own < to_expert).double())
        pool.add("informative", informative.double())
    closer = torch.cat(pool.values["closer"]).view(n, k)
    informative = torch.cat(pool.values["informative"]).view(n, k).bool()
    per_kind = {
        name: float(closer[:, j][informative[:, j]].mean()) if informative[:, j].any() else None
        for j, (name, _, _) in enumerate(COUNTERFACTUALS)
    }
    future = {
        "rgb_psnr_db": pool.mean("psnr"),
        "copy_last_rgb_psnr_db": pool.mean("copy_last_psnr"),
        "action_sensitivity": float(closer[informative].mean()) if informative.any() else float("nan"),
    }
    return {
        "tokenizer": {k: tokenizer[k] for k in ("rgb_psnr_db", "depth_absrel", "agent_error_ratio")},
        "future": {**future, "agent_error_ratio": pool.ratio("agent_err", "agent_ref")},
        "num_scenes": n,
        "details": {
            "tokenizer": {
                k: tokenizer[k] for k in ("depth_agent_error_ratio", "rgb_codes_used", "num_frames")
            },
            "codebook_size": tok.config.codebook_size,
            "tokens_per_frame": tok.config.tokens_per_frame,
            "future_depth_absrel": pool.ratio("absrel", "valid"),
            "action_sensitivity_by_counterfactual": per_kind,
            "counterfactuals": [
                {"name": name, kind: value} for name, kind, value in COUNTERFACTUALS
            ],
            "informative_pairs": int(informative.sum()),
            "pairs": int(informative.numel()),
            "decoding_steps": steps,
        },
    }


def run_eval_world_model(
    scenes: str | Path,
    checkpoint: str | Path,
    *,
    split: str = "test",
    max_scenes: int | None = 100,
    json_out: str | Path | None = None,
    device: str = "cpu",
    steps: int = 8,
) -> dict[str, Any]:
    """`evaluate_world_model` on the first ``max_scenes`` scenes of a synthetic dataset's split.

    The result says which dataset it measured (``dataset``: path, split, scenes used and in the split,
    the log names, the SHA-256 of ``index.json``) and is written to ``json_out`` when given.
    """
    from explorevla_rl.scenes import SceneDataset
    from explorevla_rl.world_model.checkpoint import load_checkpoint

    ds = SceneDataset(scenes, split=split)
    n = len(ds) if max_scenes is None else min(max_scenes, len(ds))
    if n == 0:
        raise ValueError(f"scene dataset {scenes} has no scenes in split {split!r}")
    sources = sorted(set(ds.sources[:n]))
    if sources != ["synthetic"]:
        raise ValueError(
            f"eval-world-model needs synthetic scenes (it renders them without agents and along "
            f"counterfactual trajectories); {scenes} split {split!r} has sources {sources}"
        )
    if max_scenes is not None and len(ds) < max_scenes:
        import warnings

        warnings.warn(
            f"split {split!r} of {scenes} has {len(ds)} scenes, fewer than max_scenes={max_scenes}; "
            "generate a larger dataset (explorevla-rl scenes generate --num-scenes ...) for the full count",
            stacklevel=2,
        )
    model, _ = load_checkpoint(checkpoint, device=device)
    rows = list(range(n))
    scene_list = [ds[i] for i in rows]
    arrays = SceneArrays.from_scenes(ds.batch(rows), torch.tensor(rows))
    result = evaluate_world_model(model, arrays, scene_list, steps=steps)
    result["dataset"] = {
        "scenes": str(scenes),
        "split": split,
        "num_scenes_used": n,
        "num_scenes_in_split": len(ds),
        "log_names": sorted({s.log_name for s in scene_list}),
        "index_sha256": hashlib.sha256((Path(scenes) / "index.json").read_bytes()).hexdigest(),
    }
    result["checkpoint"] = str(checkpoint)
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(result, indent=2))
    return result
