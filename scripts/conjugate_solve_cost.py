"""Cost of the cup model per query: ``jax.jit(model.local_fit)`` on one wrench at a time.

The shipped ``data/analytic_cup_dataset`` (10⁴ samples, k = 20), conjugate coordinates (and physical
with ``--coords physical``; K from the deformation-space neighbours with ``--stiffness-from
deformation``, docs/cup_model.md "Where K comes from"); 64 query wrenches drawn from the dataset and perturbed by 5 %
(seed 5), cycled.  Prints one JSON line: XLA CPU kernels per call (profiler trace,
``cupjax.benchmarks.controller.count_kernels``) and the median / fastest / p90 call (ms).
Uses only the public API, so it also runs against another checkout's package.
``--against OLD/cupjax/core/cup.py`` loads another version of the cup module beside this one
(it must import only modules this checkout has) and times both in one process, call by call
alternating, so that both see the same load:

    taskset -c 1 python scripts/conjugate_solve_cost.py --against OLD/cupjax/core/cup.py
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.benchmarks.controller import count_kernels
from cupjax.core.cup import CupDataset, LocalLinearCup
from cupjax.io.datasets import read_dataset
from cupjax.paths import shipped_analytic_dataset


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--calls", type=int, default=15000, help="timed calls")
    ap.add_argument("--coords", choices=("conjugate", "physical"), default="conjugate")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default="wrench",
                    help="where K comes from (LocalLinearCup.fit's stiffness_from)")
    ap.add_argument("--against", default=None, help="another cup.py to time beside this one")
    a = ap.parse_args()
    cupjax.configure()
    ds = read_dataset(shipped_analytic_dataset())
    classes = {os.path.dirname(os.path.dirname(cupjax.__file__)): (LocalLinearCup, CupDataset)}
    if a.against:
        spec = importlib.util.spec_from_file_location("cup_against", a.against)
        mod = importlib.util.module_from_spec(spec)
        sys.modules["cup_against"] = mod
        spec.loader.exec_module(mod)
        classes[os.path.abspath(a.against)] = (mod.LocalLinearCup, mod.CupDataset)
    rng = np.random.default_rng(5)
    W = np.asarray(ds.W)[rng.integers(0, ds.n, 64)] * (1 + 0.05 * rng.standard_normal((64, 6)))
    runs = {}
    for name, (cls, dcls) in classes.items():
        extra = {} if a.stiffness_from == "wrench" else {"stiffness_from": a.stiffness_from}
        model = cls.fit(dcls(ds.X, ds.W), k=20, coords=a.coords, **extra)
        args = [(model, jnp.asarray(w)) for w in W]
        f = jax.jit(lambda m, w: m.local_fit(w))
        runs[name] = (f, args, count_kernels(f, args, reps=20).get("kernels_per_call"))
        for x in args:
            jax.block_until_ready(f(*x))
    ts = {name: np.empty(a.calls) for name in runs}
    for i in range(a.calls):
        for name, (f, args, _) in runs.items():
            x = args[i % len(args)]
            t0 = time.perf_counter()
            jax.block_until_ready(f(*x))
            ts[name][i] = (time.perf_counter() - t0) * 1e3
    for name, (_, _, kernels) in runs.items():
        t = ts[name]
        print(json.dumps({"cup": name, "coords": a.coords, "stiffness_from": a.stiffness_from, "kernels": kernels, "median_ms": round(float(np.median(t)), 4),
                          "min_ms": round(float(t.min()), 4), "p90_ms": round(float(np.percentile(t, 90)), 4),
                          "load_avg_1min": round(os.getloadavg()[0], 2)}))


if __name__ == "__main__":
    main()
