"""`PDMScorer`: NAVSIM's PDM score (v1.1 PDMS) and extended PDM score (v2.2 EPDMS), batched and stateless.

One call scores ``[B, G]`` proposals of ``B`` scenes. Per scene, the reference (PDM-Closed) trajectory is
simulated and scored once, and every candidate's ego progress is normalised pairwise against it, as the
benchmark does (one official call per proposal); a batch gives the same numbers as scoring each alone.

The per-scene rows (the reference and, with the v2 human filter, the logged human trajectory) and the
``B x G`` proposals are simulated and scored as one sequence of rows (`pipeline.py`), cut into spans of at
most ``chunk_size`` rows so memory stays bounded for any ``B x G``. With ``num_workers > 1``, groups of scenes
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

import torch
from tensordict import TensorDict

from explorevla_rl.scenes.scene import Scene, stack_scenes
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring import pipeline
from explorevla_rl.scoring.collector import collector_paused
from explorevla_rl.scoring.parallel import PARALLEL
from explorevla_rl.scoring.pipeline import Rows, Setup, cat
from explorevla_rl.scoring.validity import (
    InvalidReason,
    check_prev_proposals,
    check_proposals,
    prev_reasons,
    proposal_reasons,
    raise_invalid,
)
from explorevla_rl.scoring.workers import CALL_TIMEOUT_S, ScoringProcesses, scene_fields, scene_view, to_wire
from explorevla_rl.validation import check_number

__all__ = ["V1_KEYS", "V2_KEYS", "InvalidReason", "PDMScorer", "PreparedScenes"]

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
#: fewest rows per concurrent span worth a thread (below it, one span is faster)
MIN_ROWS_PER_WORKER = 1024
#: fewest rows per share worth a worker process (processes do not contend for one interpreter, so
#: small shares pay: on 2 cores, 1.2-1.3x at 256 rows, 1.1-1.4x at 512, 1.4-1.6x at 1024)
MIN_ROWS_PER_PROCESS = 128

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
        worker_timeout_s: float | None = CALL_TIMEOUT_S,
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
        check_number("worker_timeout_s", worker_timeout_s, gt=0, optional=True, hint="seconds, or None")
        self.version = version
        self.human_filter = bool(human_filter)
        self.strict = bool(strict)
        self.chunk_size = int(chunk_size)
        self.num_workers = int(num_workers)
        self.parallel = parallel
        self.worker_timeout_s = None if worker_timeout_s is None else float(worker_timeout_s)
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
        with collector_paused():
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
            out = self._run_scenes(scenes, flat, prev_flat, G, times)
        else:
            out = self._run_prepared(prepared, flat, prev_flat, scene_index.repeat_interleave(G), times)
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
        with collector_paused():
            return self._prepare(scenes)

    def _prepare(self, scenes: Scene) -> PreparedScenes:
        if scenes.batch_dims == 0:
            scenes = stack_scenes([scenes])
        pipeline.check_route(scenes)
        per = pipeline.prepare_scenes(scenes, self._setup)
        extra, extra_index = pipeline.extra_rows(per)
        every, _ = self._score_spans(Rows.none(extra), per, extra, extra_index, 1)
        reference = pipeline.reference_terms(every, scenes.batch_size[0], self._setup)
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
            self._pool = ScoringProcesses(self.num_workers - 1, timeout_s=self.worker_timeout_s)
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
        except BaseException:
            self.close()  # a worker that died before it got its request, or a failure here: start afresh
            raise
        finally:
            answers, error = [], None
            for worker in range(sent if self._pool is pool else 0):
                try:
                    answers.append(pool.receive(worker))
                except TimeoutError as exc:  # unresponsive: stopped below with the others, unread
                    error = error or exc
                    break
                except RuntimeError as exc:  # every answer is read before raising (no stale answers)
                    error = error or exc
            if error is not None:
                self.close()
                raise error
        return parts + answers

    def _run_scenes(self, scenes: Scene, flat: torch.Tensor, prev_flat, G: int, times) -> dict:
        """Score ``B`` scenes' ``[B * G]`` rows: in one group, or in groups of whole scenes (context build
        included) in threads or processes."""
        pool = self._processes(flat.device)
        min_rows = MIN_ROWS_PER_WORKER if pool is None else MIN_ROWS_PER_PROCESS
        groups = self._scene_groups(scenes.batch_size[0], G, min_rows)
        if len(groups) == 1:  # one group of scenes; its row spans may still run concurrently
            workers = 1 if self.parallel == "processes" else self.num_workers
            return self._score_scenes(scenes, flat, prev_flat, G, *times, workers)

        def rows(group: tuple[int, int]) -> tuple:
            lo, hi = group[0] * G, group[1] * G
            return flat[lo:hi], None if prev_flat is None else prev_flat[lo:hi]

        if pool is not None:
            requests = [
                ("scenes", (to_wire(scene_fields(scenes, *g)), to_wire(rows(g)), G, *times))
                for g in groups[1:]
            ]
            first = groups[0]
            parts = self._in_processes(
                pool,
                requests,
                lambda: self._score_scenes(scene_view(scenes, *first), *rows(first), G, *times, 1),
            )
        else:

            def run(group: tuple[int, int]) -> dict:
                return self._score_scenes(scene_view(scenes, *group), *rows(group), G, *times, 1)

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
        shares = self.num_workers if n >= self.num_workers * MIN_ROWS_PER_PROCESS else 1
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

    @property
    def _setup(self) -> Setup:
        return Setup(self.version, self.human_filter, self.return_internals)

    def _score_keys(self) -> tuple[str, ...]:
        return V1_KEYS if self.version == "v1" else V2_KEYS

    def _scene_groups(self, num_scenes: int, per_scene: int, min_rows: int) -> list[tuple[int, int]]:
        """``[lo, hi)`` scene ranges scored concurrently (threads or processes): ``num_workers`` near-equal
        groups when there are enough scenes and rows (at least ``min_rows`` proposals each), else one."""
        workers = min(self.num_workers, num_scenes)
        if workers < 2 or num_scenes * per_scene < workers * min_rows:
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
        per = pipeline.prepare_scenes(scenes, self._setup, summarise=False)
        b = scenes.batch_size[0]
        scene_index = torch.arange(b, device=flat.device).repeat_interleave(per_scene)
        rows = Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
        extra, extra_index = pipeline.extra_rows(per)
        every, props = self._score_spans(rows, per, extra, extra_index, workers)
        E = extra.shape[0]
        reference = pipeline.reference_terms({k: v[:E] for k, v in every.items()}, b, self._setup)
        rest = {k: v[E:] for k, v in every.items()}
        return pipeline.finish_rows(rest, props, per, reference, scene_index, self._setup)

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
        rows = Rows(flat, prev_flat, scene_index, interval_s, prev_interval_s)
        none = flat.new_zeros(0, M.NUM_STATES, 3)
        every, props = self._score_spans(rows, prepared.per, none, scene_index[:0], workers)
        return pipeline.finish_rows(every, props, prepared.per, prepared.reference, scene_index, self._setup)

    def _score_spans(
        self, rows: Rows, per: dict, extra: torch.Tensor, extra_index: torch.Tensor, workers: int
    ) -> tuple[dict, dict]:
        """Score the per-scene rows ``extra [E, 41, 3]`` then the proposals, in spans of at most
        ``chunk_size`` rows.

        Returns the concatenated span results: ``every`` covers all ``E + N`` rows (``E`` per-scene rows
        first), ``props`` only the ``N`` proposal rows.
        """
        total = extra.shape[0] + rows.poses.shape[0]
        spans = self._spans(total, workers)

        def run(span: tuple[int, int]) -> tuple[dict, dict]:
            return pipeline.score_span(span, rows, per, extra, extra_index, self._setup)

        if workers > 1 and len(spans) > 1:
            with ThreadPoolExecutor(max_workers=min(workers, len(spans))) as pool:
                pieces = list(pool.map(run, spans))
        else:
            pieces = [run(span) for span in spans]
        every = {k: cat([p[0][k] for p in pieces]) for k in pieces[0][0]}
        props = {k: cat([p[1][k] for p in pieces if k in p[1]]) for k in pieces[-1][1]}
        return every, props

    def _spans(self, total: int, workers: int = 1) -> list[tuple[int, int]]:
        """``[lo, hi)`` row spans of near-equal size, at most ``chunk_size`` rows each, and a multiple of
        ``workers`` spans when every worker gets at least `MIN_ROWS_PER_WORKER` rows."""
        count = math.ceil(total / self.chunk_size)
        if workers > 1 and total >= workers * MIN_ROWS_PER_WORKER:
            count = workers * math.ceil(count / workers)
        edges = [total * j // count for j in range(count + 1)]
        return [(lo, hi) for lo, hi in itertools.pairwise(edges) if hi > lo]
