import pytest
import torch

from explorevla_rl.distributed.functional import combine_ess, rank_minibatch_rows, shard_bounds, split_seed
from explorevla_rl.losses.functional import effective_sample_size


def test_shares_concatenate_to_the_whole_in_order():
    shares = [shard_bounds(12, rank=r, world_size=3) for r in range(3)]
    assert shares == [(0, 4), (4, 8), (8, 12)]
    assert shard_bounds(5, rank=0, world_size=1) == (0, 5)


def test_uneven_shares_and_bad_ranks_are_refused():
    with pytest.raises(ValueError, match=r"7 scenes cannot be split evenly over world_size=2.*by 2"):
        shard_bounds(7, rank=0, world_size=2, what="scenes")
    with pytest.raises(ValueError, match=r"rank must be in \[0, world_size=2\), got 2"):
        shard_bounds(8, rank=2, world_size=2)
    with pytest.raises(ValueError, match="world_size must be an int >= 1"):
        shard_bounds(8, rank=0, world_size=0)


def test_rank_minibatch_rows_keep_whole_groups():
    index = torch.tensor([8, 9, 10, 11, 0, 1, 2, 3, 4, 5, 6, 7, 12, 13, 14, 15])  # groups 2, 0, 1, 3 (G = 4)
    first = rank_minibatch_rows(index, group_size=4, rank=0, world_size=2)
    second = rank_minibatch_rows(index, group_size=4, rank=1, world_size=2)
    assert first.tolist() == [8, 9, 10, 11, 0, 1, 2, 3]
    assert torch.equal(torch.cat([first, second]), index)
    with pytest.raises(ValueError, match="groups per minibatch"):
        rank_minibatch_rows(index[:12], group_size=4, rank=0, world_size=2)  # 3 groups over 2 ranks
    with pytest.raises(ValueError, match="not made of whole groups"):
        rank_minibatch_rows(index[:6], group_size=4, rank=0, world_size=1)


def test_split_seed_streams_are_distinct_and_stable():
    seeds = {split_seed(s, k) for s in range(20) for k in range(5)}
    assert len(seeds) == 100 and all(0 <= s < 2**62 for s in seeds)
    assert split_seed(7, 1) == split_seed(7, 1)


def test_combine_ess_equals_the_ess_of_the_union():
    log_w = torch.randn(12, dtype=torch.float64)
    parts = log_w.view(3, 4)
    mean = parts.exp().mean(-1)
    ess = torch.stack([effective_sample_size(p) for p in parts])
    combined = combine_ess(mean, ess, torch.full((3,), 4.0, dtype=torch.float64))
    assert float(combined) == pytest.approx(float(effective_sample_size(log_w)), rel=1e-12)
