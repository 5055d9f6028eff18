"""The package stands alone, as the wheel ships it (``pip wheel
clients/python``, ``make dist``): every module of ``ccqd_client`` imports
from the package and its declared dependencies only, never from the clone
(``tests/``, ``examples/``, ``schemas/``), and pyproject.toml ships every
module and the README it names."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import REPO

ROOT = REPO / "clients" / "python"
PACKAGE = ROOT / "ccqd_client"

LOADED = """
import importlib, pkgutil, sys
sys.path.insert(0, sys.argv[1])
import ccqd_client
for m in pkgutil.iter_modules(ccqd_client.__path__):
    importlib.import_module("ccqd_client." + m.name)
for m in list(sys.modules.values()):
    f = getattr(m, "__file__", None)
    if f:
        print(m.__name__, f)
"""


def test_every_module_imports_from_the_package_and_its_dependencies_only(tmp_path):
    """A copy of the package alone, outside the clone, imports in an isolated
    interpreter (as from a wheel) and loads no file of the clone."""
    shutil.copytree(PACKAGE, tmp_path / "ccqd_client", ignore=shutil.ignore_patterns("__pycache__"))
    r = subprocess.run([sys.executable, "-I", "-c", LOADED, str(tmp_path)], cwd=tmp_path,
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    loaded = dict(line.split(" ", 1) for line in r.stdout.splitlines())
    ours = {n: Path(f) for n, f in loaded.items() if n == "ccqd_client" or n.startswith("ccqd_client.")}
    assert {f"ccqd_client.{p.stem}" for p in PACKAGE.glob("*.py") if p.stem != "__init__"} <= set(ours)
    assert all(tmp_path in f.parents for f in ours.values()), ours
    venv = Path(sys.prefix).resolve()
    clone = [f for f in map(lambda f: Path(f).resolve(), loaded.values())
             if REPO in f.parents and venv not in f.parents]
    assert not clone, f"the package loads files of the clone: {clone}"


def test_pyproject_ships_every_module_and_its_readme():
    tomllib = pytest.importorskip("tomllib")
    meta = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = meta["tool"]["setuptools"]["packages"]
    found = sorted(str(p.parent.relative_to(ROOT)).replace("/", ".") for p in PACKAGE.rglob("__init__.py"))
    assert packages == found, "every package directory is listed (setuptools ships only those)"
    readme = meta["project"]["readme"]
    assert (ROOT / readme).is_file() and ROOT in (ROOT / readme).resolve().parents
    assert meta["project"]["license"] == "MIT OR Apache-2.0"
