"""PDMScorer: invalid proposals, batch = single, chunking, EC weights, argument errors."""

import itertools
import math

import pytest
import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scoring import InvalidReason, PDMScorer, pipeline
from explorevla_rl.scoring.pipeline import MIN_ROWS_PER_WORKER

from ._same import assert_same

F64 = torch.float64


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_invalid_rows_score_zero_and_others_unchanged(small, version):
    scenes, poses, _, _ = small
    scorer = PDMScorer(version)
    clean = scorer(scenes, poses)
    bad = poses.clone()
    bad[0, 1, 3, 0] = float("nan")
    bad[2, 5, 7, 2] = float("inf")
    out = scorer(scenes, bad)
    assert out["invalid"].sum().item() == 2
    assert out["invalid_reason"][0, 1].item() == InvalidReason.NON_FINITE
    assert out["invalid_reason"][2, 5].item() == InvalidReason.NON_FINITE
    for key in out.keys():  # noqa: SIM118 (TensorDict)
        if out[key].is_floating_point():
            assert not torch.isnan(out[key][out["invalid"]]).any(), key
    assert out["score"][0, 1].item() == 0.0 and out["score"][2, 5].item() == 0.0
    keep = ~out["invalid"]
    assert torch.equal(out["score"][keep], clean["score"][keep])


def test_strict_names_the_rows(small):
    scenes, poses, _, _ = small
    bad = poses.clone()
    bad[1, 2, 0, 0] = float("nan")
    with pytest.raises(ValueError, match=r"\(scene 1, proposal 2\): NON_FINITE"):
        PDMScorer("v1", strict=True)(scenes, bad)


def test_wrong_pose_width_is_invalid_not_an_error(small):
    scenes, poses, _, _ = small
    out = PDMScorer("v1")(scenes, poses[..., :2])
    assert out["invalid"].all() and (out["invalid_reason"] == InvalidReason.WRONG_SHAPE).all()
    assert (out["score"] == 0).all()


def test_shape_and_argument_errors(small):
    scenes, poses, _, _ = small
    with pytest.raises(ValueError, match=r"\[B, G, P, 3\]"):
        PDMScorer("v1")(scenes, poses[0])
    with pytest.raises(ValueError, match="6 scenes"):
        PDMScorer("v1")(scenes, poses[:2])
    with pytest.raises(ValueError, match="'v1' \\(PDMS\\) or 'v2'"):
        PDMScorer("v3")
    with pytest.raises(ValueError, match="human_filter"):
        PDMScorer("v1", human_filter=True)
    with pytest.raises(ValueError, match="chunk_size"):
        PDMScorer("v2", chunk_size=0)
    with pytest.raises(ValueError, match="num_workers must be a positive number of threads, got 0"):
        PDMScorer("v1", num_workers=0)


@pytest.mark.parametrize("version", ["v1", "v2"])
def test_batch_equals_single_and_chunking(small, version):
    scenes, poses, prev, _ = small
    full = PDMScorer(version)(scenes, poses, prev_proposals=prev)
    chunked = PDMScorer(version, chunk_size=5)(scenes, poses, prev_proposals=prev)
    assert_same(full, chunked, "chunk_size=5")
    one = PDMScorer(version)
    for b, g in [(0, 0), (1, 3), (4, 7), (5, 2)]:
        single = one(
            scenes[b : b + 1],
            poses[b : b + 1, g : g + 1],
            prev_proposals=None if prev is None else prev[b : b + 1, g : g + 1],
        )
        assert single["score"].item() == pytest.approx(full["score"][b, g].item(), abs=1e-12)
        assert single["ep"].item() == pytest.approx(full["ep"][b, g].item(), abs=1e-12)


@pytest.mark.parametrize(
    ("version", "human_filter"), [("v1", False), ("v2", False), ("v2", True)], ids=["v1", "v2", "v2_hf"]
)
def test_threads_and_spans_change_no_value(small, monkeypatch, version, human_filter):
    scenes, poses, prev, _ = small
    prev = None if version == "v1" else prev
    kw = {"human_filter": human_filter, "return_internals": True}
    full = PDMScorer(version, **kw)(scenes, poses, prev_proposals=prev)
    monkeypatch.setattr("explorevla_rl.scoring.pipeline.MIN_ROWS_PER_WORKER", 1)
    # (scenes, chunk, workers): scene groups in threads; groups cut in spans; one scene's spans in threads
    for b, chunk, workers in [(6, 4096, 2), (6, 7, 3), (1, 5, 2), (6, 13, 1)]:
        split = PDMScorer(version, chunk_size=chunk, num_workers=workers, **kw)
        assert len(split._engine.scene_groups(b, 8, min_rows=1)) == min(b, workers)
        out = split(scenes[:b], poses[:b], prev_proposals=None if prev is None else prev[:b])
        assert_same(full[:b], out, (b, chunk, workers))


