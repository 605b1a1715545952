"""merg3r_flow's modules import each other without cycles, function-local imports included.

A function-local import can hide a cycle from Python (the import runs after both modules have
loaded) but not from the design: freshness (``staleness``), parameter resolution (``params``),
manifest assembly (``manifests``), locking (``lock``), running units (``fanout``) and running a
stage (``runner``) each have one owner, called in one direction; the command line's consoles
live in ``cli/console``. This test parses every module with ``ast`` (no import runs) and fails
on any cycle, naming the edges with their lines.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

#: The one accepted cycle: the stage registry. ``pipeline.default_pipeline()`` and the artifact
#: lookups by name (``artifacts._layout``) import ``merg3r_flow.stages`` (inside the function),
#: whose stage modules import ``pipeline`` for ``StageSpec`` and ``artifacts`` for
#: ``ArtifactSpec``. The edges must stay function-local (checked below).
ALLOWED_EDGES = {
    ("merg3r_flow.pipeline", "merg3r_flow.stages"),
    ("merg3r_flow.artifacts", "merg3r_flow.stages"),
}

#: Modules that must exist (a rename must update this test, not silently shrink it).
CORE = {
    "merg3r_flow.runner",
    "merg3r_flow.fanout",
    "merg3r_flow.staleness",
    "merg3r_flow.params",
    "merg3r_flow.manifests",
    "merg3r_flow.pipeline",
    "merg3r_flow.config",
    "merg3r_flow.workspace",
    "merg3r_flow.run_pipeline",
    "merg3r_flow.lock",
    "merg3r_flow.cli.app",
    "merg3r_flow.cli.console",
    "merg3r_flow.cli.slurm",
    "merg3r_flow.cli.stage_commands",
    "merg3r_flow.cli.run_cmds",
}


def package_modules(root: Path = ROOT) -> dict[str, Path]:
    """Module name -> file, for every package of ``pyproject.toml`` (stages/, schemas/ and
    workflows/ live at the top level but install as merg3r_flow.stages etc.)."""
    setup = tomllib.loads((root / "pyproject.toml").read_text())["tool"]["setuptools"]
    dirs: dict[str, str] = setup["package-dir"]
    modules: dict[str, Path] = {}
    for package in setup["packages"]:
        owner = max((p for p in dirs if package == p or package.startswith(p + ".")), key=len)
        folder = root / dirs[owner] / Path(*package[len(owner) :].split(".")[1:])
        for file in sorted(folder.glob("*.py")):
            name = package if file.stem == "__init__" else f"{package}.{file.stem}"
            modules[name] = file
    return modules


def _target(name: str, modules: dict[str, Path]) -> str | None:
    """The module of ``modules`` that importing ``name`` loads last (longest prefix)."""
    parts = name.split(".")
    while parts:
        if ".".join(parts) in modules:
            return ".".join(parts)
        parts.pop()
    return None


def import_edges(
    modules: dict[str, Path], sources: dict[str, str] | None = None
) -> dict[str, dict[str, tuple[int, bool]]]:
    """module -> {imported module: (line, whether the import is inside a function)}.

    Every import statement counts: top level, inside functions, under ``TYPE_CHECKING``.
    ``sources`` replaces the text of some modules (for testing this test).
    """
    edges: dict[str, dict[str, tuple[int, bool]]] = {}
    for module, file in modules.items():
        text = (sources or {}).get(module) or file.read_text()
        tree = ast.parse(text, filename=str(file))
        is_package = file.stem == "__init__"
        local_ids: set[int] = set()
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                for inner in ast.walk(node):
                    if isinstance(inner, ast.Import | ast.ImportFrom):
                        local_ids.add(id(inner))
        found: dict[str, tuple[int, bool]] = {}
        for node in ast.walk(tree):
            names: list[str] = []
            if isinstance(node, ast.Import):
                names = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                if node.level:  # relative: from the module's package, level - 1 up
                    base = module.split(".") if is_package else module.split(".")[:-1]
                    base = base[: len(base) - (node.level - 1)]
                    source = ".".join([*base, *([node.module] if node.module else [])])
                else:
                    source = node.module or ""
                # `from pkg import sub` imports the submodule when there is one
                names = [source, *(f"{source}.{alias.name}" for alias in node.names)]
            for name in names:
                target = _target(name, modules) if name.startswith("merg3r_flow") else None
                if target is not None and target != module:
                    line, local = node.lineno, id(node) in local_ids
                    old = found.get(target)
                    if old is None or (old[1] and not local):  # report a top-level one first
                        found[target] = (line, local)
        edges[module] = found
    return edges


def cycles(
    edges: dict[str, dict[str, tuple[int, bool]]],
    allowed: set[tuple[str, str]] = ALLOWED_EDGES,
) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan), sorted."""
    graph = {m: sorted(t for t in ts if (m, t) not in allowed) for m, ts in edges.items()}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    for start in sorted(graph):  # iterative, so deep chains do not hit the recursion limit
        if start in index:
            continue
        work = [(start, iter(graph[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is not None:
                if child not in index:
                    index[child] = low[child] = len(index)
                    stack.append(child)
                    on_stack.add(child)
                    work.append((child, iter(graph.get(child, []))))
                elif child in on_stack:
                    low[node] = min(low[node], index[child])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[node])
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
    return sorted(found)


def describe(component: list[str], edges: dict[str, dict[str, tuple[int, bool]]]) -> str:
    members = set(component)
    lines = [" <-> ".join(component)]
    for module in component:
        for target, (line, local) in sorted(edges[module].items()):
            if target in members and (module, target) not in ALLOWED_EDGES:
                where = "in a function" if local else "top level"
                lines.append(f"  {module} -> {target} (line {line}, {where})")
    return "\n".join(lines)


def test_the_package_has_no_import_cycle() -> None:
    modules = package_modules()
    assert not CORE - set(modules), sorted(CORE - set(modules))
    edges = import_edges(modules)
    found = cycles(edges)
    assert not found, "import cycles:\n" + "\n".join(describe(c, edges) for c in found)


def test_the_allowed_registry_edge_stays_in_a_function() -> None:
    edges = import_edges(package_modules())
    for module, target in ALLOWED_EDGES:
        assert target in edges[module], f"{module} no longer imports {target}: drop the exception"
        line, local = edges[module][target]
        assert local, f"{module} imports {target} at the top level (line {line})"


def test_a_cycle_through_a_function_local_import_is_found() -> None:
    """The check itself: a function-local import from fanout back into runner (the cycle this
    layout removed) is reported, as is one from cli/console back into cli/app."""
    modules = package_modules()
    fanout = modules["merg3r_flow.fanout"].read_text()
    console = modules["merg3r_flow.cli.console"].read_text()
    back = "\n\ndef _back() -> None:\n    from merg3r_flow.runner import run_stage  # noqa\n"
    found = cycles(import_edges(modules, {"merg3r_flow.fanout": fanout + back}))
    assert ["merg3r_flow.fanout", "merg3r_flow.runner"] in found
    relative = "\n\ndef _back() -> None:\n    from .app import build_app  # noqa\n"
    found = cycles(import_edges(modules, {"merg3r_flow.cli.console": console + relative}))
    assert any({"merg3r_flow.cli.app", "merg3r_flow.cli.console"} <= set(c) for c in found)
