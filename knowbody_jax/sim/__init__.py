"""Simulation: MJCF assets, MuJoCo/MJX scenes, CPU rendering, correspondences, and
the studies' batched MJX episodes (``mjx_episodes``: randomized FR3 + wrist camera;
``push_episodes``: push-a-box approach episodes)."""
