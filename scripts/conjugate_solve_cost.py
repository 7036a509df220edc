"""Cost of the cup model per query: ``jax.jit(model.local_fit)`` on one wrench at a time.

The shipped ``data/cup_dataset`` (10⁴ samples, k = 20), conjugate coordinates (and physical
with ``--coords physical``); 64 query wrenches drawn from the dataset and perturbed by 5 %
(seed 5), cycled.  Prints one JSON line: XLA CPU kernels per call (profiler trace,
``cupjax.benchmarks.controller.count_kernels``) and the median / fastest / p90 call (ms).
Uses only the public API, so it also runs against another checkout's package; to compare
two trees, alternate them in one session, pinned to one core:

    for i in 1 2 3 4; do for t in OLD_TREE .; do
      PYTHONPATH=$t taskset -c 1 python scripts/conjugate_solve_cost.py; done; done
"""

from __future__ import annotations

import argparse
import json
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.benchmarks.controller import count_kernels
from cupjax.core.cup import LocalLinearCup
from cupjax.io.datasets import read_dataset
from cupjax.paths import shipped_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=15000, help="timed calls")
    ap.add_argument("--coords", choices=("conjugate", "physical"), default="conjugate")
    a = ap.parse_args()
    cupjax.configure()
    ds = read_dataset(shipped_dataset())
    model = LocalLinearCup.fit(ds, k=20, coords=a.coords)
    rng = np.random.default_rng(5)
    W = np.asarray(ds.W)[rng.integers(0, ds.n, 64)] * (1 + 0.05 * rng.standard_normal((64, 6)))
    args = [(model, jnp.asarray(w)) for w in W]
    f = jax.jit(lambda m, w: m.local_fit(w))
    kernels = count_kernels(f, args, reps=20).get("kernels_per_call")
    for x in args:
        jax.block_until_ready(f(*x))
    ts = np.empty(a.calls)
    for i in range(a.calls):
        x = args[i % len(args)]
        t0 = time.perf_counter()
        jax.block_until_ready(f(*x))
        ts[i] = time.perf_counter() - t0
    ts *= 1e3
    print(json.dumps({"package": os.path.dirname(os.path.dirname(cupjax.__file__)), "coords": a.coords,
                      "kernels": kernels, "median_ms": round(float(np.median(ts)), 4),
                      "min_ms": round(float(ts.min()), 4), "p90_ms": round(float(np.percentile(ts, 90)), 4),
                      "load_avg_1min": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
