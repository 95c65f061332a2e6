"""The closed-loop world: the scorer's tracker at the first step, determinism, resume, ends of episodes."""

import numpy as np
import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.scoring import PDMScorer
from explorevla_rl.sim.expert import expert_actions
from explorevla_rl.sim.world import ClosedLoopWorld, EndReason
from sim.factories import SEEDS, scenario, stopped_ego, with_one_agent

T = torch.arange(1, 9, dtype=torch.float32) * 0.5


def _straight_on(world, speed=None):
    v = (
        world.observation()["velocity_mps"][:, 0].float()
        if speed is None
        else torch.full((world.num_rows,), speed)
    )
    action = torch.zeros(world.num_rows, 8, 3)
    action[..., 0] = v[:, None] * T
    return action


@pytest.mark.parametrize("road_type", ["curve", "intersection"])
def test_first_step_is_the_pdm_scorers_simulation(road_type):
    sc = scenario(road_type)
    logged = generate_scene(seed=SEEDS[road_type], road_type=road_type, image_hw=(4, 6))
    actions = torch.stack([logged.expert_poses, logged.expert_poses * torch.tensor([0.8, 1.3, 1.0])]).float()
    world = ClosedLoopWorld([sc], rows=[0, 0], image_hw=None)
    world.step(actions)
    out = PDMScorer("v1", return_internals=True)(stack_scenes([logged]), actions[None].double())
    scorer = out["states"][0]  # [2, 41, 11] global
    executed = world.ego[:, : world.substeps + 1]
    assert (executed[..., :2] - scorer[:, : world.substeps + 1, :2]).abs().max() < 1e-6
    assert (executed[..., 2] - scorer[:, : world.substeps + 1, 2]).abs().max() < 1e-9


def test_same_scenarios_and_actions_give_the_same_episode_bit_for_bit():
    scenarios = [scenario("merge"), scenario("intersection")]
    worlds = [ClosedLoopWorld(scenarios, reactive=True, image_hw=(8, 14)) for _ in range(2)]
    for _ in range(3):
        actions = [expert_actions(w) for w in worlds]
        assert torch.equal(actions[0], actions[1])
        for w, a in zip(worlds, actions):
            w.step(a)
    a, b = (w.state_dict() for w in worlds)
    for key in ("ego", "agent_pose", "images", "route_s"):
        assert torch.equal(a[key], b[key]), key


def test_an_episode_resumes_from_its_saved_state():
    scenarios = [scenario("straight"), scenario("curve")]
    world = ClosedLoopWorld(scenarios, reactive=True, image_hw=(8, 14))
    for _ in range(2):
        world.step(expert_actions(world))
    saved = world.state_dict()
    for _ in range(2):
        world.step(expert_actions(world))
    resumed = ClosedLoopWorld(scenarios, reactive=True, image_hw=(8, 14))
    resumed.load_state_dict(saved)
    for _ in range(2):
        resumed.step(expert_actions(resumed))
    for key in ("ego", "agent_pose", "images", "terminated"):
        assert torch.equal(world.state_dict()[key], resumed.state_dict()[key]), key
    assert torch.equal(world.scores()["cls"], resumed.scores()["cls"])
    other = ClosedLoopWorld(scenarios[:1], image_hw=(8, 14))
    with pytest.raises(ValueError, match="of another world"):
        other.load_state_dict(saved)


def test_a_nan_action_ends_only_its_episode_as_invalid():
    world = ClosedLoopWorld([scenario("straight")], rows=[0, 0], image_hw=None)
    action = _straight_on(world)
    action[1, 3, 0] = float("nan")
    out = world.step(action)
    assert out["invalid"].tolist() == [False, True] and out["terminated"].tolist() == [False, True]
    assert out["reward"][1] == 0 and out["reward"][0] > 0
    assert world.end_reason[1] == EndReason.INVALID_ACTION
    scores = world.scores()
    assert scores["invalid"].tolist() == [0.0, 1.0] and scores["cls"][1] == 0
    again = world.step(_straight_on(world))  # the ended row stays as it was
    assert again["stepped"].tolist() == [True, False] and world.steps.tolist() == [2, 0]  # it never moved


