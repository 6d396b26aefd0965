"""Issue #16 (hardening), the command line: each test first builds the input
that failed on main (a folder of the user's files where the store goes, a
previous run's store, a negative seed, an --out that is a file, an
unwritable --json, --trials 100000000, a junk database) and then asserts a
one-line refusal with exit code 2 (1 for a damaged store), no traceback,
before any work, and nothing deleted."""

import json
import os
import subprocess
import sys
import time
import tracemalloc
from pathlib import Path

import pytest

from knowbody_jax.store import Store, verify_store

REPO = Path(__file__).resolve().parents[1]


def _cli(*args, timeout=120):
    env = dict(os.environ, PYTHONPATH=str(REPO))
    t0 = time.monotonic()
    r = subprocess.run([sys.executable, "-m", "knowbody_jax.cli", *map(str, args)], capture_output=True, text=True,
                       timeout=timeout, env=env, cwd=str(REPO))
    return r, time.monotonic() - t0


def _one_line_error(text: str) -> str:
    assert "Traceback" not in text, text
    lines = [ln for ln in text.strip().splitlines() if ln.strip() and not ln.startswith(("usage:", " "))]
    assert len(lines) == 1, text
    return lines[0]


def _store(root: Path, n: int = 3) -> str:
    with Store.create(root) as st:
        for t in range(n):
            st.evidence.append("note", {"t": t})
        return st.evidence.head()[1]


# ----------------------------------------------------------------- run: deletes nothing it did not make


def test_run_refuses_a_folder_of_user_files_where_the_store_goes_and_deletes_nothing(tmp_path, capsys):
    from knowbody_jax.run import main

    out = tmp_path / "out"
    (out / "store").mkdir(parents=True)
    precious = out / "store" / "thesis.tex"
    precious.write_text("three years of work")
    t0 = time.monotonic()
    rc = main(["--out", str(out), "--tasks", "duck_box", "--trials", "1", "--quiet"])  # on main: rmtree, rc 0
    assert rc == 2 and time.monotonic() - t0 < 30
    assert precious.read_text() == "three years of work"
    line = _one_line_error(capsys.readouterr().err)
    assert "not a knowbody store" in line and "refusing" in line
    # --overwrite does not change that: only a marked store may be replaced
    assert main(["--out", str(out), "--overwrite", "--quiet"]) == 2 and precious.exists()


def test_run_refuses_the_previous_runs_store_unless_overwrite(tmp_path, capsys):
    from knowbody_jax.run import build_parser, main, store_dir_problem

    out = tmp_path / "out"
    head = _store(out / "store")
    assert main(["--out", str(out), "--quiet"]) == 2  # on main: the previous run's evidence was deleted
    assert "--overwrite" in _one_line_error(capsys.readouterr().err)
    rep = verify_store(out / "store", expected_head=head)
    assert rep.ok, rep.message
    args = build_parser().parse_args(["--out", str(out), "--overwrite"])
    assert store_dir_problem(out / "store", args) is None  # a marked store may be replaced when asked
    assert main(["--out", str(out), "--overwrite", "--resume", "--quiet"]) == 2


@pytest.mark.parametrize("argv,needle", [
    (["--seed", "-1"], "--seed"),
    (["--trials", "100000000"], "--trials"),
    (["--trials", "0"], "--trials"),
    (["--max-attempts", "0"], "--max-attempts"),
    (["--out", "{file}"], "is a file"),
    (["--out", "{file}/sub"], "is a file"),
    (["--store", "{file}"], "is a file"),
    (["--json", "{file}/summary.json"], "is a file"),
    (["--json", "{dir}"], "is a directory"),
])
def test_run_arguments_are_checked_before_any_work(tmp_path, capsys, argv, needle):
    from knowbody_jax.run import main

    f = tmp_path / "a_file"
    f.write_text("x")
    argv = [a.format(file=f, dir=tmp_path) for a in argv]
    out = tmp_path / "fresh_out"
    if "--out" not in argv:
        argv += ["--out", str(out)]
    t0 = time.monotonic()
    rc = main(argv + ["--quiet"])
    assert rc == 2 and time.monotonic() - t0 < 30  # on main: a trace, or the failure after the whole run
    assert needle in _one_line_error(capsys.readouterr().err)
    assert not out.exists()  # nothing was made


