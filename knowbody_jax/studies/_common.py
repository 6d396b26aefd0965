"""Compatibility alias of ``knowbody_jax.studies.common`` (the old private
name; ``knowbody_jax.run`` still imports it). New code imports ``common``."""

from knowbody_jax.studies.common import *  # noqa: F401,F403
