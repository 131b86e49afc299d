"""The layers hold: import-linter's contracts (pyproject.toml) pass, they name every library module,
and the project's import graph, function-local imports included, has no circle."""

from __future__ import annotations

import pkgutil
import subprocess
import sys
import tomllib
from pathlib import Path

import grimp

import cm3d_pipeline

ROOT = Path(__file__).resolve().parents[1]
UPPER_LAYERS = {"commands", "orchestration", "definitions"}  # cm3d_pipeline's modules that may import Dagster


def _contracts() -> list[dict]:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]


def test_import_linter_contracts_pass() -> None:
    """`lint-imports` in its own process: in process it reconfigures logging and disables every logger
    that already exists (its dictConfig keeps the default disable_existing_loggers), which silenced
    the warnings of later tests in the same worker."""
    code = ("import sys; from importlinter.cli import lint_imports; "
            "sys.exit(lint_imports(config_filename='pyproject.toml', no_cache=True))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-2000:]  # the report says which import broke which contract


def test_the_code_location_and_the_cli_load_without_torch() -> None:
    """torch costs ~2.5 s of the code location's 5.5 s import, paid by the daemon, the webserver's code
    server and every step process; only the stages that compute with it import it (training, the
    transformers models), so a labeling step (here its medoid, once torch's) never does. scipy.optimize
    (0.6 s) is the fusion's Hungarian matching's alone, scipy.spatial (~0.4 s) the evaluator's and the
    lane index's k-d trees'."""
    code = ("import sys, numpy, cm3d_pipeline.definitions, cm3d_pipeline.commands.cli; "
            "from cm3d_pipeline.labeling.medoid import medoid_index; "
            "medoid_index(numpy.random.default_rng(0).normal(size=(600, 3)), max_points=512); "
            "print(sorted(m for m in ('torch', 'transformers', 'scipy.optimize', 'scipy.spatial') if m in sys.modules))")
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0 and done.stdout.strip() == "[]", done.stdout[-2000:] + done.stderr[-2000:]


def test_the_library_contract_names_every_library_module() -> None:
    """A new top-level module of cm3d_pipeline is either library (listed, so checked) or an upper layer."""
    library = set(_contracts()[0]["source_modules"])
    modules = {f"cm3d_pipeline.{m.name}" for m in pkgutil.iter_modules(cm3d_pipeline.__path__) if m.name not in UPPER_LAYERS}
    assert modules == library


def _cycles(graph: grimp.ImportGraph) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan, iterative)."""
    adjacency = {m: sorted(graph.find_modules_directly_imported_by(m)) for m in sorted(graph.modules)}
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    for start in adjacency:
        if start in index:
            continue
        work = [(start, iter(adjacency[start]))]
        index[start] = low[start] = len(index)
        stack.append(start)
        on_stack.add(start)
        while work:
            node, children = work[-1]
            child = next(children, None)
            if child is None:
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
            elif child not in index:
                index[child] = low[child] = len(index)
                stack.append(child)
                on_stack.add(child)
                work.append((child, iter(adjacency[child])))
            elif child in on_stack:
                low[node] = min(low[node], index[child])
    return found


def test_the_import_graph_has_no_circle() -> None:
    """grimp reads every import, those inside functions too: none can hide a cycle."""
    graph = grimp.build_graph("cm3d_pipeline", "assets", "resources", exclude_type_checking_imports=True)
    assert _cycles(graph) == []


def test_the_cycle_finder_finds_a_cycle() -> None:
    graph = grimp.ImportGraph()
    for a, b in [("p.a", "p.b"), ("p.b", "p.c"), ("p.c", "p.a"), ("p.c", "p.d")]:
        graph.add_import(importer=a, imported=b)
    assert _cycles(graph) == [["p.a", "p.b", "p.c"]]


def test_dagsters_private_modules_are_imported_in_one_documented_place() -> None:
    """No `dagster._core` / `dagster._utils` import anywhere but tests/dagster_internals.py (which says why)."""
    import ast

    allowed = ROOT / "tests" / "dagster_internals.py"
    found = []
    for folder in ("cm3d_pipeline", "assets", "resources", "bench", "tests"):
        for path in sorted((ROOT / folder).rglob("*.py")):
            if path == allowed:
                continue
            for node in ast.walk(ast.parse(path.read_text(), str(path))):
                names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                    [node.module or ""] if isinstance(node, ast.ImportFrom) else []
                found += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.startswith("dagster._")]
    assert found == []
