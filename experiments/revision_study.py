"""Revision study on MJX push episodes (old rule reused vs dependency-aware refit); see knowbody_jax/studies/revision_study.py."""
from knowbody_jax.studies.revision_study import main

if __name__ == "__main__":
    raise SystemExit(main())
