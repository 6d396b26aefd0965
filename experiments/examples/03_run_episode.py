"""Example 3: run one episode of the KnowBody loop (duck into the box).

A store holds E, M, K and the body registry B; the episode pins the body,
observes (three RGB-D views -> perception), compiles the planner context,
lets the scripted KnowBody planner decide through the body queries, runs the
motion through gates S on the certified joint path, has the reviewer judge
the milestones from sensed evidence, and records everything in E. Success is
the judge's verdict (the only reader of simulator truth).

    python experiments/examples/03_run_episode.py
"""

import argparse
import json
import tempfile
from pathlib import Path

import knowbody_jax  # noqa: F401  (XLA flags, GL backend before jax / mujoco)
from knowbody_jax.body.init import declared_body
from knowbody_jax.harness.episode import run_episode
from knowbody_jax.harness.robot import MujocoRobot
from knowbody_jax.harness.scripted import ScriptedPlanner
from knowbody_jax.harness.task_contracts import contract_for
from knowbody_jax.harness.verifier import ScriptedVerifier
from knowbody_jax.run import make_skill
from knowbody_jax.store import Knowledge, Store


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="duck_box", choices=("duck_box", "push_apple"), help="task (default duck_box)")
    ap.add_argument("--seed", type=int, default=1, help="scene layout seed (default 1)")
    ap.add_argument("--quick", action="store_true", help="accepted for uniformity (one episode is already small)")
    ap.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    args = ap.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp, Store.open(Path(tmp) / "store", create=True) as store:
        store.registry.publish(declared_body(), Knowledge(), note="declared hardware body (example)")
        robot = MujocoRobot(args.task, args.seed)
        contract = contract_for(args.task)
        try:
            res = run_episode(store, robot, ScriptedPlanner(make_skill(args.task)),
                              ScriptedVerifier(robot, contract=contract), contract,
                              episode_id=f"example.{args.task}", with_images=False)
        finally:
            robot.close()
        kinds = {}
        for rec in store.evidence.find():
            kinds[rec.kind] = kinds.get(rec.kind, 0) + 1
        ok = store.evidence.verify().ok
    print(f"{args.task}: success (judge) {res.success}, reviewer says complete {res.verifier_success}, "
          f"{res.rounds} rounds; reason: {res.reason}")
    print("evidence records: " + ", ".join(f"{k} {n}" for k, n in sorted(kinds.items())) + f"; chain intact: {ok}")
    figures = {"success": res.success, "verifier_success": res.verifier_success, "rounds": res.rounds,
               "records": kinds, "chain_intact": ok}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(figures, f, indent=2)
    return figures


if __name__ == "__main__":
    main()
