"""The layer contract of fa_cli, checked on its import graph.

Every module of fa_cli is in one layer; a module imports modules of its own layer or of lower
ones, never of a higher one, and no set of modules imports itself round in a cycle. The graph
is every ``import`` in the source, at a module's top and inside its functions alike (a cycle
hidden in a function fails here too); only imports under ``if TYPE_CHECKING:`` are left out,
since they never run. ``from fa_cli.pkg import name`` is an import of ``fa_cli.pkg.name`` when
that is a module, else of ``fa_cli.pkg``.

An import inside a function is allowed only where it keeps a heavy library out of a command
that does not use it (torch, SB3 and gymnasium out of ``fa plan`` and ``fa status``, which stay
torch-free; matplotlib out of everything but the report): each such import is listed in
:data:`FUNCTION_IMPORTS` with its one-line reason. ``fa_cli/__init__.py`` (the library) imports
inside its functions throughout: Python imports it before any submodule, so what it imported at
the top every ``fa`` command would pay for.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "fa_cli"

# Bottom first. A module belongs to the layer of the longest prefix that names it (a package
# prefix covers its submodules; "fa_cli" itself is only the library, fa_cli/__init__.py).
LAYERS: list[tuple[str, tuple[str, ...]]] = [
    ("errors, states, shown text, lease holders, progress callbacks: import nothing of fa", ("fa_cli.errors", "fa_cli.states", "fa_cli.untrusted", "fa_cli.holders", "fa_cli.stages")),
    ("the architectures' registry (torch-free)", ("fa_cli.architectures",)),
    ("env presets: hyperparameters and plan-time rates", ("fa_cli.presets",)),
    ("configuration: every default and limit", ("fa_cli.config",)),
    ("metric rows, the host", ("fa_cli.records", "fa_cli.host")),
    ("the database's tables", ("fa_cli.db.models",)),
    ("the schema's migrations", ("fa_cli.db.migrations",)),
    ("opening a database, backups", ("fa_cli.db",)),
    ("envs and networks", ("fa_cli.envs", "fa_cli.nets")),
    ("planning: specs, filters, estimates", ("fa_cli.planning",)),
    ("checkpoints", ("fa_cli.checkpoints",)),
    ("the migrations' scripts (Alembic loads them by path)", ("fa_cli.db.migrations.versions",)),
    ("attempts", ("fa_cli.attempts",)),
    ("the queue, and the thread that renews a lease", ("fa_cli.queue", "fa_cli.leases")),
    ("training one job", ("fa_cli.training",)),
    ("figures", ("fa_cli.plots",)),
    ("watching a queue", ("fa_cli.watch",)),
    ("workers", ("fa_cli.workers",)),
    ("the report", ("fa_cli.report",)),
    ("the library", ("fa_cli",)),
    ("the command line", ("fa_cli.cli",)),
]

# (importer, imported) -> why the import waits for the function that needs it.
FUNCTION_IMPORTS: dict[tuple[str, str], str] = {
    ("fa_cli.checkpoints.format", "fa_cli.envs"): "gymnasium only when a checkpoint is packed (the queue stores blobs torch-free)",
    ("fa_cli.planning.preflight", "fa_cli.envs"): "gymnasium only for the trial build, never in `fa plan --dry-run`",
    ("fa_cli.planning.preflight", "fa_cli.nets.registry"): "torch only for the trial build of each policy (`fa plan` without --dry-run)",
    ("fa_cli.planning.spec", "fa_cli.envs"): "gymnasium only where a spec names an env to check, not for `fa status`' imports",
    ("fa_cli.workers.loop", "fa_cli.training.run"): "torch in the worker process only: fa work's parent never imports it",
    ("fa_cli.cli.app", "fa_cli.watch.render"): "torch and SB3 only for `fa render-policy`",
    ("fa_cli.cli.app", "fa_cli.watch.tensorboard"): "the TensorBoard writer only for `fa tensorboard`",
    ("fa_cli.cli.display", "fa_cli.report.tables"): "matplotlib and scipy only for `fa report`'s summary",
    ("fa_cli.cli.app", "fa_cli.report.tables"): "matplotlib and scipy only for `fa report`",
    ("fa_cli.cli.app", "fa_cli.report.resolve"): "matplotlib and scipy only for `fa plan --resolve`",
    ("fa_cli.workers.loop", "fa_cli.training.group_run"): "torch in the worker process only, for a job of the grouped engine",
}
LIBRARY = "fa_cli"  # imports inside every function (module docstring)


def _modules() -> dict[str, Path]:
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        found[".".join(parts)] = path
    return found


MODULES = _modules()


def _type_checking(node: ast.AST) -> bool:
    return isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test)


def _imports(name: str, path: Path) -> list[tuple[str, int, bool]]:
    """(imported fa module, line, inside a function) for every import of ``name`` that runs."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, int, bool]] = []

    def visit(node: ast.AST, in_function: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if _type_checking(child):
                continue
            inner = in_function or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda))
            targets: list[str] = []
            if isinstance(child, ast.Import):
                targets = [alias.name for alias in child.names]
            elif isinstance(child, ast.ImportFrom):
                base = child.module or ""
                if child.level:
                    up = package.split(".")[: len(package.split(".")) - child.level + 1]
                    base = ".".join(up + ([child.module] if child.module else []))
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in child.names]
            for target in targets:
                while target and target not in MODULES:
                    target = target.rpartition(".")[0]
                if target and target != name:
                    found.append((target, child.lineno, in_function))
            visit(child, inner)

    visit(ast.parse(path.read_text()), False)
    return found


