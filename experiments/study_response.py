"""MJX randomized response study; see knowbody_jax/studies/response_study.py."""
from knowbody_jax.studies.response_study import main

if __name__ == "__main__":
    raise SystemExit(main())
