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


# Reason names shared by the estimators' own ``Reason`` enums (issue #16,
# hardening). Codes stay per module (each enum numbers its own); a member
# with one of these names means the same thing everywhere, and ``describe``
# appends the sentence to the name.
REASON_TEXT = {
    "NOT_A_ROTATION": "a rotation input is not orthonormal with determinant +1 within the configured tolerance",
    "NON_FINITE_INPUT": "an input is NaN or infinite",
    "OVERFLOW": "an input or the result is too large to represent in this dtype",
    "EMPTY_INPUT": "the input holds no elements (zero transitions, points, sources or landmarks)",
    "TOO_FEW_POINTS": "fewer input points than the estimator's minimum",
    "HOLDOUT_ERROR_EXCEEDS_BOUND": "the held-out prediction error exceeds the configured bound",
    "HOLDOUT_UNAVAILABLE": "no held-out error could be computed, so the fit is not validated",
}


def describe(enum_cls: type[enum.IntEnum], code: int) -> str:
    """Human-readable reason: lower-case name with spaces, plus the shared
    sentence of ``REASON_TEXT`` for the names listed there."""
    try:
        name = enum_cls(int(code)).name
    except ValueError:
        return f"unrecognised reason code {int(code)}"
    text = name.lower().replace("_", " ")
    return f"{text}: {REASON_TEXT[name]}" if name in REASON_TEXT else text
