"""Two gloo ranks under torchrun train what one process trains: GRPO and stage 1.

Tolerance: the ranks compute the same sums in other groupings (each rank's forward sees half the rows,
DDP adds two half-batch gradient means, the loss diagnostics are averaged over ranks), so float32 results
agree to rounding, not bit for bit. Parameters: within 1e-4 absolute after 12 Adam steps at lr 1e-2
(Adam divides each gradient by its own running size, so a rounding difference in a small gradient moves
the step; observed below 1e-6 on one x86_64 CPU and up to 1.8e-5 on another, while the LoRA B matrices,
zero at the start, move by up to 0.1). Logged scalars: within 1e-3 relative or 1e-5 absolute (the GRPO
objective and the KL estimates are means of differences of log-probabilities of magnitude ~1e2, and the
kinematic noise model's log-probabilities go through a least-squares solve for its coefficients: 2e-5
relative was observed, and 1.5e-4 on step 3's largest ratio on the second CPU; near zero only an
absolute bound means anything). Both ranks end with the same parameters exactly (DDP hands them the
same averaged gradients).
"""

import pytest
import torch

from . import ddp_job
from .launch import torchrun_job

PARAM_ATOL = 1e-4
LONG_RUN_PARAM_ATOL = 3e-4  # 4 GRPO steps (16 Adam steps at lr 1e-2): rounding grows with the steps
SCALAR_RTOL = 1e-3
SCALAR_ATOL = 1e-5


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("ddp")
    ddp_job.make_stage1_checkpoint(tmp / "stage1")
    ranks = torchrun_job("stage1,grpo", tmp, tmp / "two", nproc=2, timeout_s=150)
    return tmp, ranks


def _assert_same_params(one: dict, two: dict, *, atol: float) -> None:
    assert one.keys() == two.keys() and one
    for name, value in one.items():
        if value.is_floating_point():
            worst = float((two[name] - value).abs().max())
            assert worst <= atol, f"{name}: largest difference {worst:.3g} > {atol:g}"
        else:
            assert torch.equal(two[name], value), name


def test_two_rank_grpo_equals_one_process(runs):
    tmp, ranks = runs
    one = ddp_job.run_grpo(tmp, tmp / "one_grpo")
    two = ranks[0]["grpo"]
    _assert_same_params(one["trainable"], two["trainable"], atol=PARAM_ATOL)
    _assert_same_params(ranks[1]["grpo"]["trainable"], two["trainable"], atol=0.0)  # ranks agree exactly
    assert any(float(v.abs().sum()) > 0 for k, v in one["trainable"].items() if "lora_B" in k)  # it trained
    assert [h["step"] for h in two["history"]] == [1, 2, 3]
    for mine, theirs in zip(one["history"], two["history"], strict=True):
        keys = {k for k in mine if not k.startswith("perf/")}
        assert keys == {k for k in theirs if not k.startswith("perf/")}
        for key in sorted(keys):
            expected = pytest.approx(mine[key], rel=SCALAR_RTOL, abs=SCALAR_ATOL)
            assert theirs[key] == expected, (mine["step"], key)


def test_two_rank_stage1_equals_one_process(runs, tmp_path):
    _, ranks = runs
    one = ddp_job.run_stage1(tmp_path / "one_stage1")
    _assert_same_params(one["params"], ranks[0]["stage1"]["params"], atol=PARAM_ATOL)
    _assert_same_params(ranks[1]["stage1"]["params"], ranks[0]["stage1"]["params"], atol=0.0)


@pytest.mark.slow
def test_two_rank_grpo_stopped_and_resumed_equals_the_uninterrupted_run(tmp_path):
    ddp_job.make_stage1_checkpoint(tmp_path / "stage1")
    torchrun_job("grpo_stop", tmp_path, tmp_path / "two", nproc=2, timeout_s=150)
    ranks = torchrun_job("grpo_four,grpo_resume", tmp_path, tmp_path / "two", nproc=2, timeout_s=150)
    resumed, straight = ranks[0]["grpo_resume"], ranks[0]["grpo_four"]
    assert [h["step"] for h in resumed["history"]] == [1, 2, 3, 4]
    _assert_same_params(straight["trainable"], resumed["trainable"], atol=0.0)  # a resume changes nothing
    # and the run is still the one-process run, to rounding: 16 Adam steps at lr 1e-2 amplify the float32
    # grouping differences of the two ranks (7.4e-5 observed after 4 steps, below 1e-6 after 3)
    one = ddp_job.run_grpo(tmp_path, tmp_path / "one", steps=4, checkpoint_every=1)
    _assert_same_params(one["trainable"], straight["trainable"], atol=LONG_RUN_PARAM_ATOL)


@pytest.mark.slow
def test_a_bad_batch_on_one_rank_is_skipped_on_every_rank(tmp_path):
    ddp_job.make_stage1_checkpoint(tmp_path / "stage1")
    ranks = torchrun_job("grpo_nan", tmp_path, tmp_path / "two", nproc=2, timeout_s=150)
    for rank in ranks:
        run = rank["grpo_nan"]
        assert [h["train/skipped_batches"] for h in run["history"]] == [1.0, 2.0]
        assert all(float(v.abs().sum()) == 0 for k, v in run["trainable"].items() if "lora_B" in k)
    # rank 0 reports it, with the rows of rank 1's share of the gathered batch (rows 8..15 of 16)
    assert any("'rank1_nan') on 8 of 16 rows (first rows [8, 9, 10, 11, 12])" in w
               for w in ranks[0]["grpo_nan"]["warnings"])
    _assert_same_params(ranks[0]["grpo_nan"]["trainable"], ranks[1]["grpo_nan"]["trainable"], atol=0.0)


@pytest.mark.slow
def test_two_rank_stage1_resumed_equals_one_process(tmp_path):
    ranks = torchrun_job("stage1,stage1_more", tmp_path, tmp_path / "two", nproc=2, timeout_s=200)
    ddp_job.run_stage1(tmp_path / "one" / "stage1")
    one = ddp_job.run_stage1(tmp_path / "one" / "stage1", sft_steps=4, resume=True)
    _assert_same_params(one["params"], ranks[0]["stage1_more"]["params"], atol=PARAM_ATOL)
    log = tmp_path / "two" / "stage1" / "logs" / "stage1" / "scalars" / "loss.csv"
    assert [int(line.split(",")[0]) for line in log.read_text().split()] == list(range(6))  # rank 0 logs
