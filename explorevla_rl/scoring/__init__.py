"""NAVSIM PDMS (v1.1) and EPDMS (v2.2) in pure torch, batched over scenes and candidates.

`PDMScorer` is the entry point; the sub-metrics are pure functions in `explorevla_rl.scoring.metrics`,
the geometry in `explorevla_rl.scoring.geometry`, the simulation in `explorevla_rl.scoring.simulation`,
the weights of the final scores in `explorevla_rl.scoring.aggregate`, the path of a call's rows
from poses to output columns in `explorevla_rl.scoring.pipeline`, and invalid proposals' reason codes in
`explorevla_rl.scoring.validity`.

Example:
    >>> import torch
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> from explorevla_rl.scoring import PDMScorer, InvalidReason
    >>> scenes = stack_scenes([generate_scene(seed=0, road_type="straight", image_hw=(8, 8))])
    >>> out = PDMScorer("v2")(scenes, torch.full((1, 1, 8, 3), float("nan"), dtype=torch.float64))
    >>> out["epdms"].item(), InvalidReason(out["invalid_reason"].item()).name
    (0.0, 'NON_FINITE')
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

# loaded on first use, so that importing a light submodule (`parallel`, the CLI's `commands`) stays light
_EXPORTS = {name: "explorevla_rl.scoring.scorer" for name in ("V1_KEYS", "V2_KEYS", "InvalidReason",
                                                              "PDMScorer")}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
