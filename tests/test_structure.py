"""The package's import structure, and what its start-up loads.

* Every module imports the package's own modules at its top: no import of ``mapreview`` inside
  a function or class (so the structure is what the file headers say, and a circle fails at
  import instead of hiding).
* The layers import downwards only (the table in README's Architecture section): ``maps/``
  imports nothing of the orchestration or the review, ``sim/`` no stage above ``logs/``.
* No circle between modules.
* ``mapreview --help`` and ``mapreview info LOG`` load none of the heavy libraries (they are
  bound lazily, :mod:`mapreview.lazy`); neither does importing the orchestration or the app.
  Only the command line binds modules of the package lazily (its commands' modules).
"""

from __future__ import annotations

import ast
import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

import mapreview

PACKAGE = Path(mapreview.__file__).resolve().parent
ROOT = PACKAGE.parent
SAMPLE_LOG = ROOT / "sample_logs" / "forest_loop.mcap"

#: Folders whose function-level imports of the package's own modules are not moved yet.
#: Empty this list when they are; the test says so once a folder listed has none left.
FUNCTION_LEVEL_IMPORTS_NOT_YET_MOVED: list[str] = []

#: The one module that may bind the package's own modules lazily (``lazy_module("mapreview…")``):
#: the command line, whose commands' modules load when their command runs.
DEFERS_OWN_MODULES = ("mapreview/cli.py",)

#: Layers, lowest first: a module may import its own folder's modules and any lower layer's.
LAYERS: list[set[str]] = [
    {"errors", "atomicio", "jsonable", "assets", "geometry", "lazy", "memory", "__init__"},
    {"config", "types"},
    {"logs"},
    {"sim", "frontend"},
    {"backend"},
    {"maps", "review"},
    {"pipeline"},
    {"campaign"},
    {"batch", "web"},
    {"cli"},
]

#: Libraries that take tenths of a second to load and that no start-up path needs.
HEAVY = ("open3d", "gtsam", "distributed", "dask.distributed", "viser", "numba", "cv2", "scipy.optimize", "scipy.stats", "laspy", "matplotlib")


def _modules() -> dict[str, Path]:
    """Dotted name → file of every module of the package."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _own(node: ast.Import | ast.ImportFrom, module: str) -> list[str]:
    """The package's modules an import statement names (resolved to modules that exist)."""
    names: list[str] = []
    if isinstance(node, ast.Import):
        names = [a.name for a in node.names]
    else:
        base = node.module or ""
        if node.level:
            pkg = module.split(".")
            if MODULES[module].name != "__init__.py":
                pkg = pkg[:-1]
            pkg = pkg[: len(pkg) - node.level + 1]
            base = ".".join([*pkg, base] if base else pkg)
        # ``from a import b`` names the module a.b when there is one, else a
        names = [f"{base}.{a.name}" if f"{base}.{a.name}" in MODULES else base for a in node.names]
    return sorted({n for n in names if n == "mapreview" or n.startswith("mapreview.")})


def _imports(module: str) -> list[tuple[ast.Import | ast.ImportFrom, bool]]:
    """Every import statement of a module, with whether it sits at module level (in ``if``
    or ``try`` blocks at the top included) rather than in a function or class."""
    tree = ast.parse(MODULES[module].read_text(encoding="utf-8"))
    out: list[tuple[ast.Import | ast.ImportFrom, bool]] = []

    def walk(node: ast.AST, top: bool) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                out.append((child, top))
            inner = top and not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef, ast.Lambda))
            walk(child, inner)

    walk(tree, True)
    return out


def _layer(module: str) -> tuple[int, str]:
    """(layer, folder or file) of a module of the package."""
    part = module.split(".")[1] if module != "mapreview" else "__init__"
    for rank, names in enumerate(LAYERS):
        if part in names:
            return rank, part
    raise AssertionError(f"{module}: in no layer of LAYERS; add it where it belongs (and to README's table)")


