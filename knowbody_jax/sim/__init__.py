"""Simulation: MJCF assets, MuJoCo/MJX scenes, CPU rendering, correspondences."""