def test_huge_trials_fail_at_once_through_the_cli_without_a_traceback():
    r, dt = _cli("run", "--trials", "100000000", "--quiet")  # on main: 4 GB in 28 s, no output
    assert r.returncode == 2 and dt < 60
    assert "--trials must be in [1, 10000]" in _one_line_error(r.stderr)


def test_the_trial_plan_streams_rather_than_materializing():
    from knowbody_jax.run import TrialPlan, build_parser

    args = build_parser().parse_args(["--trials", "10000"])
    tracemalloc.start()
    plan = TrialPlan(args)
    n = len(plan)
    first = next(iter(plan))
    peak = tracemalloc.get_traced_memory()[1]
    tracemalloc.stop()
    assert n == 4 * 10000 * 2 and peak < 200_000  # a list of 80 000 dicts would take tens of MB
    assert first == {"task": args.tasks[0], "planner": "knowbody", "trial": 0, "seed": 0,
                     "episode_id": f"{args.tasks[0]}.knowbody.t00"}
    ids = [p["episode_id"] for p in TrialPlan(build_parser().parse_args(["--tasks", "pour", "--trials", "3"]))]
    assert len(ids) == len(set(ids)) == 6


# ----------------------------------------------------------------- robot / evidence


def test_robot_out_that_is_a_file_is_one_line_exit_2(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    for out in (f, f / "sub"):
        r, dt = _cli("robot", "--out", out)  # on main: a stack trace from mkdir
        assert r.returncode == 2 and "is a file" in _one_line_error(r.stderr)


@pytest.mark.parametrize("content", [b"", b"this is not a database\n" * 20])
def test_evidence_show_and_verify_on_a_junk_database_are_one_line(tmp_path, content):
    root = tmp_path / "store"
    _store(root)
    for suffix in ("-wal", "-shm"):
        Path(str(root / "evidence.sqlite") + suffix).unlink(missing_ok=True)
    (root / "evidence.sqlite").write_bytes(content)
    r, _ = _cli("evidence", "show", root)  # on main: sqlite3.DatabaseError traceback (or an empty listing)
    assert r.returncode == 1 and "evidence" in _one_line_error(r.stderr)
    r, _ = _cli("evidence", "verify", root)  # on main: "OK intact: 0 records"
    assert r.returncode == 1 and "FAILED" in r.stdout and "Traceback" not in r.stdout + r.stderr
    assert (root / "evidence.sqlite").read_bytes() == content  # untouched


def test_evidence_verify_expected_head_and_summary(tmp_path, capsys):
    from knowbody_jax.cli import main

    root = tmp_path / "store"
    head = _store(root)
    with Store.open(root) as st:
        reg_head = st.registry.journal_head()[1]
    assert main(["evidence", "verify", str(root), "--expected-head", head]) == 0
    out = capsys.readouterr().out
    assert head in out.replace("\n", "")  # the head is printed in full
    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"evidence_head": head, "registry_head": reg_head}))
    assert main(["evidence", "verify", str(root), "--summary", str(summary)]) == 0
    with Store.open(root) as st:  # an extended history
        st.evidence.append("note", {"late": True})
    assert main(["evidence", "verify", str(root)]) == 0  # alone it looks fine ...
    assert main(["evidence", "verify", str(root), "--summary", str(summary)]) == 1  # ... not against the head
    assert "appended after it" in capsys.readouterr().out.replace("\n", " ")
    with pytest.raises(SystemExit) as exc:
        main(["evidence", "verify", str(root), "--expected-head", "abc"])
    assert exc.value.code == 2
