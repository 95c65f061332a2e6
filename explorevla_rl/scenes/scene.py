"""The typed scene: what the policy sees and what the PDM scorer needs, as one tensorclass.

A single scene has ``batch_size=[]``; a batch has ``batch_size=[B]`` and is made with `stack_scenes`,
which pads the variable-size parts (agents, polygons, vertices, centerline, traffic lights, reference)
to the largest member and marks padding with the ``*_valid`` masks / counts.

Frames of reference:
    * global: one Cartesian map frame (x east, y north, heading counter-clockwise), float64;
    * rear-axle frame of the current pose: x forward, y left (expert and reference trajectories).

Example:
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> a = Scene.blank(num_agents=2, num_polygons=3, token="a")
    >>> b = Scene.blank(num_agents=5, num_polygons=1, token="b")
    >>> batch = stack_scenes([a, b])
    >>> batch.batch_size, batch.agent_pose.shape, batch.polygon_xy.shape
    (torch.Size([2]), torch.Size([2, 5, 51, 3]), torch.Size([2, 3, 4, 2]))
    >>> list(batch.token)
    ['a', 'b']
    >>> batch.agent_valid.sum(-1).tolist()
    [2, 5]
    >>> a.validate()
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import tensorclass

from explorevla_rl import schema

FORMAT_VERSION = 1

# Fields whose size varies between scenes: field -> tuple of (dim, size-group) padded by `stack_scenes`
# (dims counted without the batch dim). Fields in one size-group share their size.
VARIABLE_DIMS: dict[str, tuple[tuple[int, str], ...]] = {
    "agent_class": ((0, "A"),),
    "agent_size_m": ((0, "A"),),
    "agent_present": ((0, "A"),),
    "agent_pose": ((0, "A"),),
    "agent_velocity_mps": ((0, "A"),),
    "agent_valid": ((0, "A"),),
    "polygon_xy": ((0, "Q"), (1, "V")),
    "polygon_num_vertices": ((0, "Q"),),
    "polygon_layer": ((0, "Q"),),
    "polygon_on_route": ((0, "Q"),),
    "centerline": ((0, "C"),),
    "centerline_valid": ((0, "C"),),
    "light_polygon_index": ((0, "L"),),
    "light_red": ((0, "L"),),
    "light_valid": ((0, "L"),),
    "reference_poses": ((0, "R"),),
    "reference_valid": ((0, "R"),),
}
PAD_VALUES = {"polygon_layer": -1, "light_polygon_index": -1, "agent_class": -1}


#: every field of `Scene`: name -> (dtype and shape without the batch dims, meaning); shown by ``help(Scene)``
#: and in docs/keys.md. Axis letters as in `explorevla_rl.schema`; T+1 camera frames, F future frames.
SCENE_FIELDS: dict[str, tuple[str, str]] = {
    # identity
    "token": ("str", "unique scene id"),
    "log_name": ("str", "the log the scene was cut from"),
    "source": ("str", "where it comes from: synthetic, navsim, nuscenes or parity_case"),
    "data_split": ("str", "the dataset split (train, test, navtrain, ...)"),
    "scene_type": ("str", "the synthetic world's road type, or the converter's label"),
    "command_text": ("str", "the driving command as text (empty: the text of `command`)"),
    "timestamp_us": ("int64 []", "time of the current frame t0 (us)"),
    "format_version": ("int64 []", "scene format version"),
    # ego
    "ego_time_us": ("int64 [4]", "times of the ego history, t0 - 1.5 s .. t0 at 2 Hz (us)"),
    "ego_pose": ("float64 [4, 3]", "rear-axle pose x, y (m), heading (rad), global frame; the last is t0"),
    "ego_velocity_mps": ("float64 [4, 2]", "velocity, body frame (m/s)"),
    "ego_acceleration_mps2": ("float64 [4, 2]", "acceleration, body frame (m/s^2)"),
    "ego_steering_rad": ("float64 [4]", "steering angle (rad)"),
    "command": ("int64 []", "the driving command, `schema.Command`"),
    # camera
    "camera_image": ("uint8 [T+1, 3, H, W]", "front camera frames, past .. current (0.5 s apart)"),
    "camera_depth_m": ("float32 [T+1, H, W]", "metric depth of those frames (m; 0: unknown)"),
    "future_image": ("uint8 [F, 3, H, W]", "the frames at t0 + 0.5 s, ... (the world model's targets)"),
    "future_depth_m": ("float32 [F, H, W]", "their metric depth (m)"),
    "camera_intrinsics": ("float32 [3, 3]", "pinhole intrinsics of the (resized) images (pixels)"),
    "camera_extrinsics": ("float32 [4, 4]", "camera -> rear-axle transform"),
    # expert
    "expert_poses": ("float64 [8, 3]", "the logged (human) trajectory, rear-axle frame of t0, t = 0.5 .. 4 "
                     "s"),
    "has_expert": ("bool []", "the expert trajectory is known"),
    # agents
    "agent_class": ("int64 [A]", "`schema.AgentClass` (-1: padding)"),
    "agent_size_m": ("float64 [A, 3]", "box length, width, height (m)"),
    "agent_present": ("bool [A, 51]", "the agent exists at frame k (t = k * 0.1 s, 0 .. 5 s)"),
    "agent_pose": ("float64 [A, 51, 3]", "box centre x, y (m), heading (rad) per frame, global frame"),
    "agent_velocity_mps": ("float64 [A, 51, 2]", "velocity per frame, global frame (m/s)"),
    "agent_valid": ("bool [A]", "a real agent (False: padding of a batch)"),
    "agent_tokens": ("str [A]", "agent track ids"),
    # map
    "polygon_xy": ("float64 [Q, V, 2]", "map polygons as open rings, global frame (m)"),
    "polygon_num_vertices": ("int64 [Q]", "vertices used of each ring (the rest is padding)"),
    "polygon_layer": ("int64 [Q]", "`schema.MapLayer` (-1: padding)"),
    "polygon_on_route": ("bool [Q]", "the polygon lies on the route"),
    "polygon_tokens": ("str [Q]", "map object ids"),
    # route
    "centerline": ("float64 [C, 3]", "route centerline x, y (m), heading (rad), global frame"),
    "centerline_valid": ("bool [C]", "a real centerline point (False: padding)"),
    # traffic lights
    "light_polygon_index": ("int64 [L]", "the lane-connector polygon each light controls (-1: padding)"),
    "light_red": ("bool [L, 51]", "the light is red at frame k (t = k * 0.1 s)"),
    "light_valid": ("bool [L]", "a real light (False: padding)"),
    # reference (PDM-Closed) trajectory
    "reference_poses": ("float64 [R, 3]", "the ego-progress reference (PDM-Closed's plan), rear-axle "
                        "frame of t0, t = dt .. R dt"),
    "reference_interval_s": ("float64 []", "dt of the reference poses (s)"),
    "reference_valid": ("bool [R]", "a real reference pose (False: padding)"),
}


def field_table(fields: dict[str, tuple[str, str]] | None = None) -> str:
    """The fields as a text table (``help(Scene)`` shows it; docs/keys.md has it as markdown).

    Example:
        >>> print(field_table({"token": ("str", "unique scene id")}))
        token  str  unique scene id
    """
    fields = SCENE_FIELDS if fields is None else fields
    name_w = max(map(len, fields))
    type_w = max(len(kind) for kind, _ in fields.values())
    return "\n".join(f"{name:<{name_w}}  {kind:<{type_w}}  {meaning}"
                     for name, (kind, meaning) in fields.items())


class Scene:
    """One driving scene (or a batch of them): the fields below (``SCENE_FIELDS``), batch dims omitted.

    ``Scene.blank(...)`` makes one of zeros; `stack_scenes` batches scenes, padding the variable axes (A, Q,
    V, C, L, R) and marking the padding with the ``*_valid`` masks, counts and -1 codes. Frame k of the 51
    context frames (agents, lights) is at t = k * 0.1 s.

    Example:
        >>> a = Scene.blank(num_agents=1, num_polygons=3, token="a")
        >>> b = Scene.blank(num_agents=2, num_polygons=5, token="b")
        >>> a.token, a.ego_pose.shape, a.polygon_xy.shape, b.polygon_xy.shape
        ('a', torch.Size([4, 3]), torch.Size([3, 4, 2]), torch.Size([5, 4, 2]))
        >>> batch = stack_scenes([a, b])
        >>> batch.num_scenes, batch.ego_pose_global().shape, (batch.polygon_layer == -1).sum(-1).tolist()
        (2, torch.Size([2, 3]), [2, 0])
        >>> "expert_poses" in Scene.__doc__  # help(Scene) lists every field
        True
    """

    # identity
    token: str
    log_name: str
    source: str
    data_split: str
    scene_type: str
    command_text: str
    timestamp_us: torch.Tensor
    format_version: torch.Tensor
    # ego
    ego_time_us: torch.Tensor
    ego_pose: torch.Tensor
    ego_velocity_mps: torch.Tensor
    ego_acceleration_mps2: torch.Tensor
    ego_steering_rad: torch.Tensor
    command: torch.Tensor
    # camera
    camera_image: torch.Tensor
    camera_depth_m: torch.Tensor
    future_image: torch.Tensor
    future_depth_m: torch.Tensor
    camera_intrinsics: torch.Tensor
    camera_extrinsics: torch.Tensor
    # expert
    expert_poses: torch.Tensor
    has_expert: torch.Tensor
    # agents
    agent_class: torch.Tensor
    agent_size_m: torch.Tensor
    agent_present: torch.Tensor
    agent_pose: torch.Tensor
    agent_velocity_mps: torch.Tensor
    agent_valid: torch.Tensor
    agent_tokens: list
    # map
    polygon_xy: torch.Tensor
    polygon_num_vertices: torch.Tensor
    polygon_layer: torch.Tensor
    polygon_on_route: torch.Tensor
    polygon_tokens: list
    # route
    centerline: torch.Tensor
    centerline_valid: torch.Tensor
    # traffic lights
    light_polygon_index: torch.Tensor
    light_red: torch.Tensor
    light_valid: torch.Tensor
    # reference (PDM-Closed) trajectory
    reference_poses: torch.Tensor
    reference_interval_s: torch.Tensor
    reference_valid: torch.Tensor

    # ----------------------------------------------------------------------------------------------
    @classmethod
    def blank(
        cls,
        *,
        num_agents: int = 0,
        num_polygons: int = 0,
        num_vertices: int = 4,
        num_centerline: int = 2,
        num_lights: int = 0,
        num_reference: int = 50,
        num_frames: int = 2,
        num_future: int = 1,
        image_hw: tuple[int, int] = (0, 0),
        token: str = "empty",
    ) -> Scene:
        """A scene of zeros with the given sizes (a factory for tests and for writers to fill)."""
        f64, T = torch.float64, schema.NUM_CONTEXT_FRAMES
        h, w = image_hw
        return cls(
            token=token,
            log_name="",
            source="synthetic",
            data_split="",
            scene_type="",
            command_text="",
            timestamp_us=torch.zeros((), dtype=torch.int64),
            format_version=torch.tensor(FORMAT_VERSION, dtype=torch.int64),
            ego_time_us=torch.zeros(schema.NUM_EGO_HISTORY, dtype=torch.int64),
            ego_pose=torch.zeros(schema.NUM_EGO_HISTORY, 3, dtype=f64),
            ego_velocity_mps=torch.zeros(schema.NUM_EGO_HISTORY, 2, dtype=f64),
            ego_acceleration_mps2=torch.zeros(schema.NUM_EGO_HISTORY, 2, dtype=f64),
            ego_steering_rad=torch.zeros(schema.NUM_EGO_HISTORY, dtype=f64),
            command=torch.tensor(int(schema.Command.UNKNOWN)),
            camera_image=torch.zeros(num_frames, 3, h, w, dtype=torch.uint8),
            camera_depth_m=torch.zeros(num_frames, h, w),
            future_image=torch.zeros(num_future, 3, h, w, dtype=torch.uint8),
            future_depth_m=torch.zeros(num_future, h, w),
            camera_intrinsics=torch.eye(3),
            camera_extrinsics=torch.eye(4),
            expert_poses=torch.zeros(schema.NUM_POSES, 3, dtype=f64),
            has_expert=torch.tensor(False),
            agent_class=torch.zeros(num_agents, dtype=torch.int64),
            agent_size_m=torch.zeros(num_agents, 3, dtype=f64),
            agent_present=torch.zeros(num_agents, T, dtype=torch.bool),
            agent_pose=torch.zeros(num_agents, T, 3, dtype=f64),
            agent_velocity_mps=torch.zeros(num_agents, T, 2, dtype=f64),
            agent_valid=torch.ones(num_agents, dtype=torch.bool),
            agent_tokens=[f"agent_{i}" for i in range(num_agents)],
            polygon_xy=torch.zeros(num_polygons, num_vertices, 2, dtype=f64),
            polygon_num_vertices=torch.full((num_polygons,), num_vertices, dtype=torch.int64),
            polygon_layer=torch.zeros(num_polygons, dtype=torch.int64),
            polygon_on_route=torch.zeros(num_polygons, dtype=torch.bool),
            polygon_tokens=[f"poly_{i}" for i in range(num_polygons)],
            centerline=torch.zeros(num_centerline, 3, dtype=f64),
            centerline_valid=torch.ones(num_centerline, dtype=torch.bool),
            light_polygon_index=torch.zeros(num_lights, dtype=torch.int64),
            light_red=torch.zeros(num_lights, T, dtype=torch.bool),
            light_valid=torch.ones(num_lights, dtype=torch.bool),
            reference_poses=torch.zeros(num_reference, 3, dtype=f64),
            reference_interval_s=torch.tensor(0.1, dtype=f64),
            reference_valid=torch.ones(num_reference, dtype=torch.bool),
            batch_size=[],
        )

    # ----------------------------------------------------------------------------------------------
    @property
    def num_scenes(self) -> int:
        return self.batch_size[0] if self.batch_dims else 1

    def ego_pose_global(self) -> torch.Tensor:
        """Current rear-axle pose, float64 ``[..., 3]``."""
        return self.ego_pose[..., -1, :]

    def validate(self) -> None:
        """Raise a ``ValueError`` naming the scene and field when array sizes disagree.

        Only meaningful on a single (unbatched) scene; call it on ``batch[i]`` for a batch.
        """
        if self.batch_dims != 0:
            for i in range(self.batch_size[0]):
                self[i].validate()
            return
        where = f"scene {self.token!r} (log {self.log_name!r})"
        sizes: dict[str, int] = {}
        for name, dims in VARIABLE_DIMS.items():
            value = getattr(self, name)
            for dim, group in dims:
                n = value.shape[dim]
                if sizes.setdefault(group, n) != n:
                    raise ValueError(
                        f"{where}: field {name!r} has {n} entries along axis {group}, other fields "
                        f"of that axis have {sizes[group]}; every {group}-field must share its size"
                    )
        for name, count in (("agent_tokens", sizes["A"]), ("polygon_tokens", sizes["Q"])):
            if len(getattr(self, name)) != count:
                raise ValueError(
                    f"{where}: {name!r} has {len(getattr(self, name))} entries, expected {count}"
                )
        fixed = {
            "ego_pose": (schema.NUM_EGO_HISTORY, 3),
            "ego_velocity_mps": (schema.NUM_EGO_HISTORY, 2),
            "ego_acceleration_mps2": (schema.NUM_EGO_HISTORY, 2),
            "expert_poses": (schema.NUM_POSES, 3),
            "camera_intrinsics": (3, 3),
            "camera_extrinsics": (4, 4),
        }
        for name, shape in fixed.items():
            if tuple(getattr(self, name).shape) != shape:
                raise ValueError(
                    f"{where}: field {name!r} has shape {tuple(getattr(self, name).shape)}, expected {shape}"
                )
        for name in ("agent_present", "agent_pose", "agent_velocity_mps", "light_red"):
            if getattr(self, name).shape[1] != schema.NUM_CONTEXT_FRAMES:
                raise ValueError(
                    f"{where}: field {name!r} has {getattr(self, name).shape[1]} frames, expected "
                    f"{schema.NUM_CONTEXT_FRAMES} (10 Hz, 0..5 s)"
                )
        if self.camera_image.shape[0] != self.camera_depth_m.shape[0]:
            raise ValueError(
                f"{where}: {self.camera_image.shape[0]} camera frames but "
                f"{self.camera_depth_m.shape[0]} depth maps"
            )
        max_vertices = int(self.polygon_num_vertices.max()) if self.polygon_num_vertices.numel() else 0
        if max_vertices > self.polygon_xy.shape[1]:
            raise ValueError(
                f"{where}: polygon_num_vertices exceeds the {self.polygon_xy.shape[1]} stored vertices"
            )
        bad = (self.light_polygon_index[self.light_valid] >= sizes["Q"]).any() if sizes["L"] else False
        if bool(bad):
            raise ValueError(f"{where}: a traffic light points past the {sizes['Q']} polygons")


# tensorclass replaces the class docstring with its signature: keep the docstring and add the field table
_DOC = Scene.__doc__
Scene = tensorclass(Scene)
Scene.__doc__ = f"{_DOC}\n    Fields (name, dtype and shape, meaning):\n\n" + "\n".join(
    f"        {line}" for line in field_table().splitlines()) + "\n"


def _pad_to(t: torch.Tensor, dims: Sequence[tuple[int, int]], value: float) -> torch.Tensor:
    """Pad ``t`` at the end of each ``(dim, size)``."""
    for dim, size in dims:
        missing = size - t.shape[dim]
        if missing > 0:
            shape = list(t.shape)
            shape[dim] = missing
            t = torch.cat([t, t.new_full(shape, value)], dim=dim)
    return t


def pad_scene(scene: Scene, sizes: dict[str, int]) -> Scene:
    """Pad one unbatched scene's variable axes (``A, Q, V, C, L, R``) up to ``sizes``."""
    if scene.batch_dims != 0:
        raise ValueError("pad_scene takes one scene (batch_size []); index the batch first")
    fields = {}
    for name, dims in VARIABLE_DIMS.items():
        value = getattr(scene, name)
        target = [(d, sizes[g]) for d, g in dims if g in sizes]
        fields[name] = _pad_to(value, target, PAD_VALUES.get(name, 0))
    out = scene.clone(recurse=False)
    for name, value in fields.items():
        setattr(out, name, value)
    if "A" in sizes:
        out.agent_tokens = list(scene.agent_tokens) + [""] * (sizes["A"] - len(scene.agent_tokens))
    if "Q" in sizes:
        out.polygon_tokens = list(scene.polygon_tokens) + [""] * (sizes["Q"] - len(scene.polygon_tokens))
    return out


def scene_sizes(scenes: Sequence[Scene]) -> dict[str, int]:
    """The largest size of each variable axis over ``scenes`` (unbatched)."""
    sizes: dict[str, int] = {}
    for s in scenes:
        for name, dims in VARIABLE_DIMS.items():
            value = getattr(s, name)
            for dim, group in dims:
                sizes[group] = max(sizes.get(group, 0), value.shape[dim])
    return sizes


def stack_scenes(scenes: Sequence[Scene], sizes: dict[str, int] | None = None) -> Scene:
    """Stack unbatched scenes into a batch ``[B]``, padding variable axes to ``sizes`` (default: the max)."""
    if len(scenes) == 0:
        raise ValueError("stack_scenes needs at least one scene")
    sizes = scene_sizes(scenes) if sizes is None else sizes
    return torch.stack([pad_scene(s, sizes) for s in scenes])
