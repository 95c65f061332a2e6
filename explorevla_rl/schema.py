"""The contract between the parts: every TensorDict key, its dtype and shape, and the axis letters.

Axis letters used in shape comments all over the package:

    B  scenes in a batch              G  group size (candidates per scene)
    N  rows = B * G                   T  past frames (+1 for the current frame)
    F  future frames                  P  trajectory poses (8 at 0.5 s)
    A  agents (tracked + static)      K  codebook size
    M  tokens per image               S  ego-status features
    Q  polygons                       V  vertices per polygon
    C  centerline points              L  traffic lights
    R  reference-trajectory poses     H, W  image height and width

Example:
    >>> import torch
    >>> from explorevla_rl import schema
    >>> schema.ACTION_KEY
    'action'
    >>> schema.ego_state_features(torch.tensor([[5.0, 0.0]]), torch.tensor([[0.5, 0.0]]),
    ...                           torch.tensor([1])).shape
    torch.Size([1, 8])
    >>> schema.check_shape(torch.zeros(4, 8, 3), (None, 8, 3), key="action")
    >>> schema.check_shape(torch.zeros(4, 7, 3), (None, 8, 3), key="action")
    Traceback (most recent call last):
    ...
    ValueError: 'action' has shape (4, 7, 3), expected (N, 8, 3) ...
"""

from __future__ import annotations

from collections.abc import Sequence
from enum import IntEnum
from typing import Any

import torch

# --------------------------------------------------------------------------------------------------
# Trajectory sampling (NAVSIM's default `Trajectory`: 8 poses at 0.5 s, rear-axle frame of the current pose)
NUM_POSES = 8
POSE_INTERVAL_S = 0.5
# Ego history kept in a scene: 4 states at 2 Hz (t0 - 1.5 s ... t0)
NUM_EGO_HISTORY = 4
EGO_HISTORY_INTERVAL_S = 0.5
# Agents / traffic lights are stored at 10 Hz for t = 0 .. 5 s (51 frames)
NUM_CONTEXT_FRAMES = 51
CONTEXT_INTERVAL_S = 0.1

# --------------------------------------------------------------------------------------------------
# The ego vehicle, nuPlan's Pacifica (``get_pacifica_parameters``)
EGO_WIDTH_M = 1.1485 * 2.0
EGO_FRONT_LENGTH_M = 4.049
EGO_REAR_LENGTH_M = 1.127
EGO_WHEEL_BASE_M = 3.089
EGO_LENGTH_M = EGO_FRONT_LENGTH_M + EGO_REAR_LENGTH_M
EGO_HALF_LENGTH_M = EGO_LENGTH_M / 2.0
EGO_HALF_WIDTH_M = EGO_WIDTH_M / 2.0
EGO_REAR_AXLE_TO_CENTER_M = EGO_HALF_LENGTH_M - EGO_REAR_LENGTH_M


class PoseIndex(IntEnum):
    """Columns of a pose ``[..., 3]``.

    Example:
        >>> import torch
        >>> pose = torch.tensor([10.0, -2.0, 0.5])
        >>> pose[PoseIndex.HEADING].item(), pose[[PoseIndex.X, PoseIndex.Y]].tolist()
        (0.5, [10.0, -2.0])
    """

    X = 0
    Y = 1
    HEADING = 2


class Command(IntEnum):
    """The driving command (NAVSIM's one-hot order).

    Example:
        >>> import torch
        >>> torch.nn.functional.one_hot(torch.tensor(Command.RIGHT), len(Command)).tolist()
        [0, 0, 1, 0]
        >>> COMMAND_TEXT[Command(0)]
        'turn left'
    """

    LEFT = 0
    STRAIGHT = 1
    RIGHT = 2
    UNKNOWN = 3


COMMAND_TEXT = {
    Command.LEFT: "turn left",
    Command.STRAIGHT: "go straight",
    Command.RIGHT: "turn right",
    Command.UNKNOWN: "follow the road",
}


