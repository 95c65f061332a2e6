"""Omni-attention (Show-o's block rule) as an additive float mask that works for eager and SDPA attention.

Rule (spec/world_model.md section 1.2, ``create_attention_mask_lvg``): query q may attend key k if
``k <= q`` (causal) or if q and k lie in the same *full* block (an image block, the trajectory slot).
Padding keys are never attended, except that every row may attend to itself (no row is fully masked).
Because no position attends to a later block, the prefix ``[text | ego | frames]`` does not depend on
anything after it, so its keys and values can be computed once and shared by every candidate trajectory.

The mask is additive (0 = allowed, ``finfo(dtype).min`` = blocked): a boolean mask is silently wrong for
eager attention (it adds 0/1 to the scores).

Example:
    >>> from explorevla_rl.world_model.attention import Segment, SequenceLayout
    >>> layout = SequenceLayout((Segment("text", 2), Segment("image", 2, full=True), Segment("tail", 1)))
    >>> (layout.allowed() * 1).tolist()
    [[1, 0, 0, 0, 0], [1, 1, 0, 0, 0], [1, 1, 1, 1, 0], [1, 1, 1, 1, 0], [1, 1, 1, 1, 1]]
    >>> layout.additive_mask().shape
    torch.Size([1, 1, 5, 5])
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

__all__ = ["DrivingLayouts", "Segment", "SequenceLayout"]


@dataclass(frozen=True)
class Segment:
    """A run of ``length`` positions; ``full=True`` gives full attention inside it (an image block).

    Example:
        >>> SequenceLayout((Segment("text", 2), Segment("image", 3, full=True))).block_ids().tolist()
        [-1, -1, 1, 1, 1]
        >>> Segment("image", 0)
        Traceback (most recent call last):
        ...
        ValueError: Segment 'image' needs length > 0, got 0
    """

    name: str
    length: int
    full: bool = False

    def __post_init__(self) -> None:
        if self.length <= 0:
            raise ValueError(f"Segment {self.name!r} needs length > 0, got {self.length}")


@dataclass(frozen=True)
class SequenceLayout:
    """An ordered tuple of named segments (the fixed-length sequence of the unified model).

    Example:
        >>> layout = SequenceLayout((Segment("a", 3), Segment("b", 4, full=True)))
        >>> layout.length, layout.slice("b")
        (7, slice(3, 7, None))
    """

    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        names = [s.name for s in self.segments]
        if len(set(names)) != len(names):
            raise ValueError(f"SequenceLayout segment names must be unique, got {names}")

    @property
    def length(self) -> int:
        return sum(s.length for s in self.segments)

    def slice(self, name: str) -> slice:
        start = 0
        for s in self.segments:
            if s.name == name:
                return slice(start, start + s.length)
            start += s.length
        raise KeyError(f"no segment {name!r} in layout {[s.name for s in self.segments]}")

    def offset(self, name: str) -> int:
        return self.slice(name).start

    def block_ids(self, device: torch.device | None = None) -> torch.Tensor:
        """int64 [L]: the index of each position's full block, or -1 for causal positions."""
        ids = []
        for i, s in enumerate(self.segments):
            ids += [i if s.full else -1] * s.length
        return torch.tensor(ids, dtype=torch.int64, device=device)

    def allowed(
        self,
        *,
        key_padding: torch.Tensor | None = None,
        rows: slice | None = None,
        device: torch.device | None = None,
    ) -> torch.Tensor:
        """Boolean ``[Lq, L]`` (or ``[B, Lq, L]`` with padding): may row q attend to column k.

        ``key_padding`` bool [B, L] marks padding keys (True = pad); ``rows`` restricts the query rows
        (e.g. the suffix after a cached prefix).

        Shapes:
            -> [Lq, L] or [B, Lq, L]
        """
        L = self.length
        pos = torch.arange(L, device=device)
        ids = self.block_ids(device)
        rows = slice(0, L) if rows is None else rows
        q, k = pos[rows][:, None], pos[None, :]  # [Lq, 1], [1, L]
        qb, kb = ids[rows][:, None], ids[None, :]
        ok = (k <= q) | ((qb == kb) & (qb >= 0))  # [Lq, L]
        if key_padding is None:
            return ok
        if key_padding.shape[-1] != L:
            raise ValueError(f"key_padding has {key_padding.shape[-1]} columns, the layout has {L} positions")
        ok = ok[None] & ~key_padding[:, None, :].to(device=ok.device, dtype=torch.bool)  # [B, Lq, L]
        return ok | (q == k)[None]

    def additive_mask(
        self,
        *,
        key_padding: torch.Tensor | None = None,
        rows: slice | None = None,
        dtype: torch.dtype = torch.float32,
        device: torch.device | None = None,
    ) -> torch.Tensor:
        """Additive float mask ``[B or 1, 1, Lq, L]``: 0 where allowed, ``finfo(dtype).min`` where blocked."""
        ok = self.allowed(key_padding=key_padding, rows=rows, device=device)
        if ok.ndim == 2:
            ok = ok[None]
        mask = torch.zeros(ok.shape, dtype=dtype, device=ok.device)
        mask.masked_fill_(~ok, torch.finfo(dtype).min)
        return mask[:, None]  # [B, 1, Lq, L]


@dataclass(frozen=True)
class DrivingLayouts:
    """The three sequence layouts of a unified driving model, which share their prefix.

    * ``prefix``: ``[text | ego | frame_0 .. frame_{T}]`` (computed once per scene);
    * ``plan``: prefix + ``[trajectory]`` (the plan queries);
    * ``full``: prefix + ``[trajectory | future rgb | future depth]`` (or one joint future block).

    Example:
        >>> lay = DrivingLayouts.build(text_len=4, num_frames=2, tokens_per_frame=3, num_poses=8)
        >>> lay.prefix.length, lay.plan.length, lay.full.length
        (11, 19, 25)
    """

    prefix: SequenceLayout
    plan: SequenceLayout
    full: SequenceLayout

    @classmethod
    def build(
        cls,
        *,
        text_len: int,
        num_frames: int,
        tokens_per_frame: int,
        num_poses: int,
        joint_future_block: bool = False,
    ) -> DrivingLayouts:
        M = tokens_per_frame
        segments = [Segment("text", text_len), Segment("ego", 1)]
        segments += [Segment(f"frame{i}", M, full=True) for i in range(num_frames)]
        traj = Segment("trajectory", num_poses, full=True)
        future = (
            [Segment("future", 2 * M, full=True)]
            if joint_future_block
            else [Segment("future_rgb", M, full=True), Segment("future_depth", M, full=True)]
        )
        return cls(
            prefix=SequenceLayout(tuple(segments)),
            plan=SequenceLayout((*segments, traj)),
            full=SequenceLayout((*segments, traj, *future)),
        )
