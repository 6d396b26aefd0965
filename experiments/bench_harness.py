"""Harness start-up and first-call latency benchmark; see knowbody_jax/studies/bench_harness.py."""
from knowbody_jax.studies.bench_harness import main

if __name__ == "__main__":
    raise SystemExit(main())
