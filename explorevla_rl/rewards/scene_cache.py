"""`PreparedSceneCache`: score proposals of a scene source from scenes prepared once (NAVSIM's metric cache).

A plain `PDMScorer` call builds each scene's metric context (agent boxes, map polygons with their edge
strips, centerline, lights) and scores its reference rows before it scores a single proposal. A training
run scores the same few hundred scenes again and again, so the cache prepares blocks of consecutive scenes
of its source once (`PDMScorer.prepare`) and scores each call's proposals against them: a step pays only
for its proposals, with the same numbers as a plain call.

Example:
    >>> import torch
    >>> from explorevla_rl.envs.source import as_scene_source
    >>> from explorevla_rl.scenes.scene import Scene, stack_scenes
    >>> from explorevla_rl.scoring.scorer import PDMScorer
    >>> source = as_scene_source(stack_scenes([Scene.blank(token=f"s{i}") for i in range(5)]))
    >>> scorer = PDMScorer("v1")
    >>> cache = PreparedSceneCache(scorer, source, block_size=2)
    >>> index = torch.tensor([4, 0, 3])                            # scenes of three blocks, any order
    >>> proposals = torch.zeros(3, 2, 8, 3, dtype=torch.float64)   # [B, G, P, 3]
    >>> proposals[..., 0] = torch.arange(1.0, 9.0)
    >>> cached = cache.score(index, proposals)
    >>> plain = scorer(source.batch(index.tolist()), proposals)
    >>> torch.equal(cached["score"], plain["score"]), cache.num_prepared  # blocks [0, 1], [2, 3], [4]
    (True, 5)
"""

from __future__ import annotations

from collections import OrderedDict
from typing import Any

import torch
from tensordict import TensorDict

__all__ = ["PreparedSceneCache"]


class PreparedSceneCache:
    """Blocks of ``block_size`` consecutive scenes of ``source``, prepared on first use and kept (LRU).

    Args:
        scorer: the `PDMScorer` that prepares and scores.
        source: anything with ``len()`` and ``batch(indices) -> Scene`` (a `SceneDataset`, a
            `explorevla_rl.envs.source.SceneSource`).
        block_size: scenes prepared together.
        max_blocks: blocks kept in memory (least recently used ones are dropped); ``None``: all.
        device: where blocks are prepared and scored (the proposals' device).

    Shapes:
        score(scene_index int64 [B], proposals [B, G, P, 3]) -> TensorDict [B, G] (the scorer's output)

    Example:
        >>> from explorevla_rl.envs.source import as_scene_source
        >>> from explorevla_rl.scenes.scene import Scene
        >>> from explorevla_rl.scoring.scorer import PDMScorer
        >>> cache = PreparedSceneCache(PDMScorer("v1"), as_scene_source(Scene.blank()), block_size=8)
        >>> cache.num_prepared, cache.block_size
        (0, 8)
    """

    def __init__(self, scorer: Any, source: Any, *, block_size: int = 256, max_blocks: int | None = 64,
                 device: torch.device | str | None = None) -> None:
        if block_size < 1:
            raise ValueError(f"block_size must be >= 1 scene, got {block_size}")
        if max_blocks is not None and max_blocks < 1:
            raise ValueError(f"max_blocks must be >= 1 or None, got {max_blocks}")
        self.scorer, self.source = scorer, source
        self.block_size, self.max_blocks = int(block_size), max_blocks
        self.device = None if device is None else torch.device(device)
        self._blocks: OrderedDict[int, Any] = OrderedDict()

    @property
    def num_prepared(self) -> int:
        """Scenes prepared and held now."""
        return sum(len(p) for p in self._blocks.values())

    def _block(self, block: int, device: torch.device) -> Any:
        prepared = self._blocks.get(block)
        if prepared is None or prepared.device != device:
            start = block * self.block_size
            stop = min(start + self.block_size, len(self.source))
            prepared = self.scorer.prepare(self.source.batch(list(range(start, stop))).to(device))
            self._blocks[block] = prepared
            while self.max_blocks is not None and len(self._blocks) > self.max_blocks:
                self._blocks.popitem(last=False)
        self._blocks.move_to_end(block)
        return prepared

    def score(self, scene_index: torch.Tensor, proposals: torch.Tensor, **kwargs: Any) -> TensorDict:
        """Score ``proposals [B, G, P, 3]`` of the source's scenes ``scene_index [B]`` (extra keyword
        arguments go to the scorer, e.g. ``interval_s``)."""
        index = torch.as_tensor(scene_index, dtype=torch.int64).reshape(-1).cpu()  # [B]
        if index.shape[0] != proposals.shape[0]:
            raise ValueError(f"scene_index has {index.shape[0]} entries for proposals of "
                             f"{proposals.shape[0]} scenes [B, G, P, 3]; pass one source index per scene")
        if index.numel() and (int(index.min()) < 0 or int(index.max()) >= len(self.source)):
            raise IndexError(f"scene_index {index.tolist()} is outside the source's {len(self.source)} "
                             "scenes")
        device = self.device or proposals.device
        blocks = index // self.block_size  # [B]
        parts, order = [], []
        for block in torch.unique(blocks).tolist():
            rows = torch.nonzero(blocks == block).flatten()  # [b]
            local = (index[rows] - block * self.block_size).to(device)
            parts.append(self.scorer(self._block(block, device), proposals[rows.to(proposals.device)],
                                     scene_index=local, **kwargs))
            order.append(rows)
        out = torch.cat(parts, dim=0) if len(parts) > 1 else parts[0]  # [B, G] in block order
        inverse = torch.argsort(torch.cat(order)).to(out.device)
        return out[inverse]
