"""explorevla-rl: RL post-training of end-to-end driving policies on logged scenes, built on TorchRL.

Subpackages, lowest layer first (docs/design.md: the layers and the flow of data between them):
    scenes       logs -> typed scenes (MCAP, synthetic world, cache, parity cases)
    scoring      NAVSIM PDMS / EPDMS, batched, pure torch
    planning     PDM-Closed, the planner of the reference trajectory
    sim          the closed-loop world
    convert      NAVSIM / OpenScene and nuScenes converters, nuPlan maps
    policies     trajectory actor, LoRA
    world_model  image tokenizer, unified planning + generation model, token entropy
    rewards      reward terms: PDM, exploration bonus, safety gate, plug-ins
    envs         SceneReplayEnv and ClosedLoopEnv (TorchRL), gymnasium adapter
    distributed  process group, per-step draws shared by every rank
    losses       GRPOLoss, group-relative advantage
    eval         NAVSIM-style tables, plots, closed-loop evaluation
    training     stage-1 and GRPO loops, checkpoints

Importing the package imports none of them (nor torch or gymnasium); ``import explorevla_rl.envs``
registers the gymnasium id (`explorevla_rl.envs.GYM_ID`).

Example:
    >>> import explorevla_rl
    >>> explorevla_rl.__version__
    '0.1.0'
"""

__version__ = "0.1.0"