class AgentClass(IntEnum):
    """Object classes of the PDM context (nuPlan's tracked-object types that NAVSIM uses).

    Example:
        >>> AgentClass.PEDESTRIAN in AGENT_CLASSES, AgentClass.TRAFFIC_CONE in AGENT_CLASSES  # moving kinds
        (True, False)
    """

    VEHICLE = 0
    PEDESTRIAN = 1
    BICYCLE = 2
    TRAFFIC_CONE = 3
    BARRIER = 4
    CZONE_SIGN = 5
    GENERIC_OBJECT = 6


#: classes that are nuPlan ``Agent`` s (carry a velocity; an at-fault hit scores NC 0, not 0.5)
AGENT_CLASSES = (AgentClass.VEHICLE, AgentClass.PEDESTRIAN, AgentClass.BICYCLE)


class MapLayer(IntEnum):
    """Polygon layers of NAVSIM's ``PDMDrivableMap``.

    Example:
        >>> [layer.name for layer in DRIVABLE_LAYERS]  # lanes lie inside roadblocks: not listed again
        ['ROADBLOCK', 'INTERSECTION', 'CARPARK_AREA']
    """

    ROADBLOCK = 0
    LANE = 1
    LANE_CONNECTOR = 2
    INTERSECTION = 3
    CARPARK_AREA = 4


#: layers whose union is the drivable area (DAC)
DRIVABLE_LAYERS = (MapLayer.ROADBLOCK, MapLayer.INTERSECTION, MapLayer.CARPARK_AREA)
#: layers used by the multiple-lanes test and the on-route test
LANE_LAYERS = (MapLayer.LANE, MapLayer.LANE_CONNECTOR)

# --------------------------------------------------------------------------------------------------
# The PDM scorer's output columns (NAVSIM's names; ``score`` is PDMS in v1, EPDMS in v2)
PDM_V1_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")
PDM_V2_KEYS = (
    "nc",
    "dac",
    "ddc",
    "tlc",
    "ep",
    "ttc",
    "lk",
    "hc",
    "ec",
    "multiplicative_metrics_prod",
    "pdm_score_without_ec",
    "epdms",
    "score",
)

# --------------------------------------------------------------------------------------------------
# TensorDict keys (TorchRL conventions; `torchrl.data.vla` names for the observation)
IMAGE_KEY = ("observation", "image")  # uint8 [N, T+1, 3, H, W]: past and current front frames
STATE_KEY = ("observation", "state")  # float32 [N, S]: ego status, see `ego_state_features`
LANGUAGE_KEY = "language_instruction"  # NonTensor str [N]: the command as text
COMMAND_KEY = ("observation", "command")  # int64 [N]: `Command`
#: float32 [N, 5]: what the scene's tracks say about the agents ahead (`PRIVILEGED_AGENT_FEATURES`); only a
#: model built with ``ModelConfig.privileged_agents`` reads it (a diagnosis model, not a camera-only policy)
PRIVILEGED_AGENTS_KEY = ("observation", "privileged_agents")
SCENE_INDEX_KEY = "scene_index"  # int64 [N]: row of the scene in its dataset
GROUP_ID_KEY = "group_id"  # int64 [N]: rows of one group share it (adjacent rows)
ACTION_KEY = "action"  # float32 [N, P, 3]: x, y, heading in the current rear-axle frame
ACTION_LOG_PROB_KEY = "action_log_prob"  # float32 [N]: log-prob under the sampling policy
REF_ACTION_LOG_PROB_KEY = "ref_action_log_prob"  # float32 [N]: log-prob under the reference policy
REF_PARAMS_KEY = "ref_params"  # sub-TensorDict [N]: the reference policy's distribution parameters (loc, ...)
EXPERT_ACTION_KEY = ("expert", "action")  # float32 [N, P, 3]: the logged expert trajectory (0 where none)
EXPERT_VALID_KEY = ("expert", "valid")  # bool [N]: the scene has an expert trajectory
ADVANTAGE_KEY = "advantage"  # float32 [N, 1] (the reward's shape, as TorchRL's value estimators write it)
REWARD_KEY = ("next", "reward")  # float32 [N, 1]
REWARD_TERMS_KEY = ("next", "reward_terms")  # sub-TensorDict: float32 [N] per term name (an observation)
PADDING_KEY = "padding"  # bool [N]: row only fills the last batch of a sequential walk (drop in evaluation)
DONE_KEY = "done"  # bool [N, 1]
TERMINATED_KEY = "terminated"  # bool [N, 1]