@pytest.mark.parametrize(
    ("total", "chunk", "workers"),
    [(1, 4096, 2), (600, 4096, 2), (2100, 4096, 2), (9000, 4096, 2), (10, 3, 1)],
)
def test_spans_cover_the_rows_in_bounded_balanced_pieces(total, chunk, workers):
    spans = pipeline.spans(total, chunk_size=chunk, workers=workers)
    assert spans[0][0] == 0 and spans[-1][1] == total
    assert all(a[1] == b[0] for a, b in itertools.pairwise(spans))
    sizes = [hi - lo for lo, hi in spans]
    assert max(sizes) <= chunk and max(sizes) - min(sizes) <= 1
    if total >= MIN_ROWS_PER_WORKER * workers:
        assert len(spans) % workers == 0
    else:
        assert len(spans) == math.ceil(total / chunk)


def test_ec_missing_uses_fourteen_weights(small):
    scenes, poses, prev, _ = small
    without = PDMScorer("v2")(scenes, poses)
    assert torch.isnan(without["ec"]).all()
    assert torch.allclose(without["score"], without["pdm_score_without_ec"])
    with_ec = PDMScorer("v2")(scenes, poses, prev_proposals=prev)
    assert not torch.isnan(with_ec["ec"]).any()
    w = with_ec
    expected = (
        w["multiplicative_metrics_prod"]
        * (5 * w["ep"] + 5 * w["ttc"] + 2 * w["lk"] + 2 * w["hc"] + 2 * w["ec"])
        / 16
    )
    assert torch.allclose(w["score"], expected)


def test_v1_score_formula(small):
    scenes, poses, _, _ = small
    o = PDMScorer("v1")(scenes, poses)
    expected = o["nc"] * o["dac"] * (5 * o["ep"] + 5 * o["ttc"] + 2 * o["comfort"]) / 12
    assert torch.allclose(o["score"], expected)
    assert o["score"].dtype == F64 and tuple(o.batch_size) == tuple(poses.shape[:2])


def test_scores_match_reference_for_small_batch(small):
    scenes, poses, prev, cases = small
    v1 = PDMScorer("v1")(scenes, poses)["score"]
    v2 = PDMScorer("v2", human_filter=True)(scenes, poses, prev_proposals=prev)["score"]
    ref1 = torch.tensor([[p["v1"]["score"] for p in c["proposals"]] for c in cases], dtype=F64)
    ref2 = torch.tensor(
        [[p["v2"]["human_filtered"]["epdms"] for p in c["proposals"]] for c in cases], dtype=F64
    )
    assert (v1 - ref1).abs().max().item() < 1e-6
    assert (v2 - ref2).abs().max().item() < 1e-6


def test_hand_built_scene_runs_unbatched(road):
    scene = road()
    poses = torch.stack(
        [2.5 * torch.arange(1, 9, dtype=F64), torch.zeros(8, dtype=F64), torch.zeros(8, dtype=F64)], -1
    )
    out = PDMScorer("v2", human_filter=True)(scene, poses[None, None])
    assert out["score"].shape == (1, 1) and out["score"].item() > 0.9
    assert out["ep"].item() == pytest.approx(1.0, abs=1e-3)  # the same as the reference
    assert not math.isnan(out["score"].item())


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_matches_cpu(small):
    scenes, poses, prev, _ = small
    cpu = PDMScorer("v2")(scenes, poses, prev_proposals=prev)
    gpu = PDMScorer("v2")(scenes.to("cuda"), poses.cuda(), prev_proposals=prev.cuda())
    assert gpu["score"].device.type == "cuda"
    assert torch.allclose(cpu["score"], gpu["score"].cpu(), atol=1e-9)


def test_scene_without_history_scores_without_error(road):
    scene = road()
    scene.ego_time_us = torch.zeros(4, dtype=torch.int64)  # no usable past trajectory, no previous frame
    poses = torch.zeros(1, 2, 8, 3, dtype=F64)
    poses[0, 0, :, 0] = 2.5 * torch.arange(1, 9, dtype=F64)
    out = PDMScorer("v2", human_filter=True)(scene, poses, prev_proposals=poses)
    assert out["hc"].tolist() == [[1.0, 1.0]]  # NAVSIM: no past trajectory -> HC = 1
    assert torch.isnan(out["ec"]).all()  # no adjacent previous frame
    assert not torch.isnan(out["score"]).any()


