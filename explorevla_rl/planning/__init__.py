"""Planners on our scenes: NAVSIM's PDM-Closed (its plan is the reference trajectory), batched, on our scorer.

`PDMClosedPlanner` plans a batch of scenes; `with_pdm_closed_reference` writes its trajectory into the
scenes' ``reference_*`` fields (the ego-progress reference of the PDM score). The pure math is in
`explorevla_rl.planning.functional`; see ``docs/pdm_closed.md``.

Example:
    >>> from explorevla_rl.planning import with_pdm_closed_reference
    >>> from explorevla_rl.scenes.scene import stack_scenes
    >>> from explorevla_rl.scenes.synthetic import generate_scene
    >>> scenes = stack_scenes([generate_scene(seed=0, road_type="straight", image_hw=(8, 8))])
    >>> out = with_pdm_closed_reference(scenes)  # PDM-Closed's plan, 50 poses at 0.1 s
    >>> out.reference_poses.shape, bool(out.reference_valid.all())
    (torch.Size([1, 50, 3]), True)
"""

from explorevla_rl.planning.pdm_closed import PDMClosedPlanner, with_pdm_closed_reference

__all__ = ["PDMClosedPlanner", "with_pdm_closed_reference"]
