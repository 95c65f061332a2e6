import pytest
import torch

from explorevla_rl.world_model.normalizer import EntropyNormalizer


def test_bounds_are_percentiles_of_expert_and_perturbed():
    expert = torch.arange(101.0)  # percentiles are exact
    perturbed = torch.arange(100.0, 201.0)
    n = EntropyNormalizer(low_percentile=5, high_percentile=95)
    n.calibrate(expert, perturbed)
    assert n.low == pytest.approx(5.0) and n.high == pytest.approx(195.0)
    assert n(torch.tensor([5.0, 100.0, 195.0])).tolist() == pytest.approx([0.0, 0.5, 1.0])


def test_clipping_to_unit_interval():
    n = EntropyNormalizer()
    n.calibrate(torch.tensor([1.0, 1.0]), torch.tensor([3.0, 3.0]))
    b = n(torch.tensor([-5.0, 0.0, 2.0, 10.0]))
    assert b.tolist() == [0.0, 0.0, 0.5, 1.0]


def test_equal_bounds_are_guarded():
    n = EntropyNormalizer()
    n.calibrate(torch.ones(4))
    b = n(torch.tensor([0.5, 1.0, 1.5]))
    assert torch.isfinite(b).all() and b.tolist() == [0.0, 0.0, 1.0]


def test_not_calibrated_and_bad_arguments():
    with pytest.raises(RuntimeError, match="not calibrated"):
        EntropyNormalizer()(torch.ones(2))
    with pytest.raises(ValueError, match="mode must be one of"):
        EntropyNormalizer(mode="per_group")
    with pytest.raises(ValueError, match=r"high bound .* below low bound"):
        EntropyNormalizer().calibrate(torch.tensor([5.0, 5.0]), torch.tensor([1.0, 1.0]))


def test_running_mode_moves_towards_batches_and_freezes_in_eval():
    n = EntropyNormalizer(mode="running", low_percentile=0, high_percentile=100, momentum=0.5)
    n(torch.tensor([0.0, 2.0]))
    assert (n.low, n.high) == (0.0, 2.0)
    n(torch.tensor([2.0, 4.0]))
    assert (n.low, n.high) == (1.0, 3.0)
    n.training = False
    n(torch.tensor([100.0]))
    assert (n.low, n.high) == (1.0, 3.0)


def test_state_dict_round_trip():
    n = EntropyNormalizer(low_percentile=1, high_percentile=99)
    n.calibrate(torch.rand(50), torch.rand(50) + 1)
    m = EntropyNormalizer.from_state_dict(n.state_dict())
    x = torch.rand(10) * 3
    assert torch.equal(n(x), m(x)) and m.state_dict() == n.state_dict()
    with pytest.raises(KeyError, match="missing"):
        EntropyNormalizer().load_state_dict({"mode": "fixed"})


def test_non_strict_calibration_warns_and_collapses():
    n = EntropyNormalizer()
    with pytest.warns(UserWarning, match="below low bound"):
        n.calibrate(torch.tensor([5.0, 5.0]), torch.tensor([1.0, 1.0]), strict=False)
    assert n.low == n.high == 5.0
    assert n(torch.tensor([4.0, 6.0])).tolist() == [0.0, 1.0]
