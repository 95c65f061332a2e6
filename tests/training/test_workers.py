"""Reward workers: the GRPO collection on TorchRL's `MultiSyncCollector` with worker processes.

The worker tests start 2 spawned processes each (a few seconds on 2 cores); everything else runs in this
process. `make_run` (a generated dataset and a stage-1 checkpoint with a calibrated normalizer) is shared
with the determinism and soak tests.
"""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.training import builders
from explorevla_rl.training.config import GRPOConfig, small_cpu
from explorevla_rl.world_model.checkpoint import save_checkpoint
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer

IMAGE_HW = (16, 32)
OBS_KEYS = [schema.IMAGE_KEY, schema.STATE_KEY, schema.COMMAND_KEY, schema.LANGUAGE_KEY,
            schema.SCENE_INDEX_KEY, schema.GROUP_ID_KEY, schema.PADDING_KEY, schema.ACTION_KEY]


def make_run(root: Path, *, num_scenes: int = 8, calibrated: bool = True) -> tuple[Path, Path]:
    """A synthetic scene dataset (``num_scenes``, 1/4 test) and a tiny stage-1 checkpoint under ``root``."""
    from explorevla_rl.scenes.synthetic.generate import generate_dataset

    scenes = generate_dataset(root / "scenes", num_scenes=num_scenes, seed=3, test_fraction=0.25,
                              image_hw=IMAGE_HW)
    torch.manual_seed(0)
    tokenizer = TokenizerConfig(image_hw=IMAGE_HW, downsample=8, codebook_size=16, base_channels=8,
                                max_channels=16)
    model = UnifiedModel(ModelConfig(tokenizer=tokenizer, dim=16, num_layers=1, num_heads=2))
    normalizer = None
    if calibrated:
        normalizer = EntropyNormalizer()
        normalizer.calibrate(torch.tensor([2.70, 2.72, 2.74]), torch.tensor([2.76, 2.78, 2.80]))
    stage1 = save_checkpoint(root / "stage1", model, normalizer)
    return scenes, stage1


def run_config(root: Path, scenes: Path, stage1: Path, **changes) -> GRPOConfig:
    """The tiniest real GRPO run: 2 scenes x G=4 per step, safety-gated PDMS + bonus, CSV logs off."""
    values = dict(scenes=str(scenes), stage1_checkpoint=str(stage1), out_dir=str(root / "run"), group_size=4,
                  batch_size=8, minibatch_size=8, steps=3, epochs=1, lora_rank=2, lora_alpha=4,
                  checkpoint_every=1, logger="none", progress=False, eval_max_scenes=2, device="cpu",
                  safety_delta=0.0)
    values.update(changes)
    return small_cpu(**values)


@pytest.fixture(scope="module")
def run_files(tmp_path_factory):
    return make_run(tmp_path_factory.mktemp("workers"))


@pytest.fixture(autouse=True)
def _one_thread_children(monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "1")


def _parts(config: GRPOConfig):
    device = torch.device("cpu")
    model, normalizer = builders.build_model(config, device)
    actor = builders.build_actor(model)
    env = builders.build_env(config, None, builders.build_reward(config, model, normalizer), device)
    return model, actor, env


# --------------------------------------------------------------------------------------------------
# In this process: the worker's env and reward against the learner's
def test_worker_reward_equals_the_learners_for_the_same_scenes_and_actions(run_files, tmp_path):
    config = run_config(tmp_path, *run_files, collector_workers=2)
    _, actor, env = _parts(config)
    worker_env = builders.make_worker_env(config.to_dict(), rank=0, world_size=1, worker=1, device=None)
    assert worker_env.batch_size == (4,)  # 1 scene x G per worker: 2 workers share the 2 scenes
    assert worker_env.sampler.shard.index == 1 and worker_env.sampler.shard.count == 2
    td = worker_env.reset()
    assert set(td[schema.SCENE_INDEX_KEY].tolist()) <= {1, 3, 5}  # worker 1 of 2 owns the odd scenes
    td = actor(td)
    mine = worker_env.step(td)
    # the learner's reward (the LoRA policy with adapters off as world model) in an env of the same size
    one_scene = config.replace(batch_size=4, minibatch_size=4, collector_workers=0)
    learner = builders.build_env(one_scene, None, env.reward_module, torch.device("cpu")).step(
        td.select(*OBS_KEYS))
    torch.testing.assert_close(mine["next", "reward"], learner["next", "reward"], rtol=0, atol=0)
    for key in ("pdms", "bonus", "entropy", "bonus_contribution"):
        torch.testing.assert_close(mine["next", "reward_terms", key], learner["next", "reward_terms", key],
                                   rtol=0, atol=0)
    assert bool((mine["next", "reward_terms", "bonus"] > 0).all())  # the world model was really queried


