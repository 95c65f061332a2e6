"""The claims of docs/metrics.md "Scoring your own trajectories", checked on the public parity cases."""

import torch

from explorevla_rl.scenes.parity_cases import case_to_scene
from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scoring import PDMScorer

FILTER_METRICS = ("nc", "dac", "tlc", "ddc", "ttc", "lk", "hc", "ep")


def test_invalid_rows_get_every_sub_score_zero(public_cases):
    scenes = stack_scenes([case_to_scene(c) for c in public_cases[:2]])
    proposals = scenes.expert_poses[:, None].repeat(1, 2, 1, 1).clone()  # [2, 2, 8, 3]
    proposals[:, 1, 3, 0] = float("nan")
    for version in ("v1", "v2"):
        out = PDMScorer(version)(scenes, proposals)
        bad = out[:, 1]
        assert bad["invalid"].all() and not out[:, 0]["invalid"].any()
        for key in bad.keys():  # noqa: SIM118 (iterating a TensorDict walks its rows)
            if key not in ("invalid", "invalid_reason"):
                assert (bad[key] == 0).all(), (version, key)
        if version == "v2":
            assert out[:, 0]["ec"].isnan().all()  # a valid row without a previous frame: EC unknown


def test_the_files_human_scores_are_the_filter_pass_ep_and_hc_one(public_cases):
    scenes = stack_scenes([case_to_scene(c) for c in public_cases])
    assert {c["human"]["sampling"]["interval_length"] for c in public_cases} == {0.5}
    human = torch.tensor([c["human"]["poses"] for c in public_cases], dtype=torch.float64)[:, None]
    out = PDMScorer("v2")(scenes, human, interval_s=0.5)[:, 0]  # [200]
    differ = {}
    for key in FILTER_METRICS:
        expected = torch.tensor([float(c["human"]["v2_scores"][key]) for c in public_cases],
                                dtype=torch.float64)
        differ[key] = int(((out[key] - expected).abs() > 1e-9).sum())
        if key in ("ep", "hc"):
            assert (expected == 1).all(), key  # the filter pass: the only proposal, no history
    assert differ == {"nc": 0, "dac": 0, "tlc": 0, "ddc": 0, "ttc": 0, "lk": 0, "hc": 75, "ep": 90}