def test_scene_without_route_centerline_is_named(small, road):
    poses = torch.zeros(1, 1, 8, 3, dtype=F64)
    poses[..., 0] = 2.5 * torch.arange(1, 9, dtype=F64)
    empty = road()
    empty.token = "no_route"
    empty.centerline, empty.centerline_valid = empty.centerline[:0], empty.centerline_valid[:0]  # C = 0
    with pytest.raises(ValueError, match=r"1 scene\(s\) have no route centerline.*scene 0 \('no_route'\)"):
        PDMScorer("v1")(empty, poses)
    scenes, _, _, _ = small
    batch = stack_scenes([scenes[0], empty, scenes[1]])  # padded: the middle scene has no valid point
    with pytest.raises(ValueError, match=r"scene 1 \('no_route'\).*convert the scenes with a map"):
        PDMScorer("v2")(batch, poses.expand(3, 1, 8, 3))


def test_no_proposals_gives_an_empty_result(small):
    scenes, poses, _, _ = small
    out = PDMScorer("v1")(scenes, poses[:, :0])
    assert tuple(out.batch_size) == (6, 0) and out["score"].numel() == 0


def test_gc_is_paused_during_a_call_and_restored(small, monkeypatch):
    import gc

    from explorevla_rl.scoring import pipeline
    from explorevla_rl.scoring.gc_pause import gc_paused

    scenes, poses, _, _ = small
    seen = []
    score_span = pipeline.score_span

    def spy(*args, **kwargs):
        seen.append(gc.isenabled())
        return score_span(*args, **kwargs)

    monkeypatch.setattr(pipeline, "score_span", spy)
    was = gc.isenabled()
    try:
        gc.enable()
        scorer = PDMScorer("v1")
        scorer(scenes, poses)
        scorer.prepare(scenes)
        assert seen and not any(seen) and gc.isenabled()
        with gc_paused():  # nested holds: the outermost restores
            with gc_paused():
                assert not gc.isenabled()
            assert not gc.isenabled()
        assert gc.isenabled()
        with pytest.raises(ValueError, match=r"\[B, G, P, 3\]"):
            scorer(scenes, poses[0])
        assert gc.isenabled()  # restored after an error too
        gc.disable()
        scorer(scenes, poses)
        assert not gc.isenabled()  # off before the call: stays off
    finally:
        gc.enable() if was else gc.disable()


@pytest.mark.parametrize("dtype", [torch.bool, torch.int64, torch.complex128])
def test_proposals_that_are_not_floating_point_are_refused(small, dtype):
    """A bool tensor was scored as 0/1 poses (0.53); a complex one lost its imaginary part."""
    scenes, poses, _, _ = small
    with pytest.raises(ValueError, match=rf"proposals must be a floating-point tensor .* got dtype {dtype}"):
        PDMScorer("v1")(scenes, poses.to(dtype))


@pytest.mark.parametrize(
    "make",
    [
        lambda prev: prev[..., :2],  # 2 values per pose
        lambda prev: prev[:, :, :0],  # no pose
        lambda prev: prev[0],  # [G, P, 3]
        lambda prev: prev[:, :3],  # G = 3
        lambda prev: prev.to(torch.bool),
        lambda prev: prev.tolist(),
    ],
)
def test_previous_proposals_of_the_wrong_shape_or_dtype_are_refused(small, make):
    """They were ignored without a word (EC NaN, the score on /14 weights)."""
    scenes, poses, prev, _ = small
    want = r"prev_proposals must be a floating-point tensor \[B=6, G=8, P' >= 1, 3\] .*, got"
    with pytest.raises(ValueError, match=want):
        PDMScorer("v2")(scenes, poses, prev_proposals=make(prev))


def test_a_non_finite_previous_proposal_flags_its_row(small):
    scenes, poses, prev, _ = small
    clean = PDMScorer("v2")(scenes, poses, prev_proposals=prev)
    bad = prev.clone()
    bad[3, 4, 2, 1] = float("nan")
    out = PDMScorer("v2")(scenes, poses, prev_proposals=bad)
    assert out["invalid"].sum().item() == 1
    assert out["invalid_reason"][3, 4].item() == InvalidReason.PREV_NON_FINITE
    assert out["score"][3, 4].item() == 0.0
    keep = ~out["invalid"]
    assert torch.equal(out["score"][keep], clean["score"][keep])
    with pytest.raises(ValueError, match=r"\(scene 3, proposal 4\): PREV_NON_FINITE"):
        PDMScorer("v2", strict=True)(scenes, poses, prev_proposals=bad)
    assert torch.equal(PDMScorer("v1")(scenes, poses, prev_proposals=bad)["score"],
                       PDMScorer("v1")(scenes, poses)["score"])  # v1 reads no previous frame
