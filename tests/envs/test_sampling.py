import pytest
import torch

from explorevla_rl.envs.sampling import (
    RandomSampler,
    ScenesExhausted,
    SequentialSampler,
    Shard,
    make_sampler,
)


def test_shards_partition_the_indices():
    shards = [Shard(rank=r, world_size=2, worker=w, num_workers=3) for r in range(2) for w in range(3)]
    got = torch.cat([s.indices(20) for s in shards]).sort().values
    assert got.tolist() == list(range(20))
    assert [s.index for s in shards] == [0, 1, 2, 3, 4, 5]


@pytest.mark.parametrize("arg, expected", [(None, Shard()), ((1, 3), Shard(1, 3)),
                                           ((1, 2, 1, 2), Shard(1, 2, 1, 2))])
def test_shard_from_arg(arg, expected):
    assert Shard.from_arg(arg) == expected


@pytest.mark.parametrize("kwargs, match", [({"rank": 2, "world_size": 2}, "rank must be in"),
                                           ({"worker": 1, "num_workers": 1}, "worker must be in"),
                                           ({"world_size": 0}, "world_size must be")])
def test_bad_shard(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Shard(**kwargs)


def test_shard_from_arg_rejects_junk():
    with pytest.raises(TypeError, match="rank, world_size"):
        Shard.from_arg((1, 2, 3))


def test_random_sampler_is_seeded_and_covers_epochs():
    a = RandomSampler(7, batch_size=3, seed=5)
    b = RandomSampler(7, batch_size=3, seed=5)
    draws_a = torch.cat([a.sample()[0] for _ in range(7)])  # 21 draws = 3 epochs
    draws_b = torch.cat([b.sample()[0] for _ in range(7)])
    assert torch.equal(draws_a, draws_b)
    for epoch in range(3):
        assert sorted(draws_a[epoch * 7:(epoch + 1) * 7].tolist()) == list(range(7))
    c = RandomSampler(7, batch_size=3, seed=6)
    assert not torch.equal(torch.cat([c.sample()[0] for _ in range(7)]), draws_a)
    a.set_seed(5)
    assert torch.equal(a.sample()[0], draws_b[:3])


def test_random_sampler_stays_in_its_shard():
    s = RandomSampler(10, batch_size=4, shard=(1, 3), seed=0)
    draws = torch.cat([s.sample()[0] for _ in range(5)])
    assert set(draws.tolist()) == {1, 4, 7}


def test_random_sampler_empty_shard_error():
    with pytest.raises(ValueError, match="owns no scenes"):
        RandomSampler(2, batch_size=1, shard=(2, 3))


def test_sequential_walk_once_with_padding_then_exhausted():
    s = SequentialSampler(7, batch_size=3, shard=(0, 2))  # indices 0, 2, 4, 6
    idx1, pad1 = s.sample()
    idx2, pad2 = s.sample()
    assert idx1.tolist() == [0, 2, 4] and not pad1.any()
    assert idx2.tolist() == [6, 6, 6] and pad2.tolist() == [False, True, True]
    assert s.exhausted and s.remaining == 0
    with pytest.raises(ScenesExhausted, match="shard 0 of 2"):
        s.sample()
    s.restart()
    assert s.sample()[0].tolist() == [0, 2, 4]


def test_sequential_shards_score_every_scene_exactly_once():
    seen = []
    for worker in range(3):
        s = SequentialSampler(11, batch_size=2, shard=Shard(worker=worker, num_workers=3))
        while not s.exhausted:
            idx, pad = s.sample()
            seen += idx[~pad].tolist()
    assert sorted(seen) == list(range(11))


def test_make_sampler_rejects_unknown_kind():
    with pytest.raises(ValueError, match="sampling must be one of"):
        make_sampler("shuffled", 3, batch_size=1)


def test_shard_from_distributed_without_a_process_group():
    assert Shard.from_distributed(worker=1, num_workers=2) == Shard(0, 1, 1, 2)


@pytest.mark.parametrize("shard", [(5, 8), (1, 2, 5, 8)])
def test_a_shard_beyond_the_scene_count_owns_no_scenes_and_says_so(shard):
    """Shard 5 of 8 over 3 scenes raised torch's 'upper bound and lower bound inconsistent with step sign'."""
    assert Shard.from_arg(shard).indices(3).tolist() == []
    with pytest.raises(ValueError, match=r"shard \d+ of \d+ owns no scenes: the dataset has only 3"):
        RandomSampler(3, batch_size=2, shard=shard)
    walk = SequentialSampler(3, batch_size=2, shard=shard)
    assert walk.exhausted
    with pytest.raises(ScenesExhausted, match=r"shard \d+ of \d+ \(0 of 3 scenes\)"):
        walk.sample()
