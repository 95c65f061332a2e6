"""FittedPlanner: the no-RL smoothing control keeps smooth plans, fits jittery ones, refuses bad planners."""

import pytest
import torch
from torch import nn

from explorevla_rl.policies import FittedPlanner
from explorevla_rl.policies import functional as PF


class _Fixed(nn.Module):
    """A planner that plans the same ``loc`` [P, 3] for every scene."""

    def __init__(self, loc):
        super().__init__()
        self.loc = loc

    def plan(self, image, state, command):
        loc = self.loc.expand(state.shape[0], -1, -1).clone()
        return loc, torch.full_like(loc, -1.0)


def _inputs(n=2):
    return torch.zeros(n, 2, 3, 4, 4, dtype=torch.uint8), torch.zeros(n, 8), torch.ones(n, dtype=torch.long)


def test_a_quadratic_plan_is_kept_and_a_jittery_one_is_fitted_by_hand():
    t = 0.5 * torch.arange(1, 9, dtype=torch.float64)
    smooth = torch.stack([6.0 * t - 0.3 * t**2, 0.1 * t**2, 0.02 * t], dim=-1)  # [8, 3], degree <= 2
    loc, log_std = FittedPlanner(_Fixed(smooth)).plan(*_inputs())
    torch.testing.assert_close(loc, smooth.expand(2, -1, -1), atol=1e-12, rtol=0)
    assert float(log_std.max()) == -1.0  # the planner's own std
    jittery = smooth.clone()
    jittery[-1, 0] -= 3.0
    loc, _ = FittedPlanner(_Fixed(jittery), degree=2).plan(*_inputs(1))
    phi = torch.stack([t / 4.0, (t / 4.0) ** 2], dim=-1)  # [8, 2]: the fit by the normal equations
    coef = torch.linalg.solve(phi.T @ phi, phi.T @ jittery[:, 0])
    torch.testing.assert_close(loc[0, :, 0], phi @ coef, atol=1e-10, rtol=0)
    torch.testing.assert_close(loc[0], PF.polynomial_fit_matrix(t, degree=2) @ jittery, atol=1e-12, rtol=0)


def test_bad_planners_are_refused():
    with pytest.raises(TypeError, match="has no plan"):
        FittedPlanner(nn.Linear(2, 2))
    with pytest.raises(ValueError, match="planned 6 poses; FittedPlanner fits 8"):
        FittedPlanner(_Fixed(torch.zeros(6, 3))).plan(*_inputs())
    with pytest.raises(ValueError, match=r"needs a degree in 1 \.\. 7, got 9"):
        FittedPlanner(_Fixed(torch.zeros(8, 3)), degree=9)
