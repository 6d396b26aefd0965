"""knowbody-jax: a JAX reference implementation of "Know Your Body".

Importing the package sets the XLA CPU flags MJX needs (see ``_xla``) before
jax is imported; import ``knowbody_jax`` before ``jax`` for them to apply.
"""

from knowbody_jax._xla import apply_xla_flags as _apply_xla_flags

_apply_xla_flags()

__version__ = "0.1.0"
