"""The synthetic driving world: procedural roads, agents, an IDM expert and a pinhole-camera renderer.

Example:
    >>> from explorevla_rl.scenes.synthetic import ROAD_TYPES, generate_scene
    >>> ROAD_TYPES
    ('straight', 'curve', 'intersection', 'merge')
    >>> generate_scene(seed=1, road_type="merge", image_hw=(8, 14)).scene_type
    'merge'
"""

from explorevla_rl.scenes.synthetic.generate import generate_dataset
from explorevla_rl.scenes.synthetic.roads import ROAD_TYPES
from explorevla_rl.scenes.synthetic.world import generate_scene

__all__ = ["ROAD_TYPES", "generate_dataset", "generate_scene"]