GRAPH = {name: _imports(name, path) for name, path in MODULES.items()}


def layer_of(module: str) -> int:
    best, best_len = None, -1
    for index, (_, prefixes) in enumerate(LAYERS):
        for prefix in prefixes:
            matches = module == prefix if prefix == LIBRARY else module == prefix or module.startswith(prefix + ".")
            if matches and len(prefix) > best_len:
                best, best_len = index, len(prefix)
    assert best is not None, f"{module} is in no layer of tests/test_layers.py: add it to LAYERS"
    return best


def _cycles() -> list[set[str]]:
    """Tarjan's strongly connected components of more than one module."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[set[str]] = []

    def connect(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in {t for t, _, _ in GRAPH[v]}:
            if w not in index:
                connect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.add(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(component)

    for module in sorted(GRAPH):
        if module not in index:
            connect(module)
    return found


def test_every_module_is_in_a_layer() -> None:
    for module in MODULES:
        layer_of(module)


def test_no_cycle() -> None:
    assert _cycles() == []


def test_no_import_of_a_higher_layer() -> None:
    upward = [
        f"{module}:{line} imports {target} ({LAYERS[layer_of(target)][0]}, above {LAYERS[layer_of(module)][0]})"
        for module, imports in GRAPH.items()
        for target, line, _ in imports
        if layer_of(target) > layer_of(module)
    ]
    assert upward == []


def test_imports_inside_functions_only_where_listed() -> None:
    unlisted = sorted(
        f"{module}:{line} imports {target} inside a function"
        for module, imports in GRAPH.items()
        if module != LIBRARY
        for target, line, in_function in imports
        if in_function and (module, target) not in FUNCTION_IMPORTS
    )
    assert unlisted == [], "import these at the top, or list them in FUNCTION_IMPORTS with a reason"


def test_every_listed_function_import_is_still_there() -> None:
    present = {(m, t) for m, imports in GRAPH.items() for t, _, in_function in imports if in_function}
    assert sorted(set(FUNCTION_IMPORTS) - present) == []


@pytest.mark.parametrize("module", sorted(MODULES))
def test_no_module_over_600_lines(module: str) -> None:
    lines = len(MODULES[module].read_text().splitlines())
    assert lines <= 600 or module in LONG_MODULES, f"{module}: {lines} lines"


# Justified exceptions to the 600-line and 60-line limits (docs/layout.md lists them).
LONG_MODULES: dict[str, str] = {}
LONG_FUNCTIONS: dict[str, str] = {
    "fa_cli.db.migrations.versions.0001_initial.upgrade": "a revision's schema, one create per table: it is history, never edited",
    "fa_cli.db.migrations.versions.0002_columns_attempts_episodes.upgrade": "a revision's schema change, as it shipped: history",
    "fa_cli.training.grouped.train": "the grouped engine's PPO update, step for step beside SB3's PPO.train that it mirrors",
    "fa_cli.db.engine._check_sqlite_file": "one check per way a SQLite file can be unusable, in the order they are tried",
}


def _functions() -> list[tuple[str, int]]:
    found = []
    for module, path in MODULES.items():
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                found.append((f"{module}.{node.name}", node.end_lineno - node.lineno + 1))
    return found


def test_no_function_over_60_lines() -> None:
    long = sorted(f"{name}: {n} lines" for name, n in _functions() if n > 60 and name not in LONG_FUNCTIONS)
    assert long == []
