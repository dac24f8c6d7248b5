"""The package declares what it imports and ships what its metadata promises."""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import sys
import tomllib
from pathlib import Path

import nlosjax

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "nlosjax"


def _requirement_names() -> set[str]:
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = list(meta["dependencies"])
    for group in meta.get("optional-dependencies", {}).values():
        reqs += group
    names = set()
    for r in reqs:
        m = re.match(r"([A-Za-z0-9_.\-]+)(?:\[([^\]]+)\])?", r)
        names.add(_norm(m.group(1)))
        for extra in (m.group(2) or "").split(","):
            names |= _extra_requirements(m.group(1), extra.strip())
    return names


def _extra_requirements(dist: str, extra: str) -> set[str]:
    """Distributions that ``dist[extra]`` brings (as its installed metadata lists them)."""
    if not extra:
        return set()
    try:
        lines = md.requires(dist) or []
    except md.PackageNotFoundError:
        return set()
    return {_norm(re.match(r"[A-Za-z0-9_.\-]+", line).group(0)) for line in lines
            if re.search(rf"extra\s*==\s*['\"]{re.escape(extra)}['\"]", line)}


def _norm(name: str) -> str:
    return re.sub(r"[-_.]+", "-", name).lower()


def _imported_top_level() -> dict[str, str]:
    """Top-level third-party modules imported anywhere in the package -> first file."""
    found: dict[str, str] = {}
    for f in sorted(PKG.rglob("*.py")):
        for node in ast.walk(ast.parse(f.read_text(), str(f))):
            names = []
            if isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names = [node.module]
            for n in names:
                top = n.split(".")[0]
                if top != "nlosjax" and top not in sys.stdlib_module_names:
                    found.setdefault(top, str(f.relative_to(ROOT)))
    return found


def test_every_imported_package_is_declared():
    dists = md.packages_distributions()
    declared = _requirement_names()
    missing = {}
    for mod, where in _imported_top_level().items():
        candidates = {_norm(d) for d in dists.get(mod, [mod])}
        if not candidates & declared:
            missing[mod] = where
    assert not missing, f"imported but not declared in pyproject.toml: {missing}"


def test_the_declaration_check_can_fail():
    # a module that no requirement provides is reported (guards the check above)
    dists = md.packages_distributions()
    assert not ({_norm(d) for d in dists.get("surely_not_a_module", ["surely-not"])}
                & _requirement_names())


def test_typed_marker_license_and_version():
    assert (PKG / "py.typed").is_file()
    assert (ROOT / "LICENSE").read_text().startswith("MIT License")
    assert md.version("nlosjax") == nlosjax.__version__


def test_public_submodules_load_on_first_access():
    # `import nlosjax as nj; nj.kernels.sampled_kernel` works in a fresh process, as
    # SciPy's submodules do; a JAX-free edge stays JAX-free; unknown names still raise
    import subprocess

    code = ("import sys, nlosjax as nj; nj.device; assert 'jax' not in sys.modules; "
            "assert callable(nj.kernels.sampled_kernel) and callable(nj.tuning.autofocus); "
            "assert 'kernels' in dir(nj)\n"
            "try:\n    nj.no_such_module\nexcept AttributeError:\n    pass\n"
            "else:\n    raise SystemExit('no AttributeError')")
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
