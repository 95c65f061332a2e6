"""The world's own planner drives its scenarios cleanly, and knows the tracker's lag."""

import pytest
import torch

from explorevla_rl.sim.expert import compensate_tracking, expert_actions
from explorevla_rl.sim.world import ClosedLoopWorld
from sim.factories import scenario, stopped_ego


@pytest.mark.parametrize("reactive", [False, True])
def test_expert_scores_high_in_closed_loop(reactive):
    scenarios = [scenario(t, duration_s=2.0) for t in ("straight", "curve", "intersection", "merge")]
    world = ClosedLoopWorld(scenarios, reactive=reactive, image_hw=None)
    while not bool(world.done.all()):
        world.step(expert_actions(world))
    scores = world.scores()
    assert (
        float(scores["cls"].mean()) > 0.9
    )  # its IDM brakes with up to 6 m/s^3: comfort may fail (CLS 0.875)
    assert float(scores["cls"].min()) >= 0.875
    assert not scores["collision"].any() and not scores["offroad"].any()


def test_tracking_compensation_brings_the_tracked_turn_onto_the_target():
    world = ClosedLoopWorld([stopped_ego(scenario("straight"))], image_hw=None)
    world.ego[0, 0, 3] = 3.0  # moving at 3 m/s into a tight left arc of radius 6 m
    t = torch.arange(1, 9, dtype=torch.float64) * 0.5
    angle = 3.0 * t / 6.0
    target = torch.stack([6.0 * torch.sin(angle), 6.0 * (1 - torch.cos(angle)), angle], -1)[None]
    idx = torch.tensor([0])

    def error(poses):
        tracked = world.track(idx, poses)[:, 5::5, :2]  # global = the rear-axle frame here (pose 0)
        start = world.ego[0, 0, :2]
        c, s = torch.cos(world.ego[0, 0, 2]), torch.sin(world.ego[0, 0, 2])
        rel = tracked - start
        local = torch.stack([c * rel[..., 0] + s * rel[..., 1], -s * rel[..., 0] + c * rel[..., 1]], -1)
        return float((local - target[..., :2]).norm(dim=-1).max())

    plain, corrected = error(target), error(compensate_tracking(world, idx, target))
    assert corrected < 0.5 * plain
