"""The ``explorevla_rl.v1`` protobuf schema: one `Scene` as packed struct-of-arrays messages.

Two messages carry a scene exactly (every dtype kept, float64 poses as ``double``):

* ``SceneState`` (topic ``/explorevla/scene``): identity strings, token lists and every non-image field;
* ``SceneSensors`` (topic ``/explorevla/sensors``): camera and future frames (uint8 as ``bytes``) and depth
  maps (packed ``float``).

Each tensor is a small array message holding its ``shape`` and its values flattened in C order
(``DoubleArray``, ``FloatArray``, ``Int64Array`` (zig-zag ``sint64``), ``BoolArray``, ``ByteArray``). Proto3
packs repeated scalars, so a field decodes into numpy in microseconds and stays plottable in Foxglove.
Changing a field number or type means a new package ``explorevla_rl.v2`` and a new format version.

Example:
    >>> from explorevla_rl.scenes.proto import scene_v1
    >>> msg = scene_v1.SceneState(token="t")
    >>> msg.ego_pose.shape.extend([4, 3]); msg.ego_pose.values.extend([0.5] * 12)
    >>> scene_v1.SceneState.FromString(msg.SerializeToString()).ego_pose.values[0]
    0.5
    >>> scene_v1.SCENE_STATE_NAME
    'explorevla_rl.v1.SceneState'
"""

from __future__ import annotations

import torch
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "explorevla_rl.v1"
SCENE_STATE_NAME = f"{PACKAGE}.SceneState"
SCENE_SENSORS_NAME = f"{PACKAGE}.SceneSensors"

_FD = descriptor_pb2.FieldDescriptorProto
#: array message -> (protobuf type of ``values``, torch dtype it carries)
ARRAY_TYPES: dict[str, tuple[int, torch.dtype]] = {
    "DoubleArray": (_FD.TYPE_DOUBLE, torch.float64),
    "FloatArray": (_FD.TYPE_FLOAT, torch.float32),
    "Int64Array": (_FD.TYPE_SINT64, torch.int64),
    "BoolArray": (_FD.TYPE_BOOL, torch.bool),
    "ByteArray": (_FD.TYPE_BYTES, torch.uint8),
}
_KIND_OF_DTYPE = {dtype: kind for kind, (_, dtype) in ARRAY_TYPES.items()}

#: SceneState: string fields (number, name, repeated?)
STATE_STRINGS: tuple[tuple[int, str, bool], ...] = (
    (1, "token", False),
    (2, "log_name", False),
    (3, "source", False),
    (4, "data_split", False),
    (5, "scene_type", False),
    (6, "command_text", False),
    (7, "agent_tokens", True),
    (8, "polygon_tokens", True),
)
#: SceneState: tensor fields (number, name, dtype)
STATE_TENSORS: tuple[tuple[int, str, torch.dtype], ...] = (
    (10, "timestamp_us", torch.int64),
    (11, "format_version", torch.int64),
    (12, "ego_time_us", torch.int64),
    (13, "ego_pose", torch.float64),
    (14, "ego_velocity_mps", torch.float64),
    (15, "ego_acceleration_mps2", torch.float64),
    (16, "ego_steering_rad", torch.float64),
    (17, "command", torch.int64),
    (18, "camera_intrinsics", torch.float32),
    (19, "camera_extrinsics", torch.float32),
    (20, "expert_poses", torch.float64),
    (21, "has_expert", torch.bool),
    (22, "agent_class", torch.int64),
    (23, "agent_size_m", torch.float64),
    (24, "agent_present", torch.bool),
    (25, "agent_pose", torch.float64),
    (26, "agent_velocity_mps", torch.float64),
    (27, "agent_valid", torch.bool),
    (28, "polygon_xy", torch.float64),
    (29, "polygon_num_vertices", torch.int64),
    (30, "polygon_layer", torch.int64),
    (31, "polygon_on_route", torch.bool),
    (32, "centerline", torch.float64),
    (33, "centerline_valid", torch.bool),
    (34, "light_polygon_index", torch.int64),
    (35, "light_red", torch.bool),
    (36, "light_valid", torch.bool),
    (37, "reference_poses", torch.float64),
    (38, "reference_interval_s", torch.float64),
    (39, "reference_valid", torch.bool),
)
#: SceneSensors: string fields and tensor fields
SENSOR_STRINGS: tuple[tuple[int, str, bool], ...] = ((1, "token", False),)
SENSOR_TENSORS: tuple[tuple[int, str, torch.dtype], ...] = (
    (2, "camera_image", torch.uint8),
    (3, "camera_depth_m", torch.float32),
    (4, "future_image", torch.uint8),
    (5, "future_depth_m", torch.float32),
)


def array_kind(dtype: torch.dtype) -> str:
    """The array message that carries ``dtype``."""
    return _KIND_OF_DTYPE[dtype]


def _file_descriptor() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name="explorevla_rl/v1/scene.proto", package=PACKAGE, syntax="proto3"
    )
    for kind, (value_type, _) in ARRAY_TYPES.items():
        msg = fdp.message_type.add(name=kind)
        msg.field.add(name="shape", number=1, type=_FD.TYPE_UINT32, label=_FD.LABEL_REPEATED)
        label = _FD.LABEL_OPTIONAL if value_type == _FD.TYPE_BYTES else _FD.LABEL_REPEATED
        msg.field.add(
            name="data" if value_type == _FD.TYPE_BYTES else "values", number=2, type=value_type, label=label
        )
    for name, strings, tensors in (
        ("SceneState", STATE_STRINGS, STATE_TENSORS),
        ("SceneSensors", SENSOR_STRINGS, SENSOR_TENSORS),
    ):
        msg = fdp.message_type.add(name=name)
        for number, field, repeated in strings:
            msg.field.add(
                name=field,
                number=number,
                type=_FD.TYPE_STRING,
                label=_FD.LABEL_REPEATED if repeated else _FD.LABEL_OPTIONAL,
            )
        for number, field, dtype in tensors:
            msg.field.add(
                name=field,
                number=number,
                type=_FD.TYPE_MESSAGE,
                label=_FD.LABEL_OPTIONAL,
                type_name=f".{PACKAGE}.{array_kind(dtype)}",
            )
    return fdp


FILE_DESCRIPTOR = _file_descriptor()
_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(FILE_DESCRIPTOR)
SceneState = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(SCENE_STATE_NAME))
SceneSensors = message_factory.GetMessageClass(_POOL.FindMessageTypeByName(SCENE_SENSORS_NAME))


def file_descriptor_set() -> bytes:
    """The serialized ``FileDescriptorSet`` stored as the MCAP schema data of both messages."""
    return descriptor_pb2.FileDescriptorSet(file=[FILE_DESCRIPTOR]).SerializeToString(deterministic=True)
