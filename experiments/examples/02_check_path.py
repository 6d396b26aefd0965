"""Example 2: check a proposed tip path with gates S (sampled-path feasibility).

A frozen planner proposes waypoints for the flange; the endpoint being
reachable does not certify the motion in between. ``check_paths`` solves every
sample along each straight segment (seeded from the previous sample), and
checks joint limits, workspace, modeled self-collision, the declared support
surface (the table top, z = 0) and joint-step continuity. It returns the
certified joint path, which the executor then runs.

    python experiments/examples/02_check_path.py
"""

import argparse
import json

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax.numpy as jnp
import numpy as np

from knowbody_jax import feasibility as F
from knowbody_jax import geometry as geo
from knowbody_jax import kinematics as kin
from knowbody_jax.sim.assets import load_model


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--forward-m", type=float, default=0.15, help="forward motion of the good path (m)")
    ap.add_argument("--quick", action="store_true", help="accepted for uniformity (the example is already small)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)

    chain = kin.Chain.from_mjmodel(load_model(), dtype=jnp.float32)
    q0 = kin.FR3_READY.astype(np.float32)
    R0, p0 = (np.asarray(x) for x in kin.fk_site(chain, q0, "flange"))
    quat0 = np.asarray(geo.mat_to_quat(jnp.asarray(R0)))
    print(f"flange at the ready pose: p_base_flange = {np.round(p0, 3)} m")

    good = np.stack([p0 + [args.forward_m, 0, 0], p0 + [args.forward_m, 0.1, -0.2]])
    into_table = np.stack([p0 + [0.1, 0, 0], p0 + [0.1, 0, -p0[2] - 0.02]])  # flange 2 cm below the table top
    paths = np.stack([good, into_table]).astype(np.float32)                  # (P=2, W=2, 3)
    quats = np.broadcast_to(quat0, (2, 2, 4)).astype(np.float32)
    res = F.check_paths(chain, q0, paths, quats, scene=F.table_scene(np.float32))

    out = []
    for i, name in enumerate(["forward and down", "into the table"]):
        e = res.explain(i)
        n = int(np.asarray(res.n_samples)[i])
        print(f"{name:>17}: {e['status']}, path feasible {e['path_feasible']}, stage '{e['stage']}', "
              f"{n} samples, min capsule distance {float(np.asarray(res.min_collision_distance)[i]):.3f} m")
        out.append({"path_feasible": e["path_feasible"], "stage": e["stage"], "n_samples": n})
    if out[0]["path_feasible"]:
        q_path = np.asarray(res.q_path)[0, :out[0]["n_samples"]]
        print(f"certified joint path: {q_path.shape[0]} samples, largest joint step "
              f"{float(np.abs(np.diff(q_path, axis=0)).max()):.4f} rad")
    figures = {"paths": out}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)
    return figures


if __name__ == "__main__":
    main()