def test_a_wrong_shape_action_ends_every_episode_with_a_warning():
    world = ClosedLoopWorld([scenario("straight")], rows=[0, 0], image_hw=None)
    with pytest.warns(RuntimeWarning, match=r"expected a float tensor \(2, 8, 3\)"):
        out = world.step(torch.zeros(2, 7, 3))
    assert out["invalid"].all() and out["done"].all() and (out["reward"] == 0).all()


def test_driving_into_a_standing_car_is_an_at_fault_collision():
    sc = with_one_agent(scenario("straight"), start_m=12.0, speed_mps=0.0)
    world = ClosedLoopWorld([sc], image_hw=None)
    while not bool(world.done.all()):
        world.step(_straight_on(world, speed=10.0))
    assert world.end_reason.tolist() == [EndReason.COLLISION]
    assert world.terminated.all() and not world.truncated.any()
    scores = world.scores()
    assert scores["nc"].item() == 0.0 and scores["cls"].item() == 0.0 and scores["collision"].item() == 1.0


def test_rear_ended_while_stopped_is_not_at_fault():
    # a replayed car drives into the standing ego from behind (non-reactive: it cannot brake)
    sc = with_one_agent(stopped_ego(scenario("straight")), start_m=-12.0, speed_mps=8.0)
    world = ClosedLoopWorld([sc], image_hw=None)
    while not bool(world.done.all()):
        world.step(torch.zeros(1, 8, 3))
    assert world.contacted.any()  # it did hit the ego
    assert world.end_reason.tolist() == [EndReason.TIME_LIMIT] and world.truncated.all()
    assert world.scores()["nc"].item() == 1.0


def test_reactive_car_stops_behind_the_standing_ego():
    sc = with_one_agent(stopped_ego(scenario("straight", duration_s=8.0)), start_m=-30.0, speed_mps=8.0)
    world = ClosedLoopWorld([sc], reactive=True, image_hw=None)
    while not bool(world.done.all()):
        world.step(torch.zeros(1, 8, 3))
    assert not world.contacted.any()
    agent_x = world.agent_pose[0, 0, : world.frame[0] + 1]
    ego_x = world.ego[0, : world.frame[0] + 1]
    gap = torch.linalg.vector_norm(agent_x[:, :2] - ego_x[:, :2], dim=-1)
    assert float(gap.min()) > 4.0 and float(world.agent_velocity[0, 0, world.frame[0]].norm()) < 0.5


def test_swerving_off_the_road_ends_offroad():
    world = ClosedLoopWorld([scenario("straight", duration_s=8.0)], image_hw=None)
    while not bool(world.done.all()):
        action = _straight_on(world)
        action[..., 1] = -torch.arange(1, 9) * 2.0  # hard right
        world.step(action)
    assert world.end_reason.tolist() == [EndReason.OFFROAD] and world.scores()["dac"].item() == 0.0


def test_a_standing_policy_makes_almost_no_progress_and_the_time_limit_truncates():
    world = ClosedLoopWorld([stopped_ego(scenario("curve"))], image_hw=None)
    while not bool(world.done.all()):
        world.step(torch.zeros(1, 8, 3))
    scores = world.scores()
    assert world.truncated.all() and not world.terminated.any() and world.steps.tolist() == [world.max_steps]
    assert (
        scores["ep"].item() < 0.05 and scores["making_progress"].item() == 0.0 and scores["cls"].item() == 0.0
    )


def test_observation_starts_as_the_logged_scene():
    sc = scenario("intersection")
    logged = generate_scene(seed=SEEDS["intersection"], road_type="intersection", image_hw=(16, 28))
    obs = ClosedLoopWorld([sc], image_hw=(16, 28)).observation()
    np.testing.assert_array_equal(obs["velocity_mps"][0].numpy(), logged.ego_velocity_mps[-1].numpy())
    np.testing.assert_array_equal(
        obs["acceleration_mps2"][0].numpy(), logged.ego_acceleration_mps2[-1].numpy()
    )
    assert obs["command"].tolist() == [int(logged.command)]
    same = (obs["image"][0] == logged.camera_image).all(1).float().mean()
    assert same > 0.98  # the batched camera draws the logged frames (texel-exact road edges)