# --------------------------------------------------------------------------------------------------
# Entries under REWARD_TERMS_KEY (each [N]) that the built-in reward terms and `RewardModule` write.
# A plug-in term writes its own `name`; these are the names the library itself reads back.
PDMS_TERM = "pdms"  # float32: NAVSIM v1 PDMS of the row (`PDMReward("v1")`)
EPDMS_TERM = "epdms"  # float32: NAVSIM v2 EPDMS (`PDMReward("v2")`)
INVALID_TERM = "invalid"  # bool: the scorer refused the row (or its action is not finite): reward 0
BONUS_TERM = "bonus"  # float32: the exploration bonus b in [0, 1] (`ExplorationBonus`)
ENTROPY_TERM = "entropy"  # float32: the raw mean token entropy behind the bonus
SAFETY_GATED_TERM = "safety_gated"  # float32: PDMS + lambda * b where PDMS > delta, else PDMS
GATE_OPEN_TERM = "gate_open"  # bool: the gate let the bonus in (all False when no term gates one)
BONUS_CONTRIBUTION_TERM = "bonus_contribution"  # float32: lambda * b where the gate is open, else 0
#: PDMReward's headline entry per NAVSIM version
SCORE_TERMS = {"v1": PDMS_TERM, "v2": EPDMS_TERM}

#: ego-status feature layout of ``STATE_KEY``: v_x, v_y (m/s), a_x, a_y (m/s^2), command one-hot (4)
STATE_FEATURES = ("velocity_x_mps", "velocity_y_mps", "acceleration_x_mps2", "acceleration_y_mps2",
                  "command_left", "command_straight", "command_right", "command_unknown")
STATE_DIM = len(STATE_FEATURES)
#: scales that bring each ego-status feature to order 1 (a head that reads the raw state divides by them)
STATE_FEATURE_SCALES = (10.0, 10.0, 3.0, 3.0, 1.0, 1.0, 1.0, 1.0)
#: privileged agent features under ``PRIVILEGED_AGENTS_KEY`` (`explorevla_rl.scenes.privileged`): distance
#: and closing speed of the nearest agents ahead in the ego's corridor, and the agents within 30 m
PRIVILEGED_NEAREST = 2
PRIVILEGED_AGENT_FEATURES = ("agent_0_distance_m", "agent_0_closing_speed_mps", "agent_1_distance_m",
                             "agent_1_closing_speed_mps", "agents_within_30m")
PRIVILEGED_AGENTS_DIM = len(PRIVILEGED_AGENT_FEATURES)
#: scales that bring each privileged feature to order 1 (the model divides by them)
PRIVILEGED_AGENT_SCALES = (60.0, 10.0, 60.0, 10.0, 10.0)
#: scales that bring a planned pose (x_m, y_m, heading_rad) to order 1 (a head that reads a plan divides by
#: them): about the distance 4 s ahead at 5 m/s, a lane's width, and a sharp turn's heading change
PLAN_FEATURE_SCALES = (20.0, 4.0, 0.5)


def ego_state_features(velocity_mps: torch.Tensor, acceleration_mps2: torch.Tensor,
                       command: torch.Tensor) -> torch.Tensor:
    """Build the ``("observation", "state")`` vector.

    Shapes:
        velocity_mps [..., 2], acceleration_mps2 [..., 2] (body frame), command [...] int -> [..., 8]
    """
    one_hot = torch.nn.functional.one_hot(command.long(), num_classes=len(Command))
    return torch.cat([velocity_mps.float(), acceleration_mps2.float(), one_hot.float()], dim=-1)


#: the error when a privileged model meets an observation without the privileged agent features
PRIVILEGED_AGENTS_MISSING = (
    f"a ModelConfig.privileged_agents model reads {PRIVILEGED_AGENTS_KEY}, which this observation lacks; "
    "observations of SceneReplayEnv and scene_observation carry it (the closed-loop env does not)")


def reads_privileged_agents(model: object) -> bool:
    """Whether ``model`` (or the model under its LoRA wrapper) was built with
    ``ModelConfig.privileged_agents`` and so reads ``PRIVILEGED_AGENTS_KEY`` after the ego status."""
    config = getattr(model, "config", None)
    if config is not None and not hasattr(config, "privileged_agents"):  # a peft wrapper's own config
        config = getattr(getattr(getattr(model, "base_model", None), "model", None), "config", None)
    return bool(getattr(config, "privileged_agents", False))


