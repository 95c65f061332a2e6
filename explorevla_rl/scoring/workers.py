"""How a `PDMScorer` call's rows run: in the calling thread, in threads, or in worker processes.

`ScoringEngine` owns a scorer's execution: it cuts a call into groups of whole scenes (or, for prepared
scenes, shares of rows) and runs each through the plain span functions of `pipeline` (`score_scenes`,
`score_prepared`), in threads of this process or, with ``parallel="processes"``, in worker processes
(`ScoringProcesses`). The pipeline never imports this module; this module never imports the scorer.

Threads share one interpreter, and the scorer's many small torch calls contend for it; processes do not,
so two processes on two cores score about twice as fast as one. A `ScoringProcesses` pool starts its
processes on first use and keeps them: forked where the platform can (no re-import of the caller's main
module, no start-up cost; each runs torch on one thread, as DataLoader workers do), else spawned. Each
takes requests from its own queue and answers on its own queue. Scene fields, proposals and answers
(a few MB at most) are copied through the queue's pipe as NumPy arrays (`to_wire`), which costs far less
than a shared-memory segment per tensor (benchmarks/results/pdm.md). Prepared scenes, sent to a process
once and kept there (the latest `KEEP_PREPARED` of them), travel through shared memory
(``torch.multiprocessing``); later calls on them send only the proposals.

One process layer: worker processes are either the scorer's (``parallel="processes"``: `score-cases`,
evaluation, a single-process training run) or the caller's (the GRPO collector's reward workers, which are
daemonic processes and may not start processes of their own). A scorer inside a daemonic process
therefore scores in its own process, with one warning; processes are never stacked on processes.

A worker that raises sends its traceback back and the call raises it; a worker that dies (killed, out of
memory) fails the call with its exit code; a worker that gives no answer within ``timeout_s`` (stopped,
stuck) fails it with `TimeoutError`; either way the processes are stopped (killed if they do not stop) and
the next call starts new ones. Queues of dead workers never hold up the exit of the calling process (their
feeder threads are not waited for); a worker whose parent is gone exits.

Example:
    >>> from explorevla_rl.scoring.workers import ScoringProcesses
    >>> pool = ScoringProcesses(1)
    >>> pool.num_processes, pool.started
    (1, False)
    >>> pool.close()
"""

from __future__ import annotations

import contextlib
import gc
import itertools
import multiprocessing
import os
import queue
import time
import traceback
import warnings
import weakref
from collections import OrderedDict
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.multiprocessing as mp

from explorevla_rl.scoring import pipeline
from explorevla_rl.scoring.parallel import PARALLEL
from explorevla_rl.scoring.pipeline import Setup
from explorevla_rl.validation import check_number

__all__ = [
    "CALL_TIMEOUT_S",
    "KEEP_PREPARED",
    "MIN_ROWS_PER_PROCESS",
    "SCORED_FIELDS",
    "ScoringEngine",
    "ScoringProcesses",
    "from_wire",
    "scene_fields",
    "scene_view",
    "to_wire",
]

#: prepared scene sets a worker keeps (least recently used dropped first)
KEEP_PREPARED = 4
#: fewest rows per share worth a worker process (processes do not contend for one interpreter, so small
#: shares pay; measured in benchmarks/results/pdm.md)
MIN_ROWS_PER_PROCESS = 128
#: seconds between liveness checks while waiting on a queue
_POLL_S = 1.0
#: default seconds a worker may take to answer one request before the call fails (`ScoringProcesses`)
CALL_TIMEOUT_S = 600.0
#: seconds a worker gets to stop by itself before it is killed
_STOP_GRACE_S = 2.0
#: the `Scene` fields the scorer reads (`pipeline.prepare_scenes`, `metrics.build_context`)
SCORED_FIELDS = (
    "ego_time_us",
    "ego_pose",
    "ego_velocity_mps",
    "ego_acceleration_mps2",
    "ego_steering_rad",
    "expert_poses",
    "has_expert",
    "agent_class",
    "agent_size_m",
    "agent_present",
    "agent_pose",
    "agent_velocity_mps",
    "agent_valid",
    "polygon_xy",
    "polygon_num_vertices",
    "polygon_layer",
    "polygon_on_route",
    "centerline",
    "centerline_valid",
    "light_polygon_index",
    "light_red",
    "light_valid",
    "reference_poses",
    "reference_interval_s",
    "reference_valid",
)


