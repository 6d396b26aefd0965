"""Response-fit throughput benchmark; see knowbody_jax/studies/bench_response.py."""
from knowbody_jax.studies.bench_response import main

if __name__ == "__main__":
    raise SystemExit(main())
