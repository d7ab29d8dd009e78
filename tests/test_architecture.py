"""The layering docs/ARCHITECTURE.md states, held against the code: every import counted,
function-local ones included (a cycle dodged by a local import is still a cycle)."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# What each part of the house may import (docs/ARCHITECTURE.md, "The packages of pipeline/"):
# "root" is pipeline's top-level modules, the others its packages; stages/ sits above them all.
MAY_IMPORT = {
    "root": set(),
    "recording": {"root"},
    "cluster": {"root"},
    "tracking": {"root"},
    "learning": {"root", "tracking"},
    "evaluation": {"root", "recording", "cluster", "tracking", "learning"},
    "synth": {"root", "recording"},
    "stages": {"root", "recording", "cluster", "tracking", "learning", "evaluation", "synth"},
}


def project_modules(root: Path = REPO) -> dict[str, Path]:
    """Dotted module name -> file, for every module of pipeline/ and stages/ (a package by its __init__)."""
    found = {}
    for top in ("pipeline", "stages"):
        for path in sorted((root / top).rglob("*.py")):
            parts = list(path.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            found[".".join(parts)] = path
    return found


def imported_modules(name: str, path: Path, known: dict[str, Path]) -> set[str]:
    """The project modules `name` imports anywhere in its file (top level or inside a function)."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    named: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            named.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                module = ".".join(base + ([node.module] if node.module else []))
            else:
                module = node.module or ""
            named.add(module)
            named.update(f"{module}.{alias.name}" for alias in node.names if f"{module}.{alias.name}" in known)
    modules = set()
    for module in named:
        while module and module not in known:  # `pipeline.config.Variant` -> `pipeline.config`
            module = module.rpartition(".")[0]
        if module and module != name:
            modules.add(module)
    return modules


def import_graph(root: Path = REPO) -> dict[str, set[str]]:
    known = project_modules(root)
    return {name: imported_modules(name, path, known) for name, path in known.items()}


def part_of_house(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "stages":
        return "stages"
    return parts[1] if len(parts) > 1 and (REPO / "pipeline" / parts[1]).is_dir() else "root"


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan, iterative)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    cycles = []
    for start in sorted(graph):
        if start in index:
            continue
        work = [(start, iter(sorted(graph[start])))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            for nxt in successors:
                if nxt not in index:
                    index[nxt] = low[nxt] = len(index)
                    stack.append(nxt)
                    on_stack.add(nxt)
                    work.append((nxt, iter(sorted(graph[nxt]))))
                    break
                if nxt in on_stack:
                    low[node] = min(low[node], index[nxt])
            else:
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
                        cycles.append(sorted(component))
    return cycles


def test_no_module_imports_another_in_a_cycle():
    assert import_cycles(import_graph()) == []


def test_the_cycle_finder_finds_a_cycle_through_a_local_import(tmp_path):
    (tmp_path / "pipeline" / "synth").mkdir(parents=True)
    (tmp_path / "stages").mkdir()
    for name in ("pipeline/__init__.py", "pipeline/synth/__init__.py", "stages/__init__.py"):
        (tmp_path / name).write_text("")
    (tmp_path / "pipeline/synth/config.py").write_text("from pipeline.synth.stats import Stats\n")
    (tmp_path / "pipeline/synth/stats.py").write_text("def f():\n    from pipeline.synth import config\n")
    assert import_cycles(import_graph(tmp_path)) == [["pipeline.synth.config", "pipeline.synth.stats"]]


def test_each_part_of_the_house_imports_only_what_the_architecture_allows():
    wrong = sorted(f"{module} -> {target}" for module, targets in import_graph().items() for target in targets
                   if part_of_house(target) != part_of_house(module)
                   and part_of_house(target) not in MAY_IMPORT[part_of_house(module)])
    assert wrong == []  # pipeline -> stages among them: MAY_IMPORT lists stages for no one


def test_every_package_of_pipeline_is_in_the_stated_layering():
    packages = {p.name for p in (REPO / "pipeline").iterdir() if (p / "__init__.py").exists()}
    assert packages == set(MAY_IMPORT) - {"root", "stages"}


def test_formats_read_and_write_and_call_no_runner_and_nothing_imports_the_cli():
    """stages/formats/ is one module per on-disk artefact: it may use other formats, never a
    stage runner; the CLI sits on top, imported by no module."""
    graph = import_graph()
    upward = sorted(f"{m} -> {t}" for m, targets in graph.items() for t in targets
                    if (m.startswith("stages.formats") and not t.startswith("stages.formats")
                        and t.startswith("stages.") and t != "stages.kernels")
                    or t == "stages.cli")
    assert upward == []


def test_the_readme_is_short_and_its_contents_reach_its_sections():
    """README.md stays a newcomer's page (at most 250 lines; results live where a stage writes
    them), and every link of its contents line names one of its headings."""
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) <= 250
    anchors = {"-".join(line.lstrip("#").strip().lower().replace(",", "").split())
               for line in lines if line.startswith("## ")}
    contents = next(line for line in lines if line.startswith("**Contents:**"))
    index = " ".join(lines[lines.index(contents): lines.index(contents) + 4])
    linked = {part.split(")")[0] for part in index.split("](#")[1:]}
    assert linked and linked <= anchors, linked - anchors
