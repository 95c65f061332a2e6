"""One rule for "the same scores" when only the batching differs (chunks, threads, processes, prepared).

Discrete sub-scores, flags, reason codes and time indices must be equal bit for bit. Continuous values
(simulated states, raw progress, EP and the final scores built from it) may differ by floating-point
round-off: vectorized CPU kernels round a row differently depending on where it falls in the batch (the
SIMD body or the scalar tail; FMA or not), by ~1e-16 on some CPUs. They must agree to 1e-12.
"""

from __future__ import annotations

import torch

#: keys whose values are continuous (compared to 1e-12); everything else is compared exactly
CONTINUOUS = (
    "states",
    "prev_states",
    "progress_raw",
    "reference_progress_raw",
    "ep",
    "score",
    "pdm_score_without_ec",
    "epdms",
)
ROUND_OFF = 1e-12


def assert_same(want, got, context) -> None:
    """Assert two scorer outputs (TensorDicts) hold the same keys and the same scores, as above."""
    assert set(got.keys()) == set(want.keys()), context
    for key in want.keys():  # noqa: SIM118 (TensorDict)
        a, b = want[key].nan_to_num(-1), got[key].nan_to_num(-1)
        if key in CONTINUOUS:
            assert torch.allclose(a, b, rtol=0.0, atol=ROUND_OFF), (context, key, (a - b).abs().max())
        else:
            assert torch.equal(a, b), (context, key)
