"""The package's import rules (docs/architecture.md), read off the source with `ast`: a
stage that reaches for the trainer, the evaluation or the CLI fails here, not at a user's."""

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "scopecli"
STAGES = ("sources", "detectors", "policies", "tracking", "writers")
ABOVE_STAGES = ("cli", "batch", "cluster", "evaluate", "training")


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imports(path: Path) -> set[str]:
    """Every module this file imports, at the top or inside a function."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            found.add(node.module)
            found |= {f"{node.module}.{a.name}" for a in node.names}  # `from scopecli import batch`
    return found


MODULES = {module_name(p): imports(p) for p in PACKAGE.rglob("*.py")}


def ours(names: set[str]) -> set[str]:
    return {n for n in names if n in MODULES}


def part(module: str) -> str:
    """The subpackage (or top-level module) a module belongs to: scopecli.policies.floor -> policies."""
    return module.split(".")[1] if module != "scopecli" else ""


def test_the_modules_are_found():
    assert {"scopecli.cli", "scopecli.core.detections", "scopecli.writers.mot", "scopecli.training.train_policy"} <= set(MODULES)


@pytest.mark.parametrize("heavy", ["torch", "gymnasium"])
def test_only_training_imports_the_training_libraries(heavy):
    users = {m for m, names in MODULES.items() if any(n == heavy or n.startswith(heavy + ".") for n in names)}
    assert users and all(part(m) == "training" for m in users), sorted(users)


@pytest.mark.slow
def test_ray_is_imported_only_by_the_cluster_executor_and_only_when_it_runs():
    import subprocess
    import sys

    users = {m for m, names in MODULES.items() if any(n == "ray" or n.startswith("ray.") for n in names)}
    assert users == {"scopecli.cluster"}
    loaded = subprocess.run([sys.executable, "-c", "import sys, scopecli.cli; print('ray' in sys.modules)"],
                            capture_output=True, text=True, check=True)
    assert loaded.stdout.strip() == "False"  # `scope detect` without --workers or --ray never loads it


def test_core_imports_nothing_of_the_package_but_itself():
    for module, names in MODULES.items():
        if part(module) == "core":
            assert all(part(n) == "core" for n in ours(names) - {"scopecli"}), (module, sorted(ours(names)))


def test_no_stage_imports_the_cli_batch_evaluation_or_training():
    for module, names in MODULES.items():
        if part(module) in STAGES:
            bad = {n for n in ours(names) if part(n) in ABOVE_STAGES}
            assert not bad, (module, sorted(bad))


def test_no_import_cycles_between_modules_or_subpackages():
    def cycle(graph: dict[str, set[str]]) -> list[str] | None:
        state: dict[str, int] = {}

        def visit(node: str, path: list[str]) -> list[str] | None:
            state[node] = 1
            for nxt in sorted(graph.get(node, ())):
                if state.get(nxt) == 1:
                    return path + [nxt]
                if nxt not in state and (found := visit(nxt, path + [nxt])):
                    return found
            state[node] = 2
            return None

        return next((c for n in sorted(graph) if n not in state and (c := visit(n, [n]))), None)

    modules = {m: ours(names) - {m, "scopecli"} for m, names in MODULES.items()}
    assert cycle(modules) is None
    parts: dict[str, set[str]] = {}
    for m, names in modules.items():
        parts.setdefault(part(m), set()).update(part(n) for n in names if part(n) != part(m))
    assert cycle(parts) is None


def test_every_subpackage_ships_in_the_wheel():
    import tomllib

    listed = set(tomllib.loads((PACKAGE.parent / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {module_name(p) for p in PACKAGE.rglob("__init__.py")}
    assert found <= listed, sorted(found - listed)
