"""PDM-Closed end to end on hand-built scenes: free road, stopped lead, blocked centerline, red light."""

import pathlib

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.planning import PDMClosedPlanner, with_pdm_closed_reference
from explorevla_rl.scenes.scene import stack_scenes
from tests.planning.factories import straight_road

F64 = torch.float64
EGO_FRONT_M = 4.049
LIMIT_MPS = 10.0


def _plan(scene, version="v1", **kw):
    kw.setdefault("speed_limit_mps", LIMIT_MPS)
    return PDMClosedPlanner(version=version).plan(stack_scenes([scene]), **kw)


def _cone_scene(**kw):
    cone = dict(x=25.0, y=-1.0, length=0.5, width=0.5, cls=schema.AgentClass.TRAFFIC_CONE)
    return straight_road(objects=[cone], **kw)


def test_free_road_follows_the_centerline_up_to_the_speed_limit():
    out = _plan(straight_road(speed_mps=5.0))
    assert out["proposal_index"].tolist() == [4]  # centerline, 1.0 x the limit
    poses = out["reference_poses"][0]  # [50, 3], t = 0.1 .. 5.0 s
    assert poses[:, 1:].abs().max().item() == 0.0  # on the centerline, heading 0
    # first IDM steps by hand: the phantom lead brakes at -3 m/s^2 (v1 = 4.7), then free road
    v1 = 4.7
    s_star = 1.0 + 1.5 * v1 + v1 * v1 / (2.0 * (1.5 * 3.0) ** 0.5)
    v2 = v1 + 0.1 * 1.5 * (1.0 - (v1 / LIMIT_MPS) ** 10 - (s_star / (400.0 - 50.5 - 2.588)) ** 2)
    assert poses[:3, 0].tolist() == pytest.approx([0.5, 0.5 + 0.1 * v1, 0.5 + 0.1 * v1 + 0.1 * v2], abs=1e-12)
    speed = torch.diff(poses[:, 0]) / 0.1
    assert (torch.diff(speed) >= -1e-9).all()  # accelerates monotonically (1.5 m/s^2 at most)
    assert torch.diff(speed).max().item() <= 0.1 * 1.5 + 1e-9
    assert 9.7 < speed[-1].item() <= LIMIT_MPS
    assert out["start_pose"][0].tolist() == [0.0, 0.0, 0.0]
    assert torch.equal(out["poses"], out["reference_poses"][:, :40])


def test_stops_behind_a_stopped_vehicle_with_the_idm_gap():
    out = _plan(straight_road(objects=[dict(x=20.0, y=0.0)]))
    front = out["reference_poses"][0, :, 0] + EGO_FRONT_M
    gap = (20.0 - 2.25) - front
    assert (gap > 1.0).all()  # never inside the 1 m minimum gap
    assert gap[-1].item() < 1.6  # closes in on it
    assert (torch.diff(out["reference_poses"][0, -5:, 0]) / 0.1).max().item() < 0.5  # nearly stopped


def test_lateral_offset_is_chosen_when_the_centerline_is_blocked():
    out = _plan(_cone_scene())
    assert out["proposal_index"].tolist() == [14]  # +1 m (left) path, 1.0 x the limit
    scores = out["proposal_scores"][0]
    assert scores[14] > scores[:10].max()  # the centerline and the right path stop at the cone
    assert out["reference_poses"][0, :, 1].tolist() == pytest.approx([1.0] * 50)


def test_stops_before_a_red_light_and_passes_a_green_one():
    red = _plan(straight_road(red_light_x_m=(20.0, 30.0)))
    front = red["reference_poses"][0, :, 0] + EGO_FRONT_M
    assert front.max().item() < 20.0 - 1.0  # the IDM minimum gap before the red connector
    assert (torch.diff(red["reference_poses"][0, -5:, 0]) / 0.1).max().item() < 0.7
    green = _plan(straight_road(red_light_x_m=(20.0, 30.0), light_is_red=False))
    assert (green["reference_poses"][0, :, 0] + EGO_FRONT_M).max().item() > 30.0


def test_v2_selection_stops_before_the_red_light_too():
    out = _plan(straight_road(red_light_x_m=(20.0, 30.0)), version="v2")
    assert (out["reference_poses"][0, :, 0] + EGO_FRONT_M).max().item() < 20.0 - 1.0


def test_all_zero_scores_pick_proposal_zero():
    scene = straight_road()
    scene.polygon_layer[0] = int(schema.MapLayer.CARPARK_AREA)
    scene.polygon_xy[0] = scene.polygon_xy[0] * 0.01  # a tiny drivable patch: every proposal leaves it
    out = _plan(scene)
    assert out["proposal_scores"].abs().max().item() == 0.0
    assert out["proposal_index"].tolist() == [0]  # centerline at 0.2 x the limit


