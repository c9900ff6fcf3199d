"""Draw the architecture from the import graph: docs/architecture.md, the rooms on one screen, one diagram per room.

    python tools/gen_architecture.py          # rewrite docs/architecture.md
    python tools/gen_architecture.py --check  # exit 1 if the file on disk is not what the code imports

A module is a file of `drivers/`, `sim_bridge/` or `confsm/` (a package's `__init__.py` when it holds code);
a room is the package folder a module sits in (`drivers/can/`, `confsm/core/`, ...). An arrow A --> B means
A imports B (any import statement: at the top, inside a function, under TYPE_CHECKING). Import circles are
found first (strongly connected components) and drawn as a group; the arrows between groups are the transitive
reduction of that acyclic condensation, so an import a longer path already says is left out.
"""

from __future__ import annotations

import argparse
import ast
import re
import sys
from collections import Counter
from pathlib import Path
from typing import NamedTuple

ROOT = Path(__file__).resolve().parents[1]
WINGS = ("drivers", "sim_bridge", "confsm")  # the dependency rule's three top packages, drawn in this order
OUT = ROOT / "docs" / "architecture.md"


class Room(NamedTuple):
    name: str  # dotted package: "drivers.can"
    about: str
    modules: list[str]
    circles: list[list[str]]  # import circles among the room's own modules
    arrows: list[tuple[str, str]]  # (module, module of this room or folder() of another room), reduced


class Picture(NamedTuple):
    graph: dict[str, dict[str, set[str]]]  # {module: {imported module: names imported from it}}
    rooms: dict[str, Room]
    between: Counter[tuple[str, str]]  # {(room, room): module-to-module imports}
    circles: list[list[str]]  # every import circle of the whole graph


