"""Offscreen OpenGL backend choice for ``mujoco.Renderer``, made by the package.

MuJoCo reads ``MUJOCO_GL`` when ``mujoco`` is first imported. If the user has
not set it, we pick EGL when libEGL can be loaded (headless, Mesa or NVIDIA),
else OSMesa (software; Debian ``libosmesa6``). A user's choice is kept.
"""

from __future__ import annotations

import ctypes.util
import os
import sys


def choose_gl_backend(env: dict | None = None) -> str | None:
    env = os.environ if env is None else env
    if env.get("MUJOCO_GL"):
        return env["MUJOCO_GL"]
    if "mujoco" in sys.modules:  # too late to influence it; leave as is
        return None
    if ctypes.util.find_library("EGL"):
        backend = "egl"
    elif ctypes.util.find_library("OSMesa"):
        backend = "osmesa"
    else:
        return None
    env["MUJOCO_GL"] = backend
    return backend
