"""Where an env's scenes come from: a `SceneDataset`, an in-memory `Scene` batch, or a dataset path.

Example:
    >>> import torch
    >>> from explorevla_rl.envs.source import as_scene_source
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> source = as_scene_source(stack_scenes([Scene.blank(token="a"), Scene.blank(token="b")]))
    >>> len(source), list(source.batch(torch.tensor([1, 1])).token)
    (2, ['b', 'b'])
    >>> as_scene_source("/nonexistent/scenes")
    Traceback (most recent call last):
    ...
    FileNotFoundError: no scene dataset at '/nonexistent/scenes': the path does not exist ...
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol, runtime_checkable

import torch

from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.scene import Scene


@runtime_checkable
class SceneSource(Protocol):
    """Anything with ``len()`` and ``batch(indices) -> Scene [B]`` (`SceneDataset` is one).

    Example:
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> class Blanks:
        ...     def __len__(self):
        ...         return 3
        ...     def batch(self, indices):
        ...         return stack_scenes([Scene.blank(token=f"scene_{int(i)}") for i in indices])
        >>> isinstance(Blanks(), SceneSource), isinstance([Scene.blank()], SceneSource)  # a list has no batch
        (True, False)
        >>> list(as_scene_source(Blanks()).batch([2, 0]).token)
        ['scene_2', 'scene_0']
    """

    def __len__(self) -> int: ...

    def batch(self, indices: list[int]) -> Scene: ...


class SceneBatchSource:
    """An in-memory `Scene` batch ``[B]`` (or one scene) served by index.

    Example:
        >>> from explorevla_rl.scenes.scene import Scene
        >>> len(SceneBatchSource(Scene.blank()))
        1
    """

    def __init__(self, scenes: Scene) -> None:
        if scenes.batch_dims == 0:
            scenes = scenes.unsqueeze(0)
        if scenes.batch_dims != 1:
            raise ValueError(f"a Scene batch for an env must have one batch dim [B], got batch_size "
                             f"{tuple(scenes.batch_size)}; reshape(-1) it first")
        self.scenes = scenes

    def __len__(self) -> int:
        return self.scenes.batch_size[0]

    def batch(self, indices: list[int] | torch.Tensor) -> Scene:
        idx = torch.as_tensor(indices, dtype=torch.int64, device=self.scenes.ego_pose.device)
        return self.scenes[idx]


def _open_dataset(path: Path, split: str | None) -> SceneSource:
    if not path.exists():
        raise FileNotFoundError(f"no scene dataset at {str(path)!r}: the path does not exist (make one with "
                                "`explorevla-rl scenes generate --out DIR` or pass a SceneDataset)")
    if not path.is_dir():
        raise NotADirectoryError(f"scene dataset path {str(path)!r} is a file; pass the dataset directory "
                                 "(the one holding index.json and logs/)")
    if not any(path.iterdir()):
        raise FileNotFoundError(f"scene dataset directory {str(path)!r} is empty: expected index.json and "
                                "logs/*.mcap (make one with `explorevla-rl scenes generate --out DIR`)")

    return SceneDataset(path, split=split)


def as_scene_source(scenes: object, *, split: str | None = None) -> SceneSource:
    """A `SceneSource` for ``scenes`` (`SceneDataset`, `Scene` batch or path); errors say what was wrong.

    ``split`` selects a split when ``scenes`` is a path.
    """
    if isinstance(scenes, Scene):
        source: SceneSource = SceneBatchSource(scenes)
        where = "the Scene batch"
    elif isinstance(scenes, str | Path):
        source = _open_dataset(Path(scenes), split)
        where = f"{str(scenes)!r}" + (f" (split {split!r})" if split else "")
    elif isinstance(scenes, SceneSource):
        source = scenes
        where = f"{type(scenes).__name__}"
    else:
        raise TypeError(f"scenes must be a SceneDataset, a Scene batch or a dataset path, got "
                        f"{type(scenes).__name__}")
    if len(source) == 0:
        raise ValueError(f"no scenes in {where}; generate or convert some first")
    return source
