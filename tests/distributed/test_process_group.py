import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.distributed.process_group import (
    DistInfo,
    all_gather_rows,
    all_reduce,
    any_rank,
    barrier,
    broadcast_object,
    distributed_session,
    info,
    rank_device,
    resolve_backend,
)


def test_single_process_collectives_are_identities():
    with distributed_session() as dist_info:
        assert dist_info == DistInfo() and info() == DistInfo()
        barrier()
        x = torch.tensor([1.0, 2.0])
        assert all_reduce(x, op="max").tolist() == [1.0, 2.0]
        assert any_rank(True) and not any_rank(False)
        assert broadcast_object({"a": 1}) == {"a": 1}


def test_all_gather_rows_keeps_tensor_entries_only():
    rows = TensorDict({"a": torch.arange(3), ("next", "ok"): torch.ones(3, dtype=torch.bool)}, batch_size=[3])
    rows.set("language_instruction", ["go", "stop", "left"])
    out = all_gather_rows(rows)
    assert set(out.keys(include_nested=True, leaves_only=True)) == {"a", ("next", "ok")}
    assert out["a"].tolist() == [0, 1, 2]


def test_backend_and_device_resolution():
    assert resolve_backend("auto", torch.device("cpu")) == "gloo"
    assert resolve_backend("auto", torch.device("cuda")) == "nccl"
    with pytest.raises(ValueError, match=r"backend='nccl' needs a CUDA device.*use backend='gloo'"):
        resolve_backend("nccl", torch.device("cpu"))
    with pytest.raises(ValueError, match="is not one of"):
        resolve_backend("mpi", torch.device("cpu"))
    assert rank_device(torch.device("cuda"), 3) == torch.device("cuda", 3)
    assert rank_device(torch.device("cuda", 1), 3) == torch.device("cuda", 1)
    assert rank_device(torch.device("cpu"), 3) == torch.device("cpu")


def test_a_half_set_torchrun_environment_is_refused(monkeypatch):
    monkeypatch.setenv("WORLD_SIZE", "2")
    monkeypatch.delenv("MASTER_ADDR", raising=False)
    monkeypatch.delenv("RANK", raising=False)
    expected = r"WORLD_SIZE=2 but \['RANK', 'MASTER_ADDR'.*launch with `torchrun"
    with pytest.raises(RuntimeError, match=expected), distributed_session():
        pass
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(ValueError, match="WORLD_SIZE='two' is not an integer"), distributed_session():
        pass
