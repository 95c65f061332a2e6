"""TLC's bounding-box pruning never drops a box that exactly touches a red lane connector."""

import math

import torch

from explorevla_rl.scenes.scene import stack_scenes
from explorevla_rl.scoring import geometry as G
from explorevla_rl.scoring import metrics as M

F64 = torch.float64


def _front_at(target: float) -> float:
    """A rear-axle x whose computed front corners lie exactly at ``target`` (heading 0)."""
    x = target - G.EGO_FRONT_LENGTH_M
    for _ in range(64):
        front = G.ego_footprint(torch.tensor([[x, 0.0, 0.0]], dtype=F64))[0][0, 0, 0].item()
        if front == target:
            return x
        x = math.nextafter(x, math.inf if front < target else -math.inf)
    raise AssertionError("no rear-axle x puts the front exactly on the target")


def test_touching_the_red_connector_counts(road, along):
    ctx = M.build_context(stack_scenes([road(red_light=True)]), version="v2")  # connector over x in [30, 40]
    sid = torch.zeros(1, dtype=torch.int64)
    x = _front_at(30.0)
    touching = along(torch.full((41,), x, dtype=F64), speed_mps=0.0)
    assert M.traffic_light_compliance(touching, sid, ctx).item() == 0.0
    short = along(torch.full((41,), x - 1e-9, dtype=F64), speed_mps=0.0)
    assert M.traffic_light_compliance(short, sid, ctx).item() == 1.0
