import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.training.guards import batch_keys, describe, find_non_finite, non_finite_losses


def _batch(n=6):
    return TensorDict({"action": torch.zeros(n, 8, 3), "action_log_prob": torch.zeros(n),
                       "loc": torch.zeros(n, 8, 3), "scale": torch.ones(n, 8, 3),
                       ("next", "reward"): torch.zeros(n, 1),
                       ("next", "reward_terms", "pdms"): torch.zeros(n),
                       ("next", "reward_terms", "gate_open"): torch.zeros(n, dtype=torch.bool),
                       "group_id": torch.zeros(n, dtype=torch.int64)}, batch_size=[n])


def test_checked_keys_are_the_policy_outputs_the_reward_and_every_term():
    keys = batch_keys(_batch())
    assert keys == ["action", "action_log_prob", "loc", "scale", ("next", "reward"),
                    ("next", "reward_terms", "gate_open"), ("next", "reward_terms", "pdms")]
    assert batch_keys(_batch().exclude("loc", "scale")) == [k for k in keys if k not in ("loc", "scale")]


def test_a_clean_batch_has_no_findings():
    assert find_non_finite(_batch()) == []


def test_bad_rows_are_counted_per_key_with_the_first_indices():
    batch = _batch(10)
    batch["action"][[7, 2, 9], 3, 1] = float("inf")
    for row in range(1, 10):
        batch["next", "reward_terms", "pdms"][row] = float("nan")
    found = find_non_finite(batch)
    assert [(f.key, f.bad_rows, f.rows, f.first_rows) for f in found] == [
        ("action", 3, 10, [2, 7, 9]),
        (("next", "reward_terms", "pdms"), 9, 10, [1, 2, 3, 4, 5]),
    ]
    assert describe(found, step=4) == ("step 4: non-finite values in 'action' on 3 of 10 rows (first rows "
                                       "[2, 7, 9]); ('next', 'reward_terms', 'pdms') on 9 of 10 rows (first "
                                       "rows [1, 2, 3, 4, 5])")


def test_a_collector_batch_counts_flat_rows():
    batch = _batch(4).unsqueeze(-1)  # [N, 1]
    batch["action_log_prob"][3, 0] = float("-inf")
    assert [(f.key, f.first_rows) for f in find_non_finite(batch)] == [("action_log_prob", [3])]


def test_loss_outputs():
    out = {"loss_objective": torch.tensor(float("nan")), "loss_kl": torch.tensor(0.1),
           "ratio_max": torch.tensor(float("inf"))}  # diagnostics are not losses
    assert [f.key for f in non_finite_losses(out)] == ["loss_objective"]
    with pytest.raises(ValueError, match="at least one"):
        describe([], step=1)
