"""The closed-loop world: synthetic scenes that run on, reactive agents, lights, the tracked ego, camera.

No TorchRL here (`explorevla_rl.envs.closed_loop` wraps the world as a TorchRL env).
"""
