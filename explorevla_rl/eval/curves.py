"""Learning curves of a GRPO run, read from its CSV logs (TorchRL's ``CSVLogger``): ``curves.png``.

Six panels over the training steps: the reward (per-step mean and best of group, both noisy because each
step draws other scenes, with the fixed probe's reward beside them), the planned trajectory's quality
(the probe's, on fixed training scenes, and the evaluations'), the KL to the reference, how far the
samples spread, the clip fraction, and the gate-open and bonus shares of the safety-gated reward.

Example:
    >>> import tempfile, pathlib
    >>> from explorevla_rl.eval.curves import read_scalars
    >>> root = pathlib.Path(tempfile.mkdtemp())
    >>> (root / "reward").mkdir()
    >>> _ = (root / "reward" / "total.csv").write_text("1,0.5\\n2,0.75\\n")
    >>> read_scalars(root)["reward/total"]
    ([1, 2], [0.5, 0.75])
"""

from __future__ import annotations

import csv
from collections.abc import Mapping, Sequence
from pathlib import Path

__all__ = ["plot_training_curves", "read_scalars"]

Series = tuple[list[int], list[float]]


def read_scalars(scalars_dir: str | Path) -> dict[str, Series]:
    """Every ``<group>/<name>.csv`` (rows ``step,value``) under ``scalars_dir`` as ``{"group/name": (steps,
    values)}``, sorted by step (a resumed run appends, so the last value of a step wins)."""
    root = Path(scalars_dir)
    if not root.is_dir():
        raise FileNotFoundError(f"no scalar logs at {root}: expected the CSVLogger's "
                                "<run>/logs/<exp>/scalars directory of a GRPO run with logger='csv'")
    out: dict[str, Series] = {}
    for path in sorted(root.rglob("*.csv")):
        by_step: dict[int, float] = {}
        with path.open(newline="") as f:
            for line, row in enumerate(csv.reader(f), start=1):
                if len(row) != 2:
                    raise ValueError(f"{path}:{line}: expected 'step,value', got {row!r}")
                by_step[int(float(row[0]))] = float(row[1])
        steps = sorted(by_step)
        out[path.relative_to(root).with_suffix("").as_posix()] = (steps, [by_step[s] for s in steps])
    return out


def _smooth(values: Sequence[float], window: int) -> list[float]:
    """Trailing moving average over ``window`` values."""
    out, total = [], 0.0
    for i, v in enumerate(values):
        total += v
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def plot_training_curves(scalars: str | Path | Mapping[str, Series], out_png: str | Path, *,
                         evals: Mapping[str, Mapping[str, float]] | None = None, score: str = "pdms",
                         title: str | None = None, smooth: int = 10) -> Path:
    """Draw the run's learning curves into ``out_png`` (PNG) and return its path.

    Args:
        scalars: the run's scalars directory (``<out_dir>/logs/<exp_name>/scalars``) or `read_scalars`'s
            result.
        evals: ``{step: evaluation}`` (the run summary's ``"evals"``), drawn as the evaluation split's
            ``score`` of the planned trajectory.
        score: the evaluation's score entry (``"pdms"`` or ``"epdms"``).
        smooth: steps in the moving average drawn over the noisy per-step series.
    """
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    series = read_scalars(scalars) if isinstance(scalars, str | Path) else dict(scalars)
    fig, axes = plt.subplots(2, 3, figsize=(15, 8), constrained_layout=True)

    def line(ax, key: str, label: str, *, color: str, raw: bool = True, scale: float = 1.0,
             marker: str | None = None) -> None:
        if key not in series:
            return
        steps, values = series[key]
        values = [v * scale for v in values]
        if marker is not None:
            ax.plot(steps, values, marker=marker, color=color, label=label, linewidth=1.5)
            return
        if raw:
            ax.plot(steps, values, color=color, alpha=0.25, linewidth=0.8)
        ax.plot(steps, _smooth(values, smooth), color=color, label=f"{label} ({smooth}-step mean)")

    ax = axes[0, 0]
    line(ax, "reward/total", "training reward, mean of the step's samples", color="tab:blue")
    line(ax, "reward/best_of_group", "training reward, best of each group", color="tab:orange")
    line(ax, "probe/reward", "probe: mean of its fixed samples", color="tab:green", marker="o")
    line(ax, "probe/reward_best_of_group", "probe: best of its fixed samples", color="tab:red", marker="s")
    ax.set(title="reward (each step draws other scenes; the probe does not)", ylabel="reward")

    ax = axes[0, 1]
    line(ax, "probe/plan_quality", "planned trajectory, probe (train scenes)", color="tab:green",
         marker="o", scale=100)
    line(ax, "probe/quality", "samples, probe (train scenes)", color="tab:olive", marker=".", scale=100)
    if evals:
        steps = sorted(int(s) for s in evals if score in evals[s])
        ax.plot(steps, [100 * evals[str(s)][score] for s in steps], marker="D", color="tab:purple",
                label=f"planned trajectory, evaluation split ({len(steps)} evaluations)")
    ax.set(title=f"{score.upper()} of the planned trajectory", ylabel=f"{score.upper()} (%)")

    ax = axes[0, 2]
    line(ax, "policy/kl_ref", "KL to the reference (nats)", color="tab:red")
    line(ax, "policy/hold_m", "held move of the mean (m, rms)", color="tab:gray")
    ax.set(title="distance from the reference policy", ylabel="nats / m")
    if not ax.lines:  # the loss computes neither without its term
        ax.text(0.5, 0.5, "not measured in this run:\nno KL or hold term (kl_coef = hold_coef = 0)",
                ha="center", va="center", transform=ax.transAxes, color="tab:gray")

    ax = axes[1, 0]
    line(ax, "explore/std_x_m", "x (m)", color="tab:blue")
    line(ax, "explore/std_y_m", "y (m)", color="tab:orange")
    line(ax, "explore/std_heading_rad", "heading (rad)", color="tab:green")
    ax.set(title="spread of a group's samples (std over G, mean over poses)", ylabel="std")

    ax = axes[1, 1]
    line(ax, "policy/clip_fraction", "clip fraction", color="tab:purple")
    line(ax, "advantage/zero_variance_groups", "groups with equal rewards", color="tab:gray")
    ax.set(title="update diagnostics", ylabel="fraction of rows / groups", ylim=(-0.02, 1.02))

    ax = axes[1, 2]
    line(ax, "reward/gate_open", "gate open (PDMS > delta)", color="tab:blue")
    line(ax, "advantage/bonus_share", "bonus share of the advantage signal", color="tab:orange")
    ax.set(title="safety gate and exploration bonus", ylabel="fraction", ylim=(-0.02, 1.02))

    for ax in axes.flat:
        ax.set_xlabel("GRPO step")
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=8, loc="best")
    if title:
        fig.suptitle(title)
    out = Path(out_png)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
