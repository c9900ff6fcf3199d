"""The one dependency rule: confsm -> drivers <- sim_bridge; drivers imports neither."""

import ast
import importlib.util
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


def module_names(package: str) -> list[str]:
    """Every module of `package` and its sub-packages, dotted (a package by its own name)."""
    names = []
    for path in sorted((ROOT / package).rglob("*.py")):
        rel = path.relative_to(ROOT).with_suffix("")
        names.append(".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts))
    return names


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


@pytest.mark.slow
def test_importing_confsm_loads_no_simulator():
    """At run time too: every confsm module (sub-packages too) imports without pulling in mujoco or sim_bridge."""
    mods = module_names("confsm")
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('mujoco', 'sim_bridge'))\n"
        "print(','.join(bad))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == ""


def test_architecture_diagram_is_current():
    """docs/architecture.md is drawn from the import graph; regenerate it with tools/gen_architecture.py."""
    done = subprocess.run([sys.executable, "tools/gen_architecture.py", "--check"], cwd=ROOT, capture_output=True)
    assert done.returncode == 0, done.stderr.decode()


@pytest.fixture(scope="module")
def gen():
    """tools/gen_architecture.py as a module (tools/ is no package: loaded from its path)."""
    spec = importlib.util.spec_from_file_location("gen_architecture", ROOT / "tools" / "gen_architecture.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    return gen


def test_circles_are_collapsed_before_reducing(gen):
    """a <-> b is a circle: both its arrows stay, and d --> c goes because d --> a --> b --> c says it."""
    rings, arrows = gen.reduce({"a": {"b"}, "b": {"a", "c"}, "c": set(), "d": {"a", "c"}})
    assert rings == [["a", "b"]]
    assert arrows == [("a", "b"), ("b", "a"), ("b", "c"), ("d", "a")]


def test_every_module_with_project_imports_has_an_arrow(gen):
    """The picture drawn in docs/architecture.md: each module that imports a project module has an arrow in its
    room's diagram (to a module of the room, into a circle, or to another room)."""
    pic = gen.picture()
    assert sum(bool(t) for t in pic.graph.values()) > len(pic.graph) // 2, "the generator reads almost no imports"
    drawn = {a for room in pic.rooms.values() for a, _ in room.arrows}
    silent = sorted(m for m, targets in pic.graph.items() if targets and m not in drawn)
    assert not silent, f"modules with imports but no arrow: {silent}"
    assert {m for room in pic.rooms.values() for m in room.modules} == set(pic.graph)


def test_the_import_graph_has_no_circle(gen):
    """confsm, drivers and sim_bridge, module by module, every import statement (function-level too)."""
    circles = gen.picture().circles
    assert not circles, f"import circles: {circles}"


def test_drivers_need_no_learning_or_simulator_packages():
    """`pip install confsm` (no extras) is enough for drivers/: no module of it imports torch, mujoco, numba
    or matplotlib, statically (any import statement, function-level ones too) or at run time (importing
    every drivers module, and what they import, loads none of them)."""
    heavy = {"torch", "mujoco", "numba", "matplotlib"}
    bad = []
    mods = module_names("drivers")
    for path in sorted((ROOT / "drivers").rglob("*.py")):
        hit = imported_top_modules(path) & heavy
        if hit:
            bad.append(f"{path.relative_to(ROOT)} imports {sorted(hit)}")
    assert not bad, bad
    code = (
        "import importlib, sys\n"
        f"for m in {mods!r}: importlib.import_module(m)\n"
        f"print(','.join(sorted({{m.split('.')[0] for m in sys.modules}} & set({sorted(heavy)!r}))))\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
    assert out.stdout.strip() == "", f"importing drivers loads {out.stdout.strip()}"
