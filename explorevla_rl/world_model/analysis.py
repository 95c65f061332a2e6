"""The paper's bonus analysis (Table 3, Figure 3 left) for a trained world model, and sample pictures.

On straight-driving test scenes the expert trajectory is perturbed in the paper's two ways: a speed
change along the same path and a direction change to a different path (`perturbations`). For each the
table gives the L2 error to the expert (metres, mean over poses) and the exploration bonus (the
checkpoint's `EntropyNormalizer` applied to the single-pass token entropy), mean and standard deviation.
The paper reports L2 5.82 / 2.15 m and bonus 0.04 / 0.29 (speed / direction): speed changes are the
larger deviation but the smaller bonus, because moving faster or slower along the road shows views the
model has seen, while turning away points the camera at views it has not.

Example:
    >>> from explorevla_rl.world_model.analysis import format_table
    >>> row = {"l2_mean": 5.8, "l2_std": 2.0, "bonus_mean": 0.04, "bonus_std": 0.03, "entropy_mean": 1.0,
    ...        "entropy_std": 0.1}
    >>> print(format_table({"num_scenes": 3, "speed": row, "direction": row}).splitlines()[2])
    | speed change | 5.80 +/- 2.00 | 0.040 +/- 0.030 | 1.0000 +/- 0.1000 | - | - |
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from explorevla_rl.choices import BONUS_SIGNALS
from explorevla_rl.world_model.checkpoint import load_checkpoint, load_normalizers
from explorevla_rl.world_model.data import SceneArrays, load_scene_arrays
from explorevla_rl.world_model.entropy import decode_future, entropy_gain, token_entropy
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer
from explorevla_rl.world_model.perturbations import (
    direction_change,
    l2_error,
    lateral_shift,
    sample_direction_angles,
    sample_speed_factors,
    speed_change,
)

__all__ = ["analyze_bonus", "bonus_table", "format_table", "plot_future_samples", "straight_scenes"]


def straight_scenes(arrays: SceneArrays, *, scene_type: str = "straight") -> torch.Tensor:
    """Rows of the scenes of ``scene_type`` (the synthetic world's road type). Shapes: -> int64 [n]."""
    rows = [i for i, t in enumerate(arrays.scene_type) if t == scene_type]
    if not rows:
        raise ValueError(
            f"no {scene_type!r} scenes in this split (scene types present: "
            f"{sorted(set(arrays.scene_type))}); generate more scenes or pass another scene_type"
        )
    return torch.tensor(rows)


def _stats(l2: torch.Tensor, values: dict[str, torch.Tensor]) -> dict[str, float]:
    out = {"l2_mean": float(l2.mean()), "l2_std": float(l2.std())}
    for name, v in values.items():
        out[f"{name}_mean"], out[f"{name}_std"] = float(v.mean()), float(v.std())
    return out


@torch.no_grad()
def analyze_bonus(
    scenes: str | Path,
    checkpoint: str | Path,
    *,
    split: str = "test",
    scene_type: str = "straight",
    samples_per_scene: int = 4,
    seed: int = 0,
    max_scenes: int | None = None,
    json_out: str | Path | None = None,
    plot: str | Path | None = None,
    device: str = "cpu",
    signal: str = "entropy",
) -> dict[str, Any]:
    """Table 3 for a checkpoint: L2 and bonus (mean, std) of speed and direction perturbations.

    ``signal`` picks the bonus: ``"entropy"`` (`token_entropy`, the paper's plain normalized mean token
    entropy and GRPO's bonus; the default) or ``"entropy_gain"`` (`entropy_gain` with its normalizer);
    both are reported (``entropy_bonus_*``, ``gain_bonus_*``).
    Returns ``{"num_scenes", "samples_per_scene", "speed": {...}, "direction": {...}, "expert": {...}}``
    (each: ``l2_mean, l2_std, bonus_mean, bonus_std`` and the raw values); writes it as JSON to
    ``json_out`` and the scatter plot of bonus against L2 to ``plot`` when given.
    """
    model, _ = load_checkpoint(checkpoint, device=device)
    normalizers = load_normalizers(checkpoint)
    for name in BONUS_SIGNALS:
        if name not in normalizers:
            raise ValueError(
                f"checkpoint {checkpoint} has no calibrated {name!r} normalizer (it has "
                f"{sorted(normalizers)}); train it with explorevla-rl train-stage1, which "
                "calibrates and stores both"
            )
    arrays = load_scene_arrays(scenes, split=split)
    result = bonus_table(
        model,
        normalizers["entropy"],
        arrays,
        gain_normalizer=normalizers["entropy_gain"],
        signal=signal,
        scene_type=scene_type,
        samples_per_scene=samples_per_scene,
        seed=seed,
        max_scenes=max_scenes,
        plot=plot,
    )
    result["split"] = split
    if json_out is not None:
        Path(json_out).parent.mkdir(parents=True, exist_ok=True)
        Path(json_out).write_text(json.dumps(result, indent=2))
    return result


@torch.no_grad()
def bonus_table(
    model: UnifiedModel,
    normalizer: EntropyNormalizer,
    arrays: SceneArrays,
    *,
    gain_normalizer: EntropyNormalizer | None = None,
    signal: str = "entropy",
    scene_type: str = "straight",
    samples_per_scene: int = 4,
    seed: int = 0,
    max_scenes: int | None = None,
    plot: str | Path | None = None,
    chunk: int = 16,
) -> dict[str, Any]:
    """`analyze_bonus` on scenes already in memory (the model's device is used).

    ``normalizer`` maps `token_entropy`, ``gain_normalizer`` (optional) maps `entropy_gain`;
    ``signal`` ("entropy" or "entropy_gain") says which one gives ``bonus_*``.
    """
    if signal not in BONUS_SIGNALS:
        raise ValueError(f"signal must be one of {BONUS_SIGNALS}, got {signal!r}")
    if signal == "entropy_gain" and gain_normalizer is None:
        raise ValueError(
            "signal='entropy_gain' needs gain_normalizer (the checkpoint's 'entropy_gain' normalizer)"
        )
    device = next(model.parameters()).device
    rows = straight_scenes(arrays, scene_type=scene_type)
    if max_scenes is not None:
        rows = rows[:max_scenes]
    data = arrays.select(rows)
    n, k = len(data), samples_per_scene
    gen = torch.Generator().manual_seed(seed)
    expert = data.expert.double()  # [n, P, 3]
    many = expert[:, None].expand(n, k, -1, -1)  # [n, k, P, 3]
    speed = speed_change(many, sample_speed_factors((n, k), generator=gen))
    direction = direction_change(many, sample_direction_angles((n, k), generator=gen))
    candidates = torch.cat([expert[:, None], speed, direction], dim=1).float()  # [n, 1 + 2k, P, 3]
    entropy, gain = [], []
    for sl in (slice(s, s + chunk) for s in range(0, n, chunk)):
        inputs = (
            data.image[sl].to(device),
            data.state[sl].to(device),
            data.command[sl].to(device),
            candidates[sl].to(device),
        )
        entropy.append(token_entropy(model, *inputs).cpu())
        gain.append(entropy_gain(model, *inputs).cpu())
    entropy, gain = torch.cat(entropy), torch.cat(gain)  # [n, 1 + 2k]
    normalizer.training = False
    values = {"entropy": entropy, "entropy_gain": gain, "entropy_bonus": normalizer(entropy)}
    if gain_normalizer is not None:
        gain_normalizer.training = False
        values["gain_bonus"] = gain_normalizer(gain)
    values["bonus"] = values["entropy_bonus" if signal == "entropy" else "gain_bonus"]
    l2 = l2_error(candidates, candidates[:, :1])  # [n, 1 + 2k]
    cols = {"expert": slice(0, 1), "speed": slice(1, 1 + k), "direction": slice(1 + k, 1 + 2 * k)}
    result: dict[str, Any] = {
        "num_scenes": n,
        "samples_per_scene": k,
        "scene_type": scene_type,
        "signal": signal,
    }
    for name, col in cols.items():
        result[name] = _stats(l2[:, col], {key: v[:, col] for key, v in values.items()})
    result["normalizers"] = {
        "entropy": normalizer.state_dict(),
        "entropy_gain": None if gain_normalizer is None else gain_normalizer.state_dict(),
    }
    if plot is not None:
        b = values["bonus"]
        _scatter(
            l2[:, cols["speed"]].flatten(),
            b[:, cols["speed"]].flatten(),
            l2[:, cols["direction"]].flatten(),
            b[:, cols["direction"]].flatten(),
            Path(plot),
            signal=signal,
        )
    return result


def format_table(result: dict[str, Any]) -> str:
    """Markdown Table 3 (mean +/- std per perturbation type): the bonus of the ``signal`` the table was
    made with, the raw entropy, the entropy gain and the bonus of the other signal."""
    signal = result.get("signal", "entropy")
    other = "entropy_gain" if signal == "entropy" else "entropy"
    other_key = "gain_bonus" if other == "entropy_gain" else "entropy_bonus"
    lines = [
        f"| perturbation | L2 error (m) | bonus ({signal}) | raw entropy (nats) | entropy gain over plan "
        f"(nats) | bonus ({other}) |",
        "|---|---|---|---|---|---|",
    ]

    def cell(r: dict[str, Any], key: str, digits: int) -> str:
        if f"{key}_mean" not in r:
            return "-"
        return f"{r[f'{key}_mean']:.{digits}f} +/- {r[f'{key}_std']:.{digits}f}"

    for name in ("speed", "direction"):
        r = result[name]
        lines.append(
            f"| {name} change | {cell(r, 'l2', 2)} | {cell(r, 'bonus', 3)} | {cell(r, 'entropy', 4)} | "
            f"{cell(r, 'entropy_gain', 4)} | {cell(r, other_key, 3)} |"
        )
    lines.append(f"\n{result['num_scenes']} straight-driving scenes, bonus from the {signal!r} signal.")
    return "\n".join(lines)


def _scatter(
    l2_speed: torch.Tensor,
    b_speed: torch.Tensor,
    l2_dir: torch.Tensor,
    b_dir: torch.Tensor,
    path: Path,
    *,
    signal: str,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    ax.scatter(l2_speed.numpy(), b_speed.numpy(), s=10, alpha=0.6, label="speed change")
    ax.scatter(l2_dir.numpy(), b_dir.numpy(), s=10, alpha=0.6, label="direction change")
    ax.set_xlabel("L2 error to expert (m)")
    ax.set_ylabel("exploration bonus" + (" (plain mean token entropy)" if signal == "entropy" else
                                         " (entropy gain over the plan)"))
    ax.set_ylim(-0.05, 1.05)
    ax.legend()
    ax.set_title("Bonus vs. deviation (straight scenes)")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


@torch.no_grad()
def plot_future_samples(
    model: UnifiedModel,
    data: SceneArrays,
    out_png: str | Path,
    *,
    num_rows: int = 4,
    steps: int = 8,
    scenes: Sequence | None = None,
    shifts_m: Sequence[float] = (1.5, -1.5),
) -> Path:
    """The paper's Figure 7 layout: per scene, the current frame, the true and the predicted future
    frame (0.5 s, expert trajectory), for RGB and depth (predicted: greedy MaskGIT decoding, then the
    tokenizer's decoder). The tokenizer's own reconstruction of the true future sits beside it, so that
    what the tokenizer loses is not mistaken for what the world model gets wrong.

    With ``scenes`` (the unbatched synthetic scenes of ``data``'s rows), counterfactual rows follow: for
    the first scene, the expert trajectory shifted sideways by each of ``shifts_m`` (left > 0), the true
    render of that future (`explorevla_rl.scenes.synthetic.render.render_future`) beside the model's
    prediction for the shifted trajectory."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = min(num_rows, len(data))
    device = next(model.parameters()).device
    part = data.select(torch.arange(n))
    rgb, depth = decode_future(
        model,
        part.image.to(device),
        part.state.to(device),
        part.command.to(device),
        part.expert[:, None].to(device),
        steps=steps,
    )
    rows = [  # (label, current, true future rgb, true depth, predicted rgb, predicted depth)
        (f"scene {i}, expert", part.image[i, -1], part.future_image[i], part.future_depth_m[i], rgb[i, 0],
         depth[i, 0])
        for i in range(n)
    ]
    if scenes is not None and shifts_m:
        from explorevla_rl.world_model.counterfactuals import render_counterfactuals

        shifted = lateral_shift(
            part.expert[:1, None].double().expand(1, len(shifts_m), -1, -1),
            torch.tensor([list(shifts_m)], dtype=torch.float64),
        ).float()  # [1, S, P, 3]
        true_rgb, true_depth = render_counterfactuals(scenes[:1], shifted)  # [1, S, 3, H, W], [1, S, H, W]
        cf_rgb, cf_depth = decode_future(
            model, part.image[:1].to(device), part.state[:1].to(device), part.command[:1].to(device),
            shifted.to(device), steps=steps,
        )
        for j, shift in enumerate(shifts_m):
            side = "left" if shift > 0 else "right"
            label = f"scene 0, shifted\n{abs(shift):g} m {side}"
            rows.append((label, part.image[0, -1], true_rgb[0, j], true_depth[0, j], cf_rgb[0, j],
                         cf_depth[0, j]))
    tok = model.tokenizer
    truth_rgb = torch.stack([r[2] for r in rows]).to(device)
    truth_depth = torch.stack([r[3] for r in rows]).to(device).float()
    rgb_rec = tok.decode_rgb(tok.encode_rgb(truth_rgb)).cpu()  # [rows, 3, H, W]
    depth_rec = tok.decode_depth(tok.encode_depth(truth_depth)).cpu()  # [rows, H, W]
    titles = [
        "current RGB",
        "true future RGB",
        "true future, tokenized",
        "predicted future RGB",
        "true future depth",
        "true depth, tokenized",
        "predicted future depth",
    ]
    fig, axes = plt.subplots(len(rows), 7, figsize=(19, 1.9 * len(rows)), dpi=110, squeeze=False)
    dmax = model.config.tokenizer.depth_max_m
    for i, (label, current, true_rgb_i, true_depth_i, pred_rgb, pred_depth) in enumerate(rows):
        panels = [
            current.permute(1, 2, 0).numpy(),
            true_rgb_i.permute(1, 2, 0).numpy(),
            rgb_rec[i].permute(1, 2, 0).numpy(),
            pred_rgb.permute(1, 2, 0).cpu().numpy(),
            true_depth_i.clamp(max=dmax).numpy(),
            depth_rec[i].numpy(),
            pred_depth.cpu().numpy(),
        ]
        for j, (ax, img) in enumerate(zip(axes[i], panels)):
            if j < 4:
                ax.imshow(img)
            else:
                ax.imshow(img, cmap="magma_r", vmin=0.0, vmax=min(dmax, 40.0))
            ax.set_xticks([])
            ax.set_yticks([])
            if i == 0:
                ax.set_title(titles[j], fontsize=9)
        axes[i, 0].set_ylabel(label, fontsize=8)
    fig.tight_layout()
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out
