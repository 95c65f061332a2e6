import itertools
import os

import pytest
import torch
from tensordict import TensorDict

from explorevla_rl import schema
from explorevla_rl.envs import SceneReplayEnv
from explorevla_rl.rewards import PDMReward, RewardModule
from explorevla_rl.rewards.pdm import SUBSCORES
from explorevla_rl.scenes.parity_cases import case_to_scene, expected_outputs, load_cases
from explorevla_rl.scenes.scene import stack_scenes

ASSET = os.path.join(os.path.dirname(__file__), "..", "assets", "pdm_cases_public.jsonl.gz")
B, G = 4, 8


@pytest.fixture(scope="module")
def reference():
    """B parity cases with G proposals of 8 x 0.5 s: scenes [B], proposals [B, G, 8, 3], official."""
    def plain(case):
        samplings = {(p["sampling"]["num_poses"], p["sampling"]["interval_length"])
                     for p in case["proposals"]}
        return samplings == {(8, 0.5)} and len(case["proposals"]) == G

    cases = list(itertools.islice((c for c in load_cases(ASSET) if plain(c)), B))
    scenes = stack_scenes([case_to_scene(c) for c in cases])
    proposals = torch.tensor([[p["poses"] for p in c["proposals"]] for c in cases], dtype=torch.float64)
    official = [expected_outputs(c) for c in cases]
    return scenes, proposals, official


def test_default_env_reward_is_the_official_pdms(reference):
    scenes, proposals, official = reference
    env = SceneReplayEnv(scenes, num_scenes=B, group_size=G, sampling="sequential")
    td = env.reset()
    assert td[schema.SCENE_INDEX_KEY].tolist() == torch.arange(B).repeat_interleave(G).tolist()
    td["action"] = proposals.reshape(B * G, 8, 3).float()
    out = env.step(td)["next"]
    expected = torch.stack([o["v1/score"] for o in official]).flatten()
    torch.testing.assert_close(out["reward"].squeeze(-1).double(), expected, atol=1e-6, rtol=0)
    terms = out["reward_terms"]
    torch.testing.assert_close(terms["pdms"].double(), expected, atol=1e-6, rtol=0)
    for sub in SUBSCORES["v1"]:
        official_sub = torch.stack([o[f"v1/{sub}"] for o in official]).flatten()
        torch.testing.assert_close(terms[sub].double(), official_sub, atol=1e-6, rtol=0)
    assert not terms["invalid"].any() and not terms["gate_open"].any()


def test_v2_env_reward_terms_are_finite_and_official(reference):
    """EC needs the previous frame's plan, which a one-step env never has: it is not a term (a NaN term
    would make the GRPO loop's guard skip every batch), and EPDMS is the official score without EC."""
    from explorevla_rl.training.guards import find_non_finite

    scenes, proposals, official = reference
    env = SceneReplayEnv(scenes, reward=[PDMReward("v2")], num_scenes=B, group_size=G,
                         sampling="sequential")
    td = env.reset()
    td["action"] = proposals.reshape(B * G, 8, 3).float()
    out = env.step(td)
    assert find_non_finite(out) == []
    terms = out["next", "reward_terms"]
    assert "ec" not in set(terms.keys())
    expected = torch.stack([o["v2/raw/pdm_score_without_ec"] for o in official]).flatten()
    torch.testing.assert_close(terms["epdms"].double(), expected, atol=1e-6, rtol=0)
    for sub in SUBSCORES["v2"]:
        official_sub = torch.stack([o[f"v2/raw/{sub}"] for o in official]).flatten()
        torch.testing.assert_close(terms[sub].double(), official_sub, atol=1e-6, rtol=0)


def test_nan_rows_are_invalid_and_score_zero_inside_a_batch(reference):
    scenes, proposals, official = reference
    action = proposals.reshape(B * G, 8, 3).float().clone()
    action[3, 5, 0] = float("nan")
    td = TensorDict(action=action, group_id=torch.arange(B).repeat_interleave(G), batch_size=[B * G])
    out = RewardModule([PDMReward("v1")])(td, scenes[torch.arange(B).repeat_interleave(G)])
    invalid = out["reward_terms", "invalid"]
    assert invalid.tolist() == [i == 3 for i in range(B * G)]
    assert out["reward"][3].item() == 0.0
    expected = torch.stack([o["v1/score"] for o in official]).flatten()
    reward = out["reward"].squeeze(-1).double()
    torch.testing.assert_close(reward[~invalid], expected[~invalid], atol=1e-6, rtol=0)


