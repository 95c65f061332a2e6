"""A scenario is its logged scene run on: the same start, agents and lights; a longer road; a route."""

import numpy as np
import pytest

from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES
from explorevla_rl.scenes.synthetic.world import generate_scene
from explorevla_rl.sim.builder import build_scenario
from explorevla_rl.sim.scenario import horizon_frames
from sim.factories import SEEDS, scenario


@pytest.mark.parametrize("road_type", ROAD_TYPES)
def test_scenario_starts_as_the_logged_scene(road_type):
    sc = scenario(road_type)
    logged = generate_scene(seed=SEEDS[road_type], road_type=road_type, image_hw=(4, 6))
    assert sc.token == logged.token and sc.command == int(logged.command)
    np.testing.assert_array_equal(sc.ego_pose, logged.ego_pose.numpy())
    np.testing.assert_array_equal(sc.ego_velocity_mps, logged.ego_velocity_mps.numpy())
    np.testing.assert_array_equal(sc.ego_time_us, logged.ego_time_us.numpy())
    # the agents' first frame is the logged one (the longer lanes are resampled: ~1 mm on curves)
    np.testing.assert_allclose(sc.agent_pose[:, 0], logged.agent_pose[:, 0].numpy(), atol=5e-3)
    np.testing.assert_array_equal(sc.agent_present[:, 0], logged.agent_present[:, 0].numpy())
    assert sc.num_frames == horizon_frames(2.0) == 71
    # the route the ego is asked to complete is the world's expert's progress over the episode
    assert sc.route_length_m == pytest.approx(sc.expert_s_m[20] - sc.expert_s_m[0])
    # the road reaches far beyond what the logged scene holds
    assert sc.route_s_m[-1] - sc.ego_s0_m > 2 * (logged.centerline.shape[0] - 40)


def test_plans_are_the_logged_motion_and_the_log_starts_from_them():
    sc = scenario("merge")
    logged = generate_scene(seed=SEEDS["merge"], road_type="merge", image_hw=(4, 6))
    np.testing.assert_allclose(
        sc.mover_plan_pose[:, :51, :2], logged.agent_pose[sc.mover_index].numpy()[..., :2], atol=5e-3
    )
    np.testing.assert_array_equal(sc.agent_pose[sc.mover_index, 0], sc.mover_plan_pose[:, 0])


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match="unknown road_type 'roundabout'"):
        build_scenario(seed=0, road_type="roundabout")
    with pytest.raises(ValueError, match=r"duration_s=0 must be in \(0, 60\]"):
        build_scenario(seed=0, road_type="curve", duration_s=0)
