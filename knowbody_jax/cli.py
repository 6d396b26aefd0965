"""``knowbody``: the project's command line.

Subcommands that run studies and sweeps forward their arguments to the
study module's own ``main`` (each has ``--help``, ``--quick``, ``--json``).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from pathlib import Path

import knowbody_jax  # noqa: F401  (XLA/GL setup before jax/mujoco)

# name -> (module, one-line help); forwarded verbatim.
STUDIES = {
    ("run", None): ("knowbody_jax.run", "the main job: harness loop on the four simulated tasks on one sampled robot, "
                    "KnowBody vs native"),
    ("replay", None): ("knowbody_jax.harness.transcript", "re-drive a run from its planner transcript (no endpoint)"),
    ("study", "response"): ("knowbody_jax.studies.response_study", "MJX randomized response-fit study"),
    ("study", "revision"): ("knowbody_jax.studies.revision_study", "dependency-aware revision study"),
    ("study", "ablation"): ("knowbody_jax.studies.ablation", "tasks x deviation levels x planners, paired trials, "
                            "Wilson intervals, continual protocol"),
    ("sweep", None): ("knowbody_jax.studies.calibration_sweep", "rule-validation calibration/power sweep"),
    ("bench", "response"): ("knowbody_jax.studies.bench_response", "response-fit throughput"),
    ("bench", "feasibility"): ("knowbody_jax.studies.bench_feasibility", "path-feasibility throughput"),
    ("bench", "queries"): ("knowbody_jax.studies.bench_queries", "warm body-query latency"),
    ("bench", "harness"): ("knowbody_jax.studies.bench_harness", "start-up, first-call vs warm tool latency, per-round overhead"),
    ("bench", "parallel"): ("knowbody_jax.studies.bench_parallel", "episodes in parallel: 1 vs N workers, fake-VLM speed-up"),
    ("body", "init"): ("knowbody_jax.body.init", "record the off-task trajectory and publish B0 into --store DIR"),
    ("body", "show"): ("knowbody_jax.report.body_report", "write the body B of a store as a page and PNGs"),
    ("report", None): ("knowbody_jax.report.run_report", "write a static HTML report of a run (RUN_DIR/report)"),
}


def _forward(module: str, argv: list[str]) -> int:
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            print(f"knowbody: {module} is not part of this build yet", file=sys.stderr)
            return 2
        raise
    return int(mod.main(argv) or 0)


def cmd_robot(args) -> int:
    """Print the chain (joints, limits, flange and TCP offsets); write PNGs."""
    import jax
    import jax.numpy as jnp
    import mujoco
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from knowbody_jax import geometry as geo
    from knowbody_jax import kinematics as kin
    from knowbody_jax.body import declared
    from knowbody_jax.sim.assets import load_model
    from knowbody_jax.sim.render import CAMERAS, Renderer

    jax.config.update("jax_enable_x64", True)
    con = Console()
    model = load_model(args.scene)
    chain = kin.Chain.from_mjmodel(model)
    t = Table(title=f"FR3 chain from {args.scene} (units: rad, rad/s)")
    for col in ("joint", "axis (body frame)", "q_min", "q_max", "v_max"):
        t.add_column(col, justify="right")
    for k, qi in enumerate(chain.body_q):
        if qi < 0:
            continue
        t.add_row(
            chain.joint_names[qi],
            " ".join(f"{v:+.0f}" for v in np.asarray(chain.jnt_axis[k])),
            f"{float(chain.q_min[qi]):+.4f}",
            f"{float(chain.q_max[qi]):+.4f}",
            f"{float(chain.v_max[qi]):.2f}",
        )
    con.print(t)
    q = jnp.asarray(declared.READY_POSE)
    R7, p7 = kin.fk_body(chain, q, "link7")
    Rf, pf = kin.fk_site(chain, q, "flange")
    Rt, pt = kin.fk_site(chain, q, "tcp")
    off_f = np.asarray(R7.T @ (pf - p7))
    off_t = np.asarray(Rf.T @ (pt - pf))
    rot_t = np.rad2deg(np.asarray(geo.so3_log(Rf.T @ Rt)))
    con.print(f"flange offset in link7 frame (m): {np.round(off_f, 4)}")
    con.print(f"TCP offset in flange frame (m): {np.round(off_t, 4)}  |  rotation vector (deg): {np.round(rot_t, 2)}")
    o = Table(title="fingertip centre vs opening (flange frame, m; from the MJCF finger slides)")
    for col in ("opening (mm)", "x", "y", "z"):
        o.add_column(col, justify="right")
    for g in declared.GRIPPER_OPENINGS_M:
        s = g / 2 / declared.FINGER_SLIDE_COS
        ch_g = kin.Chain.from_mjmodel(model, passive_qpos={"finger_left": s, "finger_right": s})
        Rf_g, pf_g = kin.fk_site(ch_g, q, "flange")
        tip = 0.5 * (kin.fk_site(ch_g, q, "left_tip")[1] + kin.fk_site(ch_g, q, "right_tip")[1])
        o.add_row(f"{1000 * g:.1f}", *(f"{v:+.4f}" for v in np.asarray(Rf_g.T @ (tip - pf_g))))
    con.print(o)
    con.print(
        f"self-collision model: {len(chain.cap_names)} capsules, {len(chain.pair_i)} checked pairs; "
        f"min distance at the ready pose {float(kin.self_collision_distance(chain, q)):.3f} m"
    )
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, 0)
    mujoco.mj_forward(model, data)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    import cv2

    with Renderer(model, args.width, args.height) as r:
        for cam in CAMERAS:
            K = r.intrinsics(cam)
            path = out / f"{cam}.png"
            cv2.imwrite(str(path), r.rgb(data, cam)[:, :, ::-1])
            con.print(f"camera {cam:6s} fx=fy={K.fx:.1f}px  {K.width}x{K.height}  -> {path}")
    return 0


def cmd_evidence_verify(args) -> int:
    from knowbody_jax.store.cli_support import evidence_verify

    return evidence_verify(args.dir, mode=args.mode, as_json=args.json, expected_head=args.expected_head,
                           expected_registry_head=args.expected_registry_head)


def cmd_evidence_show(args) -> int:
    from knowbody_jax.store.cli_support import evidence_show

    return evidence_show(args.dir, args.id, kind=args.kind, episode=args.episode, limit=args.limit)


def _chain_hash(text: str) -> str:
    """argparse type: a 64-hex-digit chain hash."""
    h = text.strip().lower()
    if len(h) != 64 or any(c not in "0123456789abcdef" for c in h):
        raise argparse.ArgumentTypeError(f"expected a 64-hex-digit chain hash, got {text!r}")
    return h


def _int_in(lo: int, hi: int):
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in [{lo}, {hi}], got {v}")
        return v

    return parse


def _check_args(parser: argparse.ArgumentParser, args) -> None:
    """Paths and cross-argument checks, before any work (one-line errors, exit 2)."""
    from knowbody_jax.store.cli_support import writable_dir_problem

    if getattr(args, "func", None) is cmd_robot:
        why = writable_dir_problem(args.out, "--out")
        if why:
            parser.error(why)
        from knowbody_jax.sim.assets import asset_path

        if not asset_path(args.scene).is_file():
            parser.error(f"--scene {args.scene}: no such MJCF file ({asset_path(args.scene)})")
    if getattr(args, "func", None) is cmd_evidence_verify and args.summary is not None:
        import json

        try:
            summary = json.loads(Path(args.summary).read_text())
        except (OSError, ValueError) as e:
            parser.error(f"--summary {args.summary}: cannot read it as JSON ({e})")
        if not isinstance(summary, dict) or "evidence_head" not in summary:
            parser.error(f"--summary {args.summary} holds no evidence_head (written by `knowbody run`)")
        try:
            args.expected_head = args.expected_head or _chain_hash(str(summary["evidence_head"]))
            if summary.get("registry_head") is not None:
                args.expected_registry_head = (args.expected_registry_head
                                               or _chain_hash(str(summary["registry_head"])))
        except argparse.ArgumentTypeError as e:
            parser.error(f"--summary {args.summary}: {e}")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="knowbody",
        description="Know Your Body: body-grounded VLM robot control in JAX + MuJoCo/MJX.",
    )
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")
    r = sub.add_parser("robot", help="print the FR3 chain and write PNGs of the three camera views")
    r.add_argument("--scene", default="scene.xml", help="MJCF scene (default: sim_assets/scene.xml)")
    r.add_argument("--out", default="out/robot", help="folder for the PNGs (default: out/robot)")
    r.add_argument("--width", type=_int_in(16, 8192), default=640, help="image width in pixels (16..8192)")
    r.add_argument("--height", type=_int_in(16, 8192), default=360, help="image height in pixels (16..8192)")
    r.set_defaults(func=cmd_robot)
    ev = sub.add_parser("evidence", help="inspect an evidence store")
    evs = ev.add_subparsers(dest="sub", metavar="NAME")
    v = evs.add_parser("verify", help="check every record's hashes and the hash chain (exit 0 when intact)")
    v.add_argument("dir", help="store directory (made by `knowbody run` or `knowbody body init --store DIR`)")
    v.add_argument("--expected-head", type=_chain_hash, default=None, metavar="H",
                   help="the evidence chain must end exactly at H (the evidence_head in the run's summary.json): "
                        "fails on any rewritten, cut or extended history")
    v.add_argument("--expected-registry-head", type=_chain_hash, default=None, metavar="H",
                   help="the registry journal must end exactly at H (registry_head in summary.json)")
    v.add_argument("--summary", type=Path, default=None, metavar="FILE",
                   help="take --expected-head / --expected-registry-head from this summary.json")
    v.add_argument("--mode", choices=("full", "chain"), default="full",
                   help="full: hash every blob; chain: blob presence and size only")
    v.add_argument("--json", action="store_true", help="print the report as JSON")
    v.set_defaults(func=cmd_evidence_verify)
    sh = evs.add_parser("show", help="list records (warns when the store fails verification), or print one")
    sh.add_argument("dir", help="store directory")
    sh.add_argument("id", nargs="?", default=None, help="record id (ev_...); omit to list")
    sh.add_argument("--kind", default=None, help="list only records of this kind")
    sh.add_argument("--episode", default=None, help="list only records of this episode")
    sh.add_argument("--limit", type=_int_in(1, 10**9), default=None, help="list at most this many records")
    sh.set_defaults(func=cmd_evidence_show)
    groups: dict[str, argparse._SubParsersAction] = {}
    for (name, subname), (module, help_) in STUDIES.items():
        if subname is None:
            sp = sub.add_parser(name, help=help_ + " (options: knowbody %s --help)" % name, add_help=False)
            sp.set_defaults(module=module)
            continue
        if name not in groups:
            g = sub.add_parser(name, help=f"{name} subcommands")
            groups[name] = g.add_subparsers(dest="sub", metavar="NAME")
        sp = groups[name].add_parser(subname, help=help_, add_help=False)
        sp.set_defaults(module=module)
    return p


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # forwarded commands: everything after the (sub)command name goes to the module
    for (name, subname), (module, _) in STUDIES.items():
        head = [name] if subname is None else [name, subname]
        if argv[: len(head)] == head:
            return _forward(module, argv[len(head):])
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 0 if not argv else 2
    _check_args(parser, args)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
