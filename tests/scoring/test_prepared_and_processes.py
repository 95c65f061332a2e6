"""PDMScorer.prepare (scenes prepared once) and parallel="processes": the same numbers as a plain call."""

import multiprocessing
import os
import pickle
import signal

import pytest
import torch

from explorevla_rl.scoring import PDMScorer
from explorevla_rl.scoring.pipeline import Setup
from explorevla_rl.scoring.workers import KEEP_PREPARED, ScoringProcesses

from ._same import assert_same

KINDS = [("v1", False), ("v2", False), ("v2", True)]
IDS = ["v1", "v2", "v2_hf"]
CONFIG = (Setup("v1"), 4096)  # what a worker process scores with: the engine's setup and chunk size


@pytest.mark.parametrize(("version", "human_filter"), KINDS, ids=IDS)
def test_prepared_scenes_score_as_a_plain_call(small, version, human_filter):
    scenes, poses, prev, _ = small
    prev = None if version == "v1" else prev
    scorer = PDMScorer(version, human_filter=human_filter, return_internals=True)
    want = scorer(scenes, poses, prev_proposals=prev)
    prepared = scorer.prepare(scenes)
    assert len(prepared) == 6
    assert_same(want, scorer(prepared, poses, prev_proposals=prev), "all scenes")
    # any selection of prepared scenes, repeats and order included
    pick = torch.tensor([3, 0, 3, 5])
    got = scorer(prepared, poses[pick], scene_index=pick, prev_proposals=None if prev is None else prev[pick])
    assert_same(want[pick], got, "selection")


def test_prepared_scenes_errors_name_the_fix(small):
    scenes, poses, _, _ = small
    v1 = PDMScorer("v1")
    prepared = v1.prepare(scenes)
    with pytest.raises(ValueError, match=r"prepared for PDMScorer\('v1'.*scorer.prepare\(scenes\)"):
        PDMScorer("v2")(prepared, poses)
    with pytest.raises(ValueError, match="4 scenes but 6 scenes were prepared; pass scene_index"):
        v1(prepared, poses[:4])
    with pytest.raises(ValueError, match=r"scene_index must be in \[0, 6\).*0\.\.6"):
        v1(prepared, poses[:2], scene_index=torch.tensor([0, 6]))
    with pytest.raises(ValueError, match=r"scene_index must be an integer tensor \[B=2\]"):
        v1(prepared, poses[:2], scene_index=torch.tensor([0.0, 1.0]))
    with pytest.raises(ValueError, match=r"scene_index selects scenes of PreparedScenes.*scenes\[index\]"):
        v1(scenes, poses, scene_index=torch.arange(6))


def test_parallel_argument_is_checked():
    with pytest.raises(ValueError, match=r"parallel must be one of \('threads', 'processes'\), got 'fork'"):
        PDMScorer("v1", parallel="fork")
    with pytest.raises(ValueError, match="num_processes must be a positive number, got 0"):
        ScoringProcesses(0)


@pytest.fixture
def one_row_per_worker(monkeypatch):
    """Split even the six-scene batch over the workers."""
    monkeypatch.setattr("explorevla_rl.scoring.pipeline.MIN_ROWS_PER_WORKER", 1)
    monkeypatch.setattr("explorevla_rl.scoring.workers.MIN_ROWS_PER_PROCESS", 1)


@pytest.mark.parametrize(("version", "human_filter"), KINDS, ids=IDS)
def test_processes_score_as_one_process(small, one_row_per_worker, version, human_filter):
    scenes, poses, prev, _ = small
    prev = None if version == "v1" else prev
    kw = {"human_filter": human_filter, "return_internals": True}
    want = PDMScorer(version, **kw)(scenes, poses, prev_proposals=prev)
    scorer = PDMScorer(version, num_workers=3, parallel="processes", **kw)
    try:
        assert scorer._engine.scene_groups(6, 8, min_rows=1) == [(0, 2), (2, 4), (4, 6)]
        assert_same(want, scorer(scenes, poses, prev_proposals=prev), "scene groups in processes")
        assert scorer._engine.pool.started and scorer._engine.pool.num_processes == 2
        prepared = scorer.prepare(scenes)
        for _ in range(2):  # the second call finds the prepared scenes already in the workers
            assert_same(want, scorer(prepared, poses, prev_proposals=prev), "prepared rows in processes")
        assert all(prepared.key in kept for kept in scorer._engine.pool._kept)
    finally:
        scorer.close()


