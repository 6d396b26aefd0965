"""Episodes in parallel: scripted ablation 1 vs 2 workers, fake-VLM speed-up 1..8 workers; see
knowbody_jax/studies/bench_parallel.py."""
from knowbody_jax.studies.bench_parallel import main

if __name__ == "__main__":
    raise SystemExit(main())