def test_worker_settings_that_cannot_work_fail_before_any_process_starts(tmp_path):
    scenes, stage1 = make_run(tmp_path / "few", num_scenes=4)  # 3 train scenes
    config = run_config(tmp_path, scenes, stage1, batch_size=16, minibatch_size=8, collector_workers=4)
    _, actor, env = _parts(config)
    with pytest.raises(ValueError, match=r"collector_workers=4 x world_size=1 = 4 scene shards, but the "
                                         r"training scenes hold only 3.*set collector_workers <= 3"):
        builders.build_collector(config, env, actor, num_steps=1)
    # a running normalizer cannot be shared by the workers
    scenes, running = make_run(tmp_path / "running", calibrated=False)
    config = run_config(tmp_path, scenes, running, collector_workers=2)
    _, actor, env = _parts(config)
    with pytest.raises(ValueError, match=r"collector_workers=2 with reward='safety_gated'.*no calibrated"):
        builders.build_collector(config, env, actor, num_steps=1)
    with pytest.raises(ValueError, match=r"no calibrated \(fixed\) entropy normalizer"):
        builders.make_worker_env(config.to_dict(), rank=0, world_size=1, worker=0, device=None)
    # a reward that cannot be pickled into a worker
    lam = lambda td, scenes: td["action"][:, 0, 0]  # noqa: E731
    lam.name = "lam"
    env = builders.build_env(config, None, [lam], torch.device("cpu"))
    with pytest.raises(TypeError, match=r"the env's reward \(RewardModule\) cannot be sent to worker "
                                        r"processes"):
        builders.build_collector(config, env, actor, num_steps=1)


def test_workers_must_split_the_scenes_of_a_collection():
    with pytest.raises(ValueError, match=r"collector_workers=3 does not divide the 4 scenes of a collection.*"
                                         r"one of \[1, 2, 4\]"):
        GRPOConfig(group_size=8, batch_size=32, collector_workers=3)
    with pytest.raises(ValueError, match=r"collector_workers=-1 must be an int >= 0"):
        GRPOConfig(collector_workers=-1)
    with pytest.raises(ValueError, match=r"collector_backend='slurm' is not one of \('process', 'ray'\)"):
        GRPOConfig(collector_backend="slurm")


@pytest.mark.skipif(importlib.util.find_spec("ray") is not None, reason="ray is installed")
def test_ray_backend_without_ray_names_the_install(run_files, tmp_path):
    config = run_config(tmp_path, *run_files, collector_workers=2, collector_backend="ray")
    _, actor, env = _parts(config)
    with pytest.raises(ImportError, match=r"needs the 'ray' package: pip install ray"):
        builders.build_collector(config, env, actor, num_steps=1)


def test_seed_collection_in_process_seeds_the_env(run_files, tmp_path):
    config = run_config(tmp_path, *run_files)
    _, actor, env = _parts(config)
    collector = builders.build_collector(config, env, actor, num_steps=2)
    try:
        draws = []
        for _ in range(2):
            builders.seed_collection(env, collector, 123)
            draws.append(next(iter(collector))[schema.SCENE_INDEX_KEY].reshape(-1))
    finally:
        collector.shutdown()
    assert torch.equal(draws[0], draws[1])


