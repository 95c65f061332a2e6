import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.training.metrics import ForwardTimer, loss_scalars, reward_scalars


def _rows():
    return TensorDict({
        ("next", "reward"): torch.tensor([[1.45], [0.5], [0.95], [0.95]]),
        ("next", "reward_terms", "pdms"): torch.tensor([0.95, 0.5, 0.95, 0.95]),
        ("next", "reward_terms", "bonus_contribution"): torch.tensor([0.5, 0.0, 0.0, 0.0]),
        ("next", "reward_terms", "gate_open"): torch.tensor([True, False, True, True]),
        ("next", "reward_terms", "invalid"): torch.tensor([False, False, False, True]),
        "group_id": torch.tensor([0, 0, 1, 1]),
        "advantage": torch.tensor([0.7, -0.7, 0.0, 0.0]),
    }, batch_size=[4])


def test_reward_scalars_hand_computed():
    rows = _rows()
    terms = rows["next", "reward_terms"]
    s = reward_scalars(rows, quality=terms["pdms"], bonus=terms["bonus_contribution"])
    assert s["reward/total"] == pytest.approx((1.45 + 0.5 + 0.95 + 0.95) / 4)
    assert s["reward/gate_open"] == 0.75 and s["reward/invalid"] == 0.25
    # group 0: |Q~| = 0.225 + 0.225, |B~| = 0.25 + 0.25; group 1 has no spread
    assert s["advantage/bonus_share"] == pytest.approx(0.5 / 0.95)
    assert s["advantage/zero_variance_groups"] == 0.5
    assert s["advantage/abs_mean"] == pytest.approx(0.35)


def test_reward_scalars_without_a_quality_part_leave_the_bonus_share_out():
    rows = _rows()
    assert "advantage/bonus_share" not in reward_scalars(rows, quality=None, bonus=None)
    terms = rows["next", "reward_terms"]
    assert reward_scalars(rows, quality=terms["pdms"], bonus=None)["advantage/bonus_share"] == 0.0


def test_loss_scalars_mean_and_max():
    outs = [TensorDict({"loss_objective": torch.tensor(-1.0), "loss_kl": torch.tensor(0.5),
                        "ratio_max": torch.tensor(r), "clip_fraction": torch.tensor(c)}, batch_size=[])
            for r, c in ((1.0, 0.0), (1.5, 0.5))]
    s = loss_scalars(outs, [torch.tensor(2.0), torch.tensor(4.0)])
    assert s["policy/ratio_max"] == 1.5 and s["policy/clip_fraction"] == 0.25
    assert s["loss/total"] == pytest.approx(-0.5) and s["optim/grad_norm"] == 3.0
    with pytest.raises(ValueError, match="at least one minibatch"):
        loss_scalars([], [])


def test_forward_timer_counts_calls_until_reset():
    module = torch.nn.Linear(2, 2)
    timer = ForwardTimer(module)
    module(torch.ones(1, 2))
    module(torch.ones(1, 2))
    assert timer.calls == 2 and timer.seconds > 0
    timer.reset()
    assert (timer.calls, timer.seconds) == (0, 0.0)
    timer.remove()
    module(torch.ones(1, 2))
    assert timer.calls == 0


def test_perf_scalars_from_the_stopwatch_phases():
    from explorevla_rl.training.metrics import perf_scalars
    from explorevla_rl.training.stopwatch import Stopwatch

    watch = Stopwatch()
    for name, seconds in (("collect", 3.0), ("sample", 1.0), ("update", 1.0), ("comm", 0.25)):
        watch.add(name, seconds)
    assert perf_scalars(watch, scenes=8) == {"perf/collect_s": 3.0, "perf/sample_s": 1.0, "perf/env_s": 2.0,
                                             "perf/update_s": 1.0, "perf/comm_s": 0.25,
                                             "perf/scenes_per_s": 2.0}
    watch.reset()
    watch.add("sample", 0.5)  # a forward hook can overlap the collect phase's ends: env time never negative
    assert perf_scalars(watch, scenes=8)["perf/env_s"] == 0.0
