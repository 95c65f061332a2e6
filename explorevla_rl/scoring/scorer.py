"""`PDMScorer`: NAVSIM's PDM score (v1.1 PDMS) and extended PDM score (v2.2 EPDMS), batched and stateless.

One call scores ``[B, G]`` proposals of ``B`` scenes. Per scene, the reference (PDM-Closed) trajectory is
simulated and scored once, and every candidate's ego progress is normalised pairwise against it, as the
benchmark does (one official call per proposal); a batch gives the same numbers as scoring each alone.

The per-scene rows (the reference and, with the v2 human filter, the logged human trajectory) and the
``B x G`` proposals are simulated and scored as one sequence of rows, cut into spans of at most
``chunk_size`` rows so memory stays bounded for any ``B x G``. With ``num_workers > 1``, groups of scenes
(or, for fewer scenes than workers, the spans) are scored concurrently, in threads or, with
``parallel="processes"``, in worker processes (`workers.py`; faster on CPU). Every metric is per row, so no
cut changes a discrete score; continuous values (simulated states, EP, the final score) may differ by
round-off, ~1e-16, where a vectorized CPU kernel rounds a row differently for another number of rows.

Scenes scored again and again can be prepared once (`PDMScorer.prepare` -> `PreparedScenes`, what NAVSIM
keeps in its metric cache): a call on prepared scenes simulates and scores only the proposals.

Example:
    >>> import os, torch
    >>> from explorevla_rl.scenes.reference import load_cases, case_to_scene
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scoring.scorer import PDMScorer
    >>> case = next(load_cases(os.path.join("tests", "assets", "pdm_cases_public.jsonl.gz")))
    >>> scenes = stack_scenes([case_to_scene(case)])
    >>> poses = torch.tensor([case["proposals"][0]["poses"]], dtype=torch.float64)[None]  # [1, 1, 8, 3]
    >>> out = PDMScorer("v1")(scenes, poses)
    >>> round(out["score"].item(), 6) == round(case["proposals"][0]["v1"]["score"], 6)
    True
    >>> bad = PDMScorer("v1")(scenes, torch.full((1, 1, 8, 3), float("nan"), dtype=torch.float64))
    >>> bad["score"].item(), bad["invalid"].item(), bad["invalid_reason"].item()
    (0.0, True, 1)
"""

from __future__ import annotations

import itertools
import math
import multiprocessing
import uuid
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from enum import IntEnum
from typing import NamedTuple

import torch
from tensordict import TensorDict

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.scoring import comfort as comfort_fn
from explorevla_rl.scoring import geometry
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.simulation import initial_state, simulate
from explorevla_rl.scoring.trajectory import resample_grouped
from explorevla_rl.scoring.workers import ScoringProcesses, scene_fields, to_wire

__all__ = ["V1_KEYS", "V2_KEYS", "InvalidReason", "PDMScorer", "PreparedScenes"]

V1_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "comfort": 2.0}  # v1.1 PDMScorerConfig (driving direction weight 0)
V2_WEIGHTS = {"ep": 5.0, "ttc": 5.0, "lk": 2.0, "hc": 2.0}  # v2.2 pdm_scorer.yaml
EC_WEIGHT = 2.0
V1_KEYS = ("nc", "dac", "ddc", "ep", "ttc", "comfort", "score")
V2_KEYS = (
    "nc",
    "dac",
    "ddc",
    "tlc",
    "ep",
    "ttc",
    "lk",
    "hc",
    "ec",
    "multiplicative_metrics_prod",
    "pdm_score_without_ec",
    "epdms",
    "score",
)
#: metrics the v2 human filter may override (EC never)
FILTERED = ("nc", "dac", "ddc", "tlc", "ep", "ttc", "lk", "hc")
EC_MAX_GAP_S = 0.55  # one-stage adjacency (run_pdm_score_one_stage.infer_start_adjacent_mapping)
#: how ``num_workers > 1`` run: threads of this process, or worker processes (CPU; `workers.py`)
PARALLEL = ("threads", "processes")
#: fewest rows per concurrent span worth a thread (below it, one span is faster)
MIN_ROWS_PER_WORKER = 1024


class InvalidReason(IntEnum):
    """Why a proposal was not scored (its score is 0)."""

    OK = 0
    NON_FINITE = 1  # NaN or inf in the poses
    WRONG_SHAPE = 2  # poses not [P >= 1, 3]
    SIMULATION_FAILED = 3  # the tracker produced non-finite states


class _Rows(NamedTuple):
    """The proposals of one call as rows: poses [N, P, 3], prev [N, P', 3] or None, scene_index [N]."""

    poses: torch.Tensor
    prev: torch.Tensor | None
    scene_index: torch.Tensor
    interval_s: float
    prev_interval_s: float


