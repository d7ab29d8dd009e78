"""dvc.yaml's deps cover the code each stage's command runs, so a code change reruns it.

The closure of a command: the CLI module's top-level imports, the imports inside the
command's function, then every project module those reach, transitively (imports anywhere
in a module count, function-level ones included). A package `__init__.py` that holds only
a docstring runs no code and is not required.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("pipeline", "stages")


def _module_file(module: str) -> Path | None:
    parts = module.split(".")
    if parts[0] not in PACKAGES:
        return None
    base = REPO.joinpath(*parts)
    if base.with_suffix(".py").exists():
        return base.with_suffix(".py")
    if (base / "__init__.py").exists():
        return base / "__init__.py"
    return None


def _imports(nodes: list[ast.AST]) -> set[str]:
    """Module names imported anywhere inside `nodes`; `from a import b` gives `a` and `a.b`."""
    found: set[str] = set()
    for root in nodes:
        for node in ast.walk(root):
            if isinstance(node, ast.Import):
                found |= {alias.name for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                found.add(node.module)
                found |= {f"{node.module}.{alias.name}" for alias in node.names}
    return found


def _parents(module: str) -> list[str]:
    parts = module.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts))]


def closure(start: set[str]) -> set[Path]:
    seen: set[str] = set()
    files: set[Path] = set()
    todo = [m for m in start]
    while todo:
        module = todo.pop()
        if module in seen:
            continue
        seen.add(module)
        path = _module_file(module)
        if path is None:
            continue
        files.add(path)
        todo += _parents(module)
        todo += sorted(_imports([ast.parse(path.read_text())]))
    return files


def _only_docstring(path: Path) -> bool:
    body = ast.parse(path.read_text()).body
    return all(isinstance(n, ast.Expr) and isinstance(n.value, ast.Constant) for n in body)


def command_closure(command: str) -> set[Path]:
    tree = ast.parse((REPO / "stages" / "cli.py").read_text())
    top = [n for n in tree.body if isinstance(n, ast.Import | ast.ImportFrom)]
    functions = [n for n in tree.body if isinstance(n, ast.FunctionDef)]
    (func,) = [f for f in functions if f.name == command.replace("-", "_")]
    helpers = [f for f in functions if f.name.startswith("_")]  # _run, _fail, _print: every command runs them
    files = closure(_imports([*top, func, *helpers])) | {REPO / "stages" / "cli.py"}
    return {p for p in files if not (p.name == "__init__.py" and _only_docstring(p))}


def _stages() -> dict[str, dict]:
    return yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]


def _covered(path: Path, deps: list[str]) -> bool:
    rel = path.relative_to(REPO)
    return any(rel == Path(d) or Path(d) in rel.parents for d in deps)


@pytest.mark.parametrize("stage", sorted(_stages()))
def test_stage_deps_cover_the_import_closure_of_its_command(stage):
    spec = _stages()[stage]
    body = spec.get("do", spec)
    command = body["cmd"].split()[1]  # `mmaud-pipe <command> ...`
    deps = [d for d in body["deps"] if not d.startswith("data/")]
    missing = sorted(str(p.relative_to(REPO)) for p in command_closure(command) if not _covered(p, deps))
    assert not missing, f"dvc.yaml stage {stage} runs code it does not depend on: {missing}"


def test_the_closure_follows_function_level_imports():
    files = {str(p.relative_to(REPO)) for p in command_closure("score")}
    assert {"stages/score.py", "pipeline/evaluation/classical.py", "pipeline/learning/model.py",
            "stages/formats/shards.py"} <= files
    assert "stages/extract.py" not in files  # another command's code is not score's