# --------------------------------------------------------------------------------------------------
# Worker processes
def test_two_workers_collect_whole_groups_scored_like_the_learner(run_files, tmp_path):
    config = run_config(tmp_path, *run_files, collector_workers=2)
    _, actor, env = _parts(config)
    one_scene = config.replace(batch_size=4, minibatch_size=4, collector_workers=0)
    learner_env = builders.build_env(one_scene, None, env.reward_module, torch.device("cpu"))
    collector = builders.build_collector(config, env, actor, num_steps=3)
    try:
        assert type(collector).__name__ == "MultiSyncCollector"
        iterator = iter(collector)
        batches = []
        for seed in (11, 12, 11):
            builders.seed_collection(env, collector, seed)
            batches.append(next(iterator).reshape(-1))
    finally:
        collector.shutdown()
    first, second, again = batches
    for rows in batches:
        assert rows.batch_size == (config.batch_size,)
        group_id = rows[schema.GROUP_ID_KEY].reshape(-1, config.group_size)  # [B, G]
        assert bool((group_id == group_id[:, :1]).all())
        index = rows[schema.SCENE_INDEX_KEY].reshape(-1, config.group_size)[:, 0].tolist()
        assert index[0] % 2 == 0 and index[1] % 2 == 1  # worker 0 owns even scene indices, worker 1 odd
        # the learner's reward gives the same values for the same scenes and actions (bit for bit, each
        # worker's rows scored as one batch of the same size, as the worker did)
        for half in rows.split(config.group_size):
            learner = learner_env.step(half.select(*OBS_KEYS))
            torch.testing.assert_close(half["next", "reward"], learner["next", "reward"], rtol=0, atol=0)
            torch.testing.assert_close(half["next", "reward_terms", "bonus"],
                                       learner["next", "reward_terms", "bonus"], rtol=0, atol=0)
    # the same seed gives the same scenes and the same sampled trajectories
    assert torch.equal(first[schema.SCENE_INDEX_KEY], again[schema.SCENE_INDEX_KEY])
    assert torch.equal(first[schema.ACTION_KEY], again[schema.ACTION_KEY])
    assert not torch.equal(first[schema.ACTION_KEY], second[schema.ACTION_KEY])


@pytest.mark.slow
def test_grpo_steps_with_two_reward_workers(run_files, tmp_path):
    from explorevla_rl.training.grpo import train_grpo

    config = run_config(tmp_path, *run_files, collector_workers=2, steps=3, learning_rate=1e-2)
    summary = train_grpo(config, eval_fn=lambda actor, config: {"pdms": 0.0})
    assert [h["step"] for h in summary["history"]] == [1, 2, 3]
    # one update per step (epochs=1, one minibatch): a ratio of 1 at steps 2 and 3 means the workers
    # sampled with the weights of the previous update (update_policy_weights_ reached them). "1" up to the
    # float32 rounding of log-probs of magnitude ~1e2 recomputed in another process (the kinematic noise's
    # least-squares coefficients: 2e-5 observed); stale weights after an lr 1e-2 step move it by > 1e-2
    for h in summary["history"]:
        assert h["policy/ratio_max"] == pytest.approx(1.0, abs=1e-4), h["step"]
    assert summary["history"][1]["optim/grad_norm"] > 0
    assert all(torch.isfinite(torch.tensor(h["reward/total"])) for h in summary["history"])
    assert summary["history"][0]["reward/bonus"] > 0  # scored with the world model in the workers
    assert Path(summary["checkpoint"]).is_file()
    assert os.environ["OMP_NUM_THREADS"] == "1"


@pytest.mark.slow
def test_ray_workers_collect_whole_groups(run_files, tmp_path):
    pytest.importorskip("ray")
    config = run_config(tmp_path, *run_files, collector_workers=2, collector_backend="ray")
    _, actor, env = _parts(config)
    collector = builders.build_collector(config, env, actor, num_steps=1)
    try:
        assert type(collector).__name__ == "RayCollector"
        builders.seed_collection(env, collector, 7)
        rows = next(iter(collector)).reshape(-1)
    finally:
        collector.shutdown()
    assert rows.batch_size == (config.batch_size,)
    group_id = rows[schema.GROUP_ID_KEY].reshape(-1, config.group_size)  # [B, G]
    assert bool((group_id == group_id[:, :1]).all())
    torch.testing.assert_close(rows["next", "reward"], env.step(rows.select(*OBS_KEYS))["next", "reward"],
                               rtol=1e-5, atol=1e-6)
