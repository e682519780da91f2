"""The package's import graph is one-way: each module imports only its own layer or lower ones, every module
has a layer, and no modules import each other in a cycle.

Imports are read from the source (ast) wherever they are: at module level, inside functions, and under
`if TYPE_CHECKING:` (a type-only import still ties the two modules together). `from pkg import name` is an
edge to the module `pkg.name` where there is one, else to `pkg`. Parent packages are not edges: that
importing `cast_jax.sim.tasks` first runs `cast_jax/sim/__init__.py` is Python's doing, and a package
whose __init__ re-exports its own modules is not a cycle.
"""

from __future__ import annotations

import ast
from collections.abc import Collection, Iterator
from pathlib import Path

PACKAGE = "cast_jax"
SOURCE = Path(__file__).resolve().parents[1] / PACKAGE

# Low to high. A prefix covers that module and the modules under it; the longest matching prefix wins.
# The root package's entry covers only its own __init__ (as a prefix it would cover everything).
LAYERS: list[tuple[str, list[str]]] = [
    ("core", ["cast_jax", "cast_jax.errors", "cast_jax.atomic_commands", "cast_jax.cli", "cast_jax.fs",
              "cast_jax.hugepages", "cast_jax.outputs"]),
    # What a robot's computer runs: the serving wire format and the light client (numpy, websockets, msgpack).
    ("wire", ["cast_jax.serving", "cast_jax.serving.protocol", "cast_jax.client"]),
    ("libraries", ["cast_jax.tokenizers", "cast_jax.models", "cast_jax.weights", "cast_jax.data",
                   "cast_jax.augment.decompose", "cast_jax.interop"]),
    ("sim", ["cast_jax.sim", "cast_jax.tabletop"]),
    ("policies", ["cast_jax.policies"]),
    # The policy server (over the policies' own act) and the robot-side loop (client + the sim's PD controller).
    ("serving", ["cast_jax.serving.batcher", "cast_jax.serving.runner", "cast_jax.serving.server", "cast_jax.serve",
                 "cast_jax.robot_loop"]),
    ("tasks", ["cast_jax.tasks"]),
    ("train", ["cast_jax.train"]),
    # The CAST pipeline: atomic-policy sampling, oracle/VLM labels from sim, configs loaded like the trainer's.
    ("augmentation", ["cast_jax.augment"]),
    # The benchmark CLIs load trained runs (cast_jax.evaluate for navigation, cast_jax.tabletop.evaluation for the
    # tabletop, whose trial runner nothing lower imports).
    ("entry points", ["cast_jax.demo", "cast_jax.evaluate", "cast_jax.export_hf", "cast_jax.convert",
                      "cast_jax.export_dataset", "cast_jax.tabletop.evaluation"]),
    ("experiments", ["cast_jax.experiments"]),  # whole runs of the system (explore -> ... -> evaluate) and their report
]


def module_files(source: Path = SOURCE) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file under `source` (a package is its __init__.py)."""
    modules = {}
    for path in sorted(source.rglob("*.py")):
        parts = path.relative_to(source.parent).with_suffix("").parts
        modules[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return modules


def _known(name: str, modules: Collection[str]) -> str:
    """`name`, or its longest prefix that is a module (an import of a function resolves to its module)."""
    while name not in modules and "." in name:
        name = name.rpartition(".")[0]
    return name


def imports_in(text: str, module: str, is_package: bool, modules: Collection[str]) -> set[str]:
    """The package's modules that the source `text` of `module` imports, anywhere in it."""
    package = module if is_package else module.rpartition(".")[0]
    found: set[str] = set()
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            found |= {_known(a.name, modules) for a in node.names if a.name.partition(".")[0] == PACKAGE}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, *([node.module] if node.module else [])])
            else:
                target = node.module or ""
            if target.partition(".")[0] != PACKAGE:
                continue
            for alias in node.names:
                name = f"{target}.{alias.name}"
                found.add(name if name in modules else _known(target, modules))
    found.discard(module)
    return found


def import_graph(source: Path = SOURCE) -> dict[str, set[str]]:
    files = module_files(source)
    return {m: imports_in(p.read_text(), m, p.name == "__init__.py", files) for m, p in files.items()}


