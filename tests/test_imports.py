"""The package's import graph: no cycles, no lazy imports, and data flowing one way.

Rooms, in the order data flows through them (glyphs -> expert -> rollout -> recordings ->
training -> policy -> rollout -> scores): a module may import the shared modules, its own room
and the rooms before it, never one after it. The entry points (each verb's command line, the
module `python -m calligrax.VERB` runs, and the `calligrax` command that runs them all) import
anything; nothing but the `calligrax` command imports them.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "calligrax"
ROOMS = ("task", "viz", "world", "data", "policy", "train", "eval")
SHARED = ("calligrax", "calligrax._platform", "calligrax.errors", "calligrax.cli",
          "calligrax.io", "calligrax.geometry", "calligrax.devices",
          "calligrax.resources", "calligrax.config")  # fmt: skip
COMMAND = "calligrax.__main__"
ENTRIES = (COMMAND, "calligrax.expert", "calligrax.demos", "calligrax.write",
           "calligrax.train.__main__", "calligrax.eval.__main__", "calligrax.data.__main__")  # fmt: skip


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports_of(path: Path, modules: set[str]) -> tuple[set[str], list[str]]:
    """(calligrax modules `path` imports, lines of imports not at module level)."""
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    found, lazy = set(), []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            # `from calligrax.room import module` imports the module, else the names' module.
            names = [
                f"{node.module}.{a.name}" if f"{node.module}.{a.name}" in modules else node.module
                for a in node.names
            ]
        else:
            continue
        ours = {n for n in names if n == "calligrax" or n.startswith("calligrax.")}
        found |= ours
        if ours and id(node) not in top and not _in_main_guard(tree, node):
            lazy.append(f"{path.name}:{node.lineno}")
    return found, lazy


def _in_main_guard(tree: ast.Module, node: ast.AST) -> bool:
    return any(
        isinstance(n, ast.If) and "__main__" in ast.unparse(n.test) and node in ast.walk(n)
        for n in tree.body
    )


def package_graph() -> tuple[dict[str, set[str]], list[str]]:
    """module -> the calligrax modules it imports, and every lazy import."""
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph, lazy = {}, []
    for name, path in paths.items():
        graph[name], lazy_here = imports_of(path, set(paths))
        graph[name].discard(name)
        lazy += lazy_here
    return graph, lazy


def room_of(module: str) -> str:
    parts = module.split(".")
    if module in SHARED:
        return "shared"
    if module in ENTRIES:
        return "entry"
    if len(parts) > 1 and parts[1] in ROOMS:
        return parts[1]
    raise AssertionError(f"{module} is in no room: add it to a room or to SHARED")


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """A cycle of the graph as a list of modules (first == last), or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (found := visit(node)):
            return found
    return None


def backward_imports(graph: dict[str, set[str]]) -> list[str]:
    """Every import that goes against the flow: a room importing a later one, a shared module
    importing a room, anything but the `calligrax` command importing an entry point."""
    order = {room: i for i, room in enumerate(ROOMS)}
    bad = []
    for module, targets in graph.items():
        src = room_of(module)
        for target in targets:
            dst = room_of(target)
            if dst == "entry" and module != COMMAND:
                bad.append(f"{module} imports the entry point {target}")
            elif dst == "shared" or src == "entry":
                continue
            elif src == "shared":
                bad.append(f"the shared module {module} imports the room {dst} ({target})")
            elif order[dst] > order[src]:
                bad.append(f"{module} ({src}) imports {target} of the later room {dst}")
    return sorted(bad)


GRAPH, LAZY = package_graph()


def test_the_package_has_no_import_cycle():
    assert find_cycle(GRAPH) is None, " -> ".join(find_cycle(GRAPH))


def test_no_room_imports_one_later_in_the_flow():
    assert backward_imports(GRAPH) == []


def test_no_lazy_imports_of_calligrax():
    assert LAZY == []


def test_every_verb_is_one_entry_point_the_command_runs():
    """Each verb's command line is the module `python -m calligrax.VERB` runs; besides the
    shared modules, every top-level module and every `__main__` is one, and the `calligrax`
    command imports each."""
    assert {m.split(".")[1] for m in ENTRIES if m != COMMAND} == {
        "train", "eval", "write", "expert", "demos", "data"
    }  # fmt: skip
    top = {m for m in GRAPH if m.count(".") == 1 and m.split(".")[1] not in ROOMS}
    mains = {m for m in GRAPH if m.endswith(".__main__")}
    assert (top | mains) - set(SHARED) == set(ENTRIES)
    assert GRAPH[COMMAND] >= set(ENTRIES) - {COMMAND}


def test_every_module_is_in_a_room():
    for module in GRAPH:
        room_of(module)
    assert {m.split(".")[1] for m in GRAPH if m.count(".") >= 2} == set(ROOMS)


@pytest.mark.parametrize(
    "planted",
    [
        {"calligrax.task.glyphs": {"calligrax.task.expert"}},  # a cycle inside a room
        {"calligrax.task.glyphs": {"calligrax.world.cell"}},  # a cycle across rooms
    ],
)
def test_a_planted_cycle_is_found(planted):
    graph = {m: set(t) for m, t in GRAPH.items()}
    for module, targets in planted.items():
        graph[module] |= targets
    cycle = find_cycle(graph)
    assert cycle is not None and cycle[0] == cycle[-1] and "calligrax.task.glyphs" in cycle


def test_a_planted_backward_import_is_found():
    graph = {m: set(t) for m, t in GRAPH.items()}
    graph["calligrax.policy.model"] = graph["calligrax.policy.model"] | {"calligrax.train.step"}
    graph["calligrax.io"] = graph["calligrax.io"] | {"calligrax.task.glyphs"}
    graph["calligrax.eval.run"] = graph["calligrax.eval.run"] | {"calligrax.demos"}
    assert backward_imports(graph) == [
        "calligrax.eval.run imports the entry point calligrax.demos",
        "calligrax.policy.model (policy) imports calligrax.train.step of the later room train",
        "the shared module calligrax.io imports the room task (calligrax.task.glyphs)",
    ]