def test_a_batch_equals_each_scene_alone_at_any_global_offset():
    scenes = [
        straight_road(origin=(512_345.0, 4_123_456.0), token="a"),
        straight_road(objects=[dict(x=20.0, y=0.0), dict(x=60.0, y=3.0, speed=2.0)], token="b"),
        _cone_scene(origin=(-3_000.0, 250.0), token="c"),
        straight_road(red_light_x_m=(30.0, 40.0), origin=(10.0, -20.0), token="d"),
    ]
    planner = PDMClosedPlanner()
    batch = planner.plan(stack_scenes(scenes), speed_limit_mps=torch.tensor([10.0, 10.0, 10.0, 12.0]))
    for i, scene in enumerate(scenes):
        alone = planner.plan(stack_scenes([scene]), speed_limit_mps=[10.0, 10.0, 10.0, 12.0][i])
        assert batch["proposal_index"][i].item() == alone["proposal_index"][0].item()
        torch.testing.assert_close(
            batch["reference_poses"][i], alone["reference_poses"][0], atol=1e-9, rtol=0
        )
        torch.testing.assert_close(
            batch["proposal_scores"][i], alone["proposal_scores"][0], atol=1e-9, rtol=0
        )
    # far from the origin the plan is the same as at the origin (float64 global coordinates)
    at_origin = planner.plan(stack_scenes([straight_road()]), speed_limit_mps=10.0)
    torch.testing.assert_close(
        batch["reference_poses"][0], at_origin["reference_poses"][0], atol=1e-6, rtol=0
    )


def test_speed_limit_fallback_and_per_scene_limits():
    planner = PDMClosedPlanner()
    scenes = stack_scenes([straight_road(), straight_road()])
    fallback = planner.plan(scenes)
    assert fallback["target_speeds_mps"][0].tolist() == pytest.approx([3.0, 6.0, 9.0, 12.0, 15.0])
    per_scene = planner.plan(scenes, speed_limit_mps=torch.tensor([5.0, float("nan")]))
    assert per_scene["target_speeds_mps"][:, -1].tolist() == [5.0, 15.0]


def test_bad_inputs_name_the_problem():
    planner = PDMClosedPlanner()
    with pytest.raises(ValueError, match=r"speed_limit_mps must be a float or a tensor \[B=1\]"):
        planner.plan(stack_scenes([straight_road()]), speed_limit_mps=torch.tensor([1.0, 2.0]))
    with pytest.raises(ValueError, match="finite and positive"):
        planner.plan(stack_scenes([straight_road()]), speed_limit_mps=-1.0)
    short = straight_road(token="no-route")
    short.centerline_valid[1:] = False
    with pytest.raises(ValueError, match=r"route centerline of >= 2 points.*no-route"):
        planner.plan(stack_scenes([short]))
    with pytest.raises(ValueError, match="version must be 'v1' or 'v2'"):
        PDMClosedPlanner(version="v3")


def test_with_pdm_closed_reference_replaces_only_the_reference():
    scene = straight_road(objects=[dict(x=20.0, y=0.0)])
    out = with_pdm_closed_reference(scene, speed_limit_mps=LIMIT_MPS)
    assert out.batch_dims == 0
    plan = _plan(scene)
    assert torch.equal(out.reference_poses, plan["reference_poses"][0])
    assert out.reference_interval_s.item() == pytest.approx(0.1)
    assert out.reference_valid.tolist() == [True] * 50
    assert torch.equal(out.agent_pose, scene.agent_pose) and torch.equal(out.centerline, scene.centerline)
    out.validate()


def test_no_hard_coded_device_in_the_planner():
    root = pathlib.Path(__file__).resolve().parents[2] / "explorevla_rl" / "planning"
    for path in root.glob("*.py"):
        text = path.read_text()
        assert '"cpu"' not in text and ".cpu()" not in text and "cuda" not in text, path.name


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu():
    scenes = stack_scenes([straight_road(objects=[dict(x=20.0, y=0.0)]), _cone_scene()])
    cpu = PDMClosedPlanner().plan(scenes, speed_limit_mps=LIMIT_MPS)
    gpu = PDMClosedPlanner().plan(scenes.to("cuda"), speed_limit_mps=LIMIT_MPS)
    assert gpu["poses"].device.type == "cuda"
    assert gpu["proposal_index"].cpu().tolist() == cpu["proposal_index"].tolist()
    torch.testing.assert_close(gpu["reference_poses"].cpu(), cpu["reference_poses"], atol=1e-8, rtol=0)


def test_non_finite_ego_state_names_the_scene_and_field():
    scene = straight_road(token="nan-speed")
    scene.ego_velocity_mps[-1, 0] = float("nan")
    with pytest.raises(ValueError, match=r"Scene.ego_velocity_mps.*'nan-speed'"):
        PDMClosedPlanner().plan(stack_scenes([straight_road(), scene]))
