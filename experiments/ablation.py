"""The offline ablation (tasks x deviation levels x planners x N paired trials); see knowbody_jax/studies/ablation.py.

    python experiments/ablation.py --quick --json out/ablation_quick.json
    python experiments/ablation.py --workers 2 --json experiments/results/ablation_cpu.json
"""
from knowbody_jax.studies.ablation import main

if __name__ == "__main__":
    raise SystemExit(main())
