"""The IDM unroll: step 0 on the path, the phantom lead, lead distances by hand, the shared lead record."""

import pytest
import torch

from explorevla_rl.planning import functional as F
from explorevla_rl.planning.observation import build_observation
from explorevla_rl.planning.unroll import build_corridor, init_unroll, light_obstacles, run_steps
from explorevla_rl.scenes.scene import stack_scenes
from tests.planning.factories import straight_road

F64 = torch.float64
TARGETS = torch.tensor([[2.0, 4.0, 6.0, 8.0, 10.0]], dtype=F64)  # 10 m/s speed limit
EGO_FRONT_M = 4.049  # rear axle to front bumper
HALF_LENGTH_OBJ_M = 2.25  # the factory's 4.5 m vehicles


def _setup(scene, *, ego_y_m=0.0):
    scenes = stack_scenes([scene])
    path = F.make_path(scenes.centerline[:, None], scenes.centerline_valid[:, None])  # one path
    obs = build_observation(scenes)
    ego_xy = scenes.ego_pose[:, -1, :2].clone()
    ego_xy[:, 1] += ego_y_m
    state = init_unroll(path, ego_xy, scenes.ego_velocity_mps[:, -1, 0], num_policies=5, num_steps=51)
    corridor = build_corridor(path, state.progress_m[..., 0, 0], TARGETS.amax(-1) * 5.0)
    return path, obs, state, corridor, light_obstacles(path, corridor, obs)


def test_step_zero_is_the_projection_on_the_path():
    _path, _, state, _, _ = _setup(straight_road(), ego_y_m=0.7)
    # the path starts at x = -50: the ego (x = 0, y = 0.7) projects to s = 50 and is placed on the path
    assert state.progress_m[0, 0, :, 0].tolist() == [50.0] * 5
    assert state.pose[0, 0, 0, 0].tolist() == [0.0, 0.0, 0.0]
    assert state.speed_mps[0, 0, :, 0].tolist() == [5.0] * 5


def test_free_road_first_steps_by_hand():
    path, obs, state, corridor, lights = _setup(straight_road())
    run_steps(path, corridor, obs, state, TARGETS, range(1, 4), lights=lights)
    root = 2.0 * (1.5 * 3.0) ** 0.5
    # step 1 copies the all-zero lead of step 0: gap = max(0 - 50 - 0, 1) = 1 -> brake at -3 m/s^2
    assert state.lead[0, 0, 4, 1].tolist() == [0.0, 0.0, 0.0]
    assert state.speed_mps[0, 0, 4, 1].item() == pytest.approx(4.7)
    assert state.progress_m[0, 0, 4, 1].item() == pytest.approx(50.5)
    # step 2: free road, lead at the path end (400 m) with the rear length 2.588 m
    assert state.lead[0, 0, 4, 2].tolist() == pytest.approx([400.0, 0.0, 2.588])
    v = 4.7
    s_star = 1.0 + 1.5 * v + v * v / root
    a = 1.5 * (1.0 - (v / 10.0) ** 10 - (s_star / (400.0 - 50.5 - 2.588)) ** 2)
    assert state.speed_mps[0, 0, 4, 2].item() == pytest.approx(v + 0.1 * a, abs=1e-12)
    assert state.progress_m[0, 0, 4, 2].item() == pytest.approx(50.97)
    # step 3 (odd) copies step 2's lead; progress advances with the step-2 speed
    assert state.lead[0, 0, 4, 3].tolist() == state.lead[0, 0, 4, 2].tolist()
    assert state.progress_m[0, 0, 4, 3].item() == pytest.approx(50.97 + 0.1 * (v + 0.1 * a), abs=1e-12)
    assert state.pose[0, 0, 4, 3].tolist() == pytest.approx([0.97 + 0.1 * (v + 0.1 * a), 0.0, 0.0])


def test_stopped_vehicle_lead_distance_by_hand():
    path, obs, state, corridor, lights = _setup(straight_road(objects=[dict(x=20.0, y=0.0)]))
    run_steps(path, corridor, obs, state, TARGETS, range(1, 51), lights=lights)
    # step 2: ego box at pose 1 (x = 0.5) ends at 0.5 + 4.049; the vehicle box starts at 20 - 2.25
    gap = (20.0 - HALF_LENGTH_OBJ_M) - (0.5 + EGO_FRONT_M)
    for k in range(5):
        assert state.lead[0, 0, k, 2].tolist() == pytest.approx([50.5 + gap, 0.0, 0.0])
    # the 1.0 x limit policy closes in on the IDM minimum gap (1 m) and nearly stops within 5 s
    remaining = state.lead[0, 0, 4, 2:, 0] - state.progress_m[0, 0, 4, 2:]
    assert (remaining[1:] <= remaining[:-1] + 1e-12).all()
    assert 1.0 < remaining[-1].item() < 1.5
    assert state.speed_mps[0, 0, 4, -1].item() < 0.4


