"""The project's modules import each other without a circle, lazily or not, and so do its folders: the layers
(core modules, representations, data, decoding, the policy, the tools and commands above it) only import down."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("clap_lightning", "backbones", "callbacks")


def _modules() -> dict[str, Path]:
    modules = {}
    for package in PACKAGES:
        for path in (ROOT / package).rglob("*.py"):
            parts = list(path.relative_to(ROOT).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            modules[".".join(parts)] = path
    return modules


def packages() -> set[str]:
    """The project's packages (folders with an ``__init__.py``), as module names."""
    return {name for name, path in _modules().items() if path.name == "__init__.py"}


def import_graph() -> dict[str, set[str]]:
    """Module → the project modules it imports anywhere in its file (top level, in functions, for type
    checking): ``from a.b import c`` counts as an import of ``a.b.c`` when that is a module, else of ``a.b``."""
    modules = _modules()

    def resolve(name: str) -> str | None:
        while name and name not in modules:
            name = name.rpartition(".")[0]
        return name or None

    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        edges = set()
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package
                    for _ in range(node.level - 1):
                        anchor = anchor.rpartition(".")[0]
                    base = f"{anchor}.{base}" if base else anchor
                targets = [f"{base}.{alias.name}" for alias in node.names]
            else:
                continue
            edges |= {t for t in map(resolve, targets) if t is not None and t != name}
        graph[name] = edges
    return graph


def folder(module: str, packages: set[str]) -> str:
    """The node a module counts as in the folder graph: ``backbones`` and ``callbacks`` whole, each subpackage of
    ``clap_lightning`` whole (``clap_lightning.sim``), every top-level module of ``clap_lightning`` on its own."""
    parts = module.split(".")
    if parts[0] != "clap_lightning":
        return parts[0]
    subpackage = ".".join(parts[:2])
    return subpackage if subpackage in packages else module


def folder_graph(graph: dict[str, set[str]], packages: set[str]) -> dict[str, set[str]]:
    """The module graph with each folder one node (``folder``); imports inside a folder drop out."""
    folded: dict[str, set[str]] = {}
    for module, imports in graph.items():
        node = folded.setdefault(folder(module, packages), set())
        node |= {folder(m, packages) for m in imports} - {folder(module, packages)}
    return folded


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan's algorithm, iteratively)."""
    index, low, on_stack, stack, found, counter = {}, {}, set(), [], [], 0
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter
        counter += 1
        stack.append(root)
        on_stack.add(root)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = counter
                    counter += 1
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(sorted(graph[child]))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                parent = work[-1][0]
                low[parent] = min(low[parent], low[node])
            if low[node] == index[node]:
                component = []
                while True:
                    member = stack.pop()
                    on_stack.discard(member)
                    component.append(member)
                    if member == node:
                        break
                if len(component) > 1:
                    found.append(sorted(component))
    return found


def test_no_modules_import_each_other_directly_or_in_a_circle():
    graph = import_graph()
    assert len(graph) > 50
    assert "clap_lightning.representations.base" in graph["clap_lightning.policy.model"]  # a top-level import
    assert "clap_lightning.policy" in graph["clap_lightning.commands.serve"]  # one inside a function
    assert (
        "clap_lightning.representations.tokens" in graph["clap_lightning.representations.drafts"]
    )  # type checking
    assert cycles(graph) == []


def test_the_cycle_check_finds_circles():
    graph = {"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}, "e": {"e"}}
    assert cycles(graph) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []


def test_no_folders_import_each_other_in_a_circle():
    graph, found = import_graph(), packages()
    folded = folder_graph(graph, found)
    rooms = {
        "clap_lightning.policy",
        "clap_lightning.tools",
        "clap_lightning.recording",
        "clap_lightning.results",
    }
    assert {"backbones", "callbacks", "clap_lightning.sim"} | rooms <= set(folded)
    circles = cycles(folded)
    crossing = [  # the module imports that make the circles, to say what to move
        f"{module} -> {imported}"
        for module, imports in sorted(graph.items())
        for imported in sorted(imports)
        if folder(module, found) != folder(imported, found)
        and any({folder(module, found), folder(imported, found)} <= set(circle) for circle in circles)
    ]
    assert circles == [], "\n".join(crossing)


def test_the_folder_graph_folds_subpackages_and_keeps_top_level_modules():
    graph = {
        "clap_lightning": set(),
        "clap_lightning.policy": {"clap_lightning.sim.rollout", "backbones.hf"},
        "clap_lightning.sim": set(),
        "clap_lightning.sim.evaluate": {"clap_lightning.sim.rollout", "clap_lightning.policy"},
        "clap_lightning.sim.rollout": set(),
        "clap_lightning.sim.deep.part": {"clap_lightning.plugins"},
        "backbones.hf": {"clap_lightning.plugins", "backbones.base"},
        "backbones.base": set(),
        "callbacks.rollout": {"clap_lightning.sim.evaluate"},
        "clap_lightning.plugins": set(),
    }
    folded = folder_graph(graph, {"clap_lightning", "clap_lightning.sim", "clap_lightning.sim.deep"})
    assert folded == {
        "clap_lightning": set(),
        "clap_lightning.policy": {"clap_lightning.sim", "backbones"},
        "clap_lightning.sim": {"clap_lightning.policy", "clap_lightning.plugins"},
        "backbones": {"clap_lightning.plugins"},
        "callbacks": {"clap_lightning.sim"},
        "clap_lightning.plugins": set(),
    }
    # no circle among the modules, one between the folders: the policy imports from sim, sim from the policy
    assert cycles(graph) == []
    assert cycles(folded) == [["clap_lightning.policy", "clap_lightning.sim"]]
