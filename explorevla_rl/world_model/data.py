"""Scenes -> the tensors the world model trains on (in memory; the CPU-scale datasets are small).

`SceneArrays` holds what stage 1 needs from each scene: past+current frames, the future RGB and depth
frame (0.5 s ahead), the ego status vector, the command and the expert trajectory. `TokenizedScenes`
holds the same after the frozen tokenizer, so a training step touches only integer codes.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> from explorevla_rl.world_model.data import SceneArrays
    >>> batch = stack_scenes([Scene.blank(image_hw=(16, 16)), Scene.blank(image_hw=(16, 16))])
    >>> arrays = SceneArrays.from_scenes(batch)
    >>> arrays.image.shape, arrays.state.shape, len(arrays)
    (torch.Size([2, 2, 3, 16, 16]), torch.Size([2, 8]), 2)
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from pathlib import Path

import torch

from explorevla_rl import schema
from explorevla_rl.scenes.privileged import agent_features
from explorevla_rl.scenes.scene import Scene
from explorevla_rl.world_model.warp import warped_codes

__all__ = ["SceneArrays", "TokenizedScenes", "load_scene_arrays", "scene_state", "tokenize_arrays"]


def scene_state(scenes: Scene) -> torch.Tensor:
    """The ``("observation", "state")`` vector of each scene's current ego status. Shapes: -> [B, S]."""
    return schema.ego_state_features(
        scenes.ego_velocity_mps[..., -1, :], scenes.ego_acceleration_mps2[..., -1, :], scenes.command
    )


@dataclass
class SceneArrays:
    """Stage-1 inputs of N scenes.

    Shapes:
        image uint8 [N, T+1, 3, H, W]; depth_m [N, T+1, H, W]; future_image uint8 [N, 3, H, W];
        future_depth_m [N, H, W]; state [N, S]; command int64 [N]; expert float32 [N, P, 3];
        indices int64 [N] (rows in the source dataset); scene_type: list[str]; privileged_agents
        float32 [N, 5] (`explorevla_rl.scenes.privileged`: read only by a privileged model)

    Example:
        >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
        >>> batch = stack_scenes([Scene.blank(image_hw=(16, 16)) for _ in range(3)])
        >>> batch.command = torch.tensor([0, 2, 3])
        >>> part = SceneArrays.from_scenes(batch, torch.tensor([10, 11, 12])).select(torch.tensor([2, 0]))
        >>> part.indices.tolist(), part.command.tolist(), part.state[:, 4:].argmax(-1).tolist()
        ([12, 10], [3, 0], [3, 0])
    """

    image: torch.Tensor
    depth_m: torch.Tensor
    future_image: torch.Tensor
    future_depth_m: torch.Tensor
    state: torch.Tensor
    command: torch.Tensor
    expert: torch.Tensor
    indices: torch.Tensor
    scene_type: list[str]
    privileged_agents: torch.Tensor

    def __len__(self) -> int:
        return self.image.shape[0]

    @classmethod
    def from_scenes(cls, scenes: Scene, indices: torch.Tensor | None = None) -> SceneArrays:
        if scenes.batch_dims != 1:
            raise ValueError(
                "SceneArrays.from_scenes takes a batch of scenes (batch_size [B]); use stack_scenes"
            )
        if scenes.future_image.shape[1] < 1:
            raise ValueError(
                "scenes have no future frame (future_image [B, F, 3, H, W] with F = 0): the world "
                "model needs the frame 0.5 s ahead"
            )
        B = scenes.batch_size[0]
        scene_type = scenes.scene_type
        return cls(
            image=scenes.camera_image,
            depth_m=scenes.camera_depth_m.float(),
            future_image=scenes.future_image[:, 0],
            future_depth_m=scenes.future_depth_m[:, 0].float(),
            state=scene_state(scenes).float(),
            command=scenes.command.long(),
            expert=scenes.expert_poses.float(),
            indices=torch.arange(B) if indices is None else indices.long(),
            scene_type=list(scene_type) if not isinstance(scene_type, str) else [scene_type] * B,
            privileged_agents=agent_features(scenes),
        )

    def select(self, rows: torch.Tensor) -> SceneArrays:
        values = {}
        for f in fields(self):
            v = getattr(self, f.name)
            values[f.name] = [v[int(i)] for i in rows] if isinstance(v, list) else v[rows]
        return SceneArrays(**values)

    def latest_frames(self, num_frames: int) -> SceneArrays:
        """The same scenes with only their latest ``num_frames`` camera frames (what a model of
        ``ModelConfig.num_frames`` reads); a ``ValueError`` when the scenes hold fewer.

        Shapes:
            image [N, T+1, 3, H, W] -> [N, num_frames, 3, H, W]; depth_m likewise
        """
        have = self.image.shape[1]
        if num_frames < 1 or num_frames > have:
            raise ValueError(f"the scenes hold {have} camera frames each (T+1), {num_frames} were asked for: "
                             "generate scenes with more (`scenes generate --past-frames`, up to 3) or lower "
                             "ModelConfig.num_frames")
        if num_frames == have:
            return self
        return replace(self, image=self.image[:, -num_frames:], depth_m=self.depth_m[:, -num_frames:])


