"""The layout keeps the rules the README states, checked by walking every module's imports.

* No service imports another: a module of ``services/{sim,planner,style,viz}`` imports only
  its own package, ``services.common`` and libraries — never another of the four, nor the
  offline tools (``eval``, ``bench``, ``report``), nor the launcher (``launch``), which may import them all.
* ``services.common`` imports no other ``services`` package.
* Only ``service.py`` files and the bus modules of ``common`` know zenoh (and the bus
  benchmark, whose baseline is plain zenoh with no project code on the path).
* No import circles among ``services`` modules (``TYPE_CHECKING`` imports included).
* No file in ``services/`` is over :data:`MAX_LINES` lines, no function over
  :data:`MAX_FUNCTION_LINES`.

Imports and functions are read with :mod:`ast` (nothing is imported), so a lazy import inside a
function counts like one at the top of the module.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SERVICES = ROOT / "services"
SERVICE_PACKAGES = ("sim", "planner", "style", "viz")
TOOL_PACKAGES = ("eval", "bench", "launch", "report")
MAX_LINES = 450
#: a function's lines, from its ``def`` to its last line (decorators excluded)
MAX_FUNCTION_LINES = 80
#: the modules of services/common that know zenoh (the transport lives behind them); the
#: codec (services/common/bus/codec.py) and the process lifecycle do not
COMMON_ZENOH = ("services/common/bus/config.py", "services/common/bus/endpoints.py",
                "services/common/bus/liveliness.py", "services/common/bus/queryable.py",
                "services/common/bus/session.py")
#: other modules allowed to import zenoh, each with its reason
ZENOH_ALSO = {
    "services/bench/bus.py": "its baseline is a plain zenoh session, no project code on the path",
}


def _modules() -> list[Path]:
    return sorted(SERVICES.rglob("*.py"))


def _imports(path: Path, source: str | None = None) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in ``path`` (or in ``source``, read as if
    it were ``path``); ``from a import b`` also yields ``a.b`` so that ``from services import
    eval`` is seen as ``services.eval``."""
    package = path.relative_to(ROOT).with_suffix("").parts[:-1]
    source = path.read_text() if source is None else source
    out: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source, str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = list(package[: len(package) - node.level + 1]) if node.level else []
            module = ".".join(base + ([node.module] if node.module else []))
            out.append((node.lineno, module))
            out += [(node.lineno, f"{module}.{alias.name}") for alias in node.names]
    return out


def _package(path: Path) -> str | None:
    """``sim`` for services/sim/adapter.py; None for modules directly under services/."""
    parts = path.relative_to(SERVICES).parts
    return parts[0] if len(parts) > 1 else None


def _where(path: Path, line: int) -> str:
    return f"{path.relative_to(ROOT)}:{line}"


def test_no_service_imports_another_or_the_tools() -> None:
    bad = []
    for path in _modules():
        own = _package(path)
        if own not in SERVICE_PACKAGES:
            continue
        for line, name in _imports(path):
            parts = name.split(".")
            if parts[0] != "services" or len(parts) < 2:
                continue
            if parts[1] != own and parts[1] in SERVICE_PACKAGES + TOOL_PACKAGES + ("cli",):
                bad.append(f"{_where(path, line)} imports {name}")
    assert not bad, "a service imports another service or a tool:\n" + "\n".join(sorted(set(bad)))


def test_common_imports_no_service() -> None:
    bad = [
        f"{_where(path, line)} imports {name}"
        for path in _modules() if _package(path) == "common"
        for line, name in _imports(path)
        if name.startswith("services.") and name.split(".")[1] != "common"
    ]
    assert not bad, "services/common imports a service:\n" + "\n".join(sorted(set(bad)))


def test_only_service_modules_and_the_bus_know_zenoh() -> None:
    bad = []
    for path in _modules():
        where = path.relative_to(ROOT).as_posix()
        if path.name == "service.py" or where in COMMON_ZENOH or where in ZENOH_ALSO:
            continue
        for line, name in _imports(path):
            if name.split(".")[0] == "zenoh":
                bad.append(f"{_where(path, line)} imports {name}")
    assert not bad, "zenoh outside service.py and the bus modules:\n" + "\n".join(sorted(set(bad)))


def test_no_module_over_the_size_limit() -> None:
    sizes = {path: len(path.read_text().splitlines()) for path in _modules()}
    big = [f"{p.relative_to(ROOT)}: {n} lines" for p, n in sorted(sizes.items()) if n > MAX_LINES]
    assert not big, f"files over {MAX_LINES} lines (split them by role):\n" + "\n".join(big)


@pytest.mark.parametrize("source, expected", [
    ("from services.sim import adapter\n", "services.sim.adapter"),
    ("from ..eval.report import table\n", "services.eval.report"),
    ("from . import scorer\n", "services.planner.scorer"),
    ("import services.viz.segments as s\n", "services.viz.segments"),
])
def test_the_walk_sees_each_form_of_import(source: str, expected: str) -> None:
    probe = SERVICES / "planner" / "probe.py"  # not on disk: the source is given
    assert expected in {name for _, name in _imports(probe, source)}


