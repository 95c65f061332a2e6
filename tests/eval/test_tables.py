import json
import math

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl.eval import tables

V1 = ("nc", "dac", "ddc", "ep", "ttc", "comfort")


def _scores_v1():
    # 2 scenes x 3 candidates
    f = lambda rows: torch.tensor(rows, dtype=torch.float64)  # noqa: E731
    td = TensorDict({k: f([[1.0, 1.0, 0.0], [0.5, 1.0, 1.0]]) for k in V1}, batch_size=[2, 3])
    td["ep"] = f([[0.8, 0.4, 0.9], [0.2, 0.6, 1.0]])
    td["score"] = f([[0.7, 0.3, 0.0], [0.1, 0.5, 0.95]])
    td["invalid"] = torch.tensor([[False, False, True], [False, False, False]])
    td["invalid_reason"] = torch.tensor([[0, 0, 1], [0, 0, 0]])
    return td


def test_summarize_means_over_scenes_hand_computed():
    s = tables.summarize(_scores_v1()[:, 0], version="v1")
    assert s["pdms"] == pytest.approx((0.7 + 0.1) / 2)
    assert s["ep"] == pytest.approx(0.5) and s["nc"] == pytest.approx(0.75)
    assert s["num_scenes"] == 2 and s["num_invalid"] == 0
    assert "score" not in s and "invalid_reason" not in s


def test_best_of_n_takes_every_subscore_from_the_chosen_candidate():
    best, index = tables.select_best(_scores_v1())
    assert index.tolist() == [0, 2]
    s = tables.summarize(best, version="v1")
    assert s["pdms"] == pytest.approx((0.7 + 0.95) / 2)
    assert s["ep"] == pytest.approx((0.8 + 1.0) / 2)


def test_nan_subscores_average_over_the_scenes_that_have_them():
    td = TensorDict({"score": torch.tensor([0.5, 1.0], dtype=torch.float64),
                     "epdms": torch.tensor([0.5, 1.0], dtype=torch.float64),
                     "ec": torch.tensor([float("nan"), 0.0], dtype=torch.float64),
                     "lk": torch.tensor([float("nan")] * 2, dtype=torch.float64)}, batch_size=[2])
    s = tables.summarize(td, version="v2")
    assert s["epdms"] == pytest.approx(0.75) and s["ec"] == 0.0 and s["lk"] is None
    assert "score" not in s


def test_markdown_v2_columns_and_missing_values():
    row = {name: 0.5 for _, name, _ in tables.COLUMNS["v2"]}
    row["ec"] = None
    text = tables.markdown_table({"stage 2": row}, version="v2")
    header, _rule, line = text.splitlines()
    assert header == ("| Method | NC ↑ | DAC ↑ | DDC ↑ | TLC ↑ | EP ↑ | TTC ↑ | LK ↑ | HC ↑ | EC ↑ "
                      "| EPDMS ↑ |")
    assert line == "| stage 2 | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 | 50.0 | - | 50.0 |"
    with pytest.raises(KeyError, match=r"row 'x' lacks \['dac', .*'epdms'\]"):
        tables.markdown_table({"x": {"nc": 1.0}}, version="v2")


def test_errors_and_json():
    with pytest.raises(ValueError, match="version='v3'"):
        tables.summarize(_scores_v1()[:, 0], version="v3")
    with pytest.raises(ValueError, match=r"batch_size \[B\]"):
        tables.summarize(_scores_v1(), version="v1")
    with pytest.raises(ValueError, match=r"batch_size \[B, G\]"):
        tables.select_best(_scores_v1()[:, 0])
    text = tables.to_json({"a": float("nan"), "b": torch.tensor([1.0, 2.0]), "c": (1, math.inf)})
    assert json.loads(text) == {"a": None, "b": [1.0, 2.0], "c": [1, None]}
