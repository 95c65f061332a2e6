"""The names of every enumerated option, in one torch-free place (configs and command lines read them).

Example:
    >>> from explorevla_rl import choices
    >>> choices.NOISE_MODELS, choices.KL_ESTIMATORS
    (('per_pose', 'time_basis', 'kinematic'), ('k1', 'k2', 'k3', 'analytic'))
"""

#: exploration noise models (`explorevla_rl.policies.noise`)
NOISE_MODELS: tuple[str, ...] = ("per_pose", "time_basis", "kinematic")
#: KL estimators of `explorevla_rl.losses.GRPOLoss`: Schulman's sample estimators and the closed form
KL_ESTIMATORS: tuple[str, ...] = ("k1", "k2", "k3", "analytic")
#: advantage scalings of `explorevla_rl.losses.functional.group_advantages` ("none" is Dr. GRPO's)
ADVANTAGE_SCALES: tuple[str, ...] = ("group", "batch", "none")
