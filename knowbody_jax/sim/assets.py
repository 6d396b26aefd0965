"""Locating and loading the project's MJCF assets, with errors that name the file."""

from __future__ import annotations

import functools
import os
from pathlib import Path

ASSET_DIR = Path(os.environ.get("KNOWBODY_ASSETS", Path(__file__).resolve().parents[2] / "sim_assets"))
SCENE = "scene.xml"


class AssetError(ValueError):
    """A missing or malformed MJCF file; the message names the file."""


def asset_path(name: str | os.PathLike) -> Path:
    """``name`` as given if it exists or is absolute, else under ``ASSET_DIR``."""
    p = Path(name)
    if p.is_absolute() or p.exists():
        return p
    return ASSET_DIR / p


def load_model(name: str | os.PathLike = SCENE):
    """Compile an MJCF file into ``mujoco.MjModel``.

    Raises ``AssetError`` naming the file when it is missing or does not
    compile (MuJoCo's own message is kept).
    """
    import mujoco

    path = asset_path(name)
    if not path.is_file():
        raise AssetError(
            f"MJCF file not found: {path} (assets are looked up in {ASSET_DIR}; "
            "set KNOWBODY_ASSETS to use another folder)"
        )
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except Exception as exc:  # mujoco raises ValueError with a parser message
        raise AssetError(f"cannot compile MJCF file {path}: {exc}") from exc


@functools.lru_cache(maxsize=8)
def cached_model(name: str = SCENE):
    """Process-wide cached model (do not mutate it)."""
    return load_model(name)


@functools.lru_cache(maxsize=8)
def default_chain(name: str = SCENE, dtype_name: str = "float64"):
    """The FR3 chain of a scene, cached per process."""
    import jax.numpy as jnp

    from knowbody_jax.kinematics import Chain

    return Chain.from_mjmodel(cached_model(name), dtype=jnp.dtype(dtype_name))
