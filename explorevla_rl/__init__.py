"""explorevla-rl: RL post-training of end-to-end driving policies on logged scenes, built on TorchRL.

Subpackages (one direction of data flow, see README):
    scenes       logs -> typed scenes (MCAP, synthetic world, cache)
    scoring      NAVSIM PDMS / EPDMS, batched, pure torch
    world_model  image tokenizer, unified planning + generation model, token entropy
    envs         SceneReplayEnv (TorchRL), gymnasium adapter
    rewards      reward terms: PDM, exploration bonus, safety gate, plug-ins
    policies     trajectory actor, LoRA
    losses       GRPOLoss, group-relative advantage
    training     stage-1 and GRPO loops, checkpoints
    eval         NAVSIM-style tables and plots
"""

__version__ = "0.1.0"
