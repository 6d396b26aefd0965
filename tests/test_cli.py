"""The console entry point."""

import subprocess
import sys

import cv2


def _run(*args, **kw):
    return subprocess.run([sys.executable, "-m", "knowbody_jax.cli", *args], capture_output=True, text=True, **kw)


def test_help_lists_commands():
    r = _run("--help")
    assert r.returncode == 0
    for cmd in ("robot", "study", "sweep"):
        assert cmd in r.stdout


def test_robot_prints_chain_and_writes_three_views(tmp_path):
    r = _run("robot", "--out", str(tmp_path), "--width", "160", "--height", "90", timeout=300)
    assert r.returncode == 0, r.stderr
    for j in range(1, 8):
        assert f"joint{j}" in r.stdout
    assert "0.107" in r.stdout and "0.15" in r.stdout
    for cam in ("wrist", "left", "right"):
        img = cv2.imread(str(tmp_path / f"{cam}.png"))
        assert img is not None and img.shape == (90, 160, 3) and img.std() > 5


def test_unknown_command_fails():
    r = _run("no-such-command")
    assert r.returncode != 0
