"""The paper's stage-2 step end to end: LoRA policy -> Collector -> env with the safety-gated reward
(PDMS + the world model's bonus, adapters off), on a tiny synthetic dataset."""

import pytest
import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import Collector

from explorevla_rl import defaults, schema
from explorevla_rl.envs import SceneReplayEnv
from explorevla_rl.envs.baseline_policies import ExpertPolicy
from explorevla_rl.policies.actor import make_trajectory_actor
from explorevla_rl.policies.lora import adapters_disabled, apply_lora
from explorevla_rl.rewards import ExplorationBonus, PDMReward, RewardModule, SafetyGatedReward
from explorevla_rl.scenes.dataset import SceneDataset
from explorevla_rl.scenes.synthetic.generate import generate_dataset
from explorevla_rl.world_model.config import ModelConfig, TokenizerConfig
from explorevla_rl.world_model.model import UnifiedModel
from explorevla_rl.world_model.normalizer import EntropyNormalizer

B, G = 2, 4


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    return generate_dataset(tmp_path_factory.mktemp("scenes"), num_scenes=3, seed=5, test_fraction=0.0,
                            image_hw=(16, 16))


def test_collector_with_lora_actor_and_gated_bonus(dataset_dir):
    torch.manual_seed(0)
    model = UnifiedModel(ModelConfig(tokenizer=TokenizerConfig(image_hw=(16, 16), codebook_size=16), dim=16,
                                     num_layers=1, num_heads=2))
    apply_lora(model, rank=4)
    normalizer = EntropyNormalizer(mode="running")
    bonus = ExplorationBonus(model, normalizer, context=lambda: adapters_disabled(model))
    reward = RewardModule([SafetyGatedReward(quality=PDMReward("v1"), bonus=bonus)])
    env = SceneReplayEnv(dataset_dir, reward=reward, num_scenes=B, group_size=G, seed=0)
    collector = Collector(env, make_trajectory_actor(model), frames_per_batch=B * G, total_frames=2 * B * G,
                          auto_register_policy_transforms=False)
    batches = list(collector)
    collector.shutdown()
    assert len(batches) == 2
    data = torch.cat([b.reshape(-1) for b in batches])  # [2 * B * G]
    assert data[schema.ACTION_LOG_PROB_KEY].shape == (2 * B * G,)
    terms = data["next", "reward_terms"]
    q, b = terms["pdms"], terms["bonus"]
    gate = q > defaults.SAFETY_DELTA
    assert torch.equal(terms["gate_open"], gate)
    assert ((b >= 0) & (b <= 1)).all()
    expected = torch.where(gate, q + defaults.BONUS_WEIGHT * b, q)  # equation 7
    torch.testing.assert_close(data["next", "reward"].squeeze(-1), expected)
    torch.testing.assert_close(terms["bonus_contribution"], torch.where(gate, 0.5 * b, torch.zeros_like(b)))
    # rows of one group share their scene and group id; groups differ
    gid = data[schema.GROUP_ID_KEY].view(-1, G)
    assert (gid == gid[:, :1]).all() and gid[:, 0].unique().numel() == 2 * B

    # the untrained actor rarely passes the gate; the expert does: the bonus is added there
    td = ExpertPolicy(SceneDataset(dataset_dir))(env.reset())
    out = env.step(td)["next"]
    q, b = out["reward_terms", "pdms"], out["reward_terms", "bonus"]
    assert out["reward_terms", "gate_open"].any()
    expected = torch.where(q > defaults.SAFETY_DELTA, q + defaults.BONUS_WEIGHT * b, q)
    torch.testing.assert_close(out["reward"].squeeze(-1), expected)


class HalfNaN(TensorDictModuleBase):
    """Test policy: the expert on even rows, NaN trajectories on odd rows."""

    def __init__(self, dataset_dir):
        super().__init__()
        self.expert = ExpertPolicy(SceneDataset(dataset_dir))
        self.in_keys, self.out_keys = [schema.SCENE_INDEX_KEY], [schema.ACTION_KEY]

    def forward(self, td):
        td = self.expert(td)
        td[schema.ACTION_KEY][1::2] = float("nan")
        return td


def test_nan_actions_inside_a_collector_run_score_zero(dataset_dir):
    env = SceneReplayEnv(dataset_dir, num_scenes=2, group_size=2, seed=0)
    collector = Collector(env, HalfNaN(dataset_dir), frames_per_batch=4, total_frames=8,
                          auto_register_policy_transforms=False)
    data = torch.cat([b.reshape(-1) for b in collector])
    collector.shutdown()
    invalid = data["next", "reward_terms", "invalid"]
    assert invalid.tolist() == [False, True] * 4
    assert (data["next", "reward"].squeeze(-1)[invalid] == 0).all()
    assert (data["next", "reward"].squeeze(-1)[~invalid] > 0.5).all()
