"""Test-suite settings: float64, persistent compile cache, low-latency CPU flags.

These must be applied before JAX starts its backend, hence at conftest import
(:func:`cupjax.configure`: importing cupjax itself changes no JAX setting).
"""

import os
from pathlib import Path

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_enable_concurrency_optimized_scheduler=false")
os.environ.setdefault("CUPJAX_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import pytest  # noqa: E402

import cupjax  # noqa: E402

cupjax.configure()  # float64 and the compile cache (CUPJAX_CACHE_DIR above)
jax.config.update("jax_cpu_enable_async_dispatch", False)

REPO = Path(__file__).resolve().parents[1]
HARDWARE = REPO.parent / "shared" / "data" / "paper-hardware"


@pytest.fixture(scope="session")
def hardware_dir() -> Path:
    """The paper's hardware recordings beside the repository; skip when absent."""
    if not HARDWARE.is_dir():
        pytest.skip("../shared/data/paper-hardware is not present")
    return HARDWARE


@pytest.fixture(scope="session")
def load_script():
    """``load_script("name")``: the repository's ``scripts/name.py`` imported as a module."""
    import importlib.util

    def load(name: str):
        spec = importlib.util.spec_from_file_location(name, Path(__file__).resolve().parents[1] / "scripts" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod

    return load