def test_ungrouped_rows_score_the_same(reference):
    scenes, proposals, _ = reference
    rows = torch.arange(B).repeat_interleave(G)
    action = proposals.reshape(B * G, 8, 3).float()
    grouped = PDMReward("v1", subscores=False)(TensorDict(action=action, group_id=rows, batch_size=[B * G]),
                                               scenes[rows])
    flat = PDMReward("v1", subscores=False)(TensorDict(action=action, batch_size=[B * G]), scenes[rows])
    torch.testing.assert_close(flat, grouped, atol=1e-6, rtol=0)


def test_version_is_checked():
    with pytest.raises(ValueError, match="version must be one of"):
        PDMReward("v3")


def test_reward_by_name_is_loaded(reference):
    scenes, proposals, official = reference
    env = SceneReplayEnv(scenes, reward="pdm", num_scenes=B, group_size=G, sampling="sequential")
    assert env.reward_module.names == ["pdms"]
    td = env.reset().set("action", proposals.reshape(B * G, 8, 3).float())
    expected = torch.stack([o["v1/score"] for o in official]).flatten()
    reward = env.step(td)["next", "reward"].squeeze(-1).double()
    torch.testing.assert_close(reward, expected, atol=1e-6, rtol=0)


def test_scorer_threads_give_the_same_reward(reference):
    scenes, proposals, _ = reference
    rows = torch.arange(B).repeat_interleave(G)
    td = TensorDict(action=proposals.reshape(B * G, 8, 3).float(), group_id=rows, batch_size=[B * G])
    threaded = PDMReward("v1", num_workers=2)
    assert threaded.scorer.num_workers == 2
    # equal up to one float32 step: the scorer's float64 EP may round by ~1e-16 with the batch's split
    torch.testing.assert_close(
        threaded(td, scenes[rows]), PDMReward("v1")(td, scenes[rows]), atol=1e-7, rtol=0
    )
    with pytest.raises(ValueError, match="num_workers must be a positive number of threads"):
        PDMReward("v1", num_workers=0)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_prepared_scene_cache_gives_the_plain_scores_and_prepares_once(reference, version):
    from explorevla_rl.envs.source import as_scene_source
    from explorevla_rl.rewards.scene_cache import PreparedSceneCache

    scenes, proposals, _ = reference
    term = PDMReward(version)
    cache = PreparedSceneCache(term.scorer, as_scene_source(scenes), block_size=3)
    calls = []
    prepare = term.scorer.prepare
    term.scorer.prepare = lambda s: calls.append(len(s)) or prepare(s)
    for order in ([3, 1, 0, 2], [2, 3, 0, 1]):
        index = torch.tensor(order)
        cached = cache.score(index, proposals[index])
        plain = term.scorer(scenes[index], proposals[index])
        for key in ("score", "invalid", *SUBSCORES[version]):
            assert torch.equal(cached[key], plain[key]), key
    assert calls == [3, 1] and cache.num_prepared == B  # two blocks, each prepared once
    with pytest.raises(IndexError, match=r"outside the source's 4 scenes"):
        cache.score(torch.tensor([4]), proposals[:1])
    with pytest.raises(ValueError, match="pass one source index per scene"):
        cache.score(torch.tensor([0, 1]), proposals[:1])


def test_the_env_scores_from_prepared_scenes(reference):
    scenes, proposals, _ = reference
    env = SceneReplayEnv(scenes, num_scenes=2, group_size=G, seed=3)
    term = env.reward_module.terms[0]
    assert term.cache is not None and term.cache.num_prepared == 0
    td = env.reset()
    index = td[schema.SCENE_INDEX_KEY][::G]
    td["action"] = proposals[index].reshape(2 * G, 8, 3).float()
    out = env.step(td)["next"]
    plain = term.scorer(scenes[index], proposals[index].float().double())["score"].flatten()
    assert torch.equal(out["reward_terms", "pdms"], plain.float())
    assert term.cache.num_prepared == B  # the whole (small) source in one block
