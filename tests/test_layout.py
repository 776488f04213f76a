"""The house's layout, read from the source with ``ast``: every ``import`` and ``from ...
import`` of every project module, at module level and inside functions alike (an import
inside a function is an arrow all the same, only a later one).

* no import cycles between the project's modules;
* the pure core never imports Zenoh, not even through another project module;
* no arrows up: every package stands on a floor of the house (:data:`FLOORS`) and imports
  only packages of the floors below its own.

A module's edges go to the project modules it names; importing ``a.b.c`` also runs the
packages ``a`` and ``a.b`` first, which is not counted (a package's ``__init__`` may import
its own modules without making a circle).
"""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("world", "learner", "agents", "approximator", "bus", "storage", "viewer", "deploy")

# Import cycles allowed for now: none.  (A cycle the tick refactor of issue 15 has still to
# remove would be listed here, as the set of its modules, with why it is there.)
ALLOWED_CYCLES: list[frozenset[str]] = []

# the pure core: these packages and modules (with their submodules), except the shells
PURE_CORE_EXCEPT = {"world.server", "approximator.service", "approximator.client"}
PURE_CORE_PACKAGES = ("world", "learner", "approximator", "storage")
PURE_CORE_MODULES = {"agents.robot", "agents.evaluate"}

# The house, floor by floor from the ground: a package imports only packages of lower floors
# (none of its own floor, none above).
FLOORS: tuple[tuple[str, ...], ...] = (
    ("learner",),  # WoLF-PHC and its snapshots: plain Python and numpy
    ("storage",),  # the run directory (reads snapshots)
    ("bus",),  # the wire contract (and the errors both sides of it raise)
    ("world",),  # the worlds and their lockstep; world.server wraps them in the bus
    ("agents", "approximator", "viewer"),  # the robot, the approximators, the drawings
    ("deploy",),  # the entry points: everything below
)
FLOOR = {pkg: level for level, pkgs in enumerate(FLOORS) for pkg in pkgs}