def _quirk_state(shared):
    scene = straight_road(objects=[dict(x=20.0, y=0.0, speed=3.0)])
    path, obs, state, corridor, lights = _setup(scene)
    run_steps(path, corridor, obs, state, TARGETS, range(1, 2), lights=lights)
    # put policies 0 and 1 past the vehicle at step 1: they see a free road, policies 2..4 see the vehicle
    state.progress_m[0, 0, :2, 1] = 80.0
    state.pose[0, 0, :2, 1] = F.path_interpolate(path, torch.tensor([[[80.0]]], dtype=F64))[0, 0, 0]
    run_steps(path, corridor, obs, state, TARGETS, range(2, 3), lights=lights, shared=shared)
    return state


def test_shared_lead_record_leaks_fields_between_policies():
    state = _quirk_state(shared=True)
    # vehicle forecast at t = 0.2 s: x = 20.6; ego front at 0.5 + 4.049
    s_lead = 50.5 + (20.6 - HALF_LENGTH_OBJ_M) - (0.5 + EGO_FRONT_M)
    lead = state.lead[0, 0, :, 2]
    assert lead[0].tolist() == pytest.approx([400.0, 0.0, 2.588])  # free road; speed never written: 0
    assert lead[1].tolist() == pytest.approx([400.0, 0.0, 2.588])
    for k in (2, 3, 4):  # the object branch writes progress and speed; the rear length is left over
        assert lead[k].tolist() == pytest.approx([s_lead, 3.0, 2.588])


def test_one_record_per_proposal_leaves_unset_fields_zero():
    state = _quirk_state(shared=False)
    assert state.lead[0, 0, 2, 2, 2].item() == 0.0
    assert state.lead[0, 0, 0, 2, 2].item() == pytest.approx(2.588)


def test_red_light_is_a_lead_without_speed():
    path, obs, state, corridor, lights = _setup(straight_road(red_light_x_m=(30.0, 40.0)))
    hit, progress = lights
    assert hit.tolist() == [[[True]]]
    assert progress.item() == pytest.approx(50.0 + 35.0)  # centroid at x = 35 on a path starting at -50
    run_steps(path, corridor, obs, state, TARGETS, range(1, 3), lights=lights)
    # distance from the ego box at x = 0.5 (front 4.549) to the connector starting at x = 30
    assert state.lead[0, 0, 4, 2].tolist() == pytest.approx([50.5 + 30.0 - (0.5 + EGO_FRONT_M), 0.0, 0.0])


def test_batched_unroll_equals_the_shapely_loop_version():
    """The vectorised unroll of a padded batch against a per-scene, per-proposal loop on shapely geometry."""
    import numpy as np

    from explorevla_rl import schema
    from explorevla_rl.planning.pdm_closed import unroll_proposals
    from explorevla_rl.scenes.synthetic import ROAD_TYPES, generate_scene
    from tests.planning import loop_reference

    scenes = [
        generate_scene(seed=i, road_type=ROAD_TYPES[i % 4], image_hw=(4, 8)) for i in (0, 5, 6, 7, 10, 11)
    ]
    cone = dict(x=25.0, y=-1.0, length=0.5, width=0.5, cls=schema.AgentClass.TRAFFIC_CONE)
    reversing = dict(x=30.0, y=0.5, heading=0.3, speed=-2.0)  # velocity against its heading
    scenes += [
        straight_road(objects=[cone, dict(x=60.0, y=0.0, speed=3.0)], origin=(1e5, -2e5)),
        straight_road(objects=[reversing], red_light_x_m=(50.0, 60.0)),
    ]
    for s in scenes[-2:]:  # camera frames of the synthetic scenes' size, so that they stack
        s.camera_image, s.camera_depth_m = scenes[0].camera_image.clone(), scenes[0].camera_depth_m.clone()
        s.future_image, s.future_depth_m = scenes[0].future_image.clone(), scenes[0].future_depth_m.clone()
    batch = stack_scenes(scenes)
    limits = torch.tensor([10.0, 13.9, 8.3, 16.7, 11.1, 19.4, 10.0, 12.0], dtype=F64)
    targets = limits[:, None] * torch.tensor([0.2, 0.4, 0.6, 0.8, 1.0], dtype=F64)
    state = unroll_proposals(batch, build_observation(batch), targets)
    object_leads = 0
    for i, scene in enumerate(scenes):
        progress, speed, lead, pose = loop_reference.unroll(scene, targets[i].numpy())
        np.testing.assert_allclose(state.progress_m[i].reshape(15, 51).numpy(), progress, atol=1e-9, rtol=0)
        np.testing.assert_allclose(state.speed_mps[i].reshape(15, 51).numpy(), speed, atol=1e-9, rtol=0)
        np.testing.assert_allclose(state.lead[i].reshape(15, 51, 3).numpy(), lead, atol=1e-9, rtol=0)
        mine = state.pose[i].reshape(15, 51, 3).numpy()
        np.testing.assert_allclose(mine[..., :2], pose[..., :2], atol=1e-9, rtol=0)
        np.testing.assert_allclose(np.sin(mine[..., 2] - pose[..., 2]), 0.0, atol=1e-9)
        object_leads += int((lead[:, 2:, 2] == 0.0).sum())  # the object branch leaves the rear length 0
    assert object_leads > 1000  # the scenes do exercise leads other than the free road
