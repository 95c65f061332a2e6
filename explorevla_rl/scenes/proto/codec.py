"""Scene <-> ``explorevla_rl.v1`` protobuf messages (`encode_scene`, `decode_scene`), exact in every dtype.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.proto.codec import decode_scene, encode_scene
    >>> scene = Scene.blank(num_agents=2, token="t", image_hw=(2, 3))
    >>> back = decode_scene(*encode_scene(scene))
    >>> back.token, back.agent_pose.dtype, torch.equal(back.camera_image, scene.camera_image)
    ('t', torch.float64, True)
"""

from __future__ import annotations

import math

import numpy as np
import torch
from tensordict import TensorDict

from explorevla_rl.scenes.proto import scene_v1
from explorevla_rl.scenes.scene import Scene


def _fill_array(target, value: torch.Tensor) -> None:
    target.shape.extend(value.shape)
    array = value.detach().cpu().contiguous()
    if array.dtype == torch.uint8:
        target.data = array.numpy().tobytes()
    else:
        target.values.extend(array.reshape(-1).tolist())


def encode_scene(scene: Scene) -> tuple[bytes, bytes]:
    """Serialize one scene into its ``SceneState`` and ``SceneSensors`` messages."""
    state, sensors = scene_v1.SceneState(), scene_v1.SceneSensors()
    for msg, strings, tensors in (
        (state, scene_v1.STATE_STRINGS, scene_v1.STATE_TENSORS),
        (sensors, scene_v1.SENSOR_STRINGS, scene_v1.SENSOR_TENSORS),
    ):
        for _, name, repeated in strings:
            if repeated:
                getattr(msg, name).extend(str(v) for v in getattr(scene, name))
            else:
                setattr(msg, name, str(getattr(scene, name)))
        for _, name, _dtype in tensors:
            _fill_array(getattr(msg, name), getattr(scene, name))
    return state.SerializeToString(deterministic=True), sensors.SerializeToString(deterministic=True)


_NUMPY_DTYPES = {
    torch.float64: np.float64,
    torch.float32: np.float32,
    torch.int64: np.int64,
    torch.bool: np.bool_,
}


def _read_array(source, dtype: torch.dtype, name: str) -> torch.Tensor:
    shape = tuple(source.shape)
    if dtype == torch.uint8:
        flat = np.frombuffer(source.data, dtype=np.uint8)
    else:
        flat = np.array(source.values, dtype=_NUMPY_DTYPES[dtype])
    if flat.size != math.prod(shape):
        raise ValueError(f"field {name!r} holds {flat.size} values for shape {shape}")
    return torch.from_numpy(flat.reshape(shape).copy() if dtype == torch.uint8 else flat.reshape(shape))


def decode_scene(state_bytes: bytes, sensors_bytes: bytes) -> Scene:
    """The inverse of `encode_scene` (raises ``ValueError`` or protobuf's ``DecodeError`` on bad bytes)."""
    state = scene_v1.SceneState.FromString(state_bytes)
    sensors = scene_v1.SceneSensors.FromString(sensors_bytes)
    if state.token != sensors.token:
        raise ValueError(f"state message of scene {state.token!r} paired with sensors of {sensors.token!r}")
    tensors: dict[str, torch.Tensor] = {}
    for msg, fields in ((state, scene_v1.STATE_TENSORS), (sensors, scene_v1.SENSOR_TENSORS)):
        for _, name, dtype in fields:
            if not msg.HasField(name):
                raise ValueError(f"field {name!r} is missing")
            tensors[name] = _read_array(getattr(msg, name), dtype, name)
    td = TensorDict(tensors, batch_size=[])
    for _, name, repeated in scene_v1.STATE_STRINGS:  # token lists stay plain lists, not a stack of strings
        td.set_non_tensor(name, list(getattr(state, name)) if repeated else getattr(state, name))
    return Scene.from_tensordict(td)
