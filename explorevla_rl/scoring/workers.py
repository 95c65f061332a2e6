"""Worker processes for `PDMScorer(parallel="processes")`: shares of one call scored on other CPU cores.

Threads share one interpreter, and the scorer's many small torch calls contend for it; processes do not,
so two processes on two cores score about twice as fast as one. A `ScoringProcesses` pool starts its
processes on first use and keeps them: forked where the platform can (no re-import of the caller's main
module, no start-up cost; each runs torch on one thread, as DataLoader workers do), else spawned. Each
takes requests from its own queue and answers on its own queue. Scene fields, proposals and answers
(a few MB at most) are copied through the queue's pipe as NumPy arrays (`to_wire`), which costs far less
than a shared-memory segment per tensor (1.4 against 11.5 ms for 16 scenes' fields, 19 against 22 ms for
256). Prepared scenes (`PreparedScenes`), sent to a process once and kept there (the latest
`KEEP_PREPARED` of them), travel through shared memory (``torch.multiprocessing``); later calls on them
send only the proposals.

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
import os
import queue
import time
import traceback
import weakref
from collections import OrderedDict
from types import SimpleNamespace
from typing import Any

import numpy as np
import torch
import torch.multiprocessing as mp

from explorevla_rl.validation import check_number

__all__ = [
    "CALL_TIMEOUT_S",
    "KEEP_PREPARED",
    "SCORED_FIELDS",
    "ScoringProcesses",
    "from_wire",
    "scene_fields",
    "scene_view",
    "to_wire",
]

#: prepared scene sets a worker keeps (least recently used dropped first)
KEEP_PREPARED = 4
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
    (slicing a `Scene` itself slices every field, images included: about 30 times as long)."""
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
    """One worker process: answer requests until told to stop or the parent is gone."""
    from explorevla_rl.scoring.scorer import PDMScorer

    torch.set_num_threads(1)
    # What the process inherited stays out of the cyclic collector: a full collection walks every object
    # (hundreds of thousands once torch is imported; about 0.2 s) and, in a forked process, writes to
    # each one's header, copying the parent's memory page by page.
    gc.freeze()
    scorers: dict[tuple, PDMScorer] = {}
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
            scorer = scorers.get(config)
            if scorer is None:
                scorer = scorers[config] = PDMScorer(**dict(config))
            if kind == "keep":
                key, value = payload
                prepared[key] = value
                while len(prepared) > KEEP_PREPARED:
                    prepared.popitem(last=False)
                answer = None
            elif kind == "scenes":
                fields, rows, per_scene, interval_s, prev_interval_s = payload
                flat, prev = from_wire(rows)
                answer = scorer._score_scenes(
                    _as_scenes(from_wire(fields)), flat, prev, per_scene, interval_s, prev_interval_s, 1
                )
            elif kind == "prepared":
                key, rows, interval_s, prev_interval_s = payload
                flat, prev, scene_index = from_wire(rows)
                prepared.move_to_end(key)
                answer = scorer._score_prepared(
                    prepared[key], flat, prev, scene_index, interval_s, prev_interval_s, 1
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

    def keep(self, worker: int, config: tuple, prepared) -> None:
        """Make sure ``worker`` holds ``prepared`` (sent once; the latest `KEEP_PREPARED` kept)."""
        kept = self._kept[worker] if self.started else None
        if kept is not None and prepared.key in kept:
            kept.move_to_end(prepared.key)
            return
        self.send(worker, "keep", config, (prepared.key, prepared))
        self.receive(worker)
        kept = self._kept[worker]
        kept[prepared.key] = None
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
