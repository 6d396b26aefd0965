"""Rule-validation calibration, power and throughput sweep; see knowbody_jax/studies/calibration_sweep.py."""
from knowbody_jax.studies.calibration_sweep import main

if __name__ == "__main__":
    raise SystemExit(main())
