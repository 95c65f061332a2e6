"""The trajectory policy: a TorchRL ``ProbabilisticActor`` over the model's Gaussian trajectory head.

The model's ``plan(image, state, command) -> (loc, log_std)`` gives the planned mean over the ``P x 3``
waypoints (x, y, heading in the rear-axle frame) and the head's own std. The actor samples a whole
trajectory as one action from a `TrajectoryDistribution` under a noise model
(`explorevla_rl.policies.noise`: per-pose Gaussian with the head's std by default, smooth time-basis or
kinematic noise), so ``action_log_prob`` is one number per row, which is what the GRPO ratio needs.

Example:
    >>> import torch
    >>> from torch import nn
    >>> from tensordict import TensorDict
    >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
    >>> from explorevla_rl.policies.actor import make_trajectory_actor
    >>> class Planner(nn.Module):  # anything with the model's `plan` signature
    ...     def __init__(self):
    ...         super().__init__()
    ...         self.head = nn.Linear(8, 48)
    ...     def plan(self, image, state, command):
    ...         loc, log_std = self.head(state).view(-1, 8, 3, 2).unbind(-1)
    ...         return loc, log_std.clamp(-3, 1)
    >>> actor = make_trajectory_actor(Planner())
    >>> td = TensorDict({("observation", "image"): torch.zeros(4, 2, 3, 8, 8, dtype=torch.uint8),
    ...                  ("observation", "state"): torch.randn(4, 8),
    ...                  ("observation", "command"): torch.ones(4, dtype=torch.int64)}, batch_size=[4])
    >>> with set_exploration_type(ExplorationType.RANDOM):
    ...     td = actor(td)
    >>> td["action"].shape, td["action_log_prob"].shape
    (torch.Size([4, 8, 3]), torch.Size([4]))
    >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
    ...     torch.equal(actor(td.clone())["action"], td["loc"])
    True
"""

from __future__ import annotations

from typing import Any

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType
from torchrl.modules import ProbabilisticActor

from explorevla_rl import schema
from explorevla_rl.policies.distribution import TrajectoryDistribution
from explorevla_rl.policies.noise import NoiseModel

__all__ = ["LOC_KEY", "SCALE_KEY", "TrajectoryGaussian", "make_trajectory_actor"]

#: intermediate keys the actor writes (the Gaussian's parameters), TorchRL's usual names
LOC_KEY = "loc"
SCALE_KEY = "scale"