def load_scene_arrays(
    path: str | Path, *, split: str | None, chunk: int = 64, limit: int | None = None
) -> SceneArrays:
    """Read a scene dataset (``explorevla_rl.scenes.SceneDataset``) split into memory."""
    from explorevla_rl.scenes import SceneDataset

    ds = SceneDataset(path, split=split)
    n = len(ds) if limit is None else min(limit, len(ds))
    if n == 0:
        raise ValueError(f"scene dataset {path} has no scenes in split {split!r} (splits: {ds.splits})")
    parts = []
    for start in range(0, n, chunk):
        idx = list(range(start, min(start + chunk, n)))
        parts.append(SceneArrays.from_scenes(ds.batch(idx), torch.tensor(idx)))
    out = {}
    for f in fields(SceneArrays):
        vals = [getattr(p, f.name) for p in parts]
        out[f.name] = [x for v in vals for x in v] if isinstance(vals[0], list) else torch.cat(vals)
    return SceneArrays(**out)


@dataclass
class TokenizedScenes:
    """Integer codes of the frames (the tokenizer's output) plus the non-image inputs, and the current
    frame itself (what a model with ``ModelConfig.future_warp_camera`` warps for the future).

    ``warp_codes``: the codes of the current frame warped along the trajectory whose future ``future_rgb``
    holds (the expert's; a counterfactual's once stage 1 swaps it in), cached for a warping model so that a
    training step does not warp; ``None`` for a model without a warp camera.

    Shapes:
        frame_codes [N, T+1, M]; future_rgb [N, M]; future_depth [N, M]; state [N, S]; command [N];
        expert [N, P, 3]; current_image uint8 [N, 3, H, W]; warp_codes [N, M] or None

    Example:
        >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
        >>> from explorevla_rl.world_model.config import TokenizerConfig
        >>> from explorevla_rl.world_model.tokenizer import ImageTokenizer
        >>> tok = ImageTokenizer(TokenizerConfig(image_hw=(16, 32), downsample=8, codebook_size=16)).eval()
        >>> arrays = SceneArrays.from_scenes(stack_scenes([Scene.blank(image_hw=(16, 32))] * 3))
        >>> codes = tokenize_arrays(tok, arrays).select(torch.tensor([0, 2]))
        >>> len(codes), codes.frame_codes.shape, codes.future_depth.shape, int(codes.frame_codes.max()) < 16
        (2, torch.Size([2, 2, 8]), torch.Size([2, 8]), True)
    """

    frame_codes: torch.Tensor
    future_rgb: torch.Tensor
    future_depth: torch.Tensor
    state: torch.Tensor
    command: torch.Tensor
    expert: torch.Tensor
    current_image: torch.Tensor
    warp_codes: torch.Tensor | None = None

    def __len__(self) -> int:
        return self.frame_codes.shape[0]

    def select(self, rows: torch.Tensor) -> TokenizedScenes:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return TokenizedScenes(**{k: None if v is None else v[rows] for k, v in values.items()})

    def to(self, device: torch.device | str) -> TokenizedScenes:
        values = {f.name: getattr(self, f.name) for f in fields(self)}
        return TokenizedScenes(**{k: None if v is None else v.to(device) for k, v in values.items()})


@torch.no_grad()
def tokenize_arrays(tokenizer: torch.nn.Module, arrays: SceneArrays, *, chunk: int = 64,
                    privileged_agents: bool = False,
                    warp_camera: tuple[float, float, float] | None = None) -> TokenizedScenes:
    """Run the frozen tokenizer over every frame once. With ``privileged_agents`` the state is the ego
    status followed by the privileged agent features (the input of a ``ModelConfig.privileged_agents``
    model): ``[N, S + 5]``. With ``warp_camera`` (a model's ``future_warp_camera``) the current frames
    warped along the expert trajectories are tokenized too (``warp_codes``)."""
    device = next(tokenizer.parameters()).device
    frames, rgb, depth, warp = [], [], [], []
    for start in range(0, len(arrays), chunk):
        sl = slice(start, start + chunk)
        img = arrays.image[sl].to(device)
        n, t = img.shape[:2]
        frames.append(tokenizer.encode_rgb(img.flatten(0, 1)).view(n, t, -1).cpu())
        rgb.append(tokenizer.encode_rgb(arrays.future_image[sl].to(device)).cpu())
        depth.append(tokenizer.encode_depth(arrays.future_depth_m[sl].to(device)).cpu())
        if warp_camera is not None:
            expert = arrays.expert[sl, None].to(device)  # [n, 1, P, 3]
            warp.append(warped_codes(tokenizer, img[:, -1], expert, camera=warp_camera)[:, 0].cpu())
    return TokenizedScenes(
        frame_codes=torch.cat(frames),
        future_rgb=torch.cat(rgb),
        future_depth=torch.cat(depth),
        state=(schema.with_privileged_agents(arrays.state, arrays.privileged_agents)  # [N, S + 5]
               if privileged_agents else arrays.state.clone()),
        command=arrays.command.clone(),
        expert=arrays.expert.clone(),
        current_image=arrays.image[:, -1].clone(),
        warp_codes=torch.cat(warp) if warp_camera is not None else None,
    )
