"""House rules any reader can check: the core does not know its clients, comments carry no dates."""

from __future__ import annotations

import ast
import importlib
import pathlib
import re
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]


def _imports(path: pathlib.Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
    return out


def _modules(pkg: str):
    return sorted((ROOT / pkg).rglob("*.py"))


def test_the_core_never_imports_the_cec():
    # Only the command lines (a client of both) may; the core does not know its clients.
    offenders = {str(p.relative_to(ROOT)): sorted(m for m in _imports(p) if m == "cec" or m.startswith("cec."))
                 for p in _modules("gpi_jax") if "cli" not in p.parts}
    assert not {k: v for k, v in offenders.items() if v}


def test_the_packages_have_subpackages_and_the_tests_mirror_them():
    subpackages = {p.parent.name for p in (ROOT / "gpi_jax").glob("*/__init__.py")}
    assert {"problem", "dp", "io", "control", "cli"} <= subpackages
    assert subpackages | {"cec"} <= {p.name for p in (ROOT / "tests").iterdir() if p.is_dir()}


def test_no_exec_and_no_hand_written_runtimes_in_the_packages():
    banned = {"exec", "eval"}
    hits = [f"{p.relative_to(ROOT)}:{node.lineno}" for pkg in ("gpi_jax", "cec") for p in _modules(pkg)
            for node in ast.walk(ast.parse(p.read_text()))
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id in banned]
    assert not hits
    imported = {m.split(".")[0] for pkg in ("gpi_jax", "cec") for p in _modules(pkg) for m in _imports(p)}
    assert not imported & {"numba", "llvmlite", "ctypes"}


def test_help_does_not_import_jax_numba_or_casadi():
    for module in ("gpi_jax.solve", "cec.compare"):
        code = (f"import runpy, sys; sys.argv = ['x', '--help']\n"
                f"try:\n    runpy.run_module({module!r}, run_name='__main__')\nexcept SystemExit:\n    pass\n"
                "print(sorted(m for m in ('jax', 'numba', 'casadi') if m in sys.modules))")
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True)
        assert out.stdout.strip().splitlines()[-1] == "[]", (module, out.stdout[-300:])


def test_importing_the_cec_does_not_load_the_solver():
    code = "import sys, cec; print(sorted(m for m in sys.modules if m.startswith('gpi_jax')))"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, check=True).stdout
    assert "gpi_jax.dp.solver" not in out and "gpi_jax.dp.bellman" not in out, out


def test_no_dates_or_clock_times_in_the_packages():
    pattern = re.compile(r"20[0-9]{2}-[01][0-9]-|#.*[0-2][0-9]:[0-5][0-9]")
    hits = [f"{p.relative_to(ROOT)}:{i}" for pkg in ("gpi_jax", "cec") for p in _modules(pkg)
            for i, line in enumerate(p.read_text().splitlines(), 1) if pattern.search(line)]
    assert not hits


def test_modules_and_functions_stay_small():
    too_long = []
    for pkg in ("gpi_jax", "cec"):
        for path in _modules(pkg):
            name = str(path.relative_to(ROOT))
            src = path.read_text()
            if len(src.splitlines()) > 400:
                too_long.append(f"{name}: {len(src.splitlines())} lines")
            for node in ast.walk(ast.parse(src)):
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)) and \
                        node.end_lineno - node.lineno + 1 > 60:
                    too_long.append(f"{name}:{node.lineno} {node.name}: {node.end_lineno - node.lineno + 1} lines")
    assert not too_long


def test_the_package_ships_its_license_types_marker_and_console_scripts():
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert (ROOT / "LICENSE").read_text().startswith("MIT License") and 'license = { text = "MIT" }' in pyproject
    assert (ROOT / "gpi_jax" / "py.typed").exists() and 'gpi_jax = ["py.typed"]' in pyproject
    for script, target in (("gpi-solve", "gpi_jax.cli.solve:main"), ("gpi-compare", "gpi_jax.cli.compare:main")):
        assert f'{script} = "{target}"' in pyproject
        module, func = target.split(":")
        assert callable(getattr(importlib.import_module(module), func))


def _module_name(path: pathlib.Path) -> str:
    return ".".join(path.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")


def test_the_dp_core_imports_neither_io_nor_control():
    # The engine is the ground the others stand on: tables, policies and simulators import it, never the reverse.
    offenders = {_module_name(p): sorted(m for m in _imports(p) if m.startswith(("gpi_jax.io", "gpi_jax.control")))
                 for p in _modules("gpi_jax/dp")}
    assert not {k: v for k, v in offenders.items() if v}


def test_no_circle_among_the_dp_modules():
    graph = {_module_name(p): {m for m in _imports(p) if m.startswith("gpi_jax.dp.")} for p in _modules("gpi_jax/dp")}
    state: dict[str, int] = {}

    def visit(node, path):
        state[node] = 1
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                raise AssertionError(" -> ".join([*path, node, nxt]))
            if nxt in graph and not state.get(nxt):
                visit(nxt, [*path, node])
        state[node] = 2

    for node in sorted(graph):
        if not state.get(node):
            visit(node, [])


def test_no_private_name_crosses_modules():
    hits = []
    for pkg in ("gpi_jax", "cec"):
        for path in _modules(pkg):
            for node in ast.walk(ast.parse(path.read_text())):
                if isinstance(node, ast.ImportFrom) and node.module and node.module.startswith(("gpi_jax", "cec")):
                    hits += [f"{_module_name(path)}: {node.module}.{a.name}" for a in node.names
                             if a.name.startswith("_") and not a.name.startswith("__")]
    assert not hits