def test_no_function_level_import_of_the_package_own_modules() -> None:
    found: dict[str, list[str]] = {}
    for module, path in MODULES.items():
        for node, top in _imports(module):
            if not top and _own(node, module):
                rel = path.relative_to(ROOT).as_posix()
                found.setdefault(rel, []).append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
    pending = {f for f in found if any(f.startswith(p) for p in FUNCTION_LEVEL_IMPORTS_NOT_YET_MOVED)}
    wrong = [line for f in sorted(set(found) - pending) for line in found[f]]
    assert not wrong, "imports of the package's own modules inside functions (move them to the top):\n" + "\n".join(wrong)
    done = [p for p in FUNCTION_LEVEL_IMPORTS_NOT_YET_MOVED if not any(f.startswith(p) for f in pending)]
    assert not done, f"{done} have no function-level imports left: empty FUNCTION_LEVEL_IMPORTS_NOT_YET_MOVED"


def test_only_the_command_line_defers_the_package_modules() -> None:
    found = []
    for path in MODULES.values():
        rel = path.relative_to(ROOT).as_posix()
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if (
                isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "lazy_module"
                and node.args and isinstance(node.args[0], ast.Constant) and str(node.args[0].value).startswith("mapreview")
                and rel not in DEFERS_OWN_MODULES
            ):
                found.append(f"{rel}:{node.lineno}: {ast.unparse(node)}")
    assert not found, "modules of the package bound lazily outside the command line (import them at the top):\n" + "\n".join(found)


def test_layers_import_downwards_only() -> None:
    """Any import (type-only ones included) of a module runs to its own folder or a lower layer."""
    upward = []
    for module in MODULES:
        rank, part = _layer(module)
        for node, _top in _imports(module):
            for target in _own(node, module):
                t_rank, t_part = _layer(target)
                if t_part != part and t_rank >= rank:
                    upward.append(f"{module} -> {target} (line {node.lineno})")
    assert not upward, "imports that run sideways or back up the layers:\n" + "\n".join(upward)


def test_maps_and_sim_import_nothing_above_them() -> None:
    """The two arrows the structure once had back up: maps -> pipeline/review, sim -> frontend."""
    above = {
        "maps": ("pipeline", "review", "web", "batch", "campaign", "cli"),
        "sim": ("frontend", "backend", "maps", "review", "pipeline", "web", "batch", "campaign", "cli"),
    }
    found = []
    for module in MODULES:
        part = module.split(".")[1] if "." in module else ""
        for node, _top in _imports(module):
            for target in _own(node, module):
                if part in above and target.split(".")[1] in above[part]:
                    found.append(f"{module} -> {target}")
    assert not found, found


def test_no_circle_between_modules() -> None:
    graph = {m: sorted({t for node, _ in _imports(m) for t in _own(node, m) if t != m}) for m in MODULES}
    state: dict[str, int] = {}
    stack: list[str] = []
    circles: list[list[str]] = []

    def visit(m: str) -> None:
        state[m] = 1
        stack.append(m)
        for t in graph[m]:
            if state.get(t) == 1:
                circles.append([*stack[stack.index(t):], t])
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in graph:
        if m not in state:
            visit(m)
    assert not circles, "circles of imports:\n" + "\n".join(" -> ".join(c) for c in circles)


def _loaded_after(code: str, tmp_path: Path) -> dict[str, object]:
    """Run ``code`` in a fresh interpreter on this checkout; it prints a JSON object."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    done = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    result: dict[str, object] = json.loads(done.stdout.strip().splitlines()[-1])
    return result


CHECK = """
import contextlib, io, json, sys
{body}
print(json.dumps({{"heavy": [m for m in {heavy!r} if m in sys.modules], "out": out}}))
"""


def test_help_loads_no_heavy_library(tmp_path: Path) -> None:
    body = """
from mapreview.cli import main
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    try:
        main(["--help"])
    except SystemExit:
        pass
out = buf.getvalue()
"""
    got = _loaded_after(CHECK.format(body=body, heavy=HEAVY), tmp_path)
    assert "usage: mapreview" in str(got["out"]) and "export" in str(got["out"])
    assert got["heavy"] == []


def test_info_loads_no_heavy_library(tmp_path: Path) -> None:
    if not SAMPLE_LOG.exists():
        pytest.skip(f"{SAMPLE_LOG} is missing (make it with `mapreview simulate --out {SAMPLE_LOG}`)")
    body = f"""
from mapreview.cli import main
buf = io.StringIO()
with contextlib.redirect_stdout(buf):
    code = main(["info", {str(SAMPLE_LOG)!r}, "--json"])
