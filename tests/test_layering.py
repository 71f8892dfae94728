"""Layering: the maths packages (pipeline.geometry, pipeline.model) stay pure.

They import neither the renderers / USD (pxr, mitsuba, drjit) nor the packages built on top of
them (assets, usd, stages, cohort, render, io). Checked statically with ``ast`` on every module,
imports inside functions, classes and ``if`` blocks included, relative imports resolved.
"""

from __future__ import annotations

import ast
from pathlib import Path

PIPELINE = Path(__file__).resolve().parents[1] / "pipeline"
MATHS_PACKAGES = ("geometry", "model")
FORBIDDEN = (
    "pxr", "mitsuba", "drjit",
    "pipeline.assets", "pipeline.usd", "pipeline.stages", "pipeline.cohort", "pipeline.render", "pipeline.io",
)
_DYNAMIC_IMPORTERS = {"import_module", "__import__"}


def _is_forbidden(module: str) -> bool:
    return any(module == bad or module.startswith(bad + ".") for bad in FORBIDDEN)


def _resolve(package: str, level: int, module: str | None) -> str:
    """The absolute module of ``from <level dots><module> import ...`` inside ``package``."""
    if level == 0:
        return module or ""
    parts = package.split(".")
    base = parts[: len(parts) - (level - 1)] if level - 1 < len(parts) else []
    return ".".join(base + ([module] if module else []))


def imported_modules(source: str, package: str, filename: str = "<string>") -> list[tuple[int, str]]:
    """(line, absolute module) for every import anywhere in ``source``, a module of ``package``.

    ``from a import b`` yields both ``a`` and ``a.b`` (b may be a submodule); string-literal calls
    of ``importlib.import_module`` / ``__import__`` count as imports too.
    """
    found = []
    for node in ast.walk(ast.parse(source, filename)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(package, node.level, node.module)
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{alias.name}" if base else alias.name)
                      for alias in node.names if alias.name != "*"]
        elif isinstance(node, ast.Call) and node.args:
            func = node.func
            name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
            arg = node.args[0]
            if name in _DYNAMIC_IMPORTERS and isinstance(arg, ast.Constant) and isinstance(arg.value, str):
                found.append((node.lineno, arg.value))
    return found


def forbidden_imports(source: str, package: str, filename: str = "<string>") -> list[str]:
    """``filename:line imports module`` for each forbidden import in ``source``."""
    hits = {}
    for line, module in imported_modules(source, package, filename):
        if _is_forbidden(module):
            hits.setdefault(line, module)  # one report per line: the shortest (first) offending name
    return [f"{filename}:{line} imports {module}" for line, module in sorted(hits.items())]


def maths_modules() -> list[Path]:
    return sorted(p for pkg in MATHS_PACKAGES for p in (PIPELINE / pkg).rglob("*.py"))


def _package_of(path: Path) -> str:
    """The package a module's relative imports resolve against (its folder, also for __init__)."""
    return ".".join(path.relative_to(PIPELINE.parent).parent.parts)


def test_maths_packages_import_no_io_usd_render_or_cohort():
    files = maths_modules()
    names = {p.relative_to(PIPELINE).as_posix() for p in files}
    assert {"geometry/mesh.py", "geometry/resample.py", "model/pca.py", "model/synthesis.py"} <= names
    offences = []
    for path in files:
        rel = path.relative_to(PIPELINE.parent).as_posix()
        offences += forbidden_imports(path.read_text(encoding="utf-8"), _package_of(path), rel)
    assert not offences, "maths packages import forbidden modules:\n" + "\n".join(offences)


def test_generator_modules_left_the_maths_packages():
    for old in ("geometry/rangefinder.py", "model/cohort.py", "model/hm08_head.py"):
        assert not (PIPELINE / old).exists(), f"pipeline/{old} belongs in pipeline/cohort/"


def test_checker_reports_violations_with_file_and_line():
    source = (
        "import numpy as np\n"
        "from pipeline.geometry.mesh import TexturedMesh\n"
        "\n"
        "def render(mesh):\n"
        "    from pxr import Usd\n"
        "    import mitsuba as mi\n"
        "    return Usd, mi\n"
        "\n"
        "class Scanner:\n"
        "    def scan(self):\n"
        "        from pipeline.cohort.rangefinder import scan_mesh\n"
        "        from ..io import ply\n"
        "        from pipeline import usd\n"
        "        import importlib\n"
        "        return importlib.import_module('drjit')\n"
    )
    hits = forbidden_imports(source, "pipeline.geometry", "pipeline/geometry/bad.py")
    assert hits == [
        "pipeline/geometry/bad.py:5 imports pxr",
        "pipeline/geometry/bad.py:6 imports mitsuba",
        "pipeline/geometry/bad.py:11 imports pipeline.cohort.rangefinder",
        "pipeline/geometry/bad.py:12 imports pipeline.io",
        "pipeline/geometry/bad.py:13 imports pipeline.usd",
        "pipeline/geometry/bad.py:15 imports drjit",
    ]


def test_checker_allows_lookalikes_and_the_maths_packages():
    source = (
        "import pxrlike\n"
        "from pipeline.iolike import x\n"
        "from pipeline.geometry import mesh\n"
        "from .layout import GridLayout\n"
        "from ..model import pca\n"
        "from pipeline.errors import InputError\n"
    )
    assert forbidden_imports(source, "pipeline.geometry", "ok.py") == []


def test_tests_mirror_the_package():
    """Every test folder is named after a pipeline subpackage (tests/ mirrors pipeline/)."""
    tests = Path(__file__).resolve().parent
    folders = sorted(d.name for d in tests.iterdir() if d.is_dir() and (d / "__init__.py").exists())
    assert folders, "no test folders found"
    assert [f for f in folders if not (PIPELINE / f / "__init__.py").is_file()] == []
