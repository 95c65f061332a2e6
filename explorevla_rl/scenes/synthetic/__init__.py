"""The synthetic driving world: procedural roads, agents, an IDM expert and a pinhole-camera renderer.

Example:
    >>> from explorevla_rl.scenes.synthetic import ROAD_TYPES, generate_scene
    >>> ROAD_TYPES
    ('straight', 'curve', 'intersection', 'merge')
    >>> generate_scene(seed=1, road_type="merge", image_hw=(8, 14)).scene_type
    'merge'
"""

from __future__ import annotations

from explorevla_rl.lazy import lazy_exports

# loaded on first use, so that importing a submodule (the command line's `cli`) stays light
_EXPORTS = {
    "generate_dataset": "explorevla_rl.scenes.synthetic.generate",
    "ROAD_TYPES": "explorevla_rl.scenes.synthetic.roads",
    "generate_scene": "explorevla_rl.scenes.synthetic.world",
}
__all__ = sorted(_EXPORTS)
__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS)