def modules() -> dict[str, Path]:
    """{dotted module name: file} for every module of the wings; an `__init__.py` counts when it holds code."""
    out = {}
    for wing in WINGS:
        for path in sorted((ROOT / wing).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            if parts[-1] == "__init__":
                tree = ast.parse(path.read_text())
                if not tree.body[1 if ast.get_docstring(tree) is not None else 0 :]:
                    continue
                parts = parts[:-1]
            out[".".join(parts)] = path
    return out


def room_of(module: str, mods: dict[str, Path]) -> str:
    """The package a module sits in (an `__init__` module is its own package's)."""
    return module if mods[module].name == "__init__.py" else module.rpartition(".")[0]


def folder(room: str) -> str:
    return room.replace(".", "/") + "/"


def imports(module: str, mods: dict[str, Path]) -> dict[str, set[str]]:
    """{project module: names} that `module` imports; `from P import n` is module P.n when that is a module."""
    package = room_of(module, mods).split(".")
    found: dict[str, set[str]] = {}
    for node in ast.walk(ast.parse(mods[module].read_text())):
        if isinstance(node, ast.Import):
            pairs = [(a.name, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(package[: len(package) - node.level + 1] if node.level else [])
            source = ".".join(p for p in (base, node.module or "") if p)
            pairs = [(f"{source}.{a.name}" if f"{source}.{a.name}" in mods else source, a.name) for a in node.names]
        else:
            continue
        for target, name in pairs:
            if target in mods and target != module:
                found.setdefault(target, set()).add(name)
    return found


def about(room: str) -> str:
    """The first sentence of the room package's docstring (the folder name when it has none)."""
    init = ROOT / folder(room) / "__init__.py"
    doc = ast.get_docstring(ast.parse(init.read_text())) if init.exists() else None
    if not doc:
        return folder(room)
    paragraph = " ".join(doc.split("\n\n")[0].split())
    return re.split(r"(?<=\.)\s+(?=[A-Z`])", paragraph, maxsplit=1)[0]


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one node (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            ring = stack[stack.index(v) :]
            del stack[stack.index(v) :]
            if len(ring) > 1:
                found.append(sorted(ring))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(found)


def reduce(edges: dict[str, set[str]]) -> tuple[list[list[str]], list[tuple[str, str]]]:
    """(circles, arrows): each circle collapsed to one node, the edges of that condensation no longer path implies
    (its transitive reduction) drawn between the modules that import, and every edge inside a circle drawn."""
    nodes = set(edges).union(*edges.values())
    rings = circles(edges)
    group = {n: n for n in nodes} | {n: ring[0] for ring in rings for n in ring}
    dag: dict[str, set[str]] = {g: set() for g in group.values()}
    for a, targets in edges.items():
        dag[group[a]] |= {group[b] for b in targets} - {group[a]}

    def reach(start: str) -> set[str]:
        seen, todo = set(), list(dag[start])
        while todo:
            n = todo.pop()
            if n not in seen:
                seen.add(n)
                todo += dag[n]
        return seen

    far = {g: set().union(*map(reach, dag[g])) for g in dag}
    arrows = [
        (a, b) for a, targets in edges.items() for b in targets if group[a] == group[b] or group[b] not in far[group[a]]
    ]
    return rings, sorted(arrows)


def picture() -> Picture:
    mods = modules()
    graph = {m: imports(m, mods) for m in mods}
    home = {m: room_of(m, mods) for m in mods}
    rooms = {}
    for name in sorted(set(home.values()), key=lambda r: (WINGS.index(r.split(".")[0]), r)):
        members = [m for m in mods if home[m] == name]
        local = {m: {t if home[t] == name else folder(home[t]) for t in graph[m]} for m in members}
        rooms[name] = Room(name, about(name), members, *reduce(local))
    between = Counter((home[a], home[b]) for a in graph for b in graph[a] if home[a] != home[b])
    return Picture(graph, rooms, between, circles({m: set(t) for m, t in graph.items()}))


def node(name: str) -> str:
    """A Mermaid id: `m_` for a module, `r_` for a room (written as its folder)."""
    return ("r_" + name.strip("/").replace("/", "_")) if name.endswith("/") else "m_" + name.replace(".", "_")


def room_diagram(room: Room) -> list[str]:
    def label(m: str) -> str:
        return "__init__" if m == room.name else m.removeprefix(room.name + ".")

    ringed = {m for ring in room.circles for m in ring}
    lines = ["```mermaid", "flowchart LR"]
    lines += [f'  {node(m)}["{label(m)}"]' for m in room.modules if m not in ringed]
    for i, ring in enumerate(room.circles):
        lines.append(f'  subgraph circle_{i}["import circle: {", ".join(map(label, ring))}"]')
        lines += [f'    {node(m)}["{label(m)}"]' for m in ring]
        lines.append("  end")
    lines += [f'  {node(r)}(["{r}"])' for r in sorted({b for _, b in room.arrows if b.endswith("/")})]
    inside = {(a, b) for ring in room.circles for a in ring for b in ring}
    lines += [f"  {node(a)} {'-.->' if (a, b) in inside else '-->'} {node(b)}" for a, b in room.arrows]
    return [*lines, "```"]


def top_diagram(pic: Picture) -> list[str]:
    lines = ["```mermaid", "flowchart LR"]
    for wing in WINGS:
        lines.append(f'  subgraph wing_{wing}["{wing}"]')
        lines += [
            f'    {node(folder(r))}["{folder(r)} ({len(room.modules)})"]'
            for r, room in pic.rooms.items()
            if r.split(".")[0] == wing
        ]
        lines.append("  end")
    lines += [f"  {node(folder(a))} -->|{n}| {node(folder(b))}" for (a, b), n in sorted(pic.between.items())]
    return [*lines, "```"]


def circle_section(pic: Picture) -> list[str]:
    if not pic.circles:
        return ["None: the import graph is acyclic (a test checks it)."]
    rings = [[(a, b) for a in ring for b in sorted(pic.graph[a]) if b in ring] for ring in pic.circles]
    lines = ["```mermaid", "flowchart LR"]
    for i, (ring, edges) in enumerate(zip(pic.circles, rings, strict=True)):
        lines.append(f'  subgraph ring_{i}["import circle {i + 1}"]')
        lines += [f'    {node(m)}["{m}"]' for m in ring]
        lines += [f"    {node(a)} --> {node(b)}" for a, b in edges]
        lines.append("  end")
    lines += ["```", ""]
    for i, edges in enumerate(rings):
        said = (f"`{a}` -> `{b}` ({', '.join(sorted(pic.graph[a][b]))})" for a, b in edges)
        lines.append(f"{i + 1}. " + "; ".join(said))
    return lines


def diagram() -> str:
    pic = picture()
    lines = [
        "# Architecture",
        "",
        "Generated from the import graph by `tools/gen_architecture.py` (a test checks it is current).",
        "A room is a package folder; `A --> B`: A imports B (any import statement, function-level ones too).",
        "Import circles are collapsed first, then the arrows a longer path implies are left out; an arrow",
        "inside a circle is dotted. `confsm` and `sim_bridge` import `drivers`; `drivers` imports neither;",
        "`confsm` never imports `sim_bridge` or `mujoco` (`tests/test_layers.py`).",
        "",
        "## Rooms",
        "",
        "Each box is a room (its module count); an arrow's number counts the module-to-module imports it stands for.",
        "",
        *top_diagram(pic),
        "",
        "| room | modules | what it is |",
        "|---|---|---|",
        *[
            f"| [`{folder(r)}`](#{folder(r).replace('/', '')}) | {len(room.modules)} | {room.about} |"
            for r, room in pic.rooms.items()
        ],
        "",
        "## Import circles",
        "",
        *circle_section(pic),
    ]
    for r, room in pic.rooms.items():
        lines += ["", f"## {folder(r)}", "", room.about, "", *room_diagram(room)]
    return "\n".join([*lines, ""])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if docs/architecture.md is out of date")
    args = parser.parse_args(argv)
    text = diagram()
    if args.check:
        if not OUT.exists() or OUT.read_text() != text:
            print(f"{OUT.relative_to(ROOT)} is out of date: run python tools/gen_architecture.py", file=sys.stderr)
            return 1
        return 0
    OUT.write_text(text)
    print(f"wrote {OUT.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
