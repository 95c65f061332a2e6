"""`PDMScorer`: NAVSIM's PDM score (v1.1 PDMS) and extended PDM score (v2.2 EPDMS), batched and stateless.

One call scores ``[B, G]`` proposals of ``B`` scenes. Per scene, the reference (PDM-Closed) trajectory is
simulated and scored once, and every candidate's ego progress is normalised pairwise against it, as the
benchmark does (one official call per proposal); a batch gives the same numbers as scoring each alone.

The per-scene rows (the reference and, with the v2 human filter, the logged human trajectory) and the
``B x G`` proposals are simulated and scored as one sequence of rows (`pipeline.py`), cut into spans of at
most ``chunk_size`` rows so memory stays bounded for any ``B x G``. With ``num_workers > 1``, groups of scenes
(or, for fewer scenes than workers, the spans) are scored concurrently, in threads or, with
``parallel="processes"``, in worker processes (faster on CPU). `PDMScorer` is the API and its checks; how the
rows run is `workers.ScoringEngine`'s (one process layer: see `workers.py`). Every metric is per row, so no
cut changes a discrete score; continuous values (simulated states, EP, the final score) may differ by
round-off, ~1e-16, where a vectorized CPU kernel rounds a row differently for another number of rows.

Scenes scored again and again can be prepared once (`PDMScorer.prepare` -> `PreparedScenes`, what NAVSIM
keeps in its metric cache): a call on prepared scenes simulates and scores only the proposals.

`explorevla-rl score-cases` checks every output against NAVSIM's own numbers on the parity cases.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scoring.scorer import PDMScorer
    >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
    >>> scenes = stack_scenes([scene])
    >>> out = PDMScorer("v1")(scenes, scene.expert_poses[None, None])  # the logged expert: [1, 1, 8, 3]
    >>> out["nc"].item(), out["dac"].item(), round(out["ep"].item(), 3), round(out["score"].item(), 3)
    (1.0, 1.0, 0.997, 0.999)
    >>> bad = PDMScorer("v1")(scenes, torch.full((1, 1, 8, 3), float("nan"), dtype=torch.float64))
    >>> bad["score"].item(), bad["invalid"].item(), bad["invalid_reason"].item()
    (0.0, True, 1)
"""

from __future__ import annotations

import uuid
from dataclasses import dataclass, field

import torch
from tensordict import TensorDict

from explorevla_rl import schema
from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.scoring import pipeline
from explorevla_rl.scoring.gc_pause import gc_paused
from explorevla_rl.scoring.pipeline import Setup
from explorevla_rl.scoring.validity import (
    InvalidReason,
    check_prev_proposals,
    check_proposals,
    prev_reasons,
    proposal_reasons,
    raise_invalid,
)
from explorevla_rl.scoring.workers import CALL_TIMEOUT_S, ScoringEngine

__all__ = ["V1_KEYS", "V2_KEYS", "InvalidReason", "PDMScorer", "PreparedScenes"]

V1_KEYS = schema.PDM_V1_KEYS  # the output columns, named in the schema
V2_KEYS = schema.PDM_V2_KEYS


@dataclass(eq=False)
class PreparedScenes:
    """Scenes prepared once for many `PDMScorer` calls (what NAVSIM keeps in its metric cache).

    Holds each scene's metric context (agent boxes, map polygons with their edge strips, centerline,
    lights), its initial and history states, and the scores of its per-scene rows: the reference
    trajectory's progress (and, with the v2 human filter, the human trajectory's metrics). Scoring proposals
    of prepared scenes simulates and scores only the proposals, with the same numbers as a plain call.
    Made by `PDMScorer.prepare`; index its scenes with ``scene_index`` in the call.

    Example:
        >>> import torch
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> from explorevla_rl.scenes.synthetic import generate_scene
        >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
        >>> scorer = PDMScorer("v1")
        >>> scenes = stack_scenes([scene])
        >>> prepared = scorer.prepare(scenes)
        >>> poses = torch.stack([scene.expert_poses, 0.5 * scene.expert_poses])[None]  # [1, 2, 8, 3]
        >>> len(prepared), torch.equal(scorer(prepared, poses)["score"], scorer(scenes, poses)["score"])
        (1, True)
    """

    version: str
    human_filter: bool
    per: dict
    reference: dict
    key: str = field(default_factory=lambda: uuid.uuid4().hex)

    def __len__(self) -> int:
        return int(self.per["s0"].shape[0])

    @property
    def device(self) -> torch.device:
        return self.per["s0"].device


