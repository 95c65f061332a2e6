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

#: gymnasium id of the single-scene env; registered on ``import explorevla_rl`` (gymnasium >= 1 has no
#: plug-in discovery), so ``gymnasium.make(GYM_ID, scenes=PATH)`` works after importing the package.
GYM_ID = "explorevla_rl/SceneReplay-v0"


def _register_gymnasium_env() -> None:
    import gymnasium

    if GYM_ID not in gymnasium.registry:
        gymnasium.register(id=GYM_ID, entry_point="explorevla_rl.envs.gym_env:SceneReplayGymEnv")


_register_gymnasium_env()
