"""The layering rule of ``docs/architecture.md``, checked on the source (ast) and in fresh
interpreters: the core imports no shell and no file format, no shell imports the command
line, and importing cupjax (or the MJX plant) changes no global state."""

from __future__ import annotations

import ast
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PKG = REPO / "cupjax"
SHELLS = ("cupjax.sim", "cupjax.hw", "cupjax.experiments", "cupjax.io", "cupjax.cli", "cupjax.benchmarks")


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path) -> set[str]:
    """Every module a file imports, anywhere in it (top level, functions, TYPE_CHECKING blocks)."""
    mod = _module_name(path)
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out: set[str] = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                name = f"{base}.{node.module}" if node.module else base
            else:
                name = node.module or ""
            out.add(name)
            out.update(f"{name}.{a.name}" for a in node.names)  # `from cupjax import sim`
    return out


MODULES = {_module_name(p): _imports(p) for p in sorted(PKG.rglob("*.py"))}


def _in(name: str, prefixes) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


def test_the_import_graph_was_read():
    assert "cupjax.core.controller" in MODULES and "cupjax.core.qp" in MODULES
    assert "cupjax.core.qp" in MODULES["cupjax.core.controller"]  # the parser sees real imports


def test_core_imports_no_shell_and_no_io():
    bad = {m: sorted(i for i in imps if _in(i, SHELLS)) for m, imps in MODULES.items() if _in(m, ("cupjax.core",))}
    assert not {m: v for m, v in bad.items() if v}, bad


def test_types_paths_and_config_sit_below_every_shell():
    for m in ("cupjax.types", "cupjax.paths", "cupjax.config"):
        assert not [i for i in MODULES[m] if _in(i, SHELLS)], (m, MODULES[m])


def test_no_shell_imports_the_cli():
    bad = {m: sorted(i for i in imps if _in(i, ("cupjax.cli",)))
           for m, imps in MODULES.items() if not _in(m, ("cupjax.cli",)) and m not in ("cupjax.__main__",)}
    assert not {m: v for m, v in bad.items() if v}, bad


def test_sim_does_not_import_hw_or_experiments():
    """The simulated plant implements the shared types (``cupjax.types``); it does not know the
    drivers, the loop or the experiments built on it."""
    bad = {m: sorted(i for i in imps if _in(i, ("cupjax.hw", "cupjax.experiments")))
           for m, imps in MODULES.items() if _in(m, ("cupjax.sim",))}
    assert not {m: v for m, v in bad.items() if v}, bad


def test_hw_does_not_import_experiments():
    bad = {m: sorted(i for i in imps if _in(i, ("cupjax.experiments",)))
           for m, imps in MODULES.items() if _in(m, ("cupjax.hw",))}
    assert not {m: v for m, v in bad.items() if v}, bad


def _fresh(code: str) -> str:
    env = dict(os.environ, PYTHONPATH=str(REPO), JAX_PLATFORMS="cpu")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=REPO, timeout=300)
    assert out.returncode == 0, out.stderr[-3000:]
    return out.stdout.strip().splitlines()[-1]


_CONFIG_SNAPSHOT = """
import json, jax
snap = lambda: {k: repr(v) for k, v in jax.config.values.items()}  # every JAX option
before = snap()
import cupjax, cupjax.sim, cupjax.experiments.rollout, cupjax.hw.testing
from jax._src import xla_bridge
print(json.dumps({"before": before, "after": snap(), "backend_started": bool(xla_bridge._backends)}))
"""


def test_import_cupjax_changes_no_jax_config():
    res = json.loads(_fresh(_CONFIG_SNAPSHOT))
    assert "jax_enable_x64" in res["before"] and res["before"] == res["after"]
    assert not res["backend_started"]  # XLA_FLAGS set after import still take effect


def test_configure_enables_float64():
    code = "import jax, cupjax; cupjax.configure(cache_dir=''); print(jax.config.jax_enable_x64)"
    assert _fresh(code) == "True"


_SOLVER_SNAPSHOT = """
import json
from mujoco.mjx._src import solver
snap = lambda: {k: id(v) for k, v in vars(solver).items()}
before = snap()
import cupjax.sim.mjx_plant as M
after = snap()
inside = {}
with M.differentiable_solver():
    inside = snap()
print(json.dumps({"same": before == after, "patched_inside": before != inside, "restored": snap() == before}))
"""


def test_importing_the_mjx_plant_patches_nothing():
    res = json.loads(_fresh(_SOLVER_SNAPSHOT))
    assert res == {"same": True, "patched_inside": True, "restored": True}


@pytest.mark.skipif(shutil.which("ruff") is None and not (Path(sys.executable).parent / "ruff").exists(),
                    reason="ruff is not installed")
def test_ruff_check_is_clean():
    ruff = shutil.which("ruff") or str(Path(sys.executable).parent / "ruff")
    out = subprocess.run([ruff, "check", "--no-cache", "."], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-2000:]
