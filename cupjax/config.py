"""JAX settings cupjax relies on, applied only when asked: ``import cupjax`` changes nothing.

:func:`configure` is called by the command line (:func:`cupjax.cli.main`) and the test suite
(``tests/conftest.py``); library users call it themselves, before their first computation:

* float64 (``jax_enable_x64``): the QPs are poorly scaled in float32 (N vs N·m vs m vs rad)
  and BoxOSQP needs thousands of iterations there.  ``CUPJAX_X64=0`` keeps JAX's float32
  default (the library then runs in float32 with looser tolerances; the entry points that
  need float64 refuse with :func:`require_x64`'s message).
* A persistent compilation cache under ``~/.cache/cupjax/jax`` (or ``$CUPJAX_CACHE_DIR``) so
  that CI and repeated command-line runs do not pay for XLA compilation twice;
  ``CUPJAX_CACHE_DIR=""`` (or ``cache_dir=""``) disables it.

:func:`low_latency_cpu` (no async dispatch, the non-concurrent scheduler) is separate because
``XLA_FLAGS`` must be set before the backend starts and is the caller's choice.

:data:`QUICK_COMPILE_CPU` and :data:`QUICKEST_COMPILE_CPU` are per-program choices, not
process settings: XLA options for one ``jax.jit`` (``compiler_options=``), which the MJX
episodes take as ``make_episode(..., compiler_options=QUICK_COMPILE_CPU)``.
"""

from __future__ import annotations

import os
import types
from pathlib import Path

import jax

__all__ = ["configure", "low_latency_cpu", "require_x64", "default_cache_dir", "QUICK_COMPILE_CPU",
           "QUICKEST_COMPILE_CPU"]

#: XLA options (``jax.jit(..., compiler_options=...)``) that shorten the CPU compilation of the
#: large MJX closed loops: XLA's MLIR fusion emitters off (``xla_cpu_use_fusion_emitters``), so
#: fusions are emitted by the classic LLVM IR emitters.  On the 2-core x86_64 VM the vmapped
#: closed loop of ``examples/04_vmap_sweep.py`` (6 scenarios) compiled in 56 s instead of 104 s
#: and its batch ran in 0.13 s instead of 0.30 s (wall, load average 4–5); the episodes agree
#: with XLA's defaults to MJX's solver tolerance (``tests/test_rollout.py``).  Applies to the
#: programs it is passed to only; other backends ignore it.
QUICK_COMPILE_CPU = types.MappingProxyType({"xla_cpu_use_fusion_emitters": False})
#: :data:`QUICK_COMPILE_CPU` and LLVM's optimisation off (``xla_backend_optimization_level`` 0):
#: for programs run a few times, where compiling is all the cost (the examples).  On the same
#: VM that closed loop compiled in 36 s instead of 96 s with :data:`QUICK_COMPILE_CPU` and its
#: batch ran in 0.5 s instead of 0.2 s (wall, load average 4–7; ``examples/README.md``).
QUICKEST_COMPILE_CPU = types.MappingProxyType({**QUICK_COMPILE_CPU, "xla_backend_optimization_level": 0})


def default_cache_dir() -> str:
    """``$CUPJAX_CACHE_DIR`` if set (empty: no cache), else ``~/.cache/cupjax/jax``."""
    return os.environ.get("CUPJAX_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "cupjax", "jax"))


def configure(*, x64: bool | None = None, cache_dir: str | Path | None = None) -> None:
    """Apply cupjax's JAX settings to this process.

    x64: enable float64 (default: on unless the environment sets ``CUPJAX_X64=0``).
    cache_dir: persistent compilation cache directory (default :func:`default_cache_dir`;
        ``""`` disables it).  A directory that cannot be created leaves the cache off.
    """
    if x64 is None:
        x64 = os.environ.get("CUPJAX_X64", "1") != "0"
    if x64:
        jax.config.update("jax_enable_x64", True)
    cache = default_cache_dir() if cache_dir is None else str(cache_dir)
    if cache:
        try:
            os.makedirs(cache, exist_ok=True)
            jax.config.update("jax_compilation_cache_dir", cache)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
            jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
        except Exception:  # a read-only home must not break the command line
            pass


def require_x64(what: str) -> None:
    """RuntimeError unless float64 is on: ``what`` (e.g. ``"cupjax tilt"``) needs it."""
    if not jax.config.read("jax_enable_x64"):
        raise RuntimeError(f"{what} needs float64: call cupjax.configure() (or jax.config.update('jax_enable_x64', True)) "
                           "before the first computation; CUPJAX_X64=0 turns it off")


def low_latency_cpu() -> None:
    """Settings that cut small-kernel latency 2–8× on few-core CPUs.

    Call before the first JAX computation.  ``XLA_FLAGS`` only takes effect if
    the CPU backend has not started yet.
    """
    flag = "--xla_cpu_enable_concurrency_optimized_scheduler=false"
    if flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " " + flag).strip()
    try:
        jax.config.update("jax_cpu_enable_async_dispatch", False)
    except Exception:
        pass