out = json.loads(buf.getvalue()) if code == 0 else code
"""
    got = _loaded_after(CHECK.format(body=body, heavy=HEAVY), tmp_path)
    assert isinstance(got["out"], dict) and got["out"], got["out"]
    assert got["heavy"] == []


def test_importing_the_orchestration_and_the_app_loads_no_heavy_library(tmp_path: Path) -> None:
    """Every module imports its own at the top; the heavy libraries wait for their first use."""
    body = """
import mapreview.batch, mapreview.pipeline, mapreview.sim, mapreview.web.app, mapreview.review.manual
import mapreview.maps.export, mapreview.frontend, mapreview.backend.solver
out = sorted(m for m in sys.modules if m.startswith("mapreview."))
"""
    got = _loaded_after(CHECK.format(body=body, heavy=HEAVY), tmp_path)
    assert "mapreview.backend.solver" in got["out"] and "mapreview.frontend.kernels" in got["out"]
    assert got["heavy"] == []


def test_a_lazy_module_is_imported_at_its_first_attribute_read(tmp_path: Path) -> None:
    body = """
from mapreview.lazy import lazy_module
tree = lazy_module("xml.dom.minidom")
before = "xml.dom.minidom" in sys.modules
doc = tree.parseString("<a><b/></a>")
out = [before, "xml.dom.minidom" in sys.modules, doc.documentElement.firstChild.tagName]
"""
    got = _loaded_after(CHECK.format(body=body, heavy=HEAVY), tmp_path)
    assert got["out"] == [False, True, "b"]


def test_kernels_are_compiled_at_their_first_call(tmp_path: Path) -> None:
    """numba loads at the first call of a kernel; the module's kernels then are numba's
    dispatchers (kernels calling kernels compile together) and agree with the Python code."""
    body = """
import numpy as np
from mapreview.frontend import kernels
before = "numba" in sys.modules
s = np.linspace(0.0, 2.0, 21)
wall = np.concatenate([np.c_[s, 0 * s], np.c_[0 * s[1:], s[1:]]])  # an L of two walls
normals = np.concatenate([np.c_[0 * s, 1 + 0 * s], np.c_[1 + 0 * s[1:], 0 * s[1:]]])
args = (wall + [0.04, -0.03], wall, normals, np.zeros(3), 0.5, 30, 1e-6, 1e-6, 1e-9)
pose, corr, rmse = kernels.icp_point_to_line(*args)
import numba
compiled = [isinstance(k, numba.core.registry.CPUDispatcher) for k in (kernels.icp_point_to_line, kernels._grid)]
reference = kernels.icp_point_to_line.py_func(*args)[0]
out = [before, "numba" in sys.modules, compiled, pose.tolist(), reference.tolist(), len(corr)]
"""
    got = _loaded_after(CHECK.format(body=body, heavy=()), tmp_path)
    before, after, compiled, pose, reference, n_corr = got["out"]  # type: ignore[misc]
    assert (before, after, compiled) == (False, True, [True, True])
    assert n_corr == 41
    assert pose == pytest.approx(reference, abs=1e-12)
    assert pose == pytest.approx([-0.04, 0.03, 0.0], abs=1e-9)  # the shift undone: x_t = x_s + t


def test_open3d_loads_its_plotly_viewer_at_first_use(tmp_path: Path) -> None:
    """After ``defer_open3d_plotly`` (the pipeline's first step), ``import open3d`` loads no Dash;
    the viewer's functions still work, and are the real ones once used."""
    body = """
from mapreview.lazy import defer_open3d_plotly
defer_open3d_plotly()
import numpy as np
import open3d as o3d
before = "dash" in sys.modules
pcd = o3d.geometry.PointCloud()
pcd.points = o3d.utility.Vector3dVector(np.random.default_rng(0).random((10, 3)))
fig = o3d.visualization.get_plotly_fig([pcd])
import open3d.visualization.draw_plotly as real
out = [before, "dash" in sys.modules, type(fig).__name__, o3d.visualization.get_plotly_fig is real.__globals__["get_plotly_fig"],
       o3d.visualization.draw_plotly.__module__]
"""
    got = _loaded_after(CHECK.format(body=body, heavy=()), tmp_path)
    assert got["out"] == [False, True, "Figure", True, "open3d.visualization.draw_plotly"]
