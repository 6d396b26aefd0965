"""Three-valued query status and reason codes, usable inside jit.

Numerical cores never raise inside jit (optimistix/lineax habit): they return
``status`` (an int32 ``Status``) and ``reason`` (an int32 code from the
module's own ``Reason`` IntEnum). The Python boundary turns codes into words.
Precedence when combining: INVALID > UNKNOWN > SUPPORTED.
"""

from __future__ import annotations

import enum

import jax.numpy as jnp


class Status(enum.IntEnum):
    SUPPORTED = 0
    UNKNOWN = 1
    INVALID = 2

    @property
    def word(self) -> str:
        return self.name.lower()


def worst(*statuses):
    """Elementwise most severe status (INVALID > UNKNOWN > SUPPORTED)."""
    out = jnp.asarray(statuses[0], jnp.int32)
    for s in statuses[1:]:
        out = jnp.maximum(out, jnp.asarray(s, jnp.int32))
    return out


def first_reason(conditions_and_codes, default: int = 0):
    """Reason code of the first true condition, in the given priority order.

    ``conditions_and_codes`` is a sequence of ``(bool_array, int_code)``; the
    result has the broadcast shape of the conditions.
    """
    out = jnp.asarray(default, jnp.int32)
    for cond, code in reversed(list(conditions_and_codes)):
        out = jnp.where(cond, jnp.int32(code), out)
    return out


def describe(enum_cls: type[enum.IntEnum], code: int) -> str:
    """Human-readable reason: lower-case name with spaces."""
    try:
        return enum_cls(int(code)).name.lower().replace("_", " ")
    except ValueError:
        return f"unrecognised reason code {int(code)}"