class TrajectoryGaussian(nn.Module):
    """Calls ``model.plan`` and returns the Gaussian's ``(loc, scale)`` over the waypoints.

    Any leading batch shape is accepted: rows are flattened for ``plan`` and reshaped back, so a
    collector's ``[N, 1]`` batch works as well as ``[N]``. ``scale = exp(log_std)``, with ``log_std``
    optionally clamped to ``log_std_bounds``.

    With ``share_identical_rows=True`` (the default), consecutive rows with the same observation (image,
    state and command: the G rows of a GRPO group) run ``plan`` once and share its output, so sampling,
    the reference log-probs and every update cost one forward per scene instead of one per trajectory.
    Gradients are the same (the shared output's gradient is the sum over its rows); only dropout inside
    the model, if any, would then be shared by the rows of a group.

    Shapes:
        image uint8 [*R, T+1, 3, H, W], state float32 [*R, S], command int64 [*R]
        -> loc [*R, P, 3], scale [*R, P, 3]

    Example:
        >>> import torch
        >>> from torch import nn
        >>> class Planner(nn.Module):
        ...     def plan(self, image, state, command):
        ...         return torch.zeros(state.shape[0], 8, 3), torch.zeros(state.shape[0], 8, 3)
        >>> image = torch.zeros(2, 1, 2, 3, 4, 4, dtype=torch.uint8)  # [*R, T+1, 3, H, W], R = (2, 1)
        >>> loc, scale = TrajectoryGaussian(Planner())(image, torch.zeros(2, 1, 8),
        ...                                            torch.ones(2, 1, dtype=torch.int64))
        >>> loc.shape, float(scale.max())
        (torch.Size([2, 1, 8, 3]), 1.0)
    """

    def __init__(self, model: nn.Module, *, log_std_bounds: tuple[float, float] | None = None,
                 share_identical_rows: bool = True) -> None:
        super().__init__()
        if not callable(getattr(model, "plan", None)):
            raise TypeError(f"{type(model).__name__} has no plan(image, state, command) -> (loc, log_std) "
                            f"method; pass the unified model (explorevla_rl.world_model.model.UnifiedModel)")
        if log_std_bounds is not None and not log_std_bounds[0] < log_std_bounds[1]:
            raise ValueError(f"log_std_bounds must be (low, high) with low < high, got {log_std_bounds}")
        self.model = model
        self.reads_privileged_agents = schema.reads_privileged_agents(model)
        self.log_std_bounds = log_std_bounds
        self.share_identical_rows = bool(share_identical_rows)

    def forward(self, image: torch.Tensor, state: torch.Tensor, command: torch.Tensor,
                privileged_agents: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        rows = command.shape  # [*R]
        if self.reads_privileged_agents and privileged_agents is None:
            raise KeyError(schema.PRIVILEGED_AGENTS_MISSING)
        if privileged_agents is not None:  # a privileged model reads [ego status | agent features]
            state = schema.with_privileged_agents(state, privileged_agents)  # [*R, S + 5]
        if image.shape[: len(rows)] != rows or state.shape[: len(rows)] != rows:
            raise ValueError(f"observation batch shapes disagree: image {tuple(image.shape)}, state "
                             f"{tuple(state.shape)}, command {tuple(command.shape)}; expected image "
                             f"[*R, T+1, 3, H, W], state [*R, S], command [*R]")
        n = rows.numel()
        image = image.reshape(n, *image.shape[len(rows):])  # [N, T+1, 3, H, W]
        state = state.reshape(n, *state.shape[len(rows):])  # [N, S]
        command = command.reshape(n)  # [N]
        first, owner = (_first_of_runs(image, state, command) if self.share_identical_rows and n > 1
                        else (None, None))
        if first is not None and first.numel() < n:
            loc, log_std = self.model.plan(image[first], state[first], command[first])  # [U, P, 3] each
            m = first.numel()
        else:
            loc, log_std = self.model.plan(image, state, command)  # [N, P, 3] each
            m, owner = n, None
        hint = "model.plan must return (loc, log_std), each [N, 8, 3]"
        schema.check_shape(loc, (m, schema.NUM_POSES, 3), key="plan loc", hint=hint)
        schema.check_shape(log_std, (m, schema.NUM_POSES, 3), key="plan log_std", hint=hint)
        if owner is not None:
            loc, log_std = loc.index_select(0, owner), log_std.index_select(0, owner)  # [N, P, 3] each
        if self.log_std_bounds is not None:
            log_std = log_std.clamp(*self.log_std_bounds)
        out_shape = (*rows, schema.NUM_POSES, 3)
        return loc.reshape(out_shape), log_std.exp().reshape(out_shape)  # [*R, P, 3] each


def _first_of_runs(image: torch.Tensor, state: torch.Tensor,
                   command: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The first row of each run of consecutive identical observations, and each row's run index.

    Shapes:
        image [N, ...], state [N, S], command [N] -> first int64 [U], owner int64 [N] (U runs)
    """
    same = (image[1:] == image[:-1]).flatten(1).all(1)  # [N-1]
    same &= (state[1:] == state[:-1]).all(1) & (command[1:] == command[:-1])
    starts = torch.cat([same.new_ones(1), ~same])  # [N]: row i starts a run
    owner = starts.long().cumsum(0) - 1  # [N]
    return starts.nonzero().squeeze(1), owner


def make_trajectory_actor(model: nn.Module, *, noise: NoiseModel | None = None, deterministic: bool = False,
                          log_std_bounds: tuple[float, float] | None = None,
                          spec: Any = None, share_identical_rows: bool = True) -> ProbabilisticActor:
    """A ``ProbabilisticActor`` reading the observation keys and writing ``action`` and ``action_log_prob``.

    Args:
        model: anything with ``plan(image, state, command) -> (loc [N, 8, 3], log_std [N, 8, 3])``, normally
            the unified model (with LoRA adapters from `explorevla_rl.policies.apply_lora` for GRPO).
        noise: how samples explore around the mean (`explorevla_rl.policies.noise`); default
            `PerPoseNoise()`: an independent Gaussian per coordinate with the head's std.
        deterministic: the default interaction type: ``False`` samples (``ExplorationType.RANDOM``),
            ``True`` returns the mean (``ExplorationType.DETERMINISTIC``). A surrounding
            ``set_exploration_type`` (as in collectors and losses) overrides it either way.
        log_std_bounds: optional clamp of ``log_std`` before ``exp``.
        spec: optional action spec (``Unbounded(shape=(8, 3))``...), passed to ``ProbabilisticActor``.
        share_identical_rows: one ``plan`` call per run of identical consecutive observations
            (`TrajectoryGaussian`).

    Keys: reads `schema.IMAGE_KEY`, `schema.STATE_KEY`, `schema.COMMAND_KEY` (and
    `schema.PRIVILEGED_AGENTS_KEY` for a ``ModelConfig.privileged_agents`` model); writes ``"loc"``,
    ``"scale"``, `schema.ACTION_KEY` ``[*R, 8, 3]`` and `schema.ACTION_LOG_PROB_KEY` ``[*R]`` (also in
    deterministic mode, where it is the log-density at the mean). ``actor.get_dist(td)`` gives the
    `TrajectoryDistribution` (event shape ``[8, 3]``) without sampling, which is what the loss uses.
    """
    in_keys = [schema.IMAGE_KEY, schema.STATE_KEY, schema.COMMAND_KEY]
    if schema.reads_privileged_agents(model):
        in_keys.append(schema.PRIVILEGED_AGENTS_KEY)
    params = TensorDictModule(TrajectoryGaussian(model, log_std_bounds=log_std_bounds,
                                                 share_identical_rows=share_identical_rows),
                              in_keys=in_keys, out_keys=[LOC_KEY, SCALE_KEY])
    interaction = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    return ProbabilisticActor(params, in_keys=[LOC_KEY, SCALE_KEY], out_keys=[schema.ACTION_KEY], spec=spec,
                              distribution_class=TrajectoryDistribution,
                              distribution_kwargs={"noise": noise},
                              return_log_prob=True, log_prob_key=schema.ACTION_LOG_PROB_KEY,
                              default_interaction_type=interaction)
