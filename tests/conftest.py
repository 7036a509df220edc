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


@pytest.fixture(scope="session")
def solve_inputs():
    """``solve_inputs(seed=5, moment=10.0)``: arguments ``(K̂⁻¹, W′, mean ΓW, X̄, sx)`` of
    ``cup.conjugate_solve`` with a scaled compliance whose rotations are soft, so that Γ(X)'s
    dependence on X matters (moment: the query's torque scale, N·m)."""
    import jax.numpy as jnp
    import numpy as np

    def make(seed: int = 5, moment: float = 10.0):
        rng = np.random.default_rng(seed)
        A = rng.standard_normal((6, 6))
        Kinvh = jnp.asarray(A @ A.T / 6 + np.eye(6))
        sx = jnp.asarray([2e-3, 2e-3, 3e-3, 0.2, 0.2, 0.05])
        Xbar = jnp.asarray(rng.standard_normal(6) * np.asarray(sx) * 0.5)
        Wq = jnp.asarray(np.r_[rng.standard_normal(3) * 5.0, rng.standard_normal(3) * moment])
        Wfbar = jnp.asarray(np.r_[rng.standard_normal(3) * 5.0, rng.standard_normal(3) * 0.05])
        return Kinvh, Wq, Wfbar, Xbar, sx

    return make
