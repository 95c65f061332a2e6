"""The trajectory policy (TorchRL ``ProbabilisticActor``), its exploration noise models and LoRA (peft).

Example:
    >>> from explorevla_rl.policies import KinematicNoise, make_trajectory_actor
    >>> KinematicNoise().num_coefficients, callable(make_trajectory_actor)
    (4, True)
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

# loaded on first use: the command line reads the noise models' names (explorevla_rl.choices) without
# importing torch, torchrl or peft
_EXPORTS = {
    "TrajectoryGaussian": "explorevla_rl.policies.actor",
    "make_trajectory_actor": "explorevla_rl.policies.actor",
    "TrajectoryDistribution": "explorevla_rl.policies.distribution",
    "FittedPlanner": "explorevla_rl.policies.fitted",
    "KinematicNoise": "explorevla_rl.policies.noise",
    "NoiseModel": "explorevla_rl.policies.noise",
    "PerPoseNoise": "explorevla_rl.policies.noise",
    "ResidualPlanner": "explorevla_rl.policies.residual",
    "TimeBasisNoise": "explorevla_rl.policies.noise",
    "make_noise": "explorevla_rl.policies.noise",
    "adapters_disabled": "explorevla_rl.policies.lora",
    "apply_lora": "explorevla_rl.policies.lora",
    "has_adapters": "explorevla_rl.policies.lora",
    "load_adapters": "explorevla_rl.policies.lora",
    "merge_adapters": "explorevla_rl.policies.lora",
    "save_adapters": "explorevla_rl.policies.lora",
    "trainable_parameters": "explorevla_rl.policies.lora",
}
__all__ = sorted(_EXPORTS)


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
