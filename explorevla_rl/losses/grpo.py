"""GRPO for continuous trajectory actions: a TorchRL ``LossModule`` with a KL penalty to a reference policy.

TorchRL's own ``torchrl.objectives.llm.GRPOLoss`` is token-only (it needs masked categorical
distributions). This loss treats one sampled trajectory as one "token": the importance ratio of a row is
``exp(new - old)`` of the whole-trajectory log-probs from the actor's distribution, and the maths lives in
`explorevla_rl.losses.functional`.

See `GRPOLoss` for a runnable example.
"""

from __future__ import annotations

import contextlib
import sys
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import ProbabilisticTensorDictModule, ProbabilisticTensorDictSequential
from tensordict.utils import NestedKey
from torch import distributions as D
from torchrl.objectives.common import LossModule

from explorevla_rl import choices, defaults, schema
from explorevla_rl.losses import functional as F
from explorevla_rl.validation import check_clip_epsilon, check_number

__all__ = ["KL_ESTIMATORS", "GRPOLoss"]

KL_ESTIMATORS = choices.KL_ESTIMATORS


class GRPOLoss(LossModule):
    """Clipped GRPO objective on whole-trajectory log-probs, anchored to a reference policy.

    Per row i (one sampled trajectory): ``r_i = exp(log pi(a_i) - log pi_old(a_i))``,
    ``gain_i = min(r_i A_i, clip(r_i, 1 - eps_low, 1 + eps_high) A_i)``; ``loss_objective = -mean(gain)``.
    The anchors, each off at weight 0:

    - ``loss_kl = kl_coef * mean(KL_i)``: ``kl_estimator`` ``"k1"``, ``"k2"``, ``"k3"`` (sample estimates
      from the stored action's log-probs under the policy and the reference; their gradients differ:
      k1's is zero in expectation, k2's is that of ``KL(pi || ref)``, k3's that of ``KL(ref || pi)``, see
      `explorevla_rl.losses.functional`) or ``"analytic"`` (``torch.distributions.kl_divergence(pi, ref)``,
      exact for Gaussians and for `explorevla_rl.policies.TrajectoryDistribution`);
    - ``loss_hold = hold_coef * mean(|pi.hold_residual(ref)|^2)``: for distributions that explore only
      some directions of the action (smooth or kinematic trajectory noise), the squared move of the mean
      in the directions they hold, which neither the ratio nor the KL sees;
    - ``loss_bc = bc_coef * mean(|mean(pi) - a*| / bc_scale)``: behaviour cloning of the expert action
      ``a*`` (rows whose ``expert_valid`` entry is False, when there is one, are left out);
    - ``loss_entropy = -entropy_coef * mean(H)``.

    Sum the ``loss_*`` entries and backpropagate.

    Reference: precomputed entries are used when present (``ref_action_log_prob`` for the sample
    estimators, ``ref_params``, the reference distribution's parameters, for ``"analytic"`` and the hold
    term; `reference_log_prob` / `reference_params` make them once per batch); otherwise the loss evaluates
    the reference itself under ``torch.no_grad()``: ``reference_actor`` when given, else the actor with its
    LoRA adapters disabled (the same model in memory). The reference must use the actor's distribution.

    Args:
        actor_network: a ``ProbabilisticActor`` such as `explorevla_rl.policies.make_trajectory_actor`;
            ``actor_network.get_dist(td)`` must give the policy distribution.
        clip_epsilon: ``eps_low`` (and ``eps_high`` unless ``clip_epsilon_high`` is given).
        clip_epsilon_high: DAPO's Clip-Higher upper bound; default ``clip_epsilon``.
        kl_coef, kl_estimator: the KL weight beta (0 skips the reference unless the hold term needs it) and
            its estimator (`KL_ESTIMATORS`).
        hold_coef: weight of the held-direction penalty (0: off).
        bc_coef, bc_scale: weight of the behaviour-cloning term and the per-coordinate scale its L1 error
            is divided by (a tensor broadcasting to the action's event shape; default 1).
        reference_actor: a separate reference policy (e.g. a frozen copy when the actor has no adapters);
            it is only ever evaluated under ``torch.no_grad()``.
        entropy_coef: weight of the entropy bonus.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-row ``loss_*`` entries).

    Keys (`set_keys`, nested keys allowed): ``action``, ``action_log_prob`` (the sampling policy's),
    ``advantage`` (``[*R]`` or ``[*R, 1]``), ``ref_action_log_prob``, ``ref_params``, ``expert_action``,
    ``expert_valid``.

    Output: the ``loss_*`` terms above (``loss_hold`` / ``loss_bc`` / ``loss_entropy`` when their weight
    is > 0) and the detached diagnostics ``clip_fraction`` (rows with the ratio outside the clip interval),
    ``kl_approx`` (``mean(old - new)``, the k1 KL to the sampling policy, as TorchRL's PPO), ``kl_ref`` (the
    mean KL to the reference, when computed), ``hold_m`` (rms held move, metres for trajectories),
    ``bc_error`` (the mean scaled L1 error to the expert), ``ess`` (normalised effective sample size of the
    ratios), ``entropy``, ``ratio_mean``, ``ratio_max``.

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
        >>> out["loss_objective"].backward()  # the policy-gradient step
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys of `GRPOLoss` (change them with ``loss.set_keys(name=key)``)."""

        action: NestedKey = schema.ACTION_KEY
        action_log_prob: NestedKey = schema.ACTION_LOG_PROB_KEY
        advantage: NestedKey = schema.ADVANTAGE_KEY
        ref_action_log_prob: NestedKey = schema.REF_ACTION_LOG_PROB_KEY
        ref_params: NestedKey = schema.REF_PARAMS_KEY
        expert_action: NestedKey = schema.EXPERT_ACTION_KEY
        expert_valid: NestedKey = schema.EXPERT_VALID_KEY

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    actor_network: ProbabilisticTensorDictSequential
    reference_actor: ProbabilisticTensorDictSequential | None

    def __init__(self, actor_network: ProbabilisticTensorDictSequential, *,
                 clip_epsilon: float = defaults.CLIP_EPSILON, clip_epsilon_high: float | None = None,
                 kl_coef: float = defaults.KL_COEF, kl_estimator: str = "k3", hold_coef: float = 0.0,
                 bc_coef: float = 0.0, bc_scale: torch.Tensor | None = None,
                 reference_actor: ProbabilisticTensorDictSequential | None = None, entropy_coef: float = 0.0,
                 reduction: str = "mean") -> None:
        super().__init__()
        if not callable(getattr(actor_network, "get_dist", None)):
            raise TypeError(f"actor_network must be a ProbabilisticActor (with get_dist), got "
                            f"{type(actor_network).__name__}; build it with make_trajectory_actor(model)")
        eps_high = clip_epsilon if clip_epsilon_high is None else clip_epsilon_high
        check_clip_epsilon("clip_epsilon", clip_epsilon)
        check_clip_epsilon("clip_epsilon_high", eps_high)
        for name, value in (("kl_coef", kl_coef), ("hold_coef", hold_coef), ("bc_coef", bc_coef),
                            ("entropy_coef", entropy_coef)):
            check_number(name, value, ge=0.0)
        if kl_estimator not in KL_ESTIMATORS:
            raise ValueError(f"kl_estimator must be one of {KL_ESTIMATORS}, got {kl_estimator!r}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        analytic = kl_coef > 0 and kl_estimator == "analytic"
        if (analytic or hold_coef > 0) and reference_actor is None and not _has_adapters(actor_network):
            what = "kl_estimator='analytic'" if analytic else "hold_coef > 0"
            raise ValueError(f"{what} needs a reference distribution: apply LoRA to the model "
                             "(explorevla_rl.policies.apply_lora; the reference is the model with adapters "
                             "disabled) or pass reference_actor=")
        self.actor_network = actor_network
        self.reference_actor = reference_actor
        self.clip_epsilon_low = float(clip_epsilon)
        self.clip_epsilon_high = float(eps_high)
        self.kl_coef = float(kl_coef)
        self.kl_estimator = kl_estimator
        self.hold_coef = float(hold_coef)
        self.bc_coef = float(bc_coef)
        scale = None if bc_scale is None else torch.as_tensor(bc_scale).detach().float()
        self.register_buffer("bc_scale", scale)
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
        keys = ["loss_objective", "loss_kl"]  # follows the weights when they are changed
        keys += [name for name, coef in (("loss_hold", self.hold_coef), ("loss_bc", self.bc_coef),
                                         ("loss_entropy", self.entropy_coef)) if coef > 0]
        keys += ["clip_fraction", "kl_approx", "ess", "entropy", "ratio_mean", "ratio_max"]
        keys += [name for name, coef in (("kl_ref", self.kl_coef), ("hold_m", self.hold_coef),
                                         ("bc_error", self.bc_coef)) if coef > 0]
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

    def _reference_actor(self) -> tuple[ProbabilisticTensorDictSequential, bool]:
        """(the reference actor, whether the actor's adapters must be disabled to run it)."""
        if self.reference_actor is not None:
            return self.reference_actor, False
        if not _has_adapters(self.actor_network):
            raise ValueError(f"no reference policy: the input has no "
                             f"{self.tensor_keys.ref_action_log_prob!r} entry, no reference_actor was given "
                             f"and the actor has no LoRA adapters to disable; apply "
                             f"explorevla_rl.policies.apply_lora, pass reference_actor=, precompute the "
                             f"reference log-prob, or set kl_coef=0 and hold_coef=0")
        return self.actor_network, True

    @torch.no_grad()
    def reference_params(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The reference policy's distribution parameters on ``tensordict``'s observations (no grad).

        Store them under the ``ref_params`` key once per batch to skip the reference forward in every
        update of the analytic KL and the hold term. Shapes: td [*R] -> TensorDict [*R] (``loc``, ...).
        """
        inputs = self._actor_inputs(tensordict)
        actor, disable = self._reference_actor()
        with _adapters_disabled(actor) if disable else contextlib.nullcontext():
            params = actor.get_dist_params(inputs)
        return params.select(*self._param_keys())

    def _param_keys(self) -> list[NestedKey]:
        module = next(m for m in reversed(list(self.actor_network.modules()))
                      if isinstance(m, ProbabilisticTensorDictModule))
        return list(module.in_keys)

    def reference_distribution(self, tensordict: TensorDictBase) -> D.Distribution:
        """The reference policy's distribution: from the stored ``ref_params`` when present, else evaluated
        (no grad): ``reference_actor`` when given, else the actor with its LoRA adapters disabled."""
        key = self.tensor_keys.ref_params
        params = tensordict.get(key) if key in tensordict.keys(include_nested=True) else None
        if params is None:
            params = self.reference_params(tensordict)
        return self.actor_network.build_dist_from_params(params)

    @torch.no_grad()
    def reference_log_prob(self, tensordict: TensorDictBase) -> torch.Tensor:
        """Log-prob of the stored action under the reference policy, ``[*R]`` (no grad).

        Store it under the ``ref_action_log_prob`` key once per batch to skip the reference forward in
        every epoch of the sample-based KL estimators.
        """
        self._check_keys(tensordict, [self.tensor_keys.action], "reference_log_prob")
        action = tensordict.get(self.tensor_keys.action).detach()
        return self.reference_distribution(tensordict).log_prob(action)

    @property
    def _analytic_kl(self) -> bool:
        return self.kl_coef > 0 and self.kl_estimator == "analytic"

    @torch.no_grad()
    def add_reference(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Store what `forward` reads of the reference policy, so that it runs once per batch instead of in
        every update: ``ref_params`` for the analytic KL and the hold term, ``ref_action_log_prob`` for the
        sample-based KL estimators; nothing when neither anchor is on. Returns ``tensordict``."""
        if self._analytic_kl or self.hold_coef > 0:
            tensordict.set(self.tensor_keys.ref_params, self.reference_params(tensordict))
        if self.kl_coef > 0 and not self._analytic_kl:
            tensordict.set(self.tensor_keys.ref_action_log_prob, self.reference_log_prob(tensordict))
        return tensordict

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
        present = set(tensordict.keys(include_nested=True))
        # the reference first: its no-grad activations are freed before the policy's graph is built,
        # so the anchors add no activation memory at the peak
        analytic = self._analytic_kl
        ref_dist = self.reference_distribution(tensordict) if analytic or self.hold_coef > 0 else None
        ref_lp = None
        if self.kl_coef > 0 and not analytic:
            if keys.ref_action_log_prob in present:
                ref_lp = tensordict.get(keys.ref_action_log_prob).detach()
            else:
                ref_lp = (ref_dist if ref_dist is not None
                          else self.reference_distribution(tensordict)).log_prob(action)  # [*R]
        dist = self.actor_network.get_dist(self._actor_inputs(tensordict))
        new_lp = dist.log_prob(action)  # [*R]
        rows = new_lp.shape
        old_lp = self._row_tensor(tensordict, keys.action_log_prob, rows).detach()
        advantage = self._row_tensor(tensordict, keys.advantage, rows).detach().to(new_lp.dtype)

        log_w = F.log_ratio(new_lp, old_lp)  # [*R]
        gain, clipped = F.clipped_surrogate(log_w, advantage, eps_low=self.clip_epsilon_low,
                                            eps_high=self.clip_epsilon_high)
        out = {"loss_objective": -self._reduce_loss(gain, tensordict)}
        diagnostics: dict[str, torch.Tensor] = {}

        kl = torch.zeros_like(new_lp)
        if analytic:
            kl = D.kl_divergence(dist, ref_dist)  # [*R]
        elif self.kl_coef > 0:
            if ref_lp.shape == (*rows, 1):
                ref_lp = ref_lp.squeeze(-1)
            if ref_lp.shape != rows:
                raise ValueError(f"reference log-prob has shape {tuple(ref_lp.shape)}, the policy's "
                                 f"{tuple(rows)}: reference_actor must have the actor's distribution")
            kl = F.kl_estimate(self.kl_estimator, ref_lp, new_lp)  # [*R]
        out["loss_kl"] = self.kl_coef * self._reduce_loss(kl, tensordict)
        if self.kl_coef > 0:
            diagnostics["kl_ref"] = kl.mean()

        if self.hold_coef > 0:
            if not callable(getattr(dist, "hold_residual", None)):
                raise TypeError(f"hold_coef > 0 needs a policy distribution with hold_residual (the "
                                f"trajectory noise models'), got {type(dist).__name__}; set hold_coef=0")
            held = dist.hold_residual(ref_dist).pow(2).flatten(len(rows)).sum(-1)  # [*R]
            out["loss_hold"] = self.hold_coef * self._reduce_loss(held, tensordict)
            diagnostics["hold_m"] = held.mean().sqrt()

        if self.bc_coef > 0:
            self._check_keys(tensordict, [keys.expert_action], "the behaviour-cloning term (bc_coef > 0)")
            expert = tensordict.get(keys.expert_action).to(dist.mean.dtype)  # [*R, *E]
            if expert.shape != dist.mean.shape:
                raise ValueError(f"{keys.expert_action!r} has shape {tuple(expert.shape)}, the policy's mean "
                                 f"{tuple(dist.mean.shape)}: one expert action per row")
            scale = 1.0 if self.bc_scale is None else self.bc_scale.to(expert)
            has_expert = torch.ones(rows, dtype=torch.bool, device=expert.device)  # [*R]
            if keys.expert_valid in present:
                has_expert = tensordict.get(keys.expert_valid).reshape(rows).bool()
            error = ((dist.mean - expert).abs() / scale).flatten(len(rows)).mean(-1)  # [*R]
            out["loss_bc"] = self.bc_coef * self._reduce_loss(error, tensordict, mask=has_expert)
            diagnostics["bc_error"] = (error[has_expert].mean() if bool(has_expert.any())
                                       else error.new_zeros(()))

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
            out.update(diagnostics)
        out = {k: (v if k.startswith("loss_") else v.detach()) for k, v in out.items()}
        return TensorDict(out, batch_size=[])


def _has_adapters(module: torch.nn.Module) -> bool:
    """Whether ``module`` holds peft LoRA layers. peft is imported only once LoRA is in play (importing
    it costs seconds): a module with adapters has already imported it, so without peft there are none."""
    if "peft" not in sys.modules:
        return False
    from explorevla_rl.policies.lora import has_adapters

    return has_adapters(module)


def _adapters_disabled(module: torch.nn.Module) -> contextlib.AbstractContextManager:
    from explorevla_rl.policies.lora import adapters_disabled

    return adapters_disabled(module)
