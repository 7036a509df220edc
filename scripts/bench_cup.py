"""Throughput of the batched local cup fit (kNN + Chen–McInroy SPD fit + X from W) on CPU.

A 10⁴-sample dataset (the paper's calibration data resampled with noise when it is
present beside the repository, else a synthetic cup-like set — the timing does not
depend on the values), k = 20, one jitted ``model.local_fit`` call per batch; reports
queries/s and the per-call latency (median, p99) for batch sizes 1, 64, 1024.

    python scripts/bench_cup.py                 # table
    python scripts/bench_cup.py --json          # JSON
    python scripts/bench_cup.py --n 10000 --k 20 --batches 1 64 1024 --seconds 2
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import jax
import numpy as np

from cupjax import CupDataset, LocalLinearCup
from cupjax.config import configure, low_latency_cpu
from cupjax.io.datasets import read_paper_json
from cupjax.paths import paper_hardware

low_latency_cpu()  # before the first computation (importing cupjax starts no backend)

PAPER = paper_hardware("calibration", "cup_calibration.json")


def dataset(n: int, seed: int = 0) -> tuple[CupDataset, str]:
    rng = np.random.default_rng(seed)
    if PAPER.exists():
        base = read_paper_json(PAPER)
        i = rng.integers(0, base.n, n)
        X = np.asarray(base.X)[i] + rng.normal(size=(n, 6)) * np.asarray(base.X).std(0) * 0.05
        W = np.asarray(base.W)[i] + rng.normal(size=(n, 6)) * np.asarray(base.W).std(0) * 0.05
        return CupDataset(X, W), "paper calibration data resampled with 5% noise"
    X = np.c_[rng.normal(size=(n, 3)) * 0.004, rng.normal(size=(n, 3)) * 0.2]
    X[:, 2] -= 0.012
    W = np.c_[X[:, :3] * 800.0, X[:, 3:] * 0.05] + rng.normal(size=(n, 6)) * np.r_[0.2, 0.2, 0.2, 0.002, 0.002, 0.002]
    return CupDataset(X, W), "synthetic linear cup with noise"


def bench(model: LocalLinearCup, W: np.ndarray, batch: int, seconds: float) -> dict:
    f = jax.jit(lambda m, w: m.local_fit(w))
    rng = np.random.default_rng(batch)
    queries = [jax.device_put(W[rng.integers(0, len(W), batch)]) for _ in range(8)]
    t0 = time.perf_counter()
    jax.block_until_ready(f(model, queries[0]))
    compile_s = time.perf_counter() - t0
    times = []
    t_end = time.perf_counter() + seconds
    i = 0
    while time.perf_counter() < t_end or len(times) < 5:
        q = queries[i % len(queries)]
        t = time.perf_counter()
        jax.block_until_ready(f(model, q))
        times.append(time.perf_counter() - t)
        i += 1
    times = np.asarray(times)
    return {"batch": batch, "calls": int(len(times)), "queries_per_s": float(batch * len(times) / times.sum()),
            "latency_median_ms": float(np.median(times) * 1e3), "latency_p99_ms": float(np.percentile(times, 99) * 1e3),
            "compile_s": compile_s}


def main(argv: list[str] | None = None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=10_000, help="dataset size (samples)")
    ap.add_argument("--k", type=int, default=20, help="neighbours (count)")
    ap.add_argument("--batches", type=int, nargs="+", default=[1, 64, 1024], help="batch sizes (queries per call)")
    ap.add_argument("--seconds", type=float, default=2.0, help="timing duration per batch size (s)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(argv)
    ds, what = dataset(a.n)
    model = LocalLinearCup.fit(ds, k=a.k)
    rows = [bench(model, np.asarray(ds.W), b, a.seconds) for b in a.batches]
    out = {"n": a.n, "k": a.k, "data": what, "device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
           "cpu_count": os.cpu_count(), "machine": platform.processor() or platform.machine(),
           "jax": jax.__version__, "rows": rows}
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"local_fit throughput: N = {a.n} samples ({what}), k = {a.k}, {out['backend']} ({out['cpu_count']} cores)")
    print(f"{'batch':>6s} {'queries/s':>12s} {'median ms/call':>15s} {'p99 ms/call':>12s} {'calls':>7s}")
    for r in rows:
        print(f"{r['batch']:6d} {r['queries_per_s']:12.0f} {r['latency_median_ms']:15.3f} {r['latency_p99_ms']:12.3f} {r['calls']:7d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
