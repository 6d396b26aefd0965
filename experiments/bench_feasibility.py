"""Endpoint IK / path feasibility throughput; see knowbody_jax/studies/bench_feasibility.py."""
from knowbody_jax.studies.bench_feasibility import main

if __name__ == "__main__":
    raise SystemExit(main())
