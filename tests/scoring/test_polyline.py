"""Polyline queries: input errors."""

import pytest
import torch

from explorevla_rl.scoring import geometry as G

F64 = torch.float64


def test_projection_onto_an_empty_polyline_names_the_shape():
    with pytest.raises(ValueError, match=r"at least 2 points.*\(1, 1, 2\)"):
        G.polyline_project(
            torch.zeros(1, 2, 2, dtype=F64),
            torch.zeros(1, dtype=torch.int64),
            torch.zeros(1, 1, 2, dtype=F64),
            torch.ones(1, 1, dtype=torch.bool),
        )