#: modules besides the commands' own (services.cli.COMMANDS) that may import argparse, each
#: with its reason: flags several commands share, or a process entry point of its own
ARGPARSE_ALSO = {
    "services/cli.py": "the entry point: the table of commands",
    "services/common/bus/config.py": "the bus flags every service takes (add_bus_arguments)",
    "services/common/bus/lifecycle.py": "a service's process from those flags (run_service)",
    "services/common/cpu.py": "the CPU-budget flags every service takes",
    "services/common/executors.py": "--executor and --ray-address of the commands that spread work",
    "services/planner/sampling_args.py": "the diffusion sampling flags of eval, open-loop and planner",
    "services/bench/bus.py": "its receiver process's own entry point (python -m services.bench.bus --receiver)",
}


def test_argparse_only_in_the_command_line_modules() -> None:
    """Below the command line, options travel typed (dataclasses, plain arguments), never as an
    argparse Namespace: only the modules that make a command's parser import argparse."""
    from services.cli import COMMANDS, Group

    entries = [e for entry in COMMANDS.values() for e in (entry.commands.values() if isinstance(entry, Group) else [entry])]
    allowed = {e.module.replace(".", "/") + ".py" for e in entries} | set(ARGPARSE_ALSO)
    assert all((ROOT / path).is_file() for path in allowed), "a module named here is gone"
    bad = [
        f"{_where(path, line)} imports {name}"
        for path in _modules() if path.relative_to(ROOT).as_posix() not in allowed
        for line, name in _imports(path)
        if name.split(".")[0] == "argparse"
    ]
    assert not bad, "argparse outside the command-line modules:\n" + "\n".join(sorted(set(bad)))


def _module_name(path: Path) -> str:
    """``services.common.bus`` for services/common/bus/__init__.py, else the dotted path."""
    parts = path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _import_graph() -> dict[str, set[str]]:
    """Each ``services`` module and the ``services`` modules it imports (the longest dotted prefix of
    an imported name that is a module: ``from services.planner.scorer import score`` is an edge to
    ``services.planner.scorer``). Imports under ``TYPE_CHECKING`` and inside functions count."""
    paths = {_module_name(path): path for path in _modules()}
    graph: dict[str, set[str]] = {}
    for name, path in paths.items():
        edges = set()
        for _, imported in _imports(path):
            parts = imported.split(".")
            target = next((".".join(parts[:k]) for k in range(len(parts), 0, -1)
                           if ".".join(parts[:k]) in paths), None)
            if target is not None and target != name:
                edges.add(target)
        graph[name] = edges
    return graph


def _circles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The import circles of ``graph``: each strongly connected set of two or more modules, sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    found: list[list[str]] = []

    def visit(node: str) -> None:  # Tarjan's algorithm
        index[node] = low[node] = len(index)
        stack.append(node)
        for other in sorted(graph.get(node, ())):
            if other not in index:
                visit(other)
                low[node] = min(low[node], low[other])
            elif other in stack:
                low[node] = min(low[node], index[other])
        if low[node] == index[node]:
            members = []
            while True:
                member = stack.pop()
                members.append(member)
                if member == node:
                    break
            if len(members) > 1:
                found.append(sorted(members))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return sorted(found)


@pytest.mark.parametrize("graph, expected", [
    ({"a": {"b"}, "b": {"a"}, "c": {"a"}}, [["a", "b"]]),
    ({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}, [["a", "b", "c"]]),
    ({"a": {"b"}, "b": {"c"}, "c": set()}, []),
])
def test_the_circle_finder_sees_circles(graph: dict[str, set[str]], expected: list[list[str]]) -> None:
    assert _circles(graph) == expected


def test_no_import_circles_among_services_modules() -> None:
    graph = _import_graph()
    circles = [
        " <-> ".join(members) + ": " + "; ".join(
            f"{a} imports {', '.join(sorted(graph[a] & set(members)))}" for a in members)
        for members in _circles(graph)
    ]
    assert not circles, "import circles among services/ modules (move the shared part out):\n" + "\n".join(circles)


def _long_functions(path: Path, source: str | None = None) -> list[str]:
    """``path:line name: N lines`` for each function of ``path`` (or of ``source``) over
    :data:`MAX_FUNCTION_LINES`, counted from its ``def`` to its last line, decorators excluded."""
    source = path.read_text() if source is None else source
    return [
        f"{path.relative_to(ROOT)}:{node.lineno} {node.name}: {node.end_lineno - node.lineno + 1} lines"
        for node in ast.walk(ast.parse(source, str(path)))
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
        and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES
    ]


def test_the_function_count_starts_at_def_and_ends_at_the_last_line() -> None:
    probe = SERVICES / "planner" / "probe.py"  # not on disk: the source is given
    body = "    x = 1\n" * (MAX_FUNCTION_LINES - 1)
    assert not _long_functions(probe, "@decorator\n@another\ndef f():\n" + body)
    assert _long_functions(probe, "def f():\n" + body + "    return x\n") == [
        f"services/planner/probe.py:1 f: {MAX_FUNCTION_LINES + 1} lines"]
    method = "class C:\n    async def g(self):\n" + "        x = 1\n" * MAX_FUNCTION_LINES
    assert _long_functions(probe, method) == [f"services/planner/probe.py:2 g: {MAX_FUNCTION_LINES + 1} lines"]


def test_no_function_over_the_size_limit() -> None:
    long = [entry for path in _modules() for entry in _long_functions(path)]
    assert not long, f"functions over {MAX_FUNCTION_LINES} lines (name their steps):\n" + "\n".join(long)