def with_privileged_agents(state: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
    """The input of a ``ModelConfig.privileged_agents`` model: the ego status, then the privileged agent
    features. Shapes: state [..., S], agents [..., 5] -> [..., S + 5] (state's dtype)."""
    return torch.cat([state, agents.to(state.dtype)], dim=-1)


def observation_state(observation: Any, *, privileged_agents: bool) -> torch.Tensor:
    """The state a model reads from an observation TensorDict: ``STATE_KEY`` ``[N, S]``, followed for a
    privileged model by ``PRIVILEGED_AGENTS_KEY``: ``[N, S + 5]``."""
    state = observation.get(STATE_KEY)
    if not privileged_agents:
        return state
    agents = observation.get(PRIVILEGED_AGENTS_KEY, None)
    if agents is None:
        raise KeyError(PRIVILEGED_AGENTS_MISSING)
    return with_privileged_agents(state, agents)


def _fmt(expected: Sequence[int | None]) -> str:
    return "(" + ", ".join("N" if e is None else str(e) for e in expected) + ")"


def check_shape(tensor: torch.Tensor, expected: Sequence[int | None], *, key: str,
                dtype: torch.dtype | None = None, hint: str = "") -> None:
    """Raise a ``ValueError`` naming ``key`` when ``tensor`` does not match ``expected``.

    ``None`` in ``expected`` matches any size.
    """
    if not isinstance(tensor, torch.Tensor):
        raise TypeError(f"{key!r} must be a torch.Tensor of shape {_fmt(expected)}, "
                        f"got {type(tensor).__name__}")
    ok = tensor.ndim == len(expected) and all(e is None or s == e for s, e in zip(tensor.shape, expected))
    if not ok:
        raise ValueError(f"{key!r} has shape {tuple(tensor.shape)}, expected {_fmt(expected)} "
                         f"(axis letters in explorevla_rl.schema). {hint}".rstrip())
    if dtype is not None and tensor.dtype != dtype:
        raise ValueError(f"{key!r} has dtype {tensor.dtype}, expected {dtype}. {hint}".rstrip())


def latest_frames(image: torch.Tensor, num_frames: int, *, image_hw: tuple[int, int]) -> torch.Tensor:
    """Check an observation's camera frames and return the latest ``num_frames`` of them (a model reads
    that many; scenes may hold more history). Raises a ``ValueError`` naming `IMAGE_KEY` otherwise.

    Shapes:
        uint8 [N, T+1, 3, H, W] (T+1 >= num_frames) -> uint8 [N, num_frames, 3, H, W]
    """
    h, w = image_hw
    check_shape(image, (None, None, 3, h, w), key="image", dtype=torch.uint8,
                hint="past and current frames, uint8, at the tokenizer's image_hw")
    if image.shape[1] < num_frames:
        raise ValueError(f"'image' has shape {tuple(image.shape)}: {image.shape[1]} frames, the model reads "
                         f"the latest {num_frames} (its config's num_frames); give scenes with more past "
                         "frames (`scenes generate --past-frames`) or a model with fewer")
    return image[:, image.shape[1] - num_frames:]


def check_state_command(state: torch.Tensor, command: torch.Tensor, *, n: int,
                        state_dim: int = STATE_DIM) -> None:
    """Check ``("observation", "state")`` ``[n, state_dim]`` and ``("observation", "command")`` ``[n]``.

    Raises a ``ValueError`` naming the key, or the command range, when they do not match.
    """
    check_shape(state, (n, state_dim), key="state",
                hint="ego status from schema.ego_state_features, then, for a ModelConfig.privileged_agents "
                     "model, the PRIVILEGED_AGENTS_KEY features")
    check_shape(command, (n,), key="command", hint="int64 schema.Command per row")
    if command.numel() and (int(command.min()) < 0 or int(command.max()) >= len(Command)):
        raise ValueError(
            f"'command' values must be in [0, {len(Command) - 1}] (schema.Command), "
            f"got range [{int(command.min())}, {int(command.max())}]"
        )
