"""knowbody-jax: a JAX reference implementation of "Know Your Body".

Importing the package first sets the XLA CPU flags MJX needs (``_xla``) and
picks an offscreen GL backend for MuJoCo (``_gl``); import ``knowbody_jax``
before ``jax`` and ``mujoco`` for them to apply.
"""

from knowbody_jax._gl import choose_gl_backend as _choose_gl_backend
from knowbody_jax._xla import apply_xla_flags as _apply_xla_flags

_apply_xla_flags()
_choose_gl_backend()

__version__ = "0.1.0"
