"""GRPO for continuous trajectory actions: a TorchRL ``LossModule`` with a KL penalty to a reference policy.

TorchRL's own ``torchrl.objectives.llm.GRPOLoss`` is token-only (it needs masked categorical
distributions). This loss treats one sampled trajectory as one "token": the importance ratio of a row is
``exp(new - old)`` of the whole-trajectory log-probs from the actor's Gaussian, and the maths lives in
`explorevla_rl.losses.functional`.

See `GRPOLoss` for a runnable example.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.objectives.common import LossModule

from explorevla_rl import defaults, schema
from explorevla_rl.losses import functional as F
from explorevla_rl.policies.lora import adapters_disabled, has_adapters
from explorevla_rl.validation import check_number

__all__ = ["KL_ESTIMATORS", "GRPOLoss"]

KL_ESTIMATORS = ("k3", "analytic")


def _normal_params(dist: D.Distribution) -> tuple[torch.Tensor, torch.Tensor, int]:
    """(loc, scale, event_dims) of an ``Independent(Normal)`` such as TorchRL's ``IndependentNormal``."""
    if not (isinstance(dist, D.Independent) and isinstance(dist.base_dist, D.Normal)):
        raise TypeError(f"kl_estimator='analytic' needs an Independent(Normal) policy distribution, got "
                        f"{type(dist).__name__}; use kl_estimator='k3'")
    return dist.base_dist.loc, dist.base_dist.scale, dist.reinterpreted_batch_ndims