def test_a_failing_worker_raises_its_traceback_and_the_next_call_works(small, one_row_per_worker):
    scenes, poses, _, _ = small
    scorer = PDMScorer("v1", num_workers=2, parallel="processes")
    try:
        want = scorer(scenes, poses)
        pool = scorer._engine.pool
        pool.send(0, "nonsense", scorer._engine.config, ())
        failed = r"(?s)worker process 0 failed:\nTraceback.*unknown request kind 'nonsense'"
        with pytest.raises(RuntimeError, match=failed):
            pool.receive(0)
        assert torch.equal(scorer(scenes, poses)["score"], want["score"])  # no stale answer in the queue
    finally:
        scorer.close()


def test_a_killed_worker_fails_the_call_by_name_and_the_next_call_starts_new_ones(small, one_row_per_worker):
    scenes, poses, _, _ = small
    scorer = PDMScorer("v1", num_workers=2, parallel="processes")
    try:
        want = scorer(scenes, poses)
        victim = scorer._engine.pool._processes[0]
        os.kill(victim.pid, signal.SIGKILL)
        victim.join(timeout=10)
        died = rf"worker process 0 \(pid {victim.pid}\) died with exit code -9"
        with pytest.raises(RuntimeError, match=died):
            scorer(scenes, poses)
        assert scorer._engine.pool is None
        assert torch.equal(scorer(scenes, poses)["score"], want["score"])
    finally:
        scorer.close()


def test_workers_keep_only_the_latest_prepared_scenes(small, one_row_per_worker):
    scenes, poses, _, _ = small
    scorer = PDMScorer("v1", num_workers=2, parallel="processes")
    try:
        sets = [scorer.prepare(scenes) for _ in range(KEEP_PREPARED + 1)]
        for prepared in sets:
            scorer(prepared, poses)
        assert list(scorer._engine.pool._kept[0]) == [p.key for p in sets[1:]]
        want = PDMScorer("v1")(scenes, poses)["score"]
        assert torch.equal(scorer(sets[0], poses)["score"], want)  # dropped, so sent again
    finally:
        scorer.close()


def test_a_scorer_pickles_without_its_processes(small, one_row_per_worker):
    scenes, poses, _, _ = small
    scorer = PDMScorer("v1", num_workers=2, parallel="processes")
    try:
        want = scorer(scenes, poses)["score"]
        copy = pickle.loads(pickle.dumps(scorer))
        assert copy._engine.pool is None and copy.parallel == "processes"
        assert torch.equal(copy(scenes, poses)["score"], want)
        copy.close()
    finally:
        scorer.close()


def test_a_daemonic_process_scores_alone_with_a_warning(small, one_row_per_worker, monkeypatch):
    scenes, poses, _, _ = small
    scorer = PDMScorer("v1", num_workers=2, parallel="processes")
    monkeypatch.setitem(multiprocessing.current_process()._config, "daemon", True)
    with pytest.warns(RuntimeWarning, match="daemonic process .* cannot start worker processes"):
        out = scorer(scenes, poses)
    assert scorer._engine.pool is None
    assert torch.equal(out["score"], PDMScorer("v1")(scenes, poses)["score"])


def test_processes_split_smaller_batches_than_threads(small):
    """Worker processes take shares from `MIN_ROWS_PER_PROCESS` rows each, threads from
    `MIN_ROWS_PER_WORKER`: a 288-row batch is split over two processes, not over two threads."""
    from explorevla_rl.scoring.pipeline import MIN_ROWS_PER_WORKER
    from explorevla_rl.scoring.workers import MIN_ROWS_PER_PROCESS

    scenes, poses, _, _ = small
    poses = poses.repeat(1, 6, 1, 1)  # [6, 48, 8, 3]: 288 rows
    assert 2 * MIN_ROWS_PER_PROCESS <= 288 < 2 * MIN_ROWS_PER_WORKER
    want = PDMScorer("v1", return_internals=True)(scenes, poses)
    threads = PDMScorer("v1", num_workers=2, return_internals=True)
    assert threads._engine.scene_groups(6, 48, min_rows=MIN_ROWS_PER_WORKER) == [(0, 6)]
    assert_same(want, threads(scenes, poses), "threads")
    scorer = PDMScorer("v1", num_workers=2, parallel="processes", return_internals=True)
    try:
        assert_same(want, scorer(scenes, poses), "scene groups in processes")
        assert scorer._engine.pool.started  # the batch was split: a worker process scored half of it
        prepared = scorer.prepare(scenes)
        assert_same(want, scorer(prepared, poses), "prepared rows in processes")
        assert prepared.key in scorer._engine.pool._kept[0]
    finally:
        scorer.close()


