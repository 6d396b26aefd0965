"""Example 1: fit the local response R from a few transitions, then ask a direction.

The wrist camera is rigidly mounted (rotation R_cam_ee, unknown to the fit).
Each transition pairs a small end-effector translation d_ee with the image
displacement of static landmarks. ``fit_response`` recovers R = (a, b, c)
(paper eq. response parameterization) with its support D; ``direction_query``
answers eq. motion query: which flange translation moves image content at xi
along image direction s.

    python experiments/examples/01_fit_response.py
"""

import argparse
import json

import knowbody_jax  # noqa: F401  (XLA flags before jax)
import jax
import jax.numpy as jnp
import numpy as np

from knowbody_jax.estimators import (ResponseConfig, ResponseReason, direction_query, fit_response, jacobian_at,
                                     normalized_intrinsics, random_rotation, response_from_camera,
                                     synthetic_transitions)
from knowbody_jax.status import Status, describe

W, H = 1280, 720


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--transitions", type=int, default=12, help="number of small motions (default 12)")
    ap.add_argument("--noise-px", type=float, default=1.0, help="pixel noise, 1 sigma (default 1)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="accepted for uniformity (the example is already small)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)

    k_mount, k_data = jax.random.split(jax.random.key(args.seed))
    R_cam_ee = random_rotation(k_mount, np.radians(10.0), jnp.float32)      # the true mount (hidden)
    K_n = normalized_intrinsics(640.0, 640.0, 640.0, 360.0, W, H, dtype=jnp.float32)
    tr = synthetic_transitions(k_data, R_cam_ee, K_n, jnp.eye(3), args.noise_px, 0.1,
                               n_transitions=args.transitions, n_landmarks=32, image_size=(W, H))
    cfg = ResponseConfig()
    model = fit_response(tr, cfg)
    print(f"fit: {Status(int(model.status)).name.lower()} ({describe(ResponseReason, int(model.reason))}), "
          f"excited rank {int(model.rank)}")
    truth = np.stack(response_from_camera(R_cam_ee, K_n))
    err = float(np.abs(np.stack([model.a, model.b, model.c]) - truth).max())
    print(f"max |(a, b, c) - truth| = {err:.2e} (normalized image units per m)")

    # "Move the content at the image centre to the right": s in image-normalized units.
    xi, s = jnp.asarray([0.5, 0.5], jnp.float32), jnp.asarray([1.0, 0.0], jnp.float32)
    q = direction_query(model, xi, s, jnp.eye(3, dtype=jnp.float32), cfg)
    d = np.asarray(q.d_ee)
    flow = np.asarray(jacobian_at(*truth, np.asarray(xi)) @ d) * np.array([W, H])  # true image flow of d (px)
    ang = float(np.degrees(np.arctan2(abs(flow[1]), flow[0])))
    print(f"direction_query: {Status(int(q.status)).name.lower()}, d_ee (flange frame) = {np.round(d, 3)}, "
          f"+-{float(q.uncertainty_deg):.2f} deg (1 sigma); true flow is {ang:.2f} deg off image-right")
    figures = {"status": int(q.status), "abc_err": err, "flow_angle_deg": ang,
               "uncertainty_deg": float(q.uncertainty_deg)}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)
    return figures


if __name__ == "__main__":
    main()
