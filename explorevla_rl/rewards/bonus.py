"""`ExplorationBonus`: the world model's normalized token entropy for each candidate trajectory.

Example:
    >>> import torch
    >>> from tensordict import TensorDict
    >>> from explorevla_rl import schema
    >>> from explorevla_rl.rewards.bonus import ExplorationBonus
    >>> calls = []
    >>> def entropy(model, image, state, command, trajectories):  # [B, G, P, 3] -> [B, G]
    ...     calls.append(tuple(trajectories.shape))
    ...     return trajectories[..., 0].abs().mean(-1)
    >>> bonus = ExplorationBonus(torch.nn.Linear(1, 1), lambda e: e.clamp(0, 1), entropy_fn=entropy)
    >>> td = TensorDict({schema.ACTION_KEY: torch.full((4, 8, 3), 0.5),
    ...                  schema.IMAGE_KEY: torch.zeros(4, 2, 3, 8, 8, dtype=torch.uint8),
    ...                  schema.STATE_KEY: torch.zeros(4, 8),
    ...                  schema.COMMAND_KEY: torch.ones(4, dtype=torch.long),
    ...                  schema.GROUP_ID_KEY: torch.tensor([7, 7, 9, 9])}, batch_size=[4])
    >>> bonus(td, None), calls
    (tensor([0.5000, 0.5000, 0.5000, 0.5000]), [(2, 2, 8, 3)])
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from explorevla_rl import schema
from explorevla_rl.choices import BONUS_SIGNALS
from explorevla_rl.rewards.base import RewardTerm, group_size_of
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.world_model.entropy import entropy_gain, token_entropy


class ExplorationBonus(RewardTerm):
    """``b = normalizer(token_entropy(model, image, state, command, trajectories))`` per row.

    The G candidates of each scene go to the world model in one batched call
    (``trajectories [B, G, P, 3]``, the scene prefix shared), under ``torch.no_grad()`` and the
    optional ``context`` (e.g. ``lambda: adapters_disabled(model)`` when the world model is the LoRA
    policy with its adapters off). Rows with a non-finite trajectory get bonus 0 (their poses are
    replaced by zeros for the call). Writes the bonus under ``name`` and the raw mean entropy under
    ``"entropy"``.

    ``signal`` picks the world model's signal: ``"entropy"`` (default; `token_entropy`, the paper's plain
    mean token entropy, eq. 5-6) or ``"entropy_gain"`` (`entropy_gain`: the same minus the entropy of
    the model's own plan for the scene; pair it with the checkpoint's ``"entropy_gain"`` normalizer).
    ``entropy_fn`` replaces both: another function of the same signature, for another world model.

    Shapes:
        td [N] (observation keys and "action" [N, 8, 3]), scenes [N] -> bonus [N], entropy [N] float32

    Example:
        >>> import torch
        >>> first_x = lambda model, image, state, command, trajectories: trajectories[..., 0, 0]
        >>> b = ExplorationBonus(torch.nn.Identity(), lambda e: e, entropy_fn=first_x)
        >>> sorted(b.outputs())
        ['bonus', 'entropy']
    """

    extra_outputs: ClassVar[dict[str, torch.dtype]] = {schema.ENTROPY_TERM: torch.float32}
    SIGNALS: ClassVar[tuple[str, ...]] = BONUS_SIGNALS

    def __init__(self, model: torch.nn.Module, normalizer: Callable[[torch.Tensor], torch.Tensor], *,
                 context: Callable[[], contextlib.AbstractContextManager] | None = None,
                 entropy_fn: Callable[..., torch.Tensor] | None = None, signal: str = "entropy",
                 name: str = schema.BONUS_TERM) -> None:
        if signal not in self.SIGNALS:
            raise ValueError(f"ExplorationBonus signal must be one of {self.SIGNALS}, got {signal!r}")
        signal_of_normalizer = getattr(normalizer, "signal", None)
        if entropy_fn is None and signal_of_normalizer is not None and signal_of_normalizer != signal:
            raise ValueError(
                f"ExplorationBonus(signal={signal!r}) got a normalizer calibrated on "
                f"{signal_of_normalizer!r}; pass the checkpoint's normalizer of that signal "
                "(world_model.checkpoint.load_normalizers)"
            )
        if entropy_fn is None:
            entropy_fn = token_entropy if signal == "entropy" else entropy_gain
        self.signal = signal
        self.model = model
        self.normalizer = normalizer
        self.context = context
        self.entropy_fn = entropy_fn
        self.name = name
        self.bonus_entry = name  # the whole value is an exploration bonus

    def _model_device(self, fallback: torch.device) -> torch.device:
        param = next(iter(self.model.parameters()), None)
        return param.device if param is not None else fallback

    def evaluate(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        action = td.get(schema.ACTION_KEY)  # [N, P, 3]
        n = action.shape[0]
        g = group_size_of(td)
        b = n // g
        device = self._model_device(action.device)
        finite = torch.isfinite(action).flatten(1).all(-1)  # [N]
        traj = torch.where(finite[:, None, None], action, torch.zeros_like(action)).float()
        traj = traj.to(device).reshape(b, g, *action.shape[1:])  # [B, G, P, 3]
        image = td.get(schema.IMAGE_KEY)[::g].to(device)  # [B, T+1, 3, H, W]
        privileged = schema.reads_privileged_agents(self.model)
        state = schema.observation_state(td, privileged_agents=privileged)[::g].to(device)  # [B, S (+ 5)]
        command = td.get(schema.COMMAND_KEY)[::g].to(device)  # [B]
        ctx = self.context() if self.context is not None else contextlib.nullcontext()
        with torch.no_grad(), ctx:
            entropy = self.entropy_fn(self.model, image, state, command, traj)  # [B, G]
            bonus = self.normalizer(entropy)  # [B, G]
        if tuple(entropy.shape) != (b, g):
            raise ValueError(f"the entropy function returned shape {tuple(entropy.shape)}, expected "
                             f"({b}, {g}) (one entropy per candidate of each scene)")
        entropy = entropy.reshape(n).to(action.device, torch.float32)
        bonus = bonus.reshape(n).to(action.device, torch.float32)
        zero = torch.zeros_like(bonus)
        return TensorDict({self.name: torch.where(finite, bonus, zero),
                           schema.ENTROPY_TERM: torch.where(finite, entropy, zero)}, batch_size=[n])

    def __repr__(self) -> str:
        model = type(self.model).__name__
        return f"ExplorationBonus(model={model}, signal={self.signal!r}, name={self.name!r})"
