"""The fitted cup law against the kNN forward reference on a random and on blocked held-out splits.

``cup_calibration.json`` stores its 1357 pairs in collection order: the calibration runs one
after another (small, large and no bending; torsion only in the first ~180 pairs; within a
run p_z stepped, lag-1 autocorrelation of p_z 0.84 along the file), with a torque reading
that drifts from run to run.  A random held-out split then leaves, for almost every held-out
pair, training pairs from the same run and the same few seconds: a local regression such as
the kNN reference (``cupjax.sim.cup_fitted.knn_forward``, k = 20) is then partly judged on
temporal neighbours.  Blocked splits remove that: ``--blocks 0`` holds out ``--folds``
contiguous fifths of the file in turn (whole runs: also a test of extrapolation to an
unseen run); ``--blocks L`` cuts the file into blocks of L pairs and fold f holds out the
blocks ≡ f (mod folds) (every run stays in training, the held-out pairs' temporal
neighbours do not).  A fold whose training part has a constant X axis (torsion, when the
first fifth is held out) is skipped and named.

Printed per axis fx fy fz tx ty tz: the held-out relative RMS ``RMS(pred − real)/std(real)``
and the Pearson correlation, pooled over each split's folds (out-of-fold predictions), of

* the kNN reference on every split;
* on the random split (``cup_fitted.holdout_split``, the split ``plant-cup fit`` uses): the
  law checkpoints ``--models`` (default the shipped ``data/plant_cup``), each fitted on it;
* on each blocked split: the law refitted on each fold's training part (``cup_fitted.fit``,
  ``--law-steps`` steps, the same seed, no inner hold-out), predicted with that part's
  fitted torque bias; 0 skips it.  One 3000-step refit takes 2 to 4 min on the shared
  2-core VM, so the default (two blocked splits, 9 refits) takes about half an hour.

It also prints the lag-1 autocorrelation of X and W along the file (≈ 0 for a shuffled file).

    python scripts/law_vs_knn_split.py [--data FILE] [--folds 5] [--blocks 0 68] [--law-steps 3000]
                                       [--models DIR ...] [--json]

Forces N, torques N·m; X in m, rad (``cupjax.io.datasets.read_paper_json``).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT = HERE.parent.parent / "shared" / "data" / "paper-hardware" / "calibration" / "cup_calibration.json"
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")


def blocked_folds(n: int, folds: int, block: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """``folds`` (train, test) index pairs of a blocked split of ``range(n)``.

    ``block`` = 0: each test part is one contiguous block (sizes differing by at most one).
    ``block`` > 0: the file is cut into contiguous blocks of ``block`` pairs (the last may be
    shorter) and fold f holds out the blocks ``b ≡ f (mod folds)``.  Either way the test
    parts are disjoint and cover every index; each train part is the rest."""
    n, folds, block = int(n), int(folds), int(block)
    if folds < 2 or folds > n:
        raise ValueError(f"--folds {folds}: must be between 2 and the number of pairs ({n})")
    if block < 0 or block * folds > n:
        raise ValueError(f"--block {block}: must be ≥ 0 (pairs) and at most n/folds = {n // folds}")
    idx = np.arange(n)
    if block == 0:
        lab = np.searchsorted(np.linspace(0, n, folds + 1).round().astype(int)[1:], idx, side="right")
    else:
        lab = (idx // block) % folds
    return [(idx[lab != f], idx[lab == f]) for f in range(folds)]


def degenerate_axes(X: np.ndarray) -> list[int]:
    """Columns of X (m, rad) without spread (std ≤ ``cup_fitted.NO_SPREAD``): the law's σ_X does
    not exist there and the kNN reference (``knn_forward``, unit scale on such an axis) never saw
    the axis move, so a fold training on such data is skipped."""
    from cupjax.sim.cup_fitted import NO_SPREAD

    return [int(i) for i in np.where(np.asarray(X, float).std(0) <= NO_SPREAD)[0]]


def random_folds(n: int, holdout: float, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """One (train, test) pair: ``cupjax.sim.cup_fitted.holdout_split`` (the fit's own split)."""
    from cupjax.sim.cup_fitted import holdout_split

    return [holdout_split(n, holdout, seed)]


def lag1_autocorr(A: np.ndarray) -> list[float]:
    """Lag-1 autocorrelation of each column along the rows (–): ≈ 0 for a shuffled file."""
    A = np.asarray(A, float) - np.mean(A, 0)
    return [float(A[1:, i] @ A[:-1, i] / (A[:, i] @ A[:, i])) for i in range(A.shape[1])]


def out_of_fold(X, W, folds, predict) -> tuple[np.ndarray, np.ndarray]:
    """(test indices, predictions) over all folds: ``predict(train, test) -> (len(test), 6)``."""
    te = np.concatenate([t for _, t in folds])
    Wp = np.concatenate([predict(tr, t) for tr, t in folds])
    return te, Wp


def law_wrench(P, X, bias) -> np.ndarray:
    """The recorded wrench the law predicts at deformations X (N, 6): its tip wrench
    (``cup_fitted.predict_tip_wrench``) plus the recording's torque bias (6,) (N, N·m)."""
    import jax
    import jax.numpy as jnp

    from cupjax.sim import cup_fitted as cf

    return np.asarray(jax.jit(cf.predict_tip_wrench)(P, jnp.asarray(X))) + np.asarray(bias)


def law_predictor(X, W, steps: int, seed: int, progress=None):
    """``predict(train, test)``: the law refitted on the training pairs only (no inner
    hold-out), then evaluated at the test X with the training part's torque bias."""
    from cupjax.sim import cup_fitted as cf

    def predict(tr, te):
        res = cf.fit(X[tr], W[tr], seed=seed, holdout=0.0, steps=steps, progress=progress)
        return law_wrench(res.params, X[te], res.bias)

    return predict


def _table(rows) -> str:
    out = [f"{'':44s}" + "".join(f"{a:>8s}" for a in AXES)]
    for name, m in rows:
        out.append(f"{name + ' rel RMS':44s}" + "".join(f"{x:8.3f}" for x in m["rel_rms"]))
        out.append(f"{name + ' corr':44s}" + "".join(f"{x:8.3f}" for x in m["corr"]))
    return "\n".join(out)


def _fail(msg: str) -> int:
    print(f"law_vs_knn_split: {msg}", file=sys.stderr)
    return 2


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None, help=f"calibration file, paper JSON (mm, N·mm); default {DEFAULT}")
    ap.add_argument("--folds", type=int, default=5, help="folds of each blocked split (count)")
    ap.add_argument("--blocks", type=int, nargs="+", default=[0, 68],
                    help="block lengths of the blocked splits (pairs); 0: one contiguous block per fold")
    ap.add_argument("--holdout", type=float, default=0.2, help="held-out fraction of the random split (–)")
    ap.add_argument("--seed", type=int, default=0, help="seed of the random split and of the law's refits")
    ap.add_argument("--law-steps", type=int, default=3000,
                    help="optimiser steps of each refit of the law on a blocked fold (count); 0: kNN only")
    ap.add_argument("--models", nargs="*", default=None,
                    help="law checkpoints judged on the random split, each fitted on it (default: data/plant_cup)")
    ap.add_argument("--k", type=int, default=20, help="neighbours of the kNN reference (count)")
    ap.add_argument("--json", action="store_true", help="print one JSON object")
    a = ap.parse_args(argv)
    data = DEFAULT if a.data is None else a.data
    if not data.is_file():
        if a.data is None:
            print(f"law_vs_knn_split: skipped, {data} not present")
            return 0
        return _fail(f"--data {data}: no such file")
    if a.law_steps < 0 or (0 < a.law_steps < 100):
        return _fail(f"--law-steps {a.law_steps}: must be 0 or ≥ 100 (optimiser steps)")
    if a.k < 8:
        return _fail(f"--k {a.k}: must be ≥ 8 (neighbours; the local fit is affine in 6 coordinates)")
    if not 0.0 < a.holdout < 1.0:
        return _fail(f"--holdout {a.holdout}: must be in (0, 1) (fraction of the pairs)")
    import jax

    jax.config.update("jax_enable_x64", True)
    from cupjax.io.datasets import read_paper_json
    from cupjax.sim import cup_fitted as cf

    try:
        ds = read_paper_json(data)
    except (ValueError, KeyError) as e:
        return _fail(f"--data {data}: {' '.join(str(e).split())}")
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    n = len(X)
    try:
        splits = {"random": random_folds(n, a.holdout, a.seed)}
        for b in a.blocks:
            splits[f"blocked_{'whole' if b == 0 else b}"] = blocked_folds(n, a.folds, b)
    except ValueError as e:
        return _fail(str(e))
    models = [None] if a.models is None else a.models
    loaded = []
    for m in models:
        try:
            P, meta = cf.load(m, with_meta=True)
        except (ValueError, FileNotFoundError) as e:
            return _fail(f"--models {m}: {' '.join(str(e).split())}")
        if (meta.get("seed"), meta.get("holdout"), meta.get("n")) != (a.seed, a.holdout, n):
            return _fail(f"--models {m or cf.default_path()}: fitted on another split (seed {meta.get('seed')}, "
                         f"holdout {meta.get('holdout')}, n {meta.get('n')})")
        loaded.append((str(m or cf.default_path()), P, meta))
    knn = lambda tr, te: cf.knn_forward(X[tr], W[tr], X[te], k=a.k)
    log = None if a.json else (lambda i, m, loss: print(f"  refit done, loss {loss:.4f}", file=sys.stderr) if i == m else None)
    law = law_predictor(X, W, a.law_steps, a.seed, progress=log)
    out = {"data": str(data), "n": n, "folds": a.folds, "holdout": a.holdout, "seed": a.seed, "law_steps": a.law_steps,
           "k": a.k, "lag1_autocorr_X": lag1_autocorr(X), "lag1_autocorr_W": lag1_autocorr(W), "splits": {}}
    for name, folds in splits.items():
        skipped = [f for f, (tr, _) in enumerate(folds) if degenerate_axes(X[tr])]
        kept = [fo for f, fo in enumerate(folds) if f not in skipped]
        res = {"skipped_folds": {str(f): f"X axes {degenerate_axes(X[folds[f][0]])} constant in its training part"
                                 for f in skipped}}
        te, Wp = out_of_fold(X, W, kept, knn)
        res[f"knn_k{a.k}"] = cf.evaluate(Wp, W[te])
        if name == "random":
            for m, P, meta in loaded:
                bias = np.r_[0.0, 0.0, 0.0, meta.get("recording_torque_bias_Nm", [0.0] * 3)]
                res[f"law {m} ({meta.get('steps')} steps)"] = cf.evaluate(law_wrench(P, X[te], bias), W[te])
        elif a.law_steps > 0:
            if not a.json:
                print(f"{name}: refitting the law on {len(kept)} folds", file=sys.stderr)
            te, Wp = out_of_fold(X, W, kept, law)
            res[f"law refit ({a.law_steps} steps)"] = cf.evaluate(Wp, W[te])
        out["splits"][name] = res
    if a.json:
        print(json.dumps(out, indent=1))
        return 0
    print(f"{data}: {n} pairs; lag-1 autocorrelation along the file, X: "
          + " ".join(f"{x:.2f}" for x in out["lag1_autocorr_X"]) + ";  W: " + " ".join(f"{x:.2f}" for x in out["lag1_autocorr_W"]))
    for name, res in out["splits"].items():
        print(f"\n{name} split" + ("" if name == "random" else f" ({a.folds} folds, pooled out-of-fold)")
              + "".join(f"; fold {f} skipped: {why}" for f, why in res["skipped_folds"].items()))
        print(_table([(f"{k} (n={m['n']})", m) for k, m in res.items() if k != "skipped_folds"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