def scene_view(scenes, lo: int, hi: int) -> SimpleNamespace:
    """Scenes ``[lo, hi)`` of a batch as what the scorer reads: views of `SCORED_FIELDS` and the batch size
    (slicing a `Scene` itself slices every field, images included: several times as long,
    benchmarks/results/design_notes.md)."""
    fields = {name: getattr(scenes, name)[lo:hi] for name in SCORED_FIELDS}
    return SimpleNamespace(**fields, batch_size=torch.Size([hi - lo]))


def scene_fields(scenes, lo: int, hi: int) -> dict[str, torch.Tensor]:
    """Scenes ``[lo, hi)`` of a batch as a dict of tensors of `SCORED_FIELDS` (no images, no strings; views
    where slicing allows, so send them with `to_wire`). Polygon rings travel packed: ``polygon_xy`` is
    replaced by ``polygon_vertices [Nv, 2]``, the real vertices in (scene, polygon, vertex) order, and
    ``polygon_max_vertices`` (see `_as_scenes`)."""
    out = vars(scene_view(scenes, lo, hi))
    del out["batch_size"]
    xy = out.pop("polygon_xy")  # [b, Q, V, 2]
    nv = out["polygon_num_vertices"].clamp(min=0, max=xy.shape[2])  # [b, Q]
    real = torch.arange(xy.shape[2], device=xy.device) < nv[..., None]  # [b, Q, V]
    out["polygon_vertices"] = xy[real]  # [Nv, 2]
    out["polygon_max_vertices"] = torch.tensor(xy.shape[2])
    return out


