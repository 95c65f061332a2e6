"""Foxglove viewer channels of a scene log (well-known ``foxglove.*`` schemas; training never reads them).

* ``/camera/front`` ``foxglove.CompressedImage``: the current front frame as PNG (frame ``camera_front``);
* ``/agents`` ``foxglove.SceneUpdate``: one cube per valid agent present at the scene time (frame ``map``);
* ``/tf`` ``foxglove.FrameTransform``: ``map -> ego`` at the current rear-axle pose, and
  ``ego -> camera_front`` from the camera extrinsics.

Example:
    >>> from explorevla_rl.scenes.scene import Scene
    >>> from explorevla_rl.scenes.proto import viewer
    >>> msgs = viewer.viewer_messages(Scene.blank(num_agents=2, image_hw=(4, 6)), log_time_ns=10**9)
    >>> [topic for topic, _ in msgs]
    ['/tf', '/tf', '/agents', '/camera/front']
"""

from __future__ import annotations

import io
import math

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from PIL import Image
from scipy.spatial.transform import Rotation

from explorevla_rl import schema

#: topic -> message class, in registration order
VIEWER_CHANNELS = {"/tf": FrameTransform, "/agents": SceneUpdate, "/camera/front": CompressedImage}
MAP_FRAME, EGO_FRAME, CAMERA_FRAME = "map", "ego", "camera_front"

_CLASS_RGBA = {
    schema.AgentClass.VEHICLE: (0.2, 0.5, 1.0, 0.7),
    schema.AgentClass.PEDESTRIAN: (1.0, 0.6, 0.1, 0.8),
    schema.AgentClass.BICYCLE: (0.1, 0.9, 0.4, 0.8),
    schema.AgentClass.TRAFFIC_CONE: (1.0, 0.3, 0.0, 0.9),
    schema.AgentClass.BARRIER: (0.7, 0.7, 0.7, 0.9),
    schema.AgentClass.CZONE_SIGN: (1.0, 1.0, 0.0, 0.9),
    schema.AgentClass.GENERIC_OBJECT: (0.6, 0.3, 0.8, 0.8),
}


def _set_time(stamp, log_time_ns: int) -> None:
    stamp.seconds, stamp.nanos = divmod(int(log_time_ns), 1_000_000_000)


def _set_yaw(quaternion, yaw_rad: float) -> None:
    quaternion.x, quaternion.y = 0.0, 0.0
    quaternion.z, quaternion.w = math.sin(yaw_rad / 2.0), math.cos(yaw_rad / 2.0)


def _transform(scene, log_time_ns: int) -> FrameTransform:
    x, y, yaw = scene.ego_pose[-1].tolist()
    msg = FrameTransform(parent_frame_id=MAP_FRAME, child_frame_id=EGO_FRAME)
    _set_time(msg.timestamp, log_time_ns)
    msg.translation.x, msg.translation.y = x, y
    _set_yaw(msg.rotation, yaw)
    return msg


def _camera_transform(scene, log_time_ns: int) -> FrameTransform | None:
    """``ego -> camera_front`` from the camera extrinsics (``None`` if they are not a proper rotation)."""
    extrinsics = scene.camera_extrinsics.double().cpu().numpy()  # [4, 4] camera -> rear axle
    rotation = extrinsics[:3, :3]
    if (
        not np.isfinite(extrinsics).all()
        or not np.allclose(rotation @ rotation.T, np.eye(3), atol=1e-4)
        or (np.linalg.det(rotation) <= 0)
    ):
        return None
    msg = FrameTransform(parent_frame_id=EGO_FRAME, child_frame_id=CAMERA_FRAME)
    _set_time(msg.timestamp, log_time_ns)
    msg.translation.x, msg.translation.y, msg.translation.z = extrinsics[:3, 3].tolist()
    x, y, z, w = Rotation.from_matrix(rotation).as_quat().tolist()
    msg.rotation.x, msg.rotation.y, msg.rotation.z, msg.rotation.w = x, y, z, w
    return msg


def _agents(scene, log_time_ns: int, agent_tokens: list[str]) -> SceneUpdate:
    msg = SceneUpdate()
    deletion = msg.deletions.add(type=1)  # ALL: each scene replaces the previous boxes
    _set_time(deletion.timestamp, log_time_ns)
    shown = (scene.agent_valid & scene.agent_present[:, 0]).tolist()  # [A], frame 0 = scene time
    poses, sizes, classes = (
        scene.agent_pose[:, 0].tolist(),
        scene.agent_size_m.tolist(),
        scene.agent_class.tolist(),
    )
    for i, token in enumerate(agent_tokens):
        if not shown[i]:
            continue
        entity = msg.entities.add(frame_id=MAP_FRAME, id=str(token) or f"agent_{i}")
        _set_time(entity.timestamp, log_time_ns)
        entity.metadata.add(key="class", value=_class_name(classes[i]))
        cube = entity.cubes.add()
        (cube.pose.position.x, cube.pose.position.y), yaw = poses[i][:2], poses[i][2]
        cube.pose.position.z = sizes[i][2] / 2.0
        _set_yaw(cube.pose.orientation, yaw)
        cube.size.x, cube.size.y, cube.size.z = sizes[i]
        cube.color.r, cube.color.g, cube.color.b, cube.color.a = _CLASS_RGBA.get(
            classes[i], (1.0, 1.0, 1.0, 0.8)
        )
    return msg


def _class_name(value: int) -> str:
    try:
        return schema.AgentClass(value).name.lower()
    except ValueError:
        return f"class_{value}"


def _image(scene, log_time_ns: int) -> CompressedImage | None:
    frames = scene.camera_image  # [T+1, 3, H, W]
    if frames.shape[0] == 0 or frames.shape[-1] == 0 or frames.shape[-2] == 0:
        return None
    rgb = np.ascontiguousarray(frames[-1].permute(1, 2, 0).cpu().numpy())  # [H, W, 3]
    buffer = io.BytesIO()
    Image.fromarray(rgb, mode="RGB").save(buffer, format="png", compress_level=1)  # fast, still lossless
    msg = CompressedImage(frame_id=CAMERA_FRAME, format="png", data=buffer.getvalue())
    _set_time(msg.timestamp, log_time_ns)
    return msg


def viewer_messages(
    scene, *, log_time_ns: int, agent_tokens: list[str] | None = None
) -> list[tuple[str, bytes]]:
    """``(topic, serialized message)`` for the viewer channels of one unbatched scene.

    ``agent_tokens`` (default: ``scene.agent_tokens``) saves a second read of the token list.
    """
    tokens = list(scene.agent_tokens) if agent_tokens is None else agent_tokens
    out = [("/tf", _transform(scene, log_time_ns))]
    camera = _camera_transform(scene, log_time_ns)
    if camera is not None:
        out.append(("/tf", camera))
    out.append(("/agents", _agents(scene, log_time_ns, tokens)))
    image = _image(scene, log_time_ns)
    if image is not None:
        out.append(("/camera/front", image))
    return [(topic, msg.SerializeToString(deterministic=True)) for topic, msg in out]
