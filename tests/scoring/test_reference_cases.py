"""The reference check: every output of all 200 public cases against the official NAVSIM numbers."""

import gzip
import json
import math

import pytest

from explorevla_rl.cli import main
from explorevla_rl.scoring.commands import check_cases, format_table


@pytest.fixture(scope="module")
def rows(public_cases):
    return check_cases(public_cases)


def test_all_public_cases_match_official_navsim(rows):
    bad = [r for r in rows if r.mismatches]
    assert not bad, "\n" + format_table(bad)
    names = {r.metric for r in rows}
    for required in (
        "v1/score",
        "v1/ego_areas",
        "v1/comfort_flags",
        "v2/epdms",
        "v2/ec",
        "v2_hf/epdms",
        "v2/prev_sim_states",
        "v1/sim_states",
        "v2/ttc_time_idx",
    ):
        assert required in names
    assert all(r.cases == 200 and r.values == 1600 for r in rows)


def _write(path, cases):
    with gzip.open(path, "wt", encoding="utf-8") as fh:
        for c in cases:
            fh.write(json.dumps(c) + "\n")


def test_command_passes_and_writes_json(public_cases, tmp_path, capsys):
    path = tmp_path / "few.jsonl.gz"
    _write(path, public_cases[:3])
    out_json = tmp_path / "out.json"
    assert main(["score-cases", str(path), "--repeat", "2", "--json", str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert report["mismatches"] == 0
    assert report["v1"]["proposals"] == 48 and report["v1"]["proposals_per_s"] > 0
    assert report["v2"]["proposals_per_s"] > 0
    assert report["v1"]["prepared_proposals_per_s"] > 0 and report["v2"]["prepare_seconds"] > 0
    text = capsys.readouterr().out
    assert "v2_hf/epdms" in text and "every value matches" in text


@pytest.mark.parametrize("parallel", ["processes", "threads"])
def test_command_with_two_workers_matches_single_scoring(public_cases, tmp_path, capsys, monkeypatch,
                                                         parallel):
    monkeypatch.setattr("explorevla_rl.scoring.pipeline.MIN_ROWS_PER_WORKER", 1)  # split at this size
    monkeypatch.setattr("explorevla_rl.scoring.workers.MIN_ROWS_PER_PROCESS", 1)
    path = tmp_path / "few.jsonl.gz"
    _write(path, public_cases[:3])
    out_json = tmp_path / "out.json"
    args = ["score-cases", str(path), "--repeat", "2", "--workers", "2", "--parallel", parallel]
    assert main([*args, "--json", str(out_json)]) == 0
    report = json.loads(out_json.read_text())
    assert report["mismatches"] == 0 and report["v1"]["proposals"] == 48
    assert report["v2"]["proposals_per_s"] > 0
    assert "every value matches" in capsys.readouterr().out


def test_command_fails_on_a_changed_reference(public_cases, tmp_path, capsys):
    case = json.loads(json.dumps(public_cases[0]))
    case["proposals"][2]["v1"]["nc"] = 0.5 if case["proposals"][2]["v1"]["nc"] != 0.5 else 1.0
    path = tmp_path / "bad.jsonl.gz"
    _write(path, [case])
    assert main(["score-cases", str(path)]) == 1
    line = next(ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("v1/nc "))
    assert line.split()[3] == "1"  # one mismatch


def _moved(case: dict, dx_m: float, dy_m: float, rotation_rad: float = 0.0) -> dict:
    """``case`` rotated by ``rotation_rad`` about the global origin, then moved by (dx_m, dy_m): ego states,
    map, agents (poses and global velocities) and every simulated state; poses in the ego frame
    (proposals, reference, human, previous frame) and body-frame velocities stay as they are."""
    case = json.loads(json.dumps(case))
    cos, sin = math.cos(rotation_rad), math.sin(rotation_rad)

    def xy(row, heading: bool = False):  # [x, y, (heading), ...] in place
        x, y = row[0], row[1]
        row[0] = cos * x - sin * y + dx_m if rotation_rad else x + dx_m
        row[1] = sin * x + cos * y + dy_m if rotation_rad else y + dy_m
        if heading and rotation_rad:
            row[2] = math.atan2(math.sin(row[2] + rotation_rad), math.cos(row[2] + rotation_rad))

    for state in [case["ego"], case.get("prev_ego"), *case["ego_past"]]:
        if state is not None:
            row = [state["x"], state["y"], state["heading"]]
            xy(row, heading=True)
            state["x"], state["y"], state["heading"] = row
    for polygon in case["map"]["polygons"]:
        for row in polygon["exterior"]:
            xy(row)
    for row in case["map"]["centerline"]:
        xy(row, heading=True)
    for agent in case["agents"]:
        for row in agent["poses"]:
            xy(row, heading=True)
        for v in agent["velocities"]:
            v[0], v[1] = cos * v[0] - sin * v[1], sin * v[0] + cos * v[1]
    rows = [*case["reference"]["sim_states"], *((case.get("human") or {}).get("sim_states") or [])]
    for proposal in case["proposals"]:
        rows += [*proposal["sim_states"], *proposal["interp_states"]]
        rows += proposal["v2"]["prev_sim_states"] or []
    for row in rows:
        xy(row, heading=True)
    return case


def test_cases_moved_to_utm_scale_still_match_official_navsim(public_cases):
    """Translation to UTM-scale coordinates (x ~ 6.5e5 m, y ~ 4.9e6 m, as nuPlan's maps) changes no score:
    every output still matches the official numbers of the unmoved case."""
    moved = [_moved(case, 6.5e5, 4.9e6) for case in public_cases[::4]]
    assert moved[0]["ego"]["x"] > 6e5 and moved[0]["proposals"][0]["sim_states"][0][1] > 4.8e6
    rows = check_cases(moved)
    bad = [r for r in rows if r.mismatches]
    assert not bad, "\n" + format_table(bad)
    assert all(r.cases == 50 for r in rows)


def test_cases_turned_towards_pi_at_utm_scale_match_official_navsim_in_the_previous_frame(public_cases):
    """Each case turned so that its ego heads within 3e-3 rad of +pi or -pi (its paths cross the wrap) and
    moved to UTM scale (1e5 to 5e6 m): every output, the previous frame's simulated states included,
    still matches the official numbers of the unmoved case."""
    offsets = [(1e5, 1e5), (6.5e5, 4.9e6), (5e6, 5e6), (3e5, 3e6)]
    moved = []
    for k, case in enumerate(public_cases[3::16]):
        target = (math.pi - 1e-3 * (k % 3 + 1)) * (1 if k % 2 else -1)
        moved.append(_moved(case, *offsets[k % len(offsets)], rotation_rad=target - case["ego"]["heading"]))
    assert max(abs(abs(c["prev_ego"]["heading"]) - math.pi) for c in moved) < 0.2
    rows = check_cases(moved)
    bad = [r for r in rows if r.mismatches]
    assert not bad, "\n" + format_table(bad)
    prev = next(r for r in rows if r.metric == "v2/prev_sim_states")
    assert prev.cases == 13 and prev.values == 104
