import itertools
import os

import pytest
import torch
from torchrl.envs.utils import ExplorationType, exploration_type

from explorevla_rl.eval.evaluate import evaluate
from explorevla_rl.scenes.parity_cases import case_to_scene, load_cases
from explorevla_rl.scenes.scene import stack_scenes

ASSETS = os.path.join(os.path.dirname(__file__), "..", "assets", "pdm_cases_public.jsonl.gz")
NUM_CASES = 4
NUM_SAMPLES = 5


@pytest.fixture(scope="module")
def cases():
    return list(itertools.islice(load_cases(ASSETS), NUM_CASES))


def _proposals(case):
    """The first NUM_SAMPLES proposals of 8 poses at 0.5 s (the policy's format)."""
    return [p for p in case["proposals"] if len(p["poses"]) == 8][:NUM_SAMPLES]


class ReplayPolicy:
    """Test policy: the mean is each case's proposal 0; sample j of a scene is its proposal j."""

    def __init__(self, cases):
        self.poses = torch.tensor([[p["poses"] for p in _proposals(c)] for c in cases], dtype=torch.float32)
        self.next = {"mean": 0, "sample": 0}

    def __call__(self, td):
        rows = td.shape[0]
        if exploration_type() == ExplorationType.DETERMINISTIC:
            start = self.next["mean"]
            action = self.poses[start:start + rows, 0]
            self.next["mean"] += rows
        else:
            n = self.poses.shape[1]
            start = self.next["sample"]
            action = self.poses[start:start + rows // n].reshape(-1, *self.poses.shape[2:])
            self.next["sample"] += rows // n
        return td.set("action", action.clone())


def test_evaluate_matches_the_official_scores_of_the_reference_cases(cases):
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    n = NUM_SAMPLES
    out = evaluate(ReplayPolicy(cases), scenes, version="v1", best_of_n=n, batch_size=3)
    expected = [_proposals(c)[0]["v1"] for c in cases]
    assert out["num_scenes"] == NUM_CASES and out["version"] == "v1"
    for key, name in (("score", "pdms"), ("nc", "nc"), ("dac", "dac"), ("ep", "ep"), ("ttc", "ttc"),
                      ("comfort", "comfort")):
        assert out[name] == pytest.approx(sum(e[key] for e in expected) / NUM_CASES, abs=1e-5), name
    best = [max(p["v1"]["score"] for p in _proposals(c)) for c in cases]
    assert out[f"best_of_{n}"]["pdms"] == pytest.approx(sum(best) / NUM_CASES, abs=1e-5)
    assert out[f"best_of_{n}"]["pdms"] >= out["pdms"]


def test_best_scene_scores_are_each_scenes_best_official_score(cases):
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    n = NUM_SAMPLES
    out = evaluate(ReplayPolicy(cases), scenes, version="v1", best_of_n=n, batch_size=3,
                   return_trajectories=True)
    best = torch.tensor([max(p["v1"]["score"] for p in _proposals(c)) for c in cases], dtype=torch.float64)
    torch.testing.assert_close(out["best_scene_scores"].double(), best, atol=1e-5, rtol=0)
    assert "best_scene_scores" not in evaluate(ReplayPolicy(cases), scenes, return_trajectories=True)


def test_evaluate_v2_and_trajectories(cases):
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    out = evaluate(ReplayPolicy(cases), scenes, version="v2", max_scenes=2, return_trajectories=True)
    assert out["num_scenes"] == 2 and out["trajectories"].shape == (2, 8, 3)
    raw = [_proposals(c)[0]["v2"]["raw"] for c in cases[:2]]
    # no previous frame is given, so EC is unknown and EPDMS is the score without EC
    assert out["ec"] is None
    assert out["nc"] == pytest.approx(sum(r["nc"] for r in raw) / 2, abs=1e-6)
    assert out["epdms"] == pytest.approx(sum(r["pdm_score_without_ec"] for r in raw) / 2, abs=1e-5)
    assert out["tokens"] == list(scenes.token[:2])
    # the per-scene scores behind the mean, for paired comparisons (no EC: the score without it)
    expected = torch.tensor([r["pdm_score_without_ec"] for r in raw], dtype=torch.float64)
    torch.testing.assert_close(out["scene_scores"].double(), expected, atol=1e-5, rtol=0)
    assert float(out["scene_scores"].mean()) == pytest.approx(out["epdms"], abs=1e-9)


def test_paired_difference_refuses_unpaired_scores():
    from explorevla_rl.eval.tables import paired_difference

    same = paired_difference(torch.ones(3), torch.ones(3))
    assert same["delta"] == 0.0 and same["se"] == 0.0 and same["better"] == same["worse"] == 0
    with pytest.raises(ValueError, match=r"two \[N\] score vectors of the same scenes"):
        paired_difference(torch.ones(3), torch.ones(4))


def test_bad_arguments(cases):
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    with pytest.raises(ValueError, match="best_of_n=0 must be >= 1"):
        evaluate(ReplayPolicy(cases), scenes, best_of_n=0)
    with pytest.raises(TypeError, match="evaluate needs a TorchRL actor"):
        evaluate(42, scenes)
    with pytest.raises(ValueError, match=r"'action' has shape \(4, 7, 3\)"):
        evaluate(lambda td: td.set("action", torch.zeros(td.shape[0], 7, 3)), scenes)


def test_policies_that_look_scenes_up_by_index_see_the_source_indices(cases):
    from explorevla_rl.envs.baseline_policies import ExpertPolicy
    from explorevla_rl.eval.evaluate import plan_trajectories
    from explorevla_rl.scoring.scorer import PDMScorer

    scenes = stack_scenes([case_to_scene(c) for c in cases])
    out = evaluate(ExpertPolicy(scenes), scenes, batch_size=3, best_of_n=2)
    direct = PDMScorer(version="v1")(scenes, scenes.expert_poses[:, None])["score"][:, 0]  # [B]
    assert out["pdms"] == pytest.approx(float(direct.mean()), abs=1e-6)
    assert out["best_of_2"]["pdms"] == pytest.approx(out["pdms"], abs=1e-6)  # the expert does not sample
    plan = plan_trajectories(ExpertPolicy(scenes), scenes[1:3], scene_index=[1, 2])
    assert torch.equal(plan, scenes.expert_poses[1:3].float())
    with pytest.raises(ValueError, match="scene_index has 1 entries for a batch of 2 scenes"):
        plan_trajectories(ExpertPolicy(scenes), scenes[1:3], scene_index=[1])


class NoisyPolicy:
    """Test policy: proposal 0 of each case, plus global-RNG noise when sampling."""

    def __init__(self, cases):
        self.poses = torch.tensor([_proposals(c)[0]["poses"] for c in cases], dtype=torch.float32)

    def __call__(self, td):
        index = td["scene_index"]
        action = self.poses[index].clone()
        if exploration_type() != ExplorationType.DETERMINISTIC:
            action[..., :2] += 1.5 * torch.randn((*action.shape[:-1], 2))
        return td.set("action", action)


def test_best_of_n_is_reproducible_from_its_seed_and_leaves_the_global_rng_alone(cases):
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    policy = NoisyPolicy(cases)

    def run(seed):
        torch.manual_seed(1234 + seed)  # the caller's RNG state must not matter
        return evaluate(policy, scenes, best_of_n=4, batch_size=3, seed=seed)["best_of_4"]

    first, again, other = run(0), run(0), run(7)
    assert first == again
    assert first != other  # another seed, other samples (1.5 m of noise changes the scores)
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    evaluate(policy, scenes, best_of_n=4, batch_size=3)
    assert torch.equal(torch.rand(3), expected)
