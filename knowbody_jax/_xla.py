"""XLA flags that MJX needs on the CPU, set before jax is imported.

jax 0.10.x on the CPU is pathologically slow for MJX programs unless the
fusion emitters are off (mujoco#2957, jax#33761), and batched multi-step
programs can deadlock unless the concurrency-optimized scheduler is off.
User-set XLA_FLAGS are kept; ours are only appended when absent, and only
for jaxlib 0.10.x: newer XLA builds no longer know these flags and refuse to
start with them (seen with jax 0.11.2 on the GPU image).
"""

from __future__ import annotations

import os
import sys

CPU_FLAGS = (
    "--xla_cpu_use_fusion_emitters=false",
    "--xla_cpu_enable_concurrency_optimized_scheduler=false",
)


def _needs_flags() -> bool:
    from importlib import metadata

    try:
        version = metadata.version("jaxlib")
    except metadata.PackageNotFoundError:
        return False
    major_minor = tuple(int(x) for x in version.split(".")[:2] if x.isdigit())
    return major_minor == (0, 10)


def apply_xla_flags(env: dict | None = None, force: bool = False) -> str:
    """Append the CPU flags to ``XLA_FLAGS`` (idempotent); returns the value."""
    env = os.environ if env is None else env
    if not (force or _needs_flags()):
        return env.get("XLA_FLAGS", "")
    flags = env.get("XLA_FLAGS", "").split()
    names = {f.split("=")[0] for f in flags}
    for flag in CPU_FLAGS:
        if flag.split("=")[0] not in names:
            flags.append(flag)
    env["XLA_FLAGS"] = " ".join(flags)
    return env["XLA_FLAGS"]


def jax_already_imported() -> bool:
    return "jax" in sys.modules
