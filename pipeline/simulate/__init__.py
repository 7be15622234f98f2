"""Synthetic nuScenes-format LiDAR world: scene layout, HDL-32E raycaster, table writer."""
