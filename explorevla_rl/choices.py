"""The names of every enumerated option, in one torch-free place (configs and command lines read them).

Example:
    >>> from explorevla_rl import choices
    >>> choices.NOISE_MODELS, choices.KL_ESTIMATORS
    (('per_pose', 'time_basis', 'kinematic'), ('k1', 'k2', 'k3', 'analytic'))
    >>> choices.NOISE_SETTINGS["kinematic"]
    ('degree', 'speed_std_mps', 'direction_std_rad', 'explore_direction', 'smoothing_std', 'smoothing_degree')
"""

#: exploration noise models (`explorevla_rl.policies.noise`)
NOISE_MODELS: tuple[str, ...] = ("per_pose", "time_basis", "kinematic")
#: the settings each noise model takes (its constructor's keyword arguments; the model checks the values)
NOISE_SETTINGS: dict[str, tuple[str, ...]] = {
    "per_pose": ("min_std",),
    "time_basis": ("degree", "x_std_m", "y_std_m", "heading"),
    "kinematic": ("degree", "speed_std_mps", "direction_std_rad", "explore_direction", "smoothing_std",
                  "smoothing_degree"),
}
#: what GRPO trains (`GRPOConfig.policy`): LoRA adapters and the head of the stage-1 model, or a small
#: residual head over the frozen stage-1 planner (`explorevla_rl.policies.residual`)
POLICIES: tuple[str, ...] = ("lora", "residual")
#: KL estimators of `explorevla_rl.losses.GRPOLoss`: Schulman's sample estimators and the closed form
KL_ESTIMATORS: tuple[str, ...] = ("k1", "k2", "k3", "analytic")
#: learning-rate schedules of GRPO (`explorevla_rl.training.functional.scheduled_learning_rate`)
LR_SCHEDULES: tuple[str, ...] = ("constant", "cosine")
#: advantage scalings of `explorevla_rl.losses.functional.group_advantages` ("none" is Dr. GRPO's)
ADVANTAGE_SCALES: tuple[str, ...] = ("group", "batch", "none")
#: the world model's signals behind the exploration bonus (`explorevla_rl.rewards.ExplorationBonus`): the
#: paper's plain mean token entropy, or that entropy above the entropy of the model's own plan
BONUS_SIGNALS: tuple[str, ...] = ("entropy", "entropy_gain")
#: what an agent perception's first convolution sees (`world_model.AgentPerceptionConfig.inputs`): the
#: frames stacked as channels, or the current frame and its differences to each earlier frame
PERCEPTION_INPUTS: tuple[str, ...] = ("frames", "differences")
