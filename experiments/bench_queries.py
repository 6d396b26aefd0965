"""Body-query latency benchmark; see knowbody_jax/studies/bench_queries.py."""
from knowbody_jax.studies.bench_queries import main

if __name__ == "__main__":
    raise SystemExit(main())
