"""Reader of the PDM parity cases."""

import copy
import gzip
import json
import math
import os
import pickle

import pytest
import torch

from explorevla_rl import schema
from explorevla_rl.scenes.parity_cases import (
    CaseFormatError,
    case_proposals,
    case_to_scene,
    expected_outputs,
    load_cases,
)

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
    assert scene.source == "parity_case" and scene.token == case["case_id"]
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
    assert [g.prev_interval_s for g in groups] == [0.5, 0.5]


def test_previous_frames_keep_their_own_sampling(cases):
    """The previous frame's interval comes from its ``sampling``, not an assumed 0.5 s; a group whose
    previous frames differ in sampling gets none (rather than one read with the wrong times)."""
    case = copy.deepcopy(cases[0])
    for prop in case["proposals"]:
        prev = prop["prev_frame"]
        prev["poses"] = [p for p in prev["poses"] for _ in range(2)]  # 16 poses
        prev["sampling"] = {"num_poses": 16, "interval_length": 0.25}
    (group,) = case_proposals([case])
    assert group.prev_interval_s == 0.25 and group.prev_poses.shape[-2] == 16
    case["proposals"][0]["prev_frame"]["sampling"]["interval_length"] = 0.5
    (group,) = case_proposals([case])
    assert group.prev_poses is None


def test_expected_outputs(cases):
    e = expected_outputs(cases[0])
    assert e["v1/score"].shape == (8,) and e["sim_states"].shape == (8, 41, 11)
    assert e["v1/ego_areas"].shape == (8, 41, 3) and e["v1/ego_areas"].dtype == torch.bool
    assert torch.isnan(e["v1/collision_time_idx"]).all()  # free road: no collision


def _gz_lines(path, cases):
    data = gzip.compress("".join(json.dumps(c) + "\n" for c in cases).encode(), mtime=0)
    path.write_bytes(data)
    return data


