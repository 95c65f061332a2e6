"""Privileged agent features: what the true scene says about the agents ahead of the ego at t0.

The camera-only policy never receives these: they are read from the scene's agent tracks, not from
its frames. They exist for diagnosis (can a policy that knew where the agents are learn more from the
reward? `benchmarks/grpo_perception.py`) and for privileged-observation experiments
(``ModelConfig.privileged_agents``: the model also reads them, under `schema.PRIVILEGED_AGENTS_KEY`),
in the spirit of the privileged teachers of driving RL.

Per scene, in the rear-axle frame of t0: for each of the ``nearest`` closest agents in the ego's
corridor ahead (``0 < x < CORRIDOR_LENGTH_M``, ``|y| < CORRIDOR_HALF_WIDTH_M``) its distance ``x`` (m) and
its closing speed (ego speed minus the agent's speed along the ego heading, m/s; > 0: the gap shrinks);
an empty slot reads distance ``CORRIDOR_LENGTH_M`` and closing speed 0. Then the number of agents within
``CROWD_RADIUS_M``.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> from explorevla_rl.scenes.privileged import agent_features, agent_feature_names
    >>> s = Scene.blank(num_agents=2)
    >>> s.agent_present[:] = True
    >>> s.agent_pose[0, :, 0] = 20.0                     # 20 m ahead, on the ego's lane
    >>> s.agent_velocity_mps[0, :, 0] = 3.0             # driving away at 3 m/s
    >>> s.agent_pose[1, :, 1] = 10.0                     # 10 m to the left: not in the corridor
    >>> s.ego_velocity_mps[-1, 0] = 8.0
    >>> agent_features(stack_scenes([s]), nearest=1).tolist()
    [[20.0, 5.0, 2.0]]
    >>> agent_feature_names(1)
    ('agent_0_distance_m', 'agent_0_closing_speed_mps', 'agents_within_30m')
"""

from __future__ import annotations

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene

__all__ = ["CORRIDOR_HALF_WIDTH_M", "CORRIDOR_LENGTH_M", "CROWD_RADIUS_M", "agent_feature_names",
           "agent_features"]

CORRIDOR_HALF_WIDTH_M = 2.5
CORRIDOR_LENGTH_M = 60.0
CROWD_RADIUS_M = 30.0


def agent_feature_names(nearest: int) -> tuple[str, ...]:
    """Names of the ``2 * nearest + 1`` columns of `agent_features`, in order
    (`schema.PRIVILEGED_AGENT_FEATURES` for the default ``nearest``)."""
    slots = [(f"agent_{k}_distance_m", f"agent_{k}_closing_speed_mps") for k in range(nearest)]
    return (*(name for pair in slots for name in pair), f"agents_within_{CROWD_RADIUS_M:.0f}m")


def agent_features(scenes: Scene, *, nearest: int = schema.PRIVILEGED_NEAREST) -> torch.Tensor:
    """The privileged agent features of a scene batch (see the module docstring).

    Shapes: scenes [B] -> float32 [B, 2 * nearest + 1]
    """
    if scenes.batch_dims != 1:
        raise ValueError("agent_features takes a batch of scenes (batch_size [B]); use stack_scenes")
    if nearest < 1:
        raise ValueError(f"nearest={nearest} must be >= 1 (the number of corridor agents described)")
    ego = scenes.ego_pose[:, -1].double()  # [B, 3] global rear-axle pose at t0
    pose = scenes.agent_pose[:, :, 0].double()  # [B, A, 3] global, frame 0 = t0
    present = scenes.agent_present[:, :, 0] & scenes.agent_valid  # [B, A]
    cos, sin = torch.cos(ego[:, 2:3]), torch.sin(ego[:, 2:3])  # [B, 1]
    dx, dy = pose[..., 0] - ego[:, 0:1], pose[..., 1] - ego[:, 1:2]  # [B, A]
    x_m, y_m = cos * dx + sin * dy, -sin * dx + cos * dy  # [B, A] ego frame of t0
    velocity = scenes.agent_velocity_mps[:, :, 0].double()  # [B, A, 2] global
    along_mps = cos * velocity[..., 0] + sin * velocity[..., 1]  # [B, A] along the ego heading
    ego_speed_mps = scenes.ego_velocity_mps[:, -1, 0:1].double()  # [B, 1] body frame x
    ahead = present & (x_m > 0) & (x_m < CORRIDOR_LENGTH_M) & (y_m.abs() < CORRIDOR_HALF_WIDTH_M)
    far = torch.full_like(x_m, CORRIDOR_LENGTH_M)
    distance_m = torch.where(ahead, x_m, far)  # [B, A]
    if distance_m.shape[1] < nearest:  # fewer agent slots than asked: pad with empty slots
        pad = nearest - distance_m.shape[1]
        distance_m = torch.cat([distance_m, far.new_full((far.shape[0], pad), CORRIDOR_LENGTH_M)], 1)
        ahead = torch.cat([ahead, ahead.new_zeros(ahead.shape[0], pad)], 1)
        along_mps = torch.cat([along_mps, along_mps.new_zeros(along_mps.shape[0], pad)], 1)
    order = distance_m.argsort(dim=1, stable=True)[:, :nearest]  # [B, nearest]
    closing_mps = torch.where(ahead, ego_speed_mps - along_mps, torch.zeros_like(along_mps))
    crowd = (present & (x_m.hypot(y_m) < CROWD_RADIUS_M)).sum(1, keepdim=True)  # [B, 1]
    slots = torch.stack([distance_m.gather(1, order), closing_mps.gather(1, order)], dim=-1)  # [B, k, 2]
    return torch.cat([slots.flatten(1), crowd.double()], dim=1).float()
