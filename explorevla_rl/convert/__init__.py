"""Converters from real driving logs (NAVSIM/OpenScene, nuScenes) to the library's MCAP scene datasets.

``explorevla-rl convert navsim ...`` and ``explorevla-rl convert nuscenes ...`` write a dataset that
`explorevla_rl.scenes.SceneDataset` opens like the synthetic one.
"""
