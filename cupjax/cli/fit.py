"""``cupjax fit``: cross-validated accuracy of the local cup model vs the global linear fit."""

from __future__ import annotations

import json as _json
import sys
import time
from typing import Annotated

import jax
import numpy as np
import tyro
from tqdm import tqdm

from cupjax.core.cup import GlobalLinearCup, LocalLinearCup
from cupjax.io.datasets import read_dataset
from cupjax.paths import paper_hardware, shipped_dataset

SUMMARY = "fit the local cup model on a dataset; cross-validated errors (mm, deg)"

DEFAULT_DATA = shipped_dataset()
PAPER_JSON = paper_hardware("calibration", "cup_calibration.json")
AXES = ("x", "y", "z", "rx", "ry", "rz")
UNITS = (1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi)  # m → mm, rad → deg


def cross_validate(ds, *, folds: int, k: int, seed: int = 0, progress: bool = True, **model_kw) -> dict:
    """Held-out RMSE per axis (mm, deg) of the local model and the global linear fit."""


    predict = jax.jit(lambda m, w: m.predict(w))
    err_l, err_g, n_extrap = [], [], 0
    t_query, n_query = 0.0, 0
    for tr, te in tqdm(ds.folds(folds, seed), desc="folds", disable=not progress, file=sys.stderr):
        train, test = ds.subset(tr), ds.subset(te)
        model = LocalLinearCup.fit(train, k=k, **model_kw)
        glob = GlobalLinearCup.fit(train)
        jax.block_until_ready(predict(model, test.W))  # compile outside the timing
        t0 = time.perf_counter()
        Xp = jax.block_until_ready(predict(model, test.W))
        t_query += time.perf_counter() - t0
        n_query += test.n
        n_extrap += int(np.sum(np.asarray(model.local_fit_info(test.W).extrapolated)))
        err_l.append(np.asarray(Xp) - test.X)
        err_g.append(np.asarray(glob.predict(test.W)) - test.X)
    el, eg = np.concatenate(err_l), np.concatenate(err_g)
    u = np.asarray(UNITS)
    rl = np.sqrt(np.mean(el**2, 0)) * u
    rg = np.sqrt(np.mean(eg**2, 0)) * u
    return {
        "n": ds.n, "folds": folds, "k": k,
        "rmse_local": dict(zip(AXES, map(float, rl))),
        "rmse_global_linear": dict(zip(AXES, map(float, rg))),
        "units": {"x": "mm", "y": "mm", "z": "mm", "rx": "deg", "ry": "deg", "rz": "deg"},
        "queries_per_s": n_query / t_query,
        "extrapolated_fraction": n_extrap / n_query,
    }


def main(
    data: Annotated[list[str] | None, tyro.conf.arg(help="dataset: the paper's cup_calibration.json (mm, N·mm), an orbax CupDataset checkpoint directory (SI), or calibration .bag files (mm, N·m); default data/cup_dataset, else the paper JSON")] = None,
    folds: Annotated[int, tyro.conf.arg(help="number of cross-validation folds (count)")] = 5,
    k: Annotated[int, tyro.conf.arg(help="neighbours per local fit (count)")] = 20,
    unexcited: Annotated[str, tyro.conf.arg(help="directions without data: 'rigid' or 'free' (no unit)")] = "rigid",
    fixed_axes: Annotated[tuple[int, ...], tyro.conf.arg(help="X axes 0..5 excluded from the fit and treated as unexcited, e.g. 5 = torsion (axis index)")] = (),
    coords: Annotated[str, tyro.conf.arg(help="wrench coordinates of the SPD fit: 'physical' (measured W, the paper) or 'conjugate' (Γ(X)W, the energy's conjugate force; no unit)")] = "physical",
    seed: Annotated[int, tyro.conf.arg(help="fold shuffling seed (integer)")] = 0,
    json: Annotated[bool, tyro.conf.arg(help="print JSON instead of a table")] = False,
) -> int:
    """Fit on training folds and report held-out RMSE of X from W per axis (mm for x, y, z;
    degrees for the rotation-vector components), local model vs global linear fit, and the
    local model's batched prediction throughput (queries/s)."""
    if data is None:
        if DEFAULT_DATA.exists():
            data = [str(DEFAULT_DATA)]
        elif PAPER_JSON.exists():
            print(f"cupjax fit: {DEFAULT_DATA} does not exist yet; using the paper's {PAPER_JSON}", file=sys.stderr)
            data = [str(PAPER_JSON)]
        else:
            print(f"cupjax fit: no dataset: {DEFAULT_DATA} does not exist and the paper data is absent; pass --data",
                  file=sys.stderr)
            return 2
    try:
        ds = read_dataset(data, option="--data")
        res = cross_validate(ds, folds=folds, k=k, seed=seed, progress=not json,
                             unexcited=unexcited, fixed_axes=fixed_axes, coords=coords)
    except (ValueError, FileNotFoundError) as e:
        print(f"cupjax fit: {e}", file=sys.stderr)
        return 2
    res["data"] = [str(d) for d in data]
    res["unexcited"], res["fixed_axes"], res["coords"] = unexcited, list(fixed_axes), coords
    if json:
        print(_json.dumps(res, indent=1))
        return 0
    print(f"dataset {', '.join(res['data'])}: N = {ds.n}, {folds}-fold CV, k = {k}, unexcited = {unexcited}, "
          f"fixed axes = {list(fixed_axes)}, coords = {coords}")
    print(f"{'held-out RMSE':22s}" + "".join(f"{a + ' (' + res['units'][a] + ')':>11s}" for a in AXES))
    for name, key in (("local (kNN + SPD)", "rmse_local"), ("global linear", "rmse_global_linear")):
        print(f"{name:22s}" + "".join(f"{res[key][a]:11.3f}" for a in AXES))
    print(f"local model: {res['queries_per_s']:.0f} queries/s (batched, jit), "
          f"{100 * res['extrapolated_fraction']:.1f}% of queries flagged as extrapolated")
    return 0