class GRPOLoss(LossModule):
    """Clipped GRPO objective on whole-trajectory log-probs plus ``kl_coef`` times a KL to a reference.

    Per row i (one sampled trajectory): ``r_i = exp(log pi(a_i) - log pi_old(a_i))``,
    ``gain_i = min(r_i A_i, clip(r_i, 1 - eps_low, 1 + eps_high) A_i)``; ``loss_objective = -mean(gain)``;
    ``loss_kl = kl_coef * mean(KL_i)`` with ``KL_i`` the k3 estimate ``exp(ref - new) - (ref - new) - 1``
    or the analytic Gaussian ``KL(pi || pi_ref)``; ``loss_entropy = -entropy_coef * mean(H)`` when
    ``entropy_coef > 0``. Sum the ``loss_*`` entries and backpropagate.

    Reference log-probs: with the k3 estimator, a precomputed ``ref_action_log_prob`` in the input is
    used when present; otherwise (and always for the analytic KL, which needs the reference
    distribution) the loss evaluates the reference itself under ``torch.no_grad()``: ``reference_actor``
    when given, else the actor with its LoRA adapters disabled (the same model in memory).

    Args:
        actor_network: a ``ProbabilisticActor`` such as `explorevla_rl.policies.make_trajectory_actor`;
            ``actor_network.get_dist(td)`` must give the policy distribution.
        clip_epsilon: ``eps_low`` (and ``eps_high`` unless ``clip_epsilon_high`` is given).
        clip_epsilon_high: DAPO's Clip-Higher upper bound; default ``clip_epsilon``.
        kl_coef: the KL weight beta; 0 skips the reference entirely (no extra forward).
        kl_estimator: ``"k3"`` or ``"analytic"``.
        reference_actor: a separate reference policy (e.g. a frozen copy when the actor has no adapters);
            it is only ever evaluated under ``torch.no_grad()``.
        entropy_coef: weight of the entropy bonus.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-row ``loss_*`` entries).

    Keys (`set_keys`, nested keys allowed): ``action``, ``action_log_prob`` (the sampling policy's),
    ``advantage`` (``[*R]`` or ``[*R, 1]``), ``ref_action_log_prob``.

    Output: ``loss_objective``, ``loss_kl`` (0 when ``kl_coef == 0``), ``loss_entropy`` (when
    ``entropy_coef > 0``) and the detached diagnostics ``clip_fraction`` (rows with the ratio outside
    the clip interval), ``kl_approx`` (``mean(old - new)``, the k1 KL to the sampling policy, as
    TorchRL's PPO), ``kl_ref`` (the mean KL to the reference, when computed), ``ess`` (normalised
    effective sample size of the ratios), ``entropy``, ``ratio_mean``, ``ratio_max``.

    Example:
        >>> import torch
        >>> from torch import nn
        >>> from tensordict import TensorDict
        >>> from explorevla_rl.losses import GRPOLoss
        >>> from explorevla_rl.policies import make_trajectory_actor
        >>> class Planner(nn.Module):
        ...     def __init__(self):
        ...         super().__init__()
        ...         self.head = nn.Linear(8, 24)
        ...     def plan(self, image, state, command):
        ...         return self.head(state).view(-1, 8, 3), torch.zeros(state.shape[0], 8, 3)
        >>> actor = make_trajectory_actor(Planner())
        >>> td = TensorDict({("observation", "image"): torch.zeros(4, 2, 3, 8, 8, dtype=torch.uint8),
        ...                  ("observation", "state"): torch.randn(4, 8),
        ...                  ("observation", "command"): torch.ones(4, dtype=torch.int64),
        ...                  "advantage": torch.tensor([1.0, -1.0, 0.5, -0.5])}, batch_size=[4])
        >>> td = actor(td)
        >>> td["ref_action_log_prob"] = td["action_log_prob"].detach()  # precomputed reference
        >>> out = GRPOLoss(actor)(td)
        >>> float(out["ratio_mean"]), float(out["loss_kl"].detach())  # same parameters: ratio 1, KL 0
        (1.0, 0.0)
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys of `GRPOLoss` (change them with ``loss.set_keys(name=key)``)."""

        action: NestedKey = schema.ACTION_KEY
        action_log_prob: NestedKey = schema.ACTION_LOG_PROB_KEY
        advantage: NestedKey = schema.ADVANTAGE_KEY
        ref_action_log_prob: NestedKey = schema.REF_ACTION_LOG_PROB_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ProbabilisticTensorDictSequential
    reference_actor: ProbabilisticTensorDictSequential | None

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, *,
                 clip_epsilon: float = defaults.CLIP_EPSILON, clip_epsilon_high: float | None = None,
                 kl_coef: float = defaults.KL_COEF, kl_estimator: str = "k3",
                 reference_actor: ProbabilisticTensorDictSequential | None = None, entropy_coef: float = 0.0,
                 reduction: str = "mean") -> None:
        super().__init__()
        if not callable(getattr(actor_network, "get_dist", None)):
            raise TypeError(f"actor_network must be a ProbabilisticActor (with get_dist), got "
                            f"{type(actor_network).__name__}; build it with make_trajectory_actor(model)")
        eps_high = clip_epsilon if clip_epsilon_high is None else clip_epsilon_high
        check_number("clip_epsilon", clip_epsilon, ge=0.0, lt=1.0)
        check_number("clip_epsilon_high", eps_high, ge=0.0)
        check_number("kl_coef", kl_coef, ge=0.0)
        check_number("entropy_coef", entropy_coef, ge=0.0)
        if kl_estimator not in KL_ESTIMATORS:
            raise ValueError(f"kl_estimator must be one of {KL_ESTIMATORS}, got {kl_estimator!r}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if (kl_coef > 0 and kl_estimator == "analytic" and reference_actor is None
                and not has_adapters(actor_network)):
            raise ValueError("kl_estimator='analytic' needs a reference distribution: apply LoRA to the "
                             "model (explorevla_rl.policies.apply_lora; the reference is the model with "
                             "adapters disabled) or pass reference_actor=")
        self.actor_network = actor_network
        self.reference_actor = reference_actor
        self.clip_epsilon_low = float(clip_epsilon)
        self.clip_epsilon_high = float(eps_high)
        self.kl_coef = float(kl_coef)
        self.kl_estimator = kl_estimator
        self.entropy_coef = float(entropy_coef)
        self.reduction = reduction
        self._in_keys = None
        self._out_keys = None

    @property
    def functional(self) -> bool:
        return False

    # -------------------------------------------------------------------------------------------- keys
    def _set_in_keys(self) -> None:
        keys = [*self.actor_network.in_keys, self.tensor_keys.action, self.tensor_keys.action_log_prob,
                self.tensor_keys.advantage]
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values: list[NestedKey]) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is not None:
            return self._out_keys
        keys = ["loss_objective", "loss_kl"]  # follows kl_coef / entropy_coef when they are changed
        if self.entropy_coef > 0:
            keys.append("loss_entropy")
        keys += ["clip_fraction", "kl_approx", "ess", "entropy", "ratio_mean", "ratio_max"]
        if self.kl_coef > 0:
            keys.append("kl_ref")
        return keys

    @out_keys.setter
    def out_keys(self, values: list[str]) -> None:
        self._out_keys = values

    # ---------------------------------------------------------------------------------------- reference
    @staticmethod
    def _check_keys(tensordict: TensorDictBase, required: list[NestedKey], what: str) -> None:
        present = set(tensordict.keys(include_nested=True))
        missing = [k for k in required if k not in present]
        if missing:
            have = sorted(map(str, tensordict.keys(include_nested=True, leaves_only=True)))
            raise KeyError(f"{what} input lacks the keys {missing} (it has {have}); rename them with "
                           f"loss.set_keys(...) or check that the actor and the advantage module ran")

    def _actor_inputs(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow selection of the actor's inputs (``get_dist`` writes nothing into the caller's td)."""
        self._check_keys(tensordict, list(self.actor_network.in_keys), "the actor's")
        return tensordict.select(*self.actor_network.in_keys)

    @torch.no_grad()
    def reference_distribution(self, tensordict: TensorDictBase) -> D.Distribution:
        """The reference policy's distribution on ``tensordict``'s observations (no grad).

        ``reference_actor`` when given, else the actor with its LoRA adapters disabled.
        """
        inputs = self._actor_inputs(tensordict)
        if self.reference_actor is not None:
            return self.reference_actor.get_dist(inputs)
        if not has_adapters(self.actor_network):
            raise ValueError(f"no reference policy: the input has no "
                             f"{self.tensor_keys.ref_action_log_prob!r} entry, no reference_actor was given "
                             f"and the actor has no LoRA adapters to disable; apply "
                             f"explorevla_rl.policies.apply_lora, pass reference_actor=, precompute the "
                             f"reference log-prob, or set kl_coef=0")
        with adapters_disabled(self.actor_network):
            return self.actor_network.get_dist(inputs)

    @torch.no_grad()
    def reference_log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Log-prob of the stored action under the reference policy, ``[*R]`` (no grad).

        Store it under the ``ref_action_log_prob`` key once per batch to skip the reference forward in
        every epoch of the k3 loss.
        """
        self._check_keys(tensordict, [self.tensor_keys.action], "reference_log_prob")
        action = tensordict.get(self.tensor_keys.action).detach()
        return self.reference_distribution(tensordict).log_prob(action)

    # ------------------------------------------------------------------------------------------ forward
    def _row_tensor(self, tensordict: TensorDictBase, key: NestedKey, shape: torch.Size) -> torch.Tensor:
        value = tensordict.get(key)
        if value.shape == (*shape, 1):
            value = value.squeeze(-1)  # [*R, 1] -> [*R]
        if value.shape != shape:
            raise ValueError(f"{key!r} has shape {tuple(value.shape)}, expected {tuple(shape)} (one value "
                             f"per row; [*R, 1] is accepted too)")
        return value

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Shapes: tensordict [*R] with action [*R, P, 3], action_log_prob [*R], advantage [*R] -> scalars."""
        keys = self.tensor_keys
        self._check_keys(tensordict, [*self.actor_network.in_keys, keys.action, keys.action_log_prob,
                                      keys.advantage], "GRPOLoss")
        action = tensordict.get(keys.action).detach()  # data, even if sampled with rsample under grad
        # the reference first: its no-grad activations are freed before the policy's graph is built,
        # so the KL term adds no activation memory at the peak
        ref_dist, ref_lp = None, None
        if self.kl_coef > 0:
            if self.kl_estimator == "analytic":
                ref_dist = self.reference_distribution(tensordict)
            elif keys.ref_action_log_prob not in tensordict.keys(include_nested=True):
                ref_lp = self.reference_distribution(tensordict).log_prob(action)  # [*R]
        dist = self.actor_network.get_dist(self._actor_inputs(tensordict))
        new_lp = dist.log_prob(action)  # [*R]
        rows = new_lp.shape
        old_lp = self._row_tensor(tensordict, keys.action_log_prob, rows).detach()
        advantage = self._row_tensor(tensordict, keys.advantage, rows).detach().to(new_lp.dtype)

        log_w = F.log_ratio(new_lp, old_lp)  # [*R]
        gain, clipped = F.clipped_surrogate(log_w, advantage, eps_low=self.clip_epsilon_low,
                                            eps_high=self.clip_epsilon_high)
        out = {"loss_objective": -self._reduce_loss(gain, tensordict)}

        if self.kl_coef > 0:
            if ref_dist is not None:
                loc, scale, event_dims = _normal_params(dist)
                ref_loc, ref_scale, _ = _normal_params(ref_dist)
                kl = F.gaussian_kl(loc, scale, ref_loc, ref_scale, event_dims=event_dims)  # [*R]
            else:
                if ref_lp is None:
                    ref_lp = self._row_tensor(tensordict, keys.ref_action_log_prob, rows).detach()
                elif ref_lp.shape != rows:
                    raise ValueError(f"reference log-prob has shape {tuple(ref_lp.shape)}, the policy's "
                                     f"{tuple(rows)}: reference_actor must have the actor's distribution")
                kl = F.k3_kl(ref_lp, new_lp)  # [*R]
            out["loss_kl"] = self.kl_coef * self._reduce_loss(kl, tensordict)
        else:
            out["loss_kl"] = self._reduce_loss(torch.zeros_like(new_lp), tensordict)

        entropy = dist.entropy()  # [*R]
        if self.entropy_coef > 0:
            out["loss_entropy"] = -self.entropy_coef * self._reduce_loss(entropy, tensordict)

        with torch.no_grad():
            ratio = log_w.exp()
            out["clip_fraction"] = clipped.to(new_lp.dtype).mean()
            out["kl_approx"] = (old_lp - new_lp).mean()
            out["ess"] = F.effective_sample_size(log_w)
            out["entropy"] = entropy.mean()
            out["ratio_mean"] = ratio.mean()
            out["ratio_max"] = ratio.max()
            if self.kl_coef > 0:
                out["kl_ref"] = kl.mean()
        out = {k: (v if k.startswith("loss_") else v.detach()) for k, v in out.items()}
        return TensorDict(out, batch_size=[])
