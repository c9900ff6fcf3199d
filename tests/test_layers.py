"""The one dependency rule: confsm -> drivers <- sim_bridge; drivers imports neither."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FORBIDDEN = {
    "confsm": {"sim_bridge", "mujoco"},
    "drivers": {"sim_bridge", "mujoco", "confsm"},
    "sim_bridge": {"confsm"},
}


def imported_top_modules(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("package", sorted(FORBIDDEN))
def test_static_imports_follow_the_rule(package):
    bad = []
    for path in sorted((ROOT / package).rglob("*.py")):
        hit = imported_top_modules(path) & FORBIDDEN[package]
        if hit:
            bad.append(f"{path.relative_to(ROOT)} imports {sorted(hit)}")
    assert not bad, bad


def test_importing_confsm_loads_no_simulator():
    """At run time too: every confsm module imports without pulling in mujoco or sim_bridge."""
    mods = [f"confsm.{p.stem}" for p in sorted((ROOT / "confsm").glob("*.py")) if p.stem != "__init__"]
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'sim_bridge'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == ""