@dataclass(eq=False)
class PreparedScenes:
    """Scenes prepared once for many `PDMScorer` calls (what NAVSIM keeps in its metric cache).

    Holds each scene's metric context (agent boxes, map polygons with their edge strips, centerline,
    lights), its initial and history states, and the scores of its per-scene rows: the reference
    trajectory's progress (and, with the v2 human filter, the human trajectory's metrics). Scoring proposals
    of prepared scenes simulates and scores only the proposals, with the same numbers as a plain call.
    Made by `PDMScorer.prepare`; index its scenes with ``scene_index`` in the call.

    Example:
        >>> import os, torch
        >>> from explorevla_rl.scenes.reference import load_cases, case_to_scene
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> case = next(load_cases(os.path.join("tests", "assets", "pdm_cases_public.jsonl.gz")))
        >>> scorer = PDMScorer("v1")
        >>> scenes = stack_scenes([case_to_scene(case)])
        >>> prepared = scorer.prepare(scenes)
        >>> poses = torch.tensor([[p["poses"] for p in case["proposals"]]], dtype=torch.float64)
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


def _cat(parts: list[torch.Tensor]) -> torch.Tensor:
    """``torch.cat`` that returns a single part as is (no copy)."""
    return parts[0] if len(parts) == 1 else torch.cat(parts)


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
        >>> PDMScorer("v2", human_filter=True).version
        'v2'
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
        return_internals: bool = False,
    ) -> None:
        if version not in ("v1", "v2"):
            raise ValueError(f"PDMScorer version must be 'v1' (PDMS) or 'v2' (EPDMS), got {version!r}")
        if human_filter and version != "v2":
            raise ValueError(
                "human_filter is part of NAVSIM v2 (EPDMS); use PDMScorer('v2', human_filter=True)"
            )
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be a positive number of proposals, got {chunk_size}")
        if int(num_workers) < 1:
            raise ValueError(f"num_workers must be a positive number of threads, got {num_workers}")
        if parallel not in PARALLEL:
            raise ValueError(f"parallel must be one of {PARALLEL}, got {parallel!r}")
        self.version = version
        self.human_filter = bool(human_filter)
        self.strict = bool(strict)
        self.chunk_size = int(chunk_size)
        self.num_workers = int(num_workers)
        self.parallel = parallel
        self.return_internals = bool(return_internals)
        self._pool: ScoringProcesses | None = None
        self._warned_daemon = False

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
        prepared = scenes if isinstance(scenes, PreparedScenes) else None
        if prepared is None:
            if scene_index is not None:
                raise ValueError(
                    "scene_index selects scenes of PreparedScenes (scorer.prepare(scenes)); "
                    "with a Scene batch, pass the selected scenes (scenes[index]) instead"
                )
            if scenes.batch_dims == 0:
                scenes = stack_scenes([scenes])
        if not isinstance(proposals, torch.Tensor) or proposals.ndim != 4:
            shape = (
                tuple(proposals.shape) if isinstance(proposals, torch.Tensor) else type(proposals).__name__
            )
            raise ValueError(f"proposals must be a tensor [B, G, P, 3] (rear-axle frame), got {shape}")
        B, G = proposals.shape[:2]
        device = proposals.device
        if prepared is None and scenes.batch_size[0] != B:
            raise ValueError(
                f"proposals cover {B} scenes but {scenes.batch_size[0]} scenes were given; "
                "proposals must be [B, G, P, 3] with B = len(scenes)"
            )
        if prepared is not None:
            scene_index = self._check_prepared(prepared, scene_index, B, device)
        if prev_proposals is not None and tuple(prev_proposals.shape[:2]) != (B, G):
            raise ValueError(
                f"prev_proposals must be [B={B}, G={G}, P, 3], got {tuple(prev_proposals.shape)}"
            )
        if prepared is None and scenes.ego_pose.device != device:
            scenes = scenes.to(device)
        proposals = proposals.to(torch.float64)
        reason = self._check(proposals)  # [B, G]
        if self.strict and bool((reason != InvalidReason.OK).any()):
            self._raise(reason)
        N = B * G
        if N == 0:
            empty = {k: proposals.new_zeros(0) for k in self._score_keys()}
            empty["invalid"] = torch.zeros(0, dtype=torch.bool, device=device)
            empty["invalid_reason"] = torch.zeros(0, dtype=torch.int64, device=device)
            return TensorDict(
                {k: v.reshape(B, G) for k, v in empty.items()}, batch_size=[B, G], device=device
            )
        if prepared is None:
            self._check_route(scenes)
        if reason.ndim == 2 and proposals.shape[-1] == 3 and proposals.shape[-2] >= 1:
            flat = proposals.reshape(N, proposals.shape[-2], 3)
            flat = torch.where(
                (reason.reshape(N) == InvalidReason.OK)[:, None, None], flat, torch.zeros_like(flat)
            )
        else:
            flat = proposals.new_zeros(N, 1, 3)
        prev_flat = None
        if prev_proposals is not None and prev_proposals.shape[-1] == 3 and prev_proposals.ndim == 4:
            prev_flat = prev_proposals.to(device=device, dtype=torch.float64).reshape(N, -1, 3)
        times = (float(interval_s), float(prev_interval_s))
        if prepared is None:
            out = self._run_scenes(scenes, flat, prev_flat, G, times)
        else:
            out = self._run_prepared(prepared, flat, prev_flat, scene_index.repeat_interleave(G), times)
        sim_bad = out.pop("_sim_bad")
        reason = reason.reshape(N).clone()
        reason[(reason == InvalidReason.OK) & sim_bad] = InvalidReason.SIMULATION_FAILED
        if self.strict and bool((reason != InvalidReason.OK).any()):
            self._raise(reason.reshape(B, G))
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
        if scenes.batch_dims == 0:
            scenes = stack_scenes([scenes])
        self._check_route(scenes)
        per = self._prepare(scenes)
        extra, extra_index = self._extra_rows(per)
        rows = _Rows(extra.new_zeros(0, 1, 3), None, extra_index[:0], 0.5, 0.5)
        every, _ = self._score_spans(rows, per, extra, extra_index, 1)
        reference = self._reference_terms(every, scenes.batch_size[0])
        del per["extra"]
        return PreparedScenes(self.version, self.human_filter, per, reference)

    def close(self) -> None:
        """Stop the worker processes of ``parallel="processes"`` (a later call starts new ones)."""
        if self._pool is not None:
            self._pool.close()
            self._pool = None

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_pool"] = None  # processes stay with their owner
        return state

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

    def _processes(self, device: torch.device) -> ScoringProcesses | None:
        """The worker processes of ``parallel="processes"`` on CPU (started on first use), else None (also
        in a daemonic process, which may not start processes: it then scores alone, with a warning)."""
        if self.parallel != "processes" or self.num_workers < 2 or device.type != "cpu":
            return None
        if multiprocessing.current_process().daemon:
            if not self._warned_daemon:
                warnings.warn(
                    f"PDMScorer(parallel='processes') runs in a daemonic process "
                    f"({multiprocessing.current_process().name}, e.g. a DataLoader or collector worker), "
                    "which cannot start worker processes: scoring in this process (use parallel='threads' "
                    "here)",
                    RuntimeWarning,
                    stacklevel=3,
                )
                self._warned_daemon = True
            return None
        if self._pool is None:
            self._pool = ScoringProcesses(self.num_workers - 1)
        return self._pool

    def _config(self) -> tuple:
        """What a worker process needs to build an equal scorer (one that scores in its own thread)."""
        return (
            ("version", self.version),
            ("human_filter", self.human_filter),
            ("chunk_size", self.chunk_size),
            ("return_internals", self.return_internals),
        )

    def _in_processes(self, pool: ScoringProcesses, requests: list, local) -> list[dict]:
        """Send ``requests`` ``[(kind, payload)]`` to workers 0.., run ``local()`` here meanwhile; every
        answer (``local``'s first) once all came back. A failure is raised after every worker answered."""
        config = self._config()
        sent = 0
        try:
            for worker, (kind, payload) in enumerate(requests):
                pool.send(worker, kind, config, payload)
                sent += 1
            threads = torch.get_num_threads()
            torch.set_num_threads(1)  # this process scores one share, as each worker: one core each
            try:
                parts = [local()]
            finally:
                torch.set_num_threads(threads)
        finally:
            answers, error = [], None
            for worker in range(sent):
                try:
                    answers.append(pool.receive(worker))
                except RuntimeError as exc:  # every answer is read before raising (no stale answers)
                    error = error or exc
            if error is not None:
                self.close()
                raise error
        return parts + answers

    def _run_scenes(self, scenes: Scene, flat: torch.Tensor, prev_flat, G: int, times) -> dict:
        """Score ``B`` scenes' ``[B * G]`` rows: in one group, or in groups of whole scenes (context build
        included) in threads or processes."""
        groups = self._scene_groups(scenes.batch_size[0], G)
        if len(groups) == 1:  # one group of scenes; its row spans may still run concurrently
            workers = 1 if self.parallel == "processes" else self.num_workers
            return self._score_scenes(scenes, flat, prev_flat, G, *times, workers)

        def rows(group: tuple[int, int]) -> tuple:
            lo, hi = group[0] * G, group[1] * G
            return flat[lo:hi], None if prev_flat is None else prev_flat[lo:hi]

        pool = self._processes(flat.device)
        if pool is not None:
            requests = [
                ("scenes", (scene_fields(scenes, *g), to_wire(rows(g)), G, *times)) for g in groups[1:]
            ]
            first = groups[0]
            parts = self._in_processes(
                pool,
                requests,
                lambda: self._score_scenes(scenes[first[0] : first[1]], *rows(first), G, *times, 1),
            )
        else:

            def run(group: tuple[int, int]) -> dict:
                return self._score_scenes(scenes[group[0] : group[1]], *rows(group), G, *times, 1)

            with ThreadPoolExecutor(max_workers=len(groups)) as pool_:
                parts = list(pool_.map(run, groups))
        return {k: torch.cat([part[k] for part in parts]) for k in parts[0]}

    def _run_prepared(
        self, prepared: PreparedScenes, flat: torch.Tensor, prev_flat, scene_index: torch.Tensor, times
    ) -> dict:
        """Score ``[n]`` proposal rows of prepared scenes: in spans (threads), or in equal shares of rows
        in processes."""
        pool = self._processes(flat.device)
        n = flat.shape[0]
        shares = self.num_workers if n >= self.num_workers * MIN_ROWS_PER_WORKER else 1
        if pool is None or shares < 2:
            workers = 1 if pool is not None else self.num_workers
            return self._score_prepared(prepared, flat, prev_flat, scene_index, *times, workers)
        edges = [n * j // shares for j in range(shares + 1)]
        spans = list(itertools.pairwise(edges))
        config = self._config()
        for worker in range(len(spans) - 1):
            pool.keep(worker, config, prepared)

        def cut(x, lo, hi):
            return None if x is None else x[lo:hi].clone()

        requests = [
            (
                "prepared",
                (prepared.key, to_wire((flat[lo:hi], cut(prev_flat, lo, hi), scene_index[lo:hi])), *times),
            )
            for lo, hi in spans[1:]
        ]
        lo0, hi0 = spans[0]
        parts = self._in_processes(
            pool,
            requests,
            lambda: self._score_prepared(
                prepared, flat[lo0:hi0], cut(prev_flat, lo0, hi0), scene_index[lo0:hi0], *times, 1
            ),
        )
        return {k: torch.cat([part[k] for part in parts]) for k in parts[0]}

    def _score_keys(self) -> tuple[str, ...]:
        return V1_KEYS if self.version == "v1" else V2_KEYS

    @staticmethod
    def _check(proposals: torch.Tensor) -> torch.Tensor:
        B, G = proposals.shape[:2]
        reason = torch.zeros(B, G, dtype=torch.int64, device=proposals.device)
        if proposals.shape[-1] != 3 or proposals.shape[-2] < 1:
            return reason.fill_(int(InvalidReason.WRONG_SHAPE))
        finite = torch.isfinite(proposals).flatten(2).all(-1)
        return torch.where(finite, reason, torch.full_like(reason, int(InvalidReason.NON_FINITE)))

    @staticmethod
    def _check_route(scenes: Scene) -> None:
        """Every scene needs a route centerline (EP, DDC and LK are measured along it)."""
        valid = scenes.centerline_valid  # [B, C]
        has_route = valid.any(-1) if valid.shape[-1] > 0 else valid.new_zeros(valid.shape[:-1])
        if bool(has_route.all()):
            return
        missing = (~has_route).nonzero().flatten().tolist()
        tokens = list(scenes.token) if isinstance(scenes.token, (list, tuple)) else [scenes.token]
        shown = ", ".join(f"{b} ({tokens[b]!r})" for b in missing[:10])
        more = f" and {len(missing) - 10} more" if len(missing) > 10 else ""
        raise ValueError(
            f"{len(missing)} scene(s) have no route centerline (centerline_valid has no True entry): "
            f"scene {shown}{more}. PDMS needs one for ego progress, driving direction and lane keeping: "
            "convert the scenes with a map, or use a reward without PDMS"
        )

    @staticmethod
    def _raise(reason: torch.Tensor) -> None:
        bad = (reason != InvalidReason.OK).nonzero().tolist()
        shown = ", ".join(
            f"(scene {b}, proposal {g}): {InvalidReason(int(reason[b, g])).name}" for b, g in bad[:10]
        )
        more = f" and {len(bad) - 10} more" if len(bad) > 10 else ""
        raise ValueError(
            f"{len(bad)} invalid proposal(s): {shown}{more}. Proposals must be finite [B, G, P, 3] "
            "poses (x, y, heading) in the rear-axle frame; use strict=False to score them 0"
        )

    def _prepare(self, scenes: Scene, *, summarise: bool = True) -> dict:
        """Everything per scene: metric context, initial states, history, and the resampled per-scene rows
        (``extra``: the reference, then the human with the v2 filter) scored with the proposals.
        ``summarise=False``: a context for this call only (`metrics.build_context`)."""
        ctx = M.build_context(scenes, version=self.version, summarise=summarise)
        B = scenes.batch_size[0]
        cur = -1
        s0 = initial_state(
            scenes.ego_pose[:, cur],
            scenes.ego_velocity_mps[:, cur],
            scenes.ego_acceleration_mps2[:, cur],
            scenes.ego_steering_rad[:, cur],
        )  # [B, 11]
        t0 = scenes.ego_time_us[:, cur]
        ref_count = scenes.reference_valid.sum(-1)
        ref = resample_grouped(
            scenes.reference_poses,
            scenes.ego_pose[:, cur],
            scenes.reference_interval_s.to(torch.float64),
            t0,
            ref_count,
        )
        # every row starts at its scene's initial state: project that box centre once per scene
        local0 = s0[:, None, :].clone()  # [B, 1, 11], x, y in the scene frame (as the rows' states)
        local0[..., :2] -= ctx.origin[:, None, :]
        center0, _ = M.center_steps(local0)  # [B, 1, 2]
        ctx.start_progress_m = M.progress_start(center0, ctx)  # [B]
        per = {"ctx": ctx, "s0": s0, "t0": t0, "extra": [ref]}  # extra: per-scene rows [B, 41, 3] each
        if self.version == "v2":
            # a scene without an increasing ego history has no past trajectory: HC = 1 (as NAVSIM with None)
            times = scenes.ego_time_us
            has_history = (times[:, 1:] > times[:, :-1]).all(-1)
            grid = times[:, -1:] + torch.tensor([-1_500_000, -1_000_000, -500_000, 0], device=times.device)
            times = torch.where(has_history[:, None], times, grid)
            hist, hist_valid = comfort_fn.history_states(
                times, scenes.ego_pose, scenes.ego_velocity_mps, scenes.ego_acceleration_mps2
            )
            per["history"], per["history_valid"], per["has_history"] = hist, hist_valid, has_history
            prev = 2  # the previous frame starts 0.5 s earlier (ego history index 2)
            per["prev_s0"] = initial_state(
                scenes.ego_pose[:, prev],
                scenes.ego_velocity_mps[:, prev],
                scenes.ego_acceleration_mps2[:, prev],
                scenes.ego_steering_rad[:, prev],
            )
            per["prev_pose"] = scenes.ego_pose[:, prev]
            per["prev_t"] = scenes.ego_time_us[:, prev]
            gap_s = (t0 - per["prev_t"]).to(torch.float64) * 1e-6
            per["ec_overlap"] = torch.round(gap_s / M.DT_S).to(torch.int64)
            per["ec_ok"] = (gap_s > 0) & (gap_s < EC_MAX_GAP_S)
            if self.human_filter:
                eight = torch.full_like(t0, scenes.expert_poses.shape[-2])
                human = resample_grouped(
                    scenes.expert_poses,
                    scenes.ego_pose[:, cur],
                    torch.full((B,), 0.5, dtype=torch.float64, device=s0.device),
                    t0,
                    eight,
                )
                per["extra"].append(human)
                per["has_expert"] = scenes.has_expert
        return per

    def _metrics(self, local: torch.Tensor, scene_index: torch.Tensor, ctx: M.MetricContext) -> dict:
        """Map- and agent-based sub-metrics of ``local [n, 41, 11]`` states (x, y relative to the scene
        origin; no EP, no comfort)."""
        ego = geometry.ego_obb(local[..., :3])  # fields [n, 41]: every metric's ego boxes
        areas, center_inter, rear_inter = M.ego_areas(local, scene_index, ctx, ego=ego)
        contacts = M.ego_contacts(ego, scene_index, ctx)  # shared by NC and TTC (its unmoved boxes)
        nc, coll_idx = M.no_at_fault_collision(local, areas, scene_index, ctx, ego=ego, contacts=contacts)
        dac = M.drivable_area(areas)
        center, step = M.center_steps(local, ego=ego)
        oncoming = areas[..., M.EgoAreaIndex.ONCOMING_TRAFFIC]
        ttc, ttc_idx = M.time_to_collision(
            local, areas, rear_inter, scene_index, ctx, ego=ego, contacts=contacts
        )
        out = {
            "nc": nc,
            "dac": dac,
            "ttc": ttc,
            "collision_time_idx": coll_idx,
            "ttc_time_idx": ttc_idx,
            "progress_raw": M.progress_raw(center, scene_index, ctx),
            "ego_areas": areas,
        }
        if self.version == "v1":
            out["ddc"] = M.driving_direction(step, oncoming)
            out["_mult"] = nc * dac
        else:
            out["ddc"] = M.driving_direction(step, oncoming & ~center_inter)
            out["tlc"] = M.traffic_light_compliance(local, scene_index, ctx, ego=ego)
            out["lk"] = M.lane_keeping(M.lane_keeping_far(center, scene_index, ctx), center_inter)
            out["hc"] = torch.ones_like(nc)
            out["ep"] = torch.ones_like(nc)
            out["_mult"] = nc * dac * out["ddc"] * out["tlc"]
        return out

    def _scene_groups(self, num_scenes: int, per_scene: int) -> list[tuple[int, int]]:
        """``[lo, hi)`` scene ranges scored in concurrent threads: ``num_workers`` near-equal groups when
        there are enough scenes and rows (at least `MIN_ROWS_PER_WORKER` proposals each), else one."""
        workers = min(self.num_workers, num_scenes)
        if workers < 2 or num_scenes * per_scene < workers * MIN_ROWS_PER_WORKER:
            return [(0, num_scenes)]
        edges = [num_scenes * j // workers for j in range(workers + 1)]
        return list(itertools.pairwise(edges))

    def _score_scenes(
        self,
        scenes: Scene,
        flat: torch.Tensor,
        prev_flat: torch.Tensor | None,
        per_scene: int,
        interval_s: float,
        prev_interval_s: float,
        workers: int,
    ) -> dict:
        """Prepare, simulate and score ``b`` scenes with ``per_scene`` proposals each (rows scene-major);
        the per-scene rows (reference, human) are scored in the same spans as the proposals.

        Shapes:
            flat [b * per_scene, P, 3], prev_flat [b * per_scene, P', 3] or None -> columns [b * per_scene]
        """
        # one context for every span of this call: strip summaries only where the spans look
        per = self._prepare(scenes, summarise=False)
        b = scenes.batch_size[0]
        scene_index = torch.arange(b, device=flat.device).repeat_interleave(per_scene)
        rows = _Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
        extra, extra_index = self._extra_rows(per)
        every, props = self._score_spans(rows, per, extra, extra_index, workers)
        E = extra.shape[0]
        reference = self._reference_terms({k: v[:E] for k, v in every.items()}, b)
        return self._finish({k: v[E:] for k, v in every.items()}, props, per, reference, scene_index)

    def _score_prepared(
        self,
        prepared: PreparedScenes,
        flat: torch.Tensor,
        prev_flat: torch.Tensor | None,
        scene_index: torch.Tensor,
        interval_s: float,
        prev_interval_s: float,
        workers: int,
    ) -> dict:
        """Simulate and score proposal rows of prepared scenes (their reference rows are already scored).

        Shapes:
            flat [n, P, 3], prev_flat [n, P', 3] or None, scene_index int64 [n] -> columns [n]
        """
        rows = _Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
        none = flat.new_zeros(0, M.NUM_STATES, 3)
        every, props = self._score_spans(rows, prepared.per, none, scene_index[:0], workers)
        return self._finish(every, props, prepared.per, prepared.reference, scene_index)

    @staticmethod
    def _extra_rows(per: dict) -> tuple[torch.Tensor, torch.Tensor]:
        """The per-scene rows ``[E, 41, 3]`` (global poses: the reference, then the human with the v2
        filter) and their scene indices ``[E]``."""
        extra = _cat(per["extra"])
        B = per["s0"].shape[0]
        return extra, torch.arange(B, device=extra.device).repeat(len(per["extra"]))

    def _reference_terms(self, every: dict, num_scenes: int) -> dict:
        """What proposals read of the per-scene rows' metrics ``every [E]``: the reference's masked and raw
        progress ``[B]`` and, with the human filter, the human's filtered metrics ``[B]``."""
        B = num_scenes
        out = {
            "masked": every["progress_raw"][:B] * every["_mult"][:B],
            "raw": every["progress_raw"][:B],
        }
        if self.human_filter:
            out["human"] = {k: every[k][B : 2 * B] for k in FILTERED if k in every}
        return out

    def _score_spans(
        self, rows: _Rows, per: dict, extra: torch.Tensor, extra_index: torch.Tensor, workers: int
    ) -> tuple[dict, dict]:
        """Score the per-scene rows ``extra [E, 41, 3]`` then the proposals, in spans of at most
        ``chunk_size`` rows.

        Returns the concatenated span results: ``every`` covers all ``E + N`` rows (``E`` per-scene rows
        first), ``props`` only the ``N`` proposal rows.
        """
        total = extra.shape[0] + rows.poses.shape[0]
        spans = self._spans(total, workers)

        def run(span: tuple[int, int]) -> tuple[dict, dict]:
            return self._score_span(span, rows, per, extra, extra_index)

        if workers > 1 and len(spans) > 1:
            with ThreadPoolExecutor(max_workers=min(workers, len(spans))) as pool:
                pieces = list(pool.map(run, spans))
        else:
            pieces = [run(span) for span in spans]
        every = {k: _cat([p[0][k] for p in pieces]) for k in pieces[0][0]}
        props = {k: _cat([p[1][k] for p in pieces if k in p[1]]) for k in pieces[-1][1]}
        return every, props

    def _spans(self, total: int, workers: int = 1) -> list[tuple[int, int]]:
        """``[lo, hi)`` row spans of near-equal size, at most ``chunk_size`` rows each, and a multiple of
        ``workers`` spans when every worker gets at least `MIN_ROWS_PER_WORKER` rows."""
        count = math.ceil(total / self.chunk_size)
        if workers > 1 and total >= workers * MIN_ROWS_PER_WORKER:
            count = workers * math.ceil(count / workers)
        edges = [total * j // count for j in range(count + 1)]
        return [(lo, hi) for lo, hi in itertools.pairwise(edges) if hi > lo]

    def _score_span(
        self,
        span: tuple[int, int],
        rows: _Rows,
        per: dict,
        extra: torch.Tensor,
        extra_index: torch.Tensor,
    ) -> tuple[dict, dict]:
        """Simulate and score rows ``[lo, hi)`` of ``[per-scene rows (E) | proposals (N)]``.

        Shapes:
            extra [E, 41, 3] global references, extra_index [E]; returns (metrics of all hi - lo rows,
            comfort and internals of the proposal rows among them)
        """
        lo, hi = span
        num_extra = extra.shape[0]
        e_lo, e_hi = min(lo, num_extra), min(hi, num_extra)  # per-scene rows in the span
        p_lo, p_hi = max(lo - num_extra, 0), max(hi - num_extra, 0)  # proposal rows in the span
        refs, index = [], []
        if e_hi > e_lo:
            refs.append(extra[e_lo:e_hi])
            index.append(extra_index[e_lo:e_hi])
        if p_hi > p_lo:
            p_index = rows.scene_index[p_lo:p_hi]
            origin = torch.cat([per["ctx"].origin[p_index], per["s0"][p_index, 2:3]], -1)  # rear-axle pose
            refs.append(resample_grouped(rows.poses[p_lo:p_hi], origin, rows.interval_s, per["t0"][p_index]))
            index.append(p_index)
        scene_index = _cat(index)  # [n]
        s0 = per["s0"][scene_index]  # [n, 11]
        states = simulate(_cat(refs), s0)  # [n, 41, 11] global
        n_extra = e_hi - e_lo
        sim_bad = torch.isnan((states - states).sum((1, 2)))  # [n]: x - x is NaN only for inf / NaN
        replace = sim_bad.clone()
        replace[:n_extra] = False  # an untrackable proposal is scored from its initial state (and flagged)
        if bool(replace.any()):
            states = torch.where(replace[:, None, None], s0[:, None, :].expand_as(states), states)
        local = states.clone()  # [n, 41, 11] with x, y in the scene frame
        local[..., :2] -= per["ctx"].origin[scene_index][:, None, :]
        every = self._metrics(local, scene_index, per["ctx"])
        if not self.return_internals:
            every.pop("ego_areas")
        props: dict = {}
        if p_hi == p_lo:
            return every, props
        mine = local[n_extra:]  # [m, 41, 11] proposal states (comfort reads no position)
        p_index = scene_index[n_extra:]
        props["_sim_bad"] = sim_bad[n_extra:]
        if self.version == "v1":
            props["comfort_flags"] = comfort_fn.comfort_v1(mine)  # [m, 6]
        else:
            hc = comfort_fn.history_comfort(per["history"][p_index], per["history_valid"][p_index], mine)
            props["hc"] = torch.where(per["has_history"][p_index], hc, torch.ones_like(hc)).to(torch.float64)
            if rows.prev is not None:
                ec, prev_states = self._extended_comfort(
                    rows.prev[p_lo:p_hi], mine, p_index, per, rows.prev_interval_s
                )
                props["ec"] = ec
                if self.return_internals:
                    props["prev_states"] = prev_states
        if self.return_internals:
            props["states"] = states[n_extra:]  # [m, 41, 11] global
        return every, props

    def _finish(self, m: dict, props: dict, per: dict, reference: dict, scene_index: torch.Tensor) -> dict:
        """EP against each scene's reference, the aggregate scores and the output columns of the proposals.

        Shapes:
            m, props: per-proposal metrics ``[N]``, reference: `_reference_terms` ``[B]``, scene_index
            ``[N]``; returns columns ``[N]``
        """
        m = dict(m)
        ref_masked = reference["masked"][scene_index]
        mult = m.pop("_mult")
        ep = M.ego_progress(m["progress_raw"], mult, ref_masked, version=self.version)
        out = {"_sim_bad": props["_sim_bad"]}
        if self.version == "v1":
            flags = props["comfort_flags"]
            c = flags.all(-1).to(torch.float64)
            w = V1_WEIGHTS
            score = mult * (w["ep"] * ep + w["ttc"] * m["ttc"] + w["comfort"] * c) / sum(w.values())
            out.update(nc=m["nc"], dac=m["dac"], ddc=m["ddc"], ep=ep, ttc=m["ttc"], comfort=c, score=score)
            if self.return_internals:
                out["comfort_flags"] = flags
        else:
            ec = props["ec"] if "ec" in props else torch.full_like(ep, math.nan)
            sub = {k: m[k] for k in ("nc", "dac", "ddc", "tlc")}
            sub.update(ep=ep, ttc=m["ttc"], lk=m["lk"], hc=props["hc"])
            raw = self._aggregate_v2(sub, ec)
            if self.human_filter:
                human = reference["human"]
                zero = {k: ((human[k] == 0.0) & per["has_expert"])[scene_index] for k in human}
                filtered = {
                    k: torch.where(zero[k], torch.ones_like(v), v) if k in zero else v for k, v in sub.items()
                }
                agg = self._aggregate_v2(filtered, ec)
                agg["pdm_score_without_ec"] = raw["pdm_score_without_ec"]  # the official filter leaves it
                sub = filtered
            else:
                agg = raw
            out.update(sub)
            out.update(agg)
            out["ec"] = ec
            out["score"] = agg["epdms"]
            if self.return_internals and "prev_states" in props:
                out["prev_states"] = props["prev_states"]
        if self.return_internals:
            out.update(
                states=props["states"],
                ego_areas=m["ego_areas"],
                progress_raw=m["progress_raw"],
                reference_progress_raw=reference["raw"][scene_index],
                collision_time_idx=m["collision_time_idx"],
                ttc_time_idx=m["ttc_time_idx"],
            )
        return out

    @staticmethod
    def _aggregate_v2(sub: dict, ec: torch.Tensor) -> dict:
        mult = sub["nc"] * sub["dac"] * sub["ddc"] * sub["tlc"]
        weighted = sum(w * sub[k] for k, w in V2_WEIGHTS.items())
        wsum = sum(V2_WEIGHTS.values())
        has_ec = ~torch.isnan(ec)
        epdms = torch.where(
            has_ec,
            mult * (weighted + EC_WEIGHT * torch.nan_to_num(ec)) / (wsum + EC_WEIGHT),
            mult * weighted / wsum,
        )
        return {
            "multiplicative_metrics_prod": mult,
            "pdm_score_without_ec": mult * weighted / wsum,
            "epdms": epdms,
        }

    def _extended_comfort(
        self,
        prev: torch.Tensor,
        states: torch.Tensor,
        scene_index: torch.Tensor,
        per: dict,
        interval_s: float,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """EC from the previous frame's proposal simulated from the ego state 0.5 s earlier (NaN if none)."""
        finite = torch.isfinite(prev).flatten(1).all(-1)
        prev = torch.where(finite[:, None, None], prev, torch.zeros_like(prev))
        ref = resample_grouped(prev, per["prev_pose"][scene_index], interval_s, per["prev_t"][scene_index])
        prev_states = simulate(ref, per["prev_s0"][scene_index])
        ok = finite & per["ec_ok"][scene_index] & ~torch.isnan((prev_states - prev_states).sum((1, 2)))
        ec = torch.full((states.shape[0],), math.nan, dtype=torch.float64, device=states.device)
        overlap = per["ec_overlap"][scene_index]
        for o in torch.unique(overlap[ok]).tolist():
            sel = (ok & (overlap == o)).nonzero().flatten()
            ec[sel] = comfort_fn.extended_comfort(states[sel], prev_states[sel], overlap=int(o)).to(
                torch.float64
            )
        return ec, prev_states
