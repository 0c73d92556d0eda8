"""How modules depend on each other: the one-way flow, and ``__all__`` as the import surface.

Building blocks (the hand, props, observables, physics defaults, the writer,
the reflex law, the action wrappers) sit below the stages that use them (data,
synthesis, transfer, tasks, agents, analysis) and never import them, even
indirectly; a helper both need lives in the lower one.
"""

import ast
import importlib.util
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

BUILDING_BLOCKS = (
    "grab_suite.entities",
    "grab_suite.observables",
    "grab_suite.geometry",
    "grab_suite.physics_defaults",
    "grab_suite.fileio",
    "grab_suite.reflex_law",
    "grab_suite.wrappers",
)
STAGES = (
    "grab_suite.data",
    "grab_suite.synthesis",
    "grab_suite.transfer",
    "grab_suite.tasks",
    "grab_suite.agents",
    "grab_suite.analysis",
    "grab_suite.batched",
)


ROOT = Path(__file__).resolve().parents[1]


def _shown(path: Path) -> str:
    return str(path.relative_to(ROOT)) if path.is_relative_to(ROOT) else str(path)


def _is_stage(module: str) -> bool:
    return any(module == stage or module.startswith(stage + ".") for stage in STAGES)


def _sources(module: str) -> list[tuple[Path, str]]:
    """(file, package its relative imports start from) of every source file of ``module``."""
    spec = importlib.util.find_spec(module)
    assert spec is not None and spec.origin is not None, f"building block {module} not found"
    if not spec.submodule_search_locations:
        return [(Path(spec.origin), module.rpartition(".")[0])]
    folder = Path(spec.origin).parent
    return [
        (path, ".".join([module, *path.relative_to(folder).parts[:-1]]))
        for path in sorted(folder.rglob("*.py"))
    ]


def _imports(path: Path, package: str) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in ``path``, function-level ones included."""
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            parts = package.split(".")
            base = parts[: len(parts) - node.level + 1] if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            # ``from grab_suite import agents`` names the stage in the alias.
            found += [(node.lineno, module)]
            found += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
    return found


@pytest.mark.parametrize("block", BUILDING_BLOCKS)
def test_building_block_sources_import_no_stage(block):
    offending = [
        f"{_shown(path)}:{line} imports {module}"
        for path, package in _sources(block)
        for line, module in _imports(path, package)
        if _is_stage(module)
    ]
    assert not offending, (
        f"{block} is a building block and must not import a stage ({', '.join(STAGES)}): "
        f"{'; '.join(offending)}. Move what both need into the lower module."
    )


@pytest.mark.parametrize("block", BUILDING_BLOCKS)
def test_importing_a_building_block_loads_no_stage(block):
    # A fresh interpreter: the stages this test session already imported do not count.
    code = (
        "import importlib, json, sys; "
        f"importlib.import_module({block!r}); "
        "print(json.dumps(sorted(sys.modules)))"
    )
    result = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=False, timeout=120
    )
    assert result.returncode == 0, f"importing {block} failed:\n{result.stderr}"
    loaded = [m for m in json.loads(result.stdout.splitlines()[-1]) if _is_stage(m)]
    assert not loaded, (
        f"importing {block} loads the stage modules {loaded}; a building block must not "
        "depend on a stage, even indirectly. Move what both need into the lower module."
    )


def _public_modules() -> tuple[str, ...]:
    """Every public module of the package (private ``_x`` modules excluded)."""
    import grab_suite

    names = ["grab_suite"]
    for info in pkgutil.walk_packages(grab_suite.__path__, "grab_suite."):
        if not any(part.startswith("_") for part in info.name.split(".")):
            names.append(info.name)
    return tuple(names)


# Modules whose ``__all__`` must list every name the rest of the project imports from them.
EXPORTING = _public_modules()


def _project_imports() -> list[tuple[str, int, str, str]]:
    """(file, line, module, name) of every ``from grab_suite... import name`` in the project."""
    found = []
    for folder in ("grab_suite", "tasks", "tests", "benchmarks"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                if isinstance(node, ast.ImportFrom) and not node.level and node.module:
                    found += [
                        (_shown(path), node.lineno, node.module, alias.name) for alias in node.names
                    ]
    return found


def _is_submodule(module: str, name: str) -> bool:
    """Whether ``module.name`` is a submodule (a plain module has none)."""
    if not hasattr(importlib.import_module(module), "__path__"):
        return False
    return importlib.util.find_spec(f"{module}.{name}") is not None


@pytest.mark.parametrize("module", EXPORTING)
def test_all_lists_what_the_project_imports(module):
    exported = getattr(importlib.import_module(module), "__all__", None)
    assert exported is not None, f"{module} has no __all__; list its public names in one"
    missing = [
        f"{path}:{line} imports {name}"
        for path, line, source, name in _project_imports()
        if source == module
        and name not in exported
        and not name.startswith("_")  # private on purpose
        and not _is_submodule(module, name)
    ]
    assert not missing, f"{module}.__all__ is {exported}; add the names: {'; '.join(missing)}"
    # A package's __all__ may name its submodules, which it imports on demand.
    undefined = [
        n
        for n in exported
        if not hasattr(importlib.import_module(module), n) and not _is_submodule(module, n)
    ]
    assert not undefined, f"{module}.__all__ names {undefined}, which it does not define"