class PDMScorer:
    """Score trajectories of a batch of scenes with NAVSIM's PDMS (``"v1"``) or EPDMS (``"v2"``).

    Args:
        version: ``"v1"`` (NAVSIM v1.1 PDMS) or ``"v2"`` (NAVSIM v2.2 EPDMS).
        human_filter: v2 only: a metric that the logged human trajectory scores 0 is set to 1 (v2.2 fix).
        strict: raise a ``ValueError`` naming the invalid rows instead of scoring them 0.
        chunk_size: rows (proposals and the per-scene reference rows) simulated and scored together
            (memory is bounded by it).
        num_workers: threads or processes scoring groups of scenes (or row spans) concurrently (1: the
            calling thread only); 2 uses both cores of a 2-core CPU: pair it with
            ``torch.set_num_threads(1)``. Results do not depend on it.
        parallel: ``"threads"`` (of this process) or ``"processes"`` (``num_workers - 1`` worker processes
            beside this one, started on first use, one core each: up to twice as fast on two cores for
            batches of thousands of rows; CPU only, `close` stops them).
        worker_timeout_s: with ``parallel="processes"``, seconds a worker process may take to answer its
            share of one call (``None``: no limit); past it the call raises `TimeoutError` and the processes
            are stopped (a stopped or stuck worker cannot hang a call).
        return_internals: also return ``states`` [B, G, 41, 11], ``ego_areas`` [B, G, 41, 3],
            ``progress_raw``, ``reference_progress_raw``, ``collision_time_idx``, ``ttc_time_idx``
            (inf = none), ``comfort_flags`` [B, G, 6] (v1) and ``prev_states`` (v2 with previous proposals).

    Call:
        ``scorer(scenes [B], proposals [B, G, P, 3], *, interval_s=0.5, prev_proposals=None,
        prev_interval_s=0.5)``, or ``scorer(prepared, proposals, scene_index=[B])`` on `PreparedScenes`
        (``scene_index``: which prepared scene each row of proposals belongs to; may be left out when all
        are scored in order); proposals are in the current rear-axle frame at ``t = interval_s * (1..P)``;
        ``prev_proposals [B, G, P', 3]`` (v2) are the previous frame's proposals relative to the ego pose
        0.5 s earlier (ego history index 2), for two-frame extended comfort; without them EC is NaN and
        EPDMS uses the /14 weights.

    Returns:
        TensorDict ``[B, G]`` of float64 sub-scores by name (see `V1_KEYS` / `V2_KEYS`; ``"score"`` is PDMS
        or EPDMS), ``"invalid"`` bool and ``"invalid_reason"`` int64 (`InvalidReason`).

    Example:
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> from explorevla_rl.scenes.synthetic import generate_scene
        >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
        >>> out = PDMScorer("v2", human_filter=True)(stack_scenes([scene]), scene.expert_poses[None, None])
        >>> round(out["epdms"].item(), 3), out["invalid"].item()
        (0.999, False)
        >>> PDMScorer("v1", num_workers=2, parallel="processes").parallel  # processes start on first use
        'processes'
    """

    def __init__(
        self,
        version: str = "v1",
        *,
        human_filter: bool = False,
        strict: bool = False,
        chunk_size: int = 4096,
        num_workers: int = 1,
        parallel: str = "threads",
        worker_timeout_s: float | None = CALL_TIMEOUT_S,
        return_internals: bool = False,
    ) -> None:
        if version not in ("v1", "v2"):
            raise ValueError(f"PDMScorer version must be 'v1' (PDMS) or 'v2' (EPDMS), got {version!r}")
        if human_filter and version != "v2":
            raise ValueError(
                "human_filter is part of NAVSIM v2 (EPDMS); use PDMScorer('v2', human_filter=True)"
            )
        self.version = version
        self.human_filter = bool(human_filter)
        self.strict = bool(strict)
        self.return_internals = bool(return_internals)
        # how the rows run (threads, worker processes, spans): `workers.ScoringEngine`, which checks its
        # arguments
        self._engine = ScoringEngine(
            Setup(self.version, self.human_filter, self.return_internals),
            chunk_size=chunk_size,
            num_workers=num_workers,
            parallel=parallel,
            timeout_s=worker_timeout_s,
        )

    @property
    def chunk_size(self) -> int:
        return self._engine.chunk_size

    @property
    def num_workers(self) -> int:
        return self._engine.num_workers

    @property
    def parallel(self) -> str:
        return self._engine.parallel

    @property
    def worker_timeout_s(self) -> float | None:
        return self._engine.timeout_s

    # ----------------------------------------------------------------------------------------------
    def __call__(
        self,
        scenes: Scene | PreparedScenes,
        proposals: torch.Tensor,
        *,
        scene_index: torch.Tensor | None = None,
        interval_s: float = 0.5,
        prev_proposals: torch.Tensor | None = None,
        prev_interval_s: float = 0.5,
    ) -> TensorDict:
        with gc_paused():
            return self._call(scenes, proposals, scene_index, interval_s, prev_proposals, prev_interval_s)

    def _call(
        self,
        scenes: Scene | PreparedScenes,
        proposals: torch.Tensor,
        scene_index: torch.Tensor | None,
        interval_s: float,
        prev_proposals: torch.Tensor | None,
        prev_interval_s: float,
    ) -> TensorDict:
        prepared = scenes if isinstance(scenes, PreparedScenes) else None
        if prepared is None:
            if scene_index is not None:
                raise ValueError(
                    "scene_index selects scenes of PreparedScenes (scorer.prepare(scenes)); "
                    "with a Scene batch, pass the selected scenes (scenes[index]) instead"
                )
            if scenes.batch_dims == 0:
                scenes = stack_scenes([scenes])
        check_proposals(proposals)
        B, G = proposals.shape[:2]
        device = proposals.device
        if prepared is None and scenes.batch_size[0] != B:
            raise ValueError(
                f"proposals cover {B} scenes but {scenes.batch_size[0]} scenes were given; "
                "proposals must be [B, G, P, 3] with B = len(scenes)"
            )
        if prepared is not None:
            scene_index = self._check_prepared(prepared, scene_index, B, device)
        check_prev_proposals(prev_proposals, B, G)
        if prepared is None and scenes.ego_pose.device != device:
            scenes = scenes.to(device)
        proposals = proposals.to(torch.float64)
        reason = proposal_reasons(proposals)  # [B, G]
        if prev_proposals is not None and self.version == "v2":  # v1 has no EC: it reads none of them
            reason = prev_reasons(prev_proposals.to(device), reason)
        if self.strict and bool((reason != InvalidReason.OK).any()):
            raise_invalid(reason)
        N = B * G
        if N == 0:
            empty = {k: proposals.new_zeros(0) for k in self._score_keys()}
            empty["invalid"] = torch.zeros(0, dtype=torch.bool, device=device)
            empty["invalid_reason"] = torch.zeros(0, dtype=torch.int64, device=device)
            return TensorDict(
                {k: v.reshape(B, G) for k, v in empty.items()}, batch_size=[B, G], device=device
            )
        if prepared is None:
            pipeline.check_route(scenes)
        if reason.ndim == 2 and proposals.shape[-1] == 3 and proposals.shape[-2] >= 1:
            flat = proposals.reshape(N, proposals.shape[-2], 3)
            flat = torch.where(
                (reason.reshape(N) == InvalidReason.OK)[:, None, None], flat, torch.zeros_like(flat)
            )
        else:
            flat = proposals.new_zeros(N, 1, 3)
        prev_flat = None
        if prev_proposals is not None:
            prev_flat = prev_proposals.to(device=device, dtype=torch.float64).reshape(N, -1, 3)
        times = (float(interval_s), float(prev_interval_s))
        if prepared is None:
            out = self._engine.run_scenes(scenes, flat, prev_flat, G, times)
        else:
            rows_scene = scene_index.repeat_interleave(G)  # [N]
            out = self._engine.run_prepared(
                prepared.key, prepared.per, prepared.reference, flat, prev_flat, rows_scene, times
            )
        sim_bad = out.pop("_sim_bad")
        reason = reason.reshape(N).clone()
        reason[(reason == InvalidReason.OK) & sim_bad] = InvalidReason.SIMULATION_FAILED
        if self.strict and bool((reason != InvalidReason.OK).any()):
            raise_invalid(reason.reshape(B, G))
        invalid = reason != InvalidReason.OK
        for k in self._score_keys():
            out[k] = torch.where(invalid, torch.zeros_like(out[k]), out[k])
        out["invalid"] = invalid
        out["invalid_reason"] = reason
        return TensorDict(
            {k: v.reshape(B, G, *v.shape[1:]) for k, v in out.items()}, batch_size=[B, G], device=device
        )

    def prepare(self, scenes: Scene) -> PreparedScenes:
        """Prepare ``scenes [B]`` once for many calls: `PreparedScenes` (metric context, initial states and
        the per-scene rows' scores), on the scenes' device. Score them with ``scorer(prepared, proposals
        [B', G, P, 3], scene_index=[B'])`` (``scene_index`` may be left out when ``B' = B``)."""
        with gc_paused():
            return self._prepare(scenes)

    def _prepare(self, scenes: Scene) -> PreparedScenes:
        if scenes.batch_dims == 0:
            scenes = stack_scenes([scenes])
        per, reference = self._engine.prepare(scenes)
        return PreparedScenes(self.version, self.human_filter, per, reference)

    def close(self) -> None:
        """Stop the worker processes of ``parallel="processes"`` (a later call starts new ones)."""
        self._engine.close()

    def _check_prepared(
        self, prepared: PreparedScenes, scene_index: torch.Tensor | None, B: int, device: torch.device
    ) -> torch.Tensor:
        """Check prepared scenes against this scorer and the proposals; the scene index ``[B]``."""
        if (prepared.version, prepared.human_filter) != (self.version, self.human_filter):
            raise ValueError(
                f"the scenes were prepared for PDMScorer({prepared.version!r}, human_filter="
                f"{prepared.human_filter}) but this scorer is PDMScorer({self.version!r}, human_filter="
                f"{self.human_filter}); prepare them with this scorer: scorer.prepare(scenes)"
            )
        if prepared.device != device:
            raise ValueError(
                f"the scenes were prepared on {prepared.device} but the proposals are on {device}; "
                "prepare scenes on the proposals' device: scorer.prepare(scenes.to(device))"
            )
        S = len(prepared)
        if scene_index is None:
            if B != S:
                raise ValueError(
                    f"proposals cover {B} scenes but {S} scenes were prepared; pass scene_index [B] "
                    "(int64, which prepared scene each row of proposals belongs to)"
                )
            return torch.arange(S, device=device)
        index = torch.as_tensor(scene_index, device=device)
        if index.shape != (B,) or index.dtype not in (torch.int32, torch.int64):
            raise ValueError(
                f"scene_index must be an integer tensor [B={B}] of prepared scene indices, got "
                f"{index.dtype} {tuple(index.shape)}"
            )
        if B and (int(index.min()) < 0 or int(index.max()) >= S):
            raise ValueError(
                f"scene_index must be in [0, {S}) (the number of prepared scenes), got values "
                f"{int(index.min())}..{int(index.max())}"
            )
        return index.to(torch.int64)

    def _score_keys(self) -> tuple[str, ...]:
        return V1_KEYS if self.version == "v1" else V2_KEYS
