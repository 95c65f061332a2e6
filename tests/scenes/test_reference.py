"""Reader of the PDM reference cases."""

import gzip
import json
import os

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.reference import case_proposals, case_to_scene, expected_outputs, load_cases

ASSET = os.path.join(os.path.dirname(__file__), os.pardir, "assets", "pdm_cases_public.jsonl.gz")


@pytest.fixture(scope="module")
def cases():
    return list(load_cases(ASSET))


def test_loads_all_public_cases(cases):
    assert len(cases) == 200
    assert cases[0]["case_id"] == "public_0000"


def test_plain_jsonl_and_blank_lines(cases, tmp_path):
    path = tmp_path / "two.jsonl"
    path.write_text(json.dumps(cases[0]) + "\n\n" + json.dumps(cases[1]) + "\n")
    assert [c["case_id"] for c in load_cases(path)] == ["public_0000", "public_0001"]


def test_malformed_line_names_file_and_line(cases, tmp_path):
    path = tmp_path / "bad.jsonl.gz"
    with gzip.open(path, "wt") as fh:
        fh.write(json.dumps(cases[0]) + "\n")
        fh.write('{"case_id": "x", "ego": \n')
    with pytest.raises(ValueError, match=r"bad\.jsonl\.gz, line 2: not valid JSON"):
        list(load_cases(path))


def test_missing_keys_and_missing_file(tmp_path):
    path = tmp_path / "k.jsonl"
    path.write_text('{"case_id": "x"}\n')
    with pytest.raises(ValueError, match=r"line 1: case is missing the keys \['ego'"):
        list(load_cases(path))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list(load_cases(tmp_path / "nope.jsonl"))


def test_case_to_scene_fields(cases):
    case = next(c for c in cases if c["traffic_lights"] and c["agents"])
    scene = case_to_scene(case)
    assert scene.source == "reference" and scene.token == case["case_id"]
    assert scene.agent_class.tolist() == [int(schema.AgentClass[a["class"]]) for a in case["agents"]]
    assert scene.agent_pose.shape == (len(case["agents"]), 51, 3)
    tokens = [p["token"] for p in case["map"]["polygons"]]
    route = set(case["map"]["route_lane_ids"])
    assert scene.polygon_on_route.tolist() == [t in route for t in tokens]
    for li, light in enumerate(case["traffic_lights"]):
        assert tokens[int(scene.light_polygon_index[li])] == light["lane_connector_id"]
        assert scene.light_red[li].tolist() == [bool(v) for v in light["red"]]
    assert scene.ego_time_us.tolist() == [8_500_000, 9_000_000, 9_500_000, 10_000_000]
    assert scene.ego_pose[-1].tolist() == [case["ego"]["x"], case["ego"]["y"], case["ego"]["heading"]]
    assert scene.ego_pose[2].tolist() == [
        case["prev_ego"]["x"],
        case["prev_ego"]["y"],
        case["prev_ego"]["heading"],
    ]
    assert bool(scene.has_expert) and scene.expert_poses.tolist() == case["human"]["poses"]
    assert scene.reference_interval_s.item() == 0.1 and scene.reference_poses.shape == (50, 3)
    nv = scene.polygon_num_vertices.tolist()
    assert nv == [len(p["exterior"]) for p in case["map"]["polygons"]]


def test_lights_off_the_map(cases):
    case = json.loads(json.dumps(next(c for c in cases if c["traffic_lights"])))
    n = len(case["traffic_lights"])
    case["traffic_lights"][0]["lane_connector_id"] = "no_such_lane"
    assert case_to_scene(case).light_red.shape[0] == n - 1  # off the route: dropped, as NAVSIM ignores it
    case["map"]["route_lane_ids"].append("no_such_lane")
    with pytest.raises(ValueError, match="'no_such_lane' has no map polygon"):
        case_to_scene(case)


def test_proposal_groups_by_sampling(cases):
    groups = case_proposals(cases)
    assert [(g.num_poses, g.interval_s) for g in groups] == [(8, 0.5), (40, 0.1)]
    assert sum(int(g.valid.sum()) for g in groups) == 1600
    dense = groups[1]
    b, g = (dense.valid).nonzero()[0].tolist()
    case = cases[dense.case_index[b]]
    j = int(dense.proposal_index[b, g])
    assert case["proposals"][j]["kind"] == "ref_dense"
    assert dense.poses[b, g].tolist() == case["proposals"][j]["poses"]
    assert dense.prev_poses.shape[-2:] == (8, 3)


def test_expected_outputs(cases):
    e = expected_outputs(cases[0])
    assert e["v1/score"].shape == (8,) and e["sim_states"].shape == (8, 41, 11)
    assert e["v1/ego_areas"].shape == (8, 41, 3) and e["v1/ego_areas"].dtype == torch.bool
    assert torch.isnan(e["v1/collision_time_idx"]).all()  # free road: no collision
