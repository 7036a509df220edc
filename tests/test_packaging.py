"""Packaging: the wheel carries the shipped data and every module, and the one resolver
(:mod:`cupjax.paths`) finds the data in a checkout and in an installed wheel."""

from __future__ import annotations

import shutil
import subprocess
import sys
import tomllib
import zipfile
from pathlib import Path

import pytest

import cupjax
from cupjax import paths

REPO = Path(__file__).resolve().parents[1]


def test_resolver_finds_the_shipped_data_in_the_checkout():
    assert paths.data_dir() == REPO / "data"
    assert paths.shipped_dataset() == REPO / "data" / "cup_dataset"
    assert (paths.shipped_dataset() / "cupjax.json").is_file()


def test_resolver_prefers_the_installed_copy(tmp_path, monkeypatch):
    # an installed wheel: the package directory holds _data/ (setuptools maps data/ there)
    pkg = tmp_path / "site" / "cupjax"
    (pkg / "_data" / "cup_dataset").mkdir(parents=True)
    monkeypatch.setattr(paths, "_PACKAGE_DIR", pkg)
    assert paths.data_dir() == pkg / "_data"
    assert paths.shipped_dataset() == pkg / "_data" / "cup_dataset"


def test_dependencies_are_pinned_consistently():
    meta = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    deps = {d.split(">")[0].split("=")[0].split("<")[0].strip(): d for d in meta["dependencies"]}
    for unused in ("qpax", "jaxlie"):
        assert unused not in deps, f"{unused} is a dependency but no package module imports it"
    rng = lambda d: d[len(d.split(">")[0].split("=")[0].split("<")[0]):]  # noqa: E731
    assert rng(deps["mujoco"]) == rng(deps["mujoco-mjx"]), "mujoco and mujoco-mjx must share one version range"


def _can_build_locally() -> bool:
    try:
        import setuptools
        import wheel  # noqa: F401
    except ImportError:
        return False
    return int(setuptools.__version__.split(".")[0]) >= 68


@pytest.mark.slow
def test_wheel_holds_the_data_and_every_module(tmp_path):
    """Build the wheel from a copy of the sources (no build artefacts left in the checkout)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        if (REPO / name).exists():
            shutil.copy2(REPO / name, src / name)
    ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
    shutil.copytree(REPO / "cupjax", src / "cupjax", ignore=ignore)
    shutil.copytree(REPO / "data", src / "data", ignore=ignore)
    out = tmp_path / "wheel"
    # without build isolation when this environment can build (the test extra installs setuptools
    # and wheel: no index needed), else pip's isolated build (fetches them)
    local = _can_build_locally()
    cmd = [sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q", "-w", str(out)]
    p = subprocess.run(cmd + (["--no-build-isolation", "--no-index"] if local else []), capture_output=True,
                       text=True, timeout=900)
    assert p.returncode == 0, p.stderr
    (whl,) = out.glob("cupjax-*.whl")
    names = set(zipfile.ZipFile(whl).namelist())
    for f in (REPO / "data").rglob("*"):
        if f.is_file():
            rel = f.relative_to(REPO / "data").as_posix()
            assert f"cupjax/_data/{rel}" in names, f"the wheel lacks data/{rel}"
    for f in (REPO / "cupjax").rglob("*.py"):
        rel = f.relative_to(REPO).as_posix()
        assert rel in names, f"the wheel lacks {rel} (a package missing from pyproject's list?)"
    assert "cupjax/py.typed" in names or not (REPO / "cupjax" / "py.typed").exists()
    assert cupjax.__version__ in whl.name
