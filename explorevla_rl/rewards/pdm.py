"""`PDMReward`: NAVSIM's PDM score (v1 PDMS or v2 EPDMS) of each row's trajectory, as a reward term.

Example:
    >>> from explorevla_rl.rewards.pdm import PDMReward
    >>> term = PDMReward("v1")
    >>> term.name, sorted(term.outputs())
    ('pdms', ['comfort', 'dac', 'ddc', 'ep', 'invalid', 'nc', 'pdms', 'ttc'])
"""

from __future__ import annotations

from typing import ClassVar

import torch
from tensordict import TensorDict, TensorDictBase

from explorevla_rl import schema
from explorevla_rl.rewards.base import RewardTerm, group_size_of
from explorevla_rl.rewards.scene_cache import PreparedSceneCache
from explorevla_rl.scenes.scene import Scene

#: sub-scores of each version that the scorer reports and this term passes through. v2's extended
#: comfort (EC) compares the plan with the previous frame's plan, which a one-step env never has: the
#: scorer reports it as NaN (unknown) and EPDMS is the score without EC, so EC is not passed through (a
#: NaN reward term would make the loop's non-finite guard skip every batch).
SUBSCORES: dict[str, tuple[str, ...]] = {
    "v1": ("nc", "dac", "ddc", "ep", "ttc", "comfort"),
    "v2": ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc"),
}


class PDMReward(RewardTerm):
    """The PDM score of every row (``explorevla_rl.scoring.PDMScorer``), rows of a group scored together.

    Rows of one group (adjacent rows sharing ``"group_id"``) share a scene, so the scorer sees
    ``scenes [B]`` and proposals ``[B, G, P, 3]``. Writes the score under ``name`` (``"pdms"`` for v1,
    ``"epdms"`` for v2), ``"invalid"`` (rows the scorer refused, e.g. non-finite poses: score 0) and,
    with ``subscores=True``, each sub-score under its NAVSIM name (``"nc"``, ``"dac"``, ...).
    ``num_workers`` scorer threads (or worker processes with ``parallel="processes"``, faster on CPU for
    batches of thousands of rows) score groups of scenes concurrently (`PDMScorer`).

    Bound to a scene source (`bind_source`, which `SceneReplayEnv` calls with its own), the term scores rows
    that carry ``"scene_index"`` from scenes prepared once (`PreparedSceneCache`, NAVSIM's metric cache):
    the same numbers, and a step pays only for its proposals.

    Shapes:
        td [N] ("action" [N, 8, 3]), scenes [N] -> entries [N] (float32; ``invalid`` bool)

    Example:
        >>> PDMReward("v2", subscores=False).outputs()
        {'epdms': torch.float32, 'invalid': torch.bool}
    """

    extra_outputs: ClassVar[dict[str, torch.dtype]] = {}

    def __init__(self, version: str = "v1", *, subscores: bool = True, human_filter: bool = False,
                 chunk_size: int = 4096, num_workers: int = 1, parallel: str = "threads",
                 interval_s: float = schema.POSE_INTERVAL_S, name: str | None = None) -> None:
        if version not in schema.SCORE_TERMS:
            raise ValueError(f"PDMReward version must be one of {sorted(schema.SCORE_TERMS)}, got "
                             f"{version!r}")
        # imported here: the scorer pulls in scipy.signal (seconds), which envs with other rewards skip
        from explorevla_rl.scoring.scorer import PDMScorer

        self.version = version
        self.name = name or schema.SCORE_TERMS[version]
        self.quality_entry = self.name  # the score is the reward's quality part
        self.interval_s = float(interval_s)
        self.subscores = SUBSCORES[version] if subscores else ()
        self.scorer = PDMScorer(version=version, human_filter=human_filter, chunk_size=chunk_size,
                                num_workers=num_workers, parallel=parallel)
        self.extra_outputs = {schema.INVALID_TERM: torch.bool, **{s: torch.float32 for s in self.subscores}}
        self.cache: PreparedSceneCache | None = None

    def bind_source(self, source: object) -> None:
        """Score rows of ``source``'s scenes (by their ``"scene_index"``) from scenes prepared once."""
        self.cache = PreparedSceneCache(self.scorer, source)

    def evaluate(self, td: TensorDictBase, scenes: Scene) -> TensorDict:
        action = td.get(schema.ACTION_KEY)  # [N, P, 3]
        n = action.shape[0]
        g = group_size_of(td)
        b = n // g
        device = scenes.ego_pose.device
        proposals = action.to(device=device, dtype=torch.float64)
        proposals = proposals.reshape(b, g, *action.shape[1:])  # [B, G, P, 3]
        if self.cache is not None and schema.SCENE_INDEX_KEY in td:
            index = td.get(schema.SCENE_INDEX_KEY).reshape(b, g)[:, 0]  # [B]: a group shares its scene
            out = self.cache.score(index, proposals, interval_s=self.interval_s)  # [B, G]
        else:
            out = self.scorer(scenes[::g], proposals, interval_s=self.interval_s)  # [B, G]
        result = TensorDict({self.name: out["score"].reshape(n).to(torch.float32),
                             schema.INVALID_TERM: out["invalid"].reshape(n).bool()}, batch_size=[n])
        for sub in self.subscores:
            result.set(sub, out[sub].reshape(n).to(torch.float32))
        return result.to(action.device)

    def __repr__(self) -> str:
        return f"PDMReward(version={self.version!r}, name={self.name!r})"