def to_wire(value: Any) -> Any:
    """CPU tensors in (nested dicts, lists, tuples of) ``value`` as NumPy arrays: pickled by value."""
    if isinstance(value, torch.Tensor):
        return value.detach().cpu().numpy()
    if isinstance(value, dict):
        return {k: to_wire(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(to_wire(v) for v in value)
    return value


def from_wire(value: Any) -> Any:
    """The inverse of `to_wire` (NumPy arrays back to tensors, without a copy)."""
    if isinstance(value, np.ndarray):
        return torch.from_numpy(value)
    if isinstance(value, dict):
        return {k: from_wire(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(from_wire(v) for v in value)
    return value


def _as_scenes(fields: dict[str, torch.Tensor]) -> SimpleNamespace:
    """A stand-in for a `Scene` batch with the scored fields (what `pipeline.prepare_scenes` reads); the
    packed polygon rings of `scene_fields` unpacked, padding vertices 0 (the scorer reads only real
    vertices)."""
    fields = dict(fields)
    packed, V = fields.pop("polygon_vertices"), int(fields.pop("polygon_max_vertices"))
    nv = fields["polygon_num_vertices"].clamp(min=0, max=V)  # [b, Q]
    xy = packed.new_zeros(*nv.shape, V, 2)
    xy[torch.arange(V, device=nv.device) < nv[..., None]] = packed
    fields["polygon_xy"] = xy
    return SimpleNamespace(**fields, batch_size=torch.Size([fields["ego_pose"].shape[0]]))


def _worker_main(requests, results, parent_pid: int) -> None:
    """One worker process: answer requests until told to stop or the parent is gone.

    A request is ``(kind, (setup, chunk_size), payload)``; the rows are scored by `pipeline`'s span
    functions in this process's one thread."""
    torch.set_num_threads(1)
    # What the process inherited stays out of the cyclic collector: a full collection walks every object
    # (hundreds of thousands once torch is imported; benchmarks/results/design_notes.md) and, in a forked
    # process, writes to each one's header, copying the parent's memory page by page.
    gc.freeze()
    prepared: OrderedDict[str, Any] = OrderedDict()
    while True:
        try:
            message = requests.get(timeout=_POLL_S)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return
            continue
        if message is None:
            return
        kind, config, payload = message
        try:
            setup, chunk_size = config
            if kind == "keep":
                key, value = payload
                prepared[key] = value
                while len(prepared) > KEEP_PREPARED:
                    prepared.popitem(last=False)
                answer = None
            elif kind == "scenes":
                fields, rows, per_scene, interval_s, prev_interval_s = payload
                flat, prev = from_wire(rows)
                answer = pipeline.score_scenes(
                    _as_scenes(from_wire(fields)), flat, prev, per_scene, interval_s, prev_interval_s, setup,
                    chunk_size=chunk_size,
                )
            elif kind == "prepared":
                key, rows, interval_s, prev_interval_s = payload
                flat, prev, scene_index = from_wire(rows)
                prepared.move_to_end(key)
                per, reference = prepared[key]
                answer = pipeline.score_prepared(
                    per, reference, flat, prev, scene_index, interval_s, prev_interval_s, setup,
                    chunk_size=chunk_size,
                )
            else:
                raise ValueError(f"unknown request kind {kind!r}")
            results.put(("ok", to_wire(answer)))
        except Exception:  # sent back and raised by the caller, with this traceback
            results.put(("error", traceback.format_exc()))


def _stop(processes: list, requests: list, results: list) -> None:
    """Stop the workers: ask the live ones, kill what has not stopped (a stopped process ignores SIGTERM
    until continued; SIGKILL ends it), and let no queue's feeder thread hold up this process's exit (one
    writing to a dead worker's pipe would block forever)."""
    for p, q in zip(processes, requests):
        if p.is_alive():
            with contextlib.suppress(OSError, ValueError):  # a closed queue: its process is gone
                q.put(None)
    for p in processes:
        p.join(timeout=_STOP_GRACE_S)
        if p.is_alive():
            p.kill()
            p.join(timeout=_STOP_GRACE_S)
    for q in (*requests, *results):
        q.cancel_join_thread()
        q.close()


class ScoringProcesses:
    """``num_processes`` worker processes that score shares of `PDMScorer` calls (CPU tensors only).

    Args:
        num_processes: worker processes (the calling process scores a share too).
        timeout_s: seconds a worker may take to answer one request (``None``: no limit); past it `receive`
            raises `TimeoutError`.

    Example:
        >>> pool = ScoringProcesses(2, timeout_s=60.0)
        >>> pool.started, pool.timeout_s
        (False, 60.0)
        >>> pool.close()
    """

    def __init__(self, num_processes: int, *, timeout_s: float | None = CALL_TIMEOUT_S) -> None:
        if int(num_processes) < 1:
            raise ValueError(f"num_processes must be a positive number, got {num_processes}")
        check_number("timeout_s", timeout_s, gt=0, optional=True, hint="seconds, or None")
        self.num_processes = int(num_processes)
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self._processes: list = []
        self._requests: list = []
        self._results: list = []
        self._kept: list[OrderedDict[str, None]] = []
        self._finalizer = None

    @property
    def started(self) -> bool:
        return bool(self._processes)

    def _start(self) -> None:
        ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
        for _ in range(self.num_processes):
            requests, results = ctx.Queue(), ctx.Queue()
            proc = ctx.Process(target=_worker_main, args=(requests, results, os.getpid()), daemon=True)
            proc.start()
            self._processes.append(proc)
            self._requests.append(requests)
            self._results.append(results)
            self._kept.append(OrderedDict())
        self._finalizer = weakref.finalize(self, _stop, self._processes, self._requests, self._results)

    def _died(self, worker: int) -> RuntimeError:
        proc = self._processes[worker]
        return RuntimeError(
            f"PDM scoring worker process {worker} (pid {proc.pid}) died with exit code {proc.exitcode}; the "
            "scorer starts new processes on its next call"
        )

    def send(self, worker: int, kind: str, config: tuple, payload: tuple) -> None:
        """Queue one request for ``worker``; `receive` returns its answer. A dead worker raises at once (its
        pipe would never be read)."""
        if not self.started:
            self._start()
        if not self._processes[worker].is_alive():
            raise self._died(worker)
        self._requests[worker].put((kind, config, payload))

    def keep(self, worker: int, config: tuple, key: str, value: Any) -> None:
        """Make sure ``worker`` holds ``value`` under ``key`` (sent once; the latest `KEEP_PREPARED` kept)."""
        kept = self._kept[worker] if self.started else None
        if kept is not None and key in kept:
            kept.move_to_end(key)
            return
        self.send(worker, "keep", config, (key, value))
        self.receive(worker)
        kept = self._kept[worker]
        kept[key] = None
        while len(kept) > KEEP_PREPARED:
            kept.popitem(last=False)

    def receive(self, worker: int) -> Any:
        """The answer to ``worker``'s oldest request; raises when it failed, the process died
        (`RuntimeError`) or gave no answer within ``timeout_s`` (`TimeoutError`)."""
        start = time.monotonic()
        while True:
            try:
                status, value = self._results[worker].get(timeout=_POLL_S)
                break
            except queue.Empty:
                proc = self._processes[worker]
                if not proc.is_alive():
                    raise self._died(worker) from None
                waited = time.monotonic() - start
                if self.timeout_s is not None and waited > self.timeout_s:
                    raise TimeoutError(
                        f"PDM scoring worker process {worker} (pid {proc.pid}) gave no answer in "
                        f"{waited:.0f} s (timeout_s={self.timeout_s:g}: the process is stopped or stuck); "
                        "the call fails, the worker processes are stopped and the next call starts new ones "
                        "(a larger timeout_s allows longer calls)"
                    ) from None
        if status == "error":
            raise RuntimeError(f"PDM scoring worker process {worker} failed:\n{value}")
        return from_wire(value)

    def close(self) -> None:
        """Stop the processes (a later request starts new ones)."""
        if self._finalizer is not None:
            self._finalizer()
        self._processes, self._requests, self._results, self._kept = [], [], [], []
        self._finalizer = None


class ScoringEngine:
    """Runs the rows of `PDMScorer` calls: in the calling thread, in ``num_workers`` threads, or in
    ``num_workers - 1`` worker processes beside the calling one (``parallel="processes"``, CPU only).

    Args:
        setup: the scorer's `pipeline.Setup` (version, human filter, internals).
        chunk_size: rows simulated and scored together (memory is bounded by it).
        num_workers: threads or processes scoring concurrently (1: the calling thread only).
        parallel: ``"threads"`` or ``"processes"`` (`PARALLEL`).
        timeout_s: seconds a worker process may take to answer its share of one call (``None``: no limit).

    Example:
        >>> import torch
        >>> from explorevla_rl.scenes.scene import stack_scenes
        >>> from explorevla_rl.scenes.synthetic import generate_scene
        >>> scene = generate_scene(seed=0, road_type="straight", image_hw=(8, 8))
        >>> engine = ScoringEngine(Setup("v1"), chunk_size=4096, num_workers=1, parallel="threads")
        >>> out = engine.run_scenes(stack_scenes([scene]), scene.expert_poses[None], None, 1, (0.5, 0.5))
        >>> round(out["score"].item(), 3), engine.scene_groups(6, 8, min_rows=1)
        (0.999, [(0, 6)])
    """

    def __init__(self, setup: Setup, *, chunk_size: int, num_workers: int, parallel: str,
                 timeout_s: float | None = CALL_TIMEOUT_S) -> None:
        if int(chunk_size) < 1:
            raise ValueError(f"chunk_size must be a positive number of proposals, got {chunk_size}")
        if int(num_workers) < 1:
            raise ValueError(f"num_workers must be a positive number of threads, got {num_workers}")
        if parallel not in PARALLEL:
            raise ValueError(f"parallel must be one of {PARALLEL}, got {parallel!r}")
        check_number("worker_timeout_s", timeout_s, gt=0, optional=True, hint="seconds, or None")
        self.setup = setup
        self.chunk_size = int(chunk_size)
        self.num_workers = int(num_workers)
        self.parallel = parallel
        self.timeout_s = None if timeout_s is None else float(timeout_s)
        self.pool: ScoringProcesses | None = None
        self._warned_daemon = False

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["pool"] = None  # processes stay with their owner
        return state

    @property
    def config(self) -> tuple:
        """What a worker process needs to score like this engine (in its one thread)."""
        return (self.setup, self.chunk_size)

    def close(self) -> None:
        """Stop the worker processes (a later call starts new ones)."""
        if self.pool is not None:
            self.pool.close()
            self.pool = None

    def processes(self, device: torch.device) -> ScoringProcesses | None:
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
                    stacklevel=4,
                )
                self._warned_daemon = True
            return None
        if self.pool is None:
            self.pool = ScoringProcesses(self.num_workers - 1, timeout_s=self.timeout_s)
        return self.pool

    def scene_groups(self, num_scenes: int, per_scene: int, *, min_rows: int) -> list[tuple[int, int]]:
        """``[lo, hi)`` scene ranges scored concurrently (threads or processes): ``num_workers`` near-equal
        groups when there are enough scenes and rows (at least ``min_rows`` proposals each), else one."""
        workers = min(self.num_workers, num_scenes)
        if workers < 2 or num_scenes * per_scene < workers * min_rows:
            return [(0, num_scenes)]
        edges = [num_scenes * j // workers for j in range(workers + 1)]
        return list(itertools.pairwise(edges))

    def prepare(self, scenes) -> tuple[dict, dict]:
        """``(per, reference)`` of ``scenes`` (`pipeline.prepare_and_score_reference`)."""
        return pipeline.prepare_and_score_reference(scenes, self.setup, chunk_size=self.chunk_size)

    def run_scenes(self, scenes, flat: torch.Tensor, prev_flat, G: int, times: tuple[float, float]) -> dict:
        """Score ``B`` scenes' ``[B * G]`` rows: in one group, or in groups of whole scenes (context build
        included) in threads or processes.

        Shapes:
            flat [B * G, P, 3], prev_flat [B * G, P', 3] or None -> columns [B * G]
        """
        pool = self.processes(flat.device)
        min_rows = pipeline.MIN_ROWS_PER_WORKER if pool is None else MIN_ROWS_PER_PROCESS
        groups = self.scene_groups(scenes.batch_size[0], G, min_rows=min_rows)
        setup, kw = self.setup, {"chunk_size": self.chunk_size}
        if len(groups) == 1:  # one group of scenes; its row spans may still run concurrently
            workers = 1 if self.parallel == "processes" else self.num_workers
            return pipeline.score_scenes(scenes, flat, prev_flat, G, *times, setup, **kw, workers=workers)

        def rows(group: tuple[int, int]) -> tuple:
            lo, hi = group[0] * G, group[1] * G
            return flat[lo:hi], None if prev_flat is None else prev_flat[lo:hi]

        def run(group: tuple[int, int]) -> dict:
            return pipeline.score_scenes(scene_view(scenes, *group), *rows(group), G, *times, setup, **kw)

        if pool is not None:
            requests = [
                ("scenes", (to_wire(scene_fields(scenes, *g)), to_wire(rows(g)), G, *times))
                for g in groups[1:]
            ]
            parts = self._in_processes(pool, requests, lambda: run(groups[0]))
        else:
            with ThreadPoolExecutor(max_workers=len(groups)) as threads:
                parts = list(threads.map(run, groups))
        return {k: torch.cat([part[k] for part in parts]) for k in parts[0]}

    def run_prepared(self, key: str, per: dict, reference: dict, flat: torch.Tensor, prev_flat,
                     scene_index: torch.Tensor, times: tuple[float, float]) -> dict:
        """Score ``[n]`` proposal rows of prepared scenes (``key`` names them in the worker processes): in
        spans (threads), or in equal shares of rows in processes.

        Shapes:
            flat [n, P, 3], prev_flat [n, P', 3] or None, scene_index int64 [n] -> columns [n]
        """
        pool = self.processes(flat.device)
        n = flat.shape[0]
        shares = self.num_workers if n >= self.num_workers * MIN_ROWS_PER_PROCESS else 1
        kw = {"chunk_size": self.chunk_size}
        if pool is None or shares < 2:
            workers = 1 if pool is not None else self.num_workers
            return pipeline.score_prepared(
                per, reference, flat, prev_flat, scene_index, *times, self.setup, **kw, workers=workers
            )
        edges = [n * j // shares for j in range(shares + 1)]
        cuts = list(itertools.pairwise(edges))
        for worker in range(len(cuts) - 1):
            pool.keep(worker, self.config, key, (per, reference))

        def cut(x, lo, hi):
            return None if x is None else x[lo:hi].clone()

        requests = [
            ("prepared", (key, to_wire((flat[lo:hi], cut(prev_flat, lo, hi), scene_index[lo:hi])), *times))
            for lo, hi in cuts[1:]
        ]
        lo0, hi0 = cuts[0]
        parts = self._in_processes(
            pool,
            requests,
            lambda: pipeline.score_prepared(
                per, reference, flat[lo0:hi0], cut(prev_flat, lo0, hi0), scene_index[lo0:hi0], *times,
                self.setup, **kw,
            ),
        )
        return {k: torch.cat([part[k] for part in parts]) for k in parts[0]}

    def _in_processes(self, pool: ScoringProcesses, requests: list, local: Callable[[], dict]) -> list[dict]:
        """Send ``requests`` ``[(kind, payload)]`` to workers 0.., run ``local()`` here meanwhile; every
        answer (``local``'s first) once all came back. A failure is raised after every worker answered."""
        sent = 0
        try:
            for worker, (kind, payload) in enumerate(requests):
                pool.send(worker, kind, self.config, payload)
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
            for worker in range(sent if self.pool is pool else 0):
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