def test_damaged_gzip_names_file_line_and_what_to_do(cases, tmp_path):
    data = _gz_lines(tmp_path / "intact.jsonl.gz", cases[:2])
    path = tmp_path / "cut.jsonl.gz"
    path.write_bytes(data[: len(data) // 2])  # EOFError inside gzip
    with pytest.raises(
        ValueError, match=r"cut\.jsonl\.gz, line \d+: damaged gzip stream \(EOFError.*regenerate"
    ):
        list(load_cases(path))
    path.write_bytes(b"zz" + data[2:])  # gzip.BadGzipFile: not a gzip file
    with pytest.raises(ValueError, match=r"cut\.jsonl\.gz, line 1: damaged gzip stream \(BadGzipFile"):
        list(load_cases(path))
    path.write_bytes(data[:40] + b"\xff" * 30 + data[70:])  # zlib.error: invalid deflate data
    with pytest.raises(
        ValueError, match=r"cut\.jsonl\.gz, line 1: damaged gzip stream \((error|BadGzipFile)"
    ):
        list(load_cases(path))


def test_cases_before_the_damage_are_yielded(cases, tmp_path):
    text = json.dumps(cases[0]) + "\n" + json.dumps(cases[1]) + "\n"
    data = gzip.compress(text.encode(), mtime=0)
    path = tmp_path / "cut.jsonl.gz"
    path.write_bytes(data[:-8])  # the CRC and length trailer gone: the stream is cut after both lines
    reader = load_cases(path)
    assert next(reader)["case_id"] == "public_0000"
    with pytest.raises(ValueError, match=r"cut\.jsonl\.gz, line \d: damaged gzip stream"):
        list(reader)


@pytest.mark.parametrize("suffix", [".jsonl", ".jsonl.gz"])
def test_non_utf8_names_file_line_and_byte(cases, tmp_path, suffix):
    first, second = (json.dumps(c).encode() + b"\n" for c in cases[:2])
    data = first + second[:30] + b"\xff" + second[30:]
    path = tmp_path / f"bad{suffix}"
    path.write_bytes(gzip.compress(data) if suffix.endswith(".gz") else data)
    with pytest.raises(ValueError, match=r"bad\.jsonl(\.gz)?, line 2: not UTF-8 \(byte 0xff at byte 31 "):
        list(load_cases(path))


def _edited(case, *keys, value=None, delete=False):
    case = copy.deepcopy(case)
    node = case
    for key in keys[:-1]:
        node = node[key]
    if delete:
        del node[keys[-1]]
    else:
        node[keys[-1]] = value
    return case


@pytest.fixture(scope="module")
def full_case(cases):
    return next(c for c in cases if c["traffic_lights"] and c["agents"] and "prev_ego" in c)


def test_damaged_nested_keys_raise_case_format_error_naming_case_and_key(full_case):
    case, cid = full_case, full_case["case_id"]
    row0 = case["map"]["centerline"][0]
    expectations = [
        (
            _edited(case, "map", "centerline", 0, value=row0[:2]),
            rf"case '{cid}': key map\.centerline must be a list of \[x, y, heading\] rows, row 0 has 2 "
            "values",
        ),
        (_edited(case, "ego", "time_us", delete=True), rf"case '{cid}': key ego\.time_us is missing"),
        (_edited(case, "ego", "time_us", value=10**30), r"key ego\.time_us must be an int64 integer"),
        (
            _edited(case, "agents", 0, "class", value="UFO"),
            r"key agents\[0\]\.class must be one of \['VEHICLE'",
        ),
        (
            _edited(case, "agents", 0, "poses", value=case["agents"][0]["poses"][:50]),
            r"key agents\[0\]\.poses must be a list of \[x, y, heading\] rows \(51 of them\), got 50 rows",
        ),
        (
            _edited(case, "agents", 0, "present", 3, value="x"),
            r"key agents\[0\]\.present must be a list of 51 flags.*item 3",
        ),
        (_edited(case, "agents", value=[None]), r"key agents\[0\] must be a JSON object, got NoneType None"),
        (_edited(case, "ego_past", 2, value="x"), r"key ego_past\[2\] must be a JSON object, got str 'x'"),
        (_edited(case, "ego_past", 1, "t", value=math.inf), r"key ego_past\[1\]\.t must be a finite number"),
        (
            _edited(case, "map", "polygons", 0, "exterior", value=[[0.0, 0.0]]),
            r"key map\.polygons\[0\]\.exterior must hold 3 or more \[x, y\] rows, got 1",
        ),
        (
            _edited(case, "map", "polygons", 0, "exterior", 1, 0, value="x"),
            r"key map\.polygons\[0\]\.exterior must be a list of \[x, y\] rows, row 1 value 0 is str 'x'",
        ),
        (
            _edited(case, "reference", "sampling", "num_poses", value=49),
            r"key reference\.poses must be a list .*\(49 of them\), got 50 rows",
        ),
        (
            _edited(case, "traffic_lights", 0, "red", value=None),
            r"key traffic_lights\[0\]\.red must be a list of 51",
        ),
        (
            _edited(case, "human", "poses", value=case["human"]["poses"][:7]),
            r"key human\.poses .*\(8 of them\), got 7",
        ),
        (_edited(case, "ego_past", value=case["ego_past"][:3]), r"key ego_past has 3 states, expected 4"),
    ]
    for edited, pattern in expectations:
        with pytest.raises(CaseFormatError, match=pattern):
            case_to_scene(edited)


@pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", [("ego", "x"), ("prev_ego", "heading"), ("ego_past", 0, "vx")])
def test_non_finite_ego_state_is_a_damaged_case(full_case, where, value):
    with pytest.raises(CaseFormatError, match=rf"key {where[0]}.*{where[-1]} must be a finite number.*got"):
        case_to_scene(_edited(full_case, *where, value=value))


def test_a_bool_is_not_an_ego_number(full_case):
    with pytest.raises(CaseFormatError, match=r"key ego\.vy must be a number, got bool True"):
        case_to_scene(_edited(full_case, "ego", "vy", value=True))


def test_non_finite_map_point_names_its_row(full_case):
    edited = _edited(full_case, "map", "centerline", 5, 1, value=math.nan)
    with pytest.raises(CaseFormatError, match=r"key map\.centerline .* of finite numbers, row 5 is \[.*nan"):
        case_to_scene(edited)


def test_case_format_error_keeps_its_fields_through_pickling():
    err = pickle.loads(pickle.dumps(CaseFormatError("c1", "map.centerline", "is missing")))
    assert (err.case_id, err.key, err.problem, str(err)) == (
        "c1",
        "map.centerline",
        "is missing",
        "case 'c1': key map.centerline is missing",
    )


def _line(path, cases):
    with open(path, "w") as fh:
        for case in cases:
            fh.write(json.dumps(case) + "\n")
    return path


def test_a_num_poses_that_is_not_the_pose_count_is_refused_before_allocating(cases, tmp_path):
    """num_poses = 10**9 sized a [B, G, 10**9, 3] float64 block (192 GB): refused by name, with the line."""
    case = copy.deepcopy(cases[0])
    case["proposals"][3]["sampling"]["num_poses"] = 10**9
    path = _line(tmp_path / "big.jsonl", [cases[1], case])
    pattern = (rf"{path}, line 2: case '{case['case_id']}': key proposals\[3\]\.poses must be a list of "
               r"\[x, y, heading\] rows \(1000000000 of them\), got 8 rows")
    with pytest.raises(CaseFormatError, match=pattern) as err:
        list(load_cases(path))
    assert err.value.where == f"{path}, line 2" and err.value.key == "proposals[3].poses"
    with pytest.raises(CaseFormatError, match=r"key proposals\[3\]\.poses .* got 8 rows"):
        case_proposals([case])  # a case built in memory is checked as well


@pytest.mark.parametrize(
    ("edit", "key", "problem"),
    [
        (lambda p: p.update(poses=p["poses"][:5]), r"proposals\[0\]\.poses", r"\(8 of them\), got 5 rows"),
        (lambda p: p["poses"][2].pop(), r"proposals\[0\]\.poses", "row 2 has 2 values"),
        (lambda p: p["sampling"].update(interval_length="0.5"), r"proposals\[0\]\.sampling\.interval_length",
         "must be a number"),
        (lambda p: p["prev_frame"].update(poses=p["prev_frame"]["poses"][:3]),
         r"proposals\[0\]\.prev_frame\.poses", r"\(8 of them\), got 3 rows"),
    ],
)
def test_malformed_proposals_name_the_line_and_key(cases, tmp_path, edit, key, problem):
    case = copy.deepcopy(cases[0])
    edit(case["proposals"][0])
    path = _line(tmp_path / "bad.jsonl", [case])
    where = rf"{path}, line 1: case '{case['case_id']}'"
    with pytest.raises(CaseFormatError, match=rf"{where}: key {key} .*{problem}"):
        list(load_cases(path))


def test_deeply_nested_json_names_file_and_line(cases, tmp_path):
    path = tmp_path / "deep.jsonl"
    path.write_text(json.dumps(cases[0]) + "\n" + "[" * 200_000 + "]" * 200_000 + "\n")
    with pytest.raises(ValueError, match=rf"{path}, line 2: JSON nested too deeply to read"):
        list(load_cases(path))


@pytest.mark.parametrize(
    ("edit", "key"),
    [
        (lambda c: c["proposals"][1].update(sim_states=c["proposals"][1]["sim_states"][:40]),
         r"proposals\[1\]\.sim_states must be a list of \[x, .*\] rows \(41 of them\), got 40 rows"),
        (lambda c: c["proposals"][2]["v1"].update(score="high"),
         r"proposals\[2\]\.v1\.score must be a number"),
        (lambda c: c["proposals"][0]["v1"]["internals"]["ego_areas"].pop("oncoming_traffic"),
         r"proposals\[0\]\.v1\.internals\.ego_areas\.oncoming_traffic is missing"),
    ],
)
def test_damaged_official_outputs_name_the_key(cases, edit, key):
    case = copy.deepcopy(cases[0])
    edit(case)
    with pytest.raises(CaseFormatError, match=rf"case '{case['case_id']}': key {key}"):
        expected_outputs(case)
