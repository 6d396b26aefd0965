"""Layering: the read-only query layer and the body snapshot / codec never
import the simulator, nor the initialization workflow; no module imports
the deleted ``init_body`` / top-level ``revision``."""

import ast
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PKG = ROOT / "knowbody_jax"


@pytest.mark.parametrize("module", ["knowbody_jax.queries", "knowbody_jax.body.snapshot", "knowbody_jax.body.codec",
                                    "knowbody_jax.body.revision", "knowbody_jax.harness.episode"])
def test_module_imports_nothing_from_sim_or_init(module):
    code = (f"import sys, {module}\n"
            "bad = sorted(m for m in sys.modules if m.startswith('knowbody_jax.sim') or m == 'knowbody_jax.body.init')\n"
            "print(','.join(bad))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "", f"{module} pulls in {out.stdout.strip()}"


def _imports(path: pathlib.Path):
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, None
        elif isinstance(node, ast.ImportFrom) and node.module:
            for a in node.names:
                yield node.module, a.name


#: the one harness module that reaches the simulator: the MuJoCo robot backend.
SIM_IMPORTERS_ALLOWED = {"robot.py"}


def test_no_static_import_of_sim_in_queries_and_harness_and_no_private_cross_imports():
    for path in [PKG / "queries.py", *sorted((PKG / "harness").rglob("*.py"))]:
        rel = path.relative_to(PKG / "harness").as_posix() if path.parent != PKG else path.name
        for mod, name in _imports(path):
            full = f"{mod}.{name}" if name else mod
            # the B0 workflow (record / fit / publish) stays out of the harness; `declared_body` (the datasheet
            # body, H alone: what the native planner holds) is the one name it may take from body.init
            if full != "knowbody_jax.body.init.declared_body":
                assert not full.startswith("knowbody_jax.body.init"), (path, full)
            if rel not in SIM_IMPORTERS_ALLOWED:
                assert not full.startswith("knowbody_jax.sim") and not (mod == "knowbody_jax" and name == "sim"), \
                    (path, full)
    for path in sorted((PKG / "body").glob("*.py")):
        for mod, name in _imports(path):
            if mod.startswith("knowbody_jax") and name:
                assert not name.startswith("_"), (path, mod, name)
    for path in sorted(PKG.rglob("*.py")):
        for mod, name in _imports(path):
            full = f"{mod}.{name}" if name else mod
            assert "init_body" not in full and full not in ("knowbody_jax.revision",), (path, full)
            assert not (mod == "knowbody_jax" and name == "revision"), path


def test_no_module_imports_another_modules_private_name():
    """``from knowbody_jax.x import _name`` and ``module._name`` attribute
    reads of another knowbody module are refused (private names stay in their
    module; shared helpers are public). Imports from the package-private
    ``_host`` / ``_pytree`` / ``_gl`` / ``_xla`` modules of public names are fine."""
    bad = []
    for path in sorted(PKG.rglob("*.py")):
        tree = ast.parse(path.read_text())
        aliases = {}
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("knowbody_jax"):
                for a in node.names:
                    if a.name.startswith("_") and not a.name.startswith("__"):
                        bad.append((path.name, node.module, a.name))
                    aliases[a.asname or a.name] = f"{node.module}.{a.name}"
            elif isinstance(node, ast.Import):
                for a in node.names:
                    if a.name.startswith("knowbody_jax"):
                        aliases[a.asname or a.name] = a.name
        for node in ast.walk(tree):
            if (isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id in aliases
                    and node.attr.startswith("_") and not node.attr.startswith("__")):
                bad.append((path.name, aliases[node.value.id], node.attr))
    assert not bad, bad
