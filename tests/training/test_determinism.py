"""Determinism: the same seed and the same number of collector workers give the same numbers, run to run."""

from __future__ import annotations

import pytest
import torch

from explorevla_rl.training.checkpoint import read_training_state
from explorevla_rl.training.grpo import train_grpo

from .test_workers import make_run, run_config

#: per-step scalars that depend on the data and the updates (timings excluded)
COMPARED = ("reward/total", "reward/pdms", "reward/bonus", "policy/kl_ref", "optim/grad_norm",
            "policy/clip_fraction")


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("determinism"))


def _no_eval(actor, config):
    return {"pdms": 0.0}


def _run(root, files, name, **changes):
    config = run_config(root, *files, out_dir=str(root / name), checkpoint_every=0, **changes)
    summary = train_grpo(config, eval_fn=_no_eval)
    return summary["history"], read_training_state(summary["checkpoint"])["trainable"]


def _assert_same(first, second):
    (history_a, params_a), (history_b, params_b) = first, second
    assert len(history_a) == len(history_b) > 0
    for a, b in zip(history_a, history_b):
        for key in COMPARED:
            assert a[key] == b[key], (a["step"], key)
    assert params_a.keys() == params_b.keys() and params_a
    for name in params_a:
        assert torch.equal(params_a[name], params_b[name]), name


def test_in_process_runs_with_the_same_seed_are_identical(run_files, tmp_path):
    first = _run(tmp_path, run_files, "a", steps=3, seed=5)
    _assert_same(first, _run(tmp_path, run_files, "b", steps=3, seed=5))
    other_history, _ = _run(tmp_path, run_files, "c", steps=3, seed=6)
    assert [h["reward/total"] for h in other_history] != [h["reward/total"] for h in first[0]]


@pytest.mark.slow
def test_two_worker_runs_with_the_same_seed_are_identical(run_files, tmp_path):
    first = _run(tmp_path, run_files, "a", steps=3, seed=5, collector_workers=2)
    _assert_same(first, _run(tmp_path, run_files, "b", steps=3, seed=5, collector_workers=2))


@pytest.mark.slow
def test_a_two_worker_run_stopped_and_resumed_matches_the_uninterrupted_one(run_files, tmp_path):
    straight = _run(tmp_path, run_files, "straight", steps=4, seed=3, collector_workers=2)
    config = run_config(tmp_path, *run_files, out_dir=str(tmp_path / "stopped"), steps=4, seed=3,
                        collector_workers=2, checkpoint_every=1)
    first = train_grpo(config.replace(stop_after=2), eval_fn=_no_eval)
    assert first["stopped_early"]
    resumed = train_grpo(config.replace(resume=True), eval_fn=_no_eval)
    _assert_same(straight, (resumed["history"], read_training_state(resumed["checkpoint"])["trainable"]))