def layer_of(module: str) -> int | None:
    """The index in LAYERS of the longest prefix covering `module`, or None."""
    best: tuple[int, int] | None = None
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            covers = module == prefix or (prefix != PACKAGE and module.startswith(prefix + "."))
            if covers and (best is None or len(prefix) > best[0]):
                best = (len(prefix), index)
    return None if best is None else best[1]


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle [a, b, ..., a] through each strongly connected group of modules (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    groups: list[set[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if nxt not in index:
                visit(nxt)
                low[node] = min(low[node], low[nxt])
            elif nxt in stack:
                low[node] = min(low[node], index[nxt])
        if low[node] == index[node]:
            group = set()
            while True:
                member = stack.pop()
                group.add(member)
                if member == node:
                    break
            if len(group) > 1:
                groups.append(group)

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return [_cycle_through(min(group), group, graph) for group in groups]


def _cycle_through(start: str, group: set[str], graph: dict[str, set[str]]) -> list[str]:
    """The shortest path start -> ... -> start inside `group` (breadth first)."""
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for nxt in sorted(graph[node] & group):
                if nxt == start:
                    return [*paths[node], start]
                if nxt not in paths:
                    paths[nxt] = [*paths[node], nxt]
                    following.append(nxt)
        frontier = following
    raise AssertionError(f"{start} is in a strongly connected group without a cycle through it")


def _upward_edges(graph: dict[str, set[str]]) -> Iterator[str]:
    for module, targets in sorted(graph.items()):
        low = layer_of(module)
        for target in sorted(targets):
            high = layer_of(target)
            if low is not None and high is not None and high > low:
                yield f"{module} ({LAYERS[low][0]}) -> {target} ({LAYERS[high][0]})"


def test_the_layer_list_names_each_prefix_once():
    prefixes = [p for _, group in LAYERS for p in group]
    assert len(prefixes) == len(set(prefixes)), sorted(p for p in prefixes if prefixes.count(p) > 1)


def test_every_module_has_a_layer():
    missing = [m for m in sorted(module_files()) if layer_of(m) is None]
    assert not missing, "modules in no layer (add them to LAYERS in tests/test_architecture.py):\n  " + \
        "\n  ".join(missing)


def test_no_module_imports_a_higher_layer():
    upward = list(_upward_edges(import_graph()))
    assert not upward, "imports of a higher layer:\n  " + "\n  ".join(upward)


def test_no_import_cycles():
    found = cycles(import_graph())
    assert not found, "import cycles:\n  " + "\n  ".join(" -> ".join(c) for c in found)


def test_the_reader_sees_every_kind_of_import():
    modules = {"cast_jax", "cast_jax.a", "cast_jax.a.b", "cast_jax.a.c", "cast_jax.d", "cast_jax.e", "cast_jax.f"}
    text = (
        "from typing import TYPE_CHECKING\n"
        "import numpy as np\n"
        "from . import c\n"  # relative: the sibling module
        "from ..d import thing\n"  # relative, two levels: a function of cast_jax.d
        "if TYPE_CHECKING:\n"
        "    from cast_jax.e import Type\n"
        "def f():\n"
        "    import cast_jax.f\n"
        "    from cast_jax.a import b, helper\n"  # b is a module (itself, dropped), helper is cast_jax.a's
    )
    assert imports_in(text, "cast_jax.a.b", False, modules) == {
        "cast_jax.a.c", "cast_jax.d", "cast_jax.e", "cast_jax.f", "cast_jax.a"}
    assert imports_in("from . import b\nfrom .c import x\n", "cast_jax.a", True, modules) == {
        "cast_jax.a.b", "cast_jax.a.c"}


def test_cycles_are_reported_as_paths():
    graph = {"x": {"y"}, "y": {"z"}, "z": {"x", "w"}, "w": set(), "p": {"q"}, "q": {"p"}}
    assert sorted(cycles(graph)) == [["p", "q", "p"], ["x", "y", "z", "x"]]
    assert cycles({"x": {"y"}, "y": set()}) == []
