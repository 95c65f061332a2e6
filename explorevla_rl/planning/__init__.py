"""Planners on our scenes: NAVSIM's PDM-Closed (its plan is the reference trajectory), batched, on our scorer.

`PDMClosedPlanner` plans a batch of scenes; `with_pdm_closed_reference` writes its trajectory into the
scenes' ``reference_*`` fields (the ego-progress reference of the PDM score). The pure math is in
`explorevla_rl.planning.functional`; see ``docs/pdm_closed.md``.

Example:
    >>> from explorevla_rl.planning import PDMClosedPlanner, with_pdm_closed_reference
    >>> PDMClosedPlanner().version
    'v1'
"""

from explorevla_rl.planning.pdm_closed import PDMClosedPlanner, with_pdm_closed_reference

__all__ = ["PDMClosedPlanner", "with_pdm_closed_reference"]