_WORKER_FAULT = """
import itertools, os, signal, sys, time
from explorevla_rl.scoring import pipeline, workers
from explorevla_rl.scenes.parity_cases import case_proposals, case_to_scene, load_cases
from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scoring import PDMScorer

workers.MIN_ROWS_PER_PROCESS = pipeline.MIN_ROWS_PER_WORKER = 1  # split even a small call
cases = [c for c in itertools.islice(load_cases(sys.argv[1]), 40)
         if all(p["sampling"]["num_poses"] == 8 for p in c["proposals"])]
cases = cases[:12]  # the worker's 6 scenes' fields: about 95 kB, more than a pipe holds (64 kB)
scenes, poses = stack_scenes([case_to_scene(c) for c in cases]), case_proposals(cases)[0].poses
kw = {} if sys.argv[2] == "killed" else {"worker_timeout_s": 3.0}
scorer = PDMScorer("v1", num_workers=2, parallel="processes", **kw)
scorer(scenes, poses)
pid = scorer._engine.pool._processes[0].pid
os.kill(pid, signal.SIGKILL if sys.argv[2] == "killed" else signal.SIGSTOP)
time.sleep(0.5)
start = time.monotonic()
try:
    scorer(scenes, poses)
except (RuntimeError, TimeoutError) as err:
    print(f"{type(err).__name__} after {time.monotonic() - start:.0f} s: {err}")
print("worker gone:", not os.path.exists(f"/proc/{pid}"), flush=True)
"""


def test_a_stopped_worker_times_out_by_name_and_close_kills_it():
    """A SIGSTOPped worker hung `receive` forever; `timeout_s` fails it naming the worker, and stopping
    the pool kills the stopped process (which ignores SIGTERM until continued)."""
    pool = ScoringProcesses(1, timeout_s=1.0)
    try:
        pool.send(0, "keep", CONFIG, ("key", None))
        pool.receive(0)
        proc = pool._processes[0]
        os.kill(proc.pid, signal.SIGSTOP)
        pool.send(0, "keep", CONFIG, ("key2", None))
        stuck = rf"worker process 0 \(pid {proc.pid}\) gave no answer in \d+ s \(timeout_s=1: the process is"
        with pytest.raises(TimeoutError, match=stuck):
            pool.receive(0)
    finally:
        pool.close()
    assert not proc.is_alive()


def test_a_dead_worker_fails_at_send_instead_of_filling_its_pipe():
    pool = ScoringProcesses(1)
    try:
        pool.send(0, "keep", CONFIG, ("key", None))
        pool.receive(0)
        proc = pool._processes[0]
        os.kill(proc.pid, signal.SIGKILL)
        proc.join(timeout=10)
        died = rf"worker process 0 \(pid {proc.pid}\) died with exit code -9"
        with pytest.raises(RuntimeError, match=died):
            pool.send(0, "keep", CONFIG, ("big", torch.zeros(1 << 18)))  # 1 MiB: over a pipe
    finally:
        pool.close()


@pytest.mark.slow  # two subprocesses that import torch and score 12 cases (10 to 20 s under load)
@pytest.mark.parametrize(
    ("fault", "expected"),
    [
        ("killed", r"RuntimeError after \d+ s: PDM scoring worker process 0 \(pid \d+\) died with exit "
                   r"code -9"),
        ("stopped", r"TimeoutError after [3-9] s: PDM scoring worker process 0 \(pid \d+\) gave no answer in "
                    r"\d s \(timeout_s=3: the process is stopped or stuck\)"),
    ],
)
def test_a_dead_or_stopped_worker_fails_the_call_and_the_process_still_exits(public_cases, fault, expected):
    """A worker killed while idle: the next call fails by name and the process exits (its request queue's
    feeder thread, blocked on the dead worker's full pipe, used to hold up the exit forever). A stopped
    worker: the call fails after ``worker_timeout_s`` instead of waiting forever, and the worker is killed."""
    import re
    import subprocess
    import sys

    from .conftest import ASSET

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    try:
        run = subprocess.run([sys.executable, "-c", _WORKER_FAULT, ASSET, fault], capture_output=True,
                             text=True, env=env, timeout=120)
    except subprocess.TimeoutExpired as err:
        pytest.fail(f"the process did not exit within 120 s: {err.stdout!r}")
    assert run.returncode == 0, run.stderr[-3000:]
    assert re.search(expected, run.stdout), run.stdout
    assert "worker gone: True" in run.stdout
