"""The planner observation: culling, class caps, forecast with frame reuse, red lights, pre-ignored ids."""

import pytest

from explorevla_rl import schema
from explorevla_rl.planning.observation import build_observation, scoring_scene
from explorevla_rl.scenes.scene import stack_scenes
from tests.planning.factories import straight_road

EGO_CENTER_X_M = 1.461  # box centre ahead of the rear axle at the origin


def test_objects_beyond_100_m_of_the_ego_centre_are_dropped():
    objs = [dict(x=EGO_CENTER_X_M + 99.9, y=0.0), dict(x=EGO_CENTER_X_M + 100.1, y=0.0)]
    obs = build_observation(stack_scenes([straight_road(objects=objs)]))
    assert obs.box_valid.tolist() == [[True, False]]


def test_nearest_25_pedestrians_are_kept():
    objs = [
        dict(x=10.0 + 2.0 * i, y=3.0, cls=schema.AgentClass.PEDESTRIAN, length=0.5, width=0.5)
        for i in range(30)
    ]
    objs.reverse()  # nearest last: the cap follows distance, not order
    obs = build_observation(stack_scenes([straight_road(objects=objs)]))
    assert obs.box_valid[0].tolist() == [False] * 5 + [True] * 25


def test_agents_forecast_at_constant_speed_static_objects_stay():
    objs = [
        dict(x=20.0, y=0.0, speed=4.0),
        dict(x=30.0, y=3.0, speed=4.0, cls=schema.AgentClass.TRAFFIC_CONE, length=0.5, width=0.5),
    ]
    scenes = stack_scenes([straight_road(objects=objs)])
    obs = build_observation(scenes)
    # samples k = 0, 2, 4, ...: t = 0.2 k'
    assert obs.box_center_xy[0, 0, :3, 0].tolist() == pytest.approx([20.0, 20.8, 21.6])
    assert obs.box_center_xy[0, 1, :3, 0].tolist() == [30.0, 30.0, 30.0]
    frames = scoring_scene(scenes, obs).agent_pose[0, 0, :6, 0]
    # odd steps reuse the preceding even frame
    assert frames.tolist() == pytest.approx([20.0, 20.0, 20.8, 20.8, 21.6, 21.6])


def test_objects_touching_the_ego_at_t0_are_ignored_in_planning_and_scoring():
    objs = [dict(x=6.0, y=0.0), dict(x=30.0, y=0.0)]  # the first overlaps the ego box (front at 4.049)
    scenes = stack_scenes([straight_road(objects=objs)])
    obs = build_observation(scenes)
    assert obs.box_valid.tolist() == [[False, True]]
    scored = scoring_scene(scenes, obs)
    assert scored.agent_valid.tolist() == [[False, True]]
    assert not scored.agent_present[0, 0].any() and scored.agent_present[0, 1].all()


@pytest.mark.parametrize(
    ("red", "on_route", "x_range", "valid"),
    [
        (True, True, (30.0, 40.0), True),
        (False, True, (30.0, 40.0), False),
        (True, False, (30.0, 40.0), False),
        (True, True, (-10.0, 10.0), False),  # the ego footprint lies within the connector: ignored
    ],
)
def test_red_lights_on_route_are_obstacles(red, on_route, x_range, valid):
    scene = straight_road(red_light_x_m=x_range, light_is_red=red)
    scene.polygon_on_route[2] = on_route
    obs = build_observation(stack_scenes([scene]))
    assert obs.light_valid.tolist() == [[valid]]


def test_scoring_scene_holds_the_t0_light_status():
    scene = straight_road(red_light_x_m=(30.0, 40.0))
    scene.light_red[0, 5:] = False  # turns green later: the planner only knows t0
    scenes = stack_scenes([scene])
    assert scoring_scene(scenes, build_observation(scenes)).light_red.all()


def test_a_present_agent_with_nan_pose_is_refused_and_absent_ones_are_ignored():
    scene = straight_road(objects=[dict(x=20.0, y=0.0), dict(x=40.0, y=0.0)], token="bad-agent")
    scene.agent_pose[1, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"'bad-agent'.*agent 1 is present at t0 with a non-finite"):
        build_observation(stack_scenes([scene]))
    scene.agent_present[1] = False
    obs = build_observation(stack_scenes([scene]))
    assert obs.box_valid.tolist() == [[True, False]] and obs.box_center_xy.isfinite().all()