def _modules() -> dict[str, Path]:
    """Every module of the project by dotted name (a package by its own name)."""
    out = {}
    for pkg in PACKAGES:
        for f in sorted((ROOT / pkg).rglob("*.py")):
            parts = list(f.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


MODULES = _modules()


def _imports(name: str, path: Path) -> list[str]:
    """The dotted names ``name`` imports, wherever in the file (``from x import y`` gives
    ``x.y`` and ``x``: ``y`` may be a module or a name in ``x``)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, up level - 1
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            out += [f"{base}.{a.name}" for a in node.names] + [base]
    return out


def _project_module(dotted: str) -> str | None:
    """The project module a dotted import name lands in: itself, or the longest prefix."""
    while dotted:
        if dotted in MODULES:
            return dotted
        dotted = dotted.rpartition(".")[0]
    return None


def _graph() -> tuple[dict[str, set[str]], set[str]]:
    """(module -> project modules it imports, modules that import zenoh themselves)."""
    edges: dict[str, set[str]] = {}
    zenoh: set[str] = set()
    for name, path in MODULES.items():
        names = _imports(name, path)
        if any(n == "zenoh" or n.startswith("zenoh.") for n in names):
            zenoh.add(name)
        targets = {_project_module(n) for n in names}
        edges[name] = {t for t in targets if t is not None and t != name}
    return edges, zenoh


EDGES, IMPORTS_ZENOH = _graph()


def _cycles(edges: dict[str, set[str]]) -> list[frozenset[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []
    for root in sorted(edges):
        if root in index:
            continue
        work = [(root, iter(sorted(edges[root])))]
        index[root] = low[root] = len(index)
        stack.append(root)
        on_stack.add(root)
        while work:
            v, children = work[-1]
            w = next(children, None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = len(index)
                    stack.append(w)
                    on_stack.add(w)
                    work.append((w, iter(sorted(edges[w]))))
                elif w in on_stack:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = set()
                while True:
                    w = stack.pop()
                    on_stack.discard(w)
                    comp.add(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    found.append(frozenset(comp))
    return found


def _reachable(start: str) -> dict[str, str]:
    """Every project module ``start`` imports, directly or not: module -> who imports it."""
    seen = {start: start}
    todo = [start]
    while todo:
        m = todo.pop()
        for t in EDGES[m]:
            if t not in seen:
                seen[t] = m
                todo.append(t)
    return seen


def _chain(seen: dict[str, str], end: str) -> str:
    path = [end]
    while seen[path[-1]] != path[-1]:
        path.append(seen[path[-1]])
    return " -> ".join(reversed(path))


def test_the_graph_holds_function_level_imports_and_finds_cycles():
    # approximator.models imports approximator.mlp (torch) only inside functions, the CLI's
    # run commands the launcher: both are edges
    assert "approximator.mlp" in EDGES["approximator.models"]
    assert "deploy.launcher" in EDGES["deploy.commands.run"]
    assert {"world.server", "bus.session"} <= IMPORTS_ZENOH
    toy = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": set(), "e": {"e"}}
    assert _cycles(toy) == [frozenset("abc")]


def test_no_import_cycles_between_the_projects_modules():
    cycles = _cycles(EDGES)
    unexpected = [c for c in cycles if c not in ALLOWED_CYCLES]
    shown = [
        "; ".join(f"{m} -> {', '.join(sorted(EDGES[m] & c))}" for m in sorted(c))
        for c in unexpected
    ]
    assert not unexpected, "import cycles:\n" + "\n".join(shown)
    gone = [sorted(c) for c in ALLOWED_CYCLES if c not in cycles]
    assert not gone, f"cycles allowed but gone, remove them from ALLOWED_CYCLES: {gone}"


def _within(module: str, names) -> bool:
    """``module`` is one of ``names`` or inside one of them (a package's modules)."""
    return any(module == n or module.startswith(n + ".") for n in names)


def _pure_core() -> list[str]:
    return sorted(
        m
        for m in MODULES
        if _within(m, (*PURE_CORE_PACKAGES, *PURE_CORE_MODULES))
        and not _within(m, PURE_CORE_EXCEPT)
    )


def test_the_pure_core_never_imports_zenoh():
    core = _pure_core()
    assert {"world.grid", "learner.wolf_phc", "approximator.kernel", "agents.robot"} <= set(core)
    assert "storage.rundir" in core
    bad = []
    for m in core:
        seen = _reachable(m)
        bad += [f"{_chain(seen, z)} imports zenoh" for z in sorted(IMPORTS_ZENOH & set(seen))]
    assert not bad, "\n".join(bad)


def _arrows_up(edges: dict[str, set[str]]) -> list[str]:
    """Every import of a package of the importer's own floor or above (within a package
    anything goes)."""
    bad = []
    for m in sorted(edges):
        pkg = m.split(".")[0]
        for t in sorted(edges[m]):
            target = t.split(".")[0]
            if target != pkg and FLOOR[target] >= FLOOR[pkg]:
                bad.append(f"{m} imports {t} (floor {FLOOR[pkg]} -> {FLOOR[target]})")
    return bad


def test_every_package_has_a_floor_and_an_arrow_up_is_caught():
    assert sorted(FLOOR) == sorted(PACKAGES)
    # the arrow issue 21 found: an import inside a function of approximator/client.py
    toy = {"approximator.client": {"agents.policy", "bus.errors"}, "bus.errors": set()}
    assert _arrows_up(toy) == ["approximator.client imports agents.policy (floor 4 -> 4)"]
    assert _arrows_up({"bus.ticks": {"world.lanes"}, "world.lanes": {"world.base"}}) == [
        "bus.ticks imports world.lanes (floor 2 -> 3)"
    ]


def test_no_arrows_up():
    bad = _arrows_up(EDGES)
    assert not bad, "\n".join(bad)


# ROS 2 (the ros2 extra) is reached at the edge only: these import rclpy, the message
# packages or rosbags; nothing else does, and nothing else imports them at module level, so
# every other module runs without the extra (world.config and the CLI import them lazily).
ROS_PACKAGES = (
    "rclpy",
    "rosbags",
    "builtin_interfaces",
    "geometry_msgs",
    "nav_msgs",
    "rosgraph_msgs",
    "sensor_msgs",
    "std_msgs",
    "std_srvs",
    "visualization_msgs",
)
ROS_EDGE = ("world.ros2", "viewer.ros2")
ROS_PURE = ("world.ros2.observe",)  # eq. 25 from readings: no rclpy


def _top_level_imports(name: str, path: Path) -> list[str]:
    """What ``name`` imports when it is imported: its module-level statements (and those
    under a module-level ``if``/``try``), not its functions'."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    out: list[str] = []
    todo = list(ast.parse(path.read_text(), str(path)).body)
    while todo:
        node = todo.pop()
        if isinstance(node, ast.Import):
            out += [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                base = ".".join([*up, base] if base else up)
            out += [f"{base}.{a.name}" for a in node.names] + [base]
        elif isinstance(node, ast.If | ast.Try):
            todo += [*node.body, *node.orelse, *getattr(node, "handlers", ()),
                     *getattr(node, "finalbody", ())]  # fmt: skip
        elif isinstance(node, ast.ExceptHandler):
            todo += node.body
    return out


def _ros(names) -> bool:
    return any(n.split(".")[0] in ROS_PACKAGES for n in names)


def test_rclpy_is_imported_at_the_ros2_edge_only():
    direct = {m for m, p in MODULES.items() if _ros(_imports(m, p))}
    assert {"world.ros2.contract", "world.ros2.link", "world.ros2.sim"} <= direct
    bad = sorted(m for m in direct if not _within(m, ROS_EDGE) or _within(m, ROS_PURE))
    assert not bad, f"modules importing ROS 2 outside the edge: {bad}"


def test_nothing_outside_the_ros2_edge_needs_the_extra_to_be_imported():
    top = {
        m: {t for t in map(_project_module, _top_level_imports(m, p)) if t and t != m}
        for m, p in MODULES.items()
    }
    needs = {m for m, p in MODULES.items() if _ros(_top_level_imports(m, p))}
    changed = True
    while changed:  # whatever imports a module that needs the extra needs it too
        more = {m for m, ts in top.items() if ts & needs} - needs
        changed = bool(more)
        needs |= more
    bad = sorted(m for m in needs if not _within(m, ROS_EDGE) or _within(m, ROS_PURE))
    assert not bad, f"modules that cannot be imported without the ros2 extra: {bad}"
    assert "world.config" not in needs and "deploy.cli" not in needs
