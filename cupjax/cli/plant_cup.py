"""``cupjax plant-cup fit|eval``: the plant's cup law fitted to, and judged on, a real calibration file.

``fit`` fits :mod:`cupjax.sim.cup_fitted` to the (X, W) pairs of a calibration file in the
paper's JSON format (``cup_calibration.json``: mm, N·mm; read with
``cupjax.io.datasets.read_paper_json``, the project's convention), holding a seeded fraction
out, and saves the parameters as an orbax checkpoint.  ``eval`` evaluates a plant cup
(a fitted checkpoint, or ``analytic``) on such a file: per axis fx fy fz tx ty tz the
relative RMS ``RMS(law − real)/std(real)`` and the Pearson correlation, beside a kNN
local-linear forward regression X → W on the same held-out split (the reference).
"""

from __future__ import annotations

import hashlib
import json as _json
import sys
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.cli import options as O

SUMMARY = "fit the plant's cup law to a real calibration file (paper JSON, mm, N·mm) and evaluate it: held-out rel. RMS and correlation per axis"
AXES = ("fx", "fy", "fz", "tx", "ty", "tz")
MIN_PAIRS_FIT = 100
MIN_PAIRS_EVAL = 10


BadInput = O.UsageError


def read_pairs(path: Path, min_pairs: int):
    """The (X, W) pairs (SI) of a paper-format calibration JSON, with unit checks."""
    from cupjax.io.datasets import read_dataset

    path = Path(path)
    if not path.exists():
        raise BadInput(f"--dataset {path}: no such file")
    try:
        ds = read_dataset(path, option="--dataset")
    except (ValueError, FileNotFoundError) as e:
        msg = " ".join(str(e).split())
        raise BadInput(msg if str(path) in msg else f"--dataset {path}: {msg}") from None
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    p = np.linalg.norm(X[:, :3], axis=1)
    if np.percentile(p, 90) < 1e-3:
        raise BadInput(f"--dataset {path}: ref_cartesians translations are below 1 mm (90th percentile "
                       f"{np.percentile(p, 90) * 1e3:.3g} mm): they look like metres; the paper's format is millimetres")
    f, t = np.linalg.norm(W[:, :3], axis=1), np.linalg.norm(W[:, 3:], axis=1)
    if np.percentile(f, 90) > 0 and np.percentile(t, 90) < 1e-4 * np.percentile(f, 90):
        raise BadInput(f"--dataset {path}: torques are below 0.1 mm × the forces (90th percentiles): they look like N·m; "
                       f"the paper's format is N·mm")
    if len(X) < min_pairs:
        raise BadInput(f"--dataset {path}: only {len(X)} pairs, at least {min_pairs} needed")
    return X, W


def _sha256(path: Path) -> str | None:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest() if Path(path).is_file() else None


def _predict(params, X, bias=None):
    import jax
    import jax.numpy as jnp

    from cupjax.sim.cup_law import tip_wrench

    Wp = np.asarray(jax.jit(jax.vmap(lambda x: tip_wrench(params, x)))(jnp.asarray(X)))
    return Wp if bias is None else Wp + np.asarray(bias)


def _table(rows: list[tuple[str, dict]]) -> str:
    out = [f"{'':34s}" + "".join(f"{a:>8s}" for a in AXES)]
    for name, m in rows:
        name = f"{name} (n={m['n']})"
        out.append(f"{name + '  rel RMS':34s}" + "".join(f"{x:8.3f}" for x in m["rel_rms"]))
        out.append(f"{name + '  corr':34s}" + "".join(f"{x:8.3f}" for x in m["corr"]))
    return "\n".join(out)


def real_sample_ranges(params, X, W, bias=None) -> dict:
    """Ranges (min, max per axis) of the cup's wrench on the object λ_c (N, N·m; at C', C' axes:
    what a seal limits) on real samples: from the real W, from the real W less the
    recording's bias, and from the law at the real X."""
    import jax
    import jax.numpy as jnp

    from cupjax.core import spatial
    from cupjax.sim.cup_law import object_wrench

    Xj = jnp.asarray(X)
    # W = −Ad*(g_CC') λ_c  ⇒  λ_c = −Ad*(g_CC')⁻¹ W = −Ad*(g_CC'⁻¹) W
    to_lam = jax.vmap(lambda x, w: -spatial.transform_wrench(spatial.pose_inverse(spatial.deformation_pose(x)), w))
    lam_real = np.asarray(to_lam(Xj, jnp.asarray(W)))
    lam_deb = np.asarray(to_lam(Xj, jnp.asarray(W - (0.0 if bias is None else np.asarray(bias)))))
    lam_law = np.asarray(jax.jit(jax.vmap(lambda x: object_wrench(params, x)))(Xj))
    rng = lambda a: [[float(a[:, i].min()), float(a[:, i].max())] for i in range(6)]
    return {"lambda_real": rng(lam_real), "lambda_real_less_bias": rng(lam_deb), "lambda_law": rng(lam_law),
            "pull_real_max_N": float(-lam_real[:, 2].min()), "pull_law_max_N": float(-lam_law[:, 2].min())}


def law_summary(params) -> dict:
    """Rest deformation (mm, deg), the elastic push at rest (N) and the law's pure-compression force curve."""
    import jax.numpy as jnp

    from cupjax.sim import cup_law

    X0 = np.asarray(cup_law.rest_deformation(params))
    W0 = np.asarray(cup_law.tip_wrench(params, jnp.asarray(X0)))
    Wv = np.asarray(cup_law.tip_wrench(params, jnp.zeros(6)))
    curve = {f"{z:g}": float(cup_law.tip_wrench(params, jnp.zeros(6).at[2].set(z * 1e-3))[2])
             for z in (-25, -22, -18, -14, -10, -8, -6, -4, -2, 0, 2)}
    return {"rest_X_mm_deg": [float(x) for x in np.r_[X0[:3] * 1e3, np.degrees(X0[3:])]],
            "wrench_at_rest_N_Nm": [float(x) for x in W0],
            "wrench_at_X0_N_Nm": [float(x) for x in Wv],
            "vacuum_force_N": float(np.asarray(params.vacuum_force)),
            "fz_pure_compression_N_by_pz_mm": curve}


def do_fit(data: Path, out: Path, seed: int, holdout: float, steps: int, overwrite: bool, json: bool,
           hidden: int = 64, lr: float = 1e-2) -> int:
    from tqdm import tqdm

    from cupjax.sim import cup_fitted as cf

    O.check_range("--holdout", holdout, 0.0, 0.9, "(fraction of the pairs)", lo_open=True, hi_open=True)
    O.check_count("--steps", steps, lo=100, unit="(optimiser steps)")
    O.check_count("--hidden", hidden, lo=1, unit="(units per layer of the input-convex network)")
    O.check_range("--lr", lr, 0.0, 1.0, "(peak learning rate of AdamW, –)", lo_open=True)
    out = Path(out)
    if out.exists() and not overwrite:
        raise BadInput(f"--out {out}: exists; pass --overwrite to replace it")
    O.check_parent("--out", out, "a parameter checkpoint directory to write")
    X, W = read_pairs(data, MIN_PAIRS_FIT)
    bar = tqdm(total=steps, desc="plant-cup fit", unit="step", file=sys.stderr, disable=json)
    res = cf.fit(X, W, seed=seed, holdout=holdout, steps=steps, hidden=hidden, lr=lr,
                 progress=lambda i, n, loss: (bar.update(100), bar.set_postfix(loss=f"{loss:.4f}")))
    bar.close()
    P = res.params
    te, tr = res.test, res.train
    law = cf.evaluate(_predict(P, X[te], res.bias), W[te])
    law_nobias = cf.evaluate(_predict(P, X[te]), W[te])
    knn = cf.evaluate(cf.knn_forward(X[tr], W[tr], X[te], k=20), W[te])
    report = {
        "dataset": str(data), "data_sha256": _sha256(data), "n": len(X), "n_train": len(tr),
        "n_held_out": len(te), "seed": int(seed), "holdout": float(holdout), "steps": int(steps),
        "hidden": int(hidden), "lr": float(lr),
        "final_loss": float(res.loss[-1]), "recording_torque_bias_Nm": [float(x) for x in res.bias[3:]],
        "working_box_lo": [float(x) for x in res.box[0]], "working_box_hi": [float(x) for x in res.box[1]],
        "held_out": {"law_plus_recording_bias": law, "law_alone": law_nobias, "knn_local_linear_k20": knn},
        "law": law_summary(P),
        "command": f"cupjax plant-cup fit --dataset {data} --out {out} --seed {seed} --holdout {holdout} --steps {steps}"
                   + (f" --hidden {hidden}" if hidden != 64 else "") + (f" --lr {lr:g}" if lr != 1e-2 else ""),
    }
    cf.save(out, P, meta=report, overwrite=overwrite)
    if json:
        print(_json.dumps(report, indent=1))
        return 0
    print(f"fitted {data}: {len(tr)} training pairs, {len(te)} held out (seed {seed}); saved {out}")
    print(_table([("law (+ recording bias)", law), ("law alone", law_nobias), ("kNN local-linear k=20", knn)]))
    s = report["law"]
    print(f"rest deformation (mm, deg): {np.round(s['rest_X_mm_deg'], 3).tolist()};  suction V = {s['vacuum_force_N']:.1f} N")
    print(f"recording torque bias (N·m): {np.round(res.bias[3:], 5).tolist()}")
    return 0


def do_eval(data: Path, model: str | None, json: bool) -> int:
    from cupjax.sim import cup_fitted as cf
    from cupjax.sim.cup_law import plant_cup_params

    X, W = read_pairs(data, MIN_PAIRS_EVAL)
    meta: dict = {}
    if model == "analytic":
        P = plant_cup_params("analytic")
    else:
        mp = cf.default_path() if model is None else Path(model)
        if not mp.exists():
            raise BadInput(f"--model {mp}: no such checkpoint directory")
        try:
            P, meta = cf.load(mp, with_meta=True)
        except (ValueError, FileNotFoundError) as e:
            raise BadInput(f"--model {mp}: {' '.join(str(e).split())}") from None
    bias = np.r_[0.0, 0.0, 0.0, meta.get("recording_torque_bias_Nm", [0.0, 0.0, 0.0])]
    res = {"dataset": str(data), "model": "analytic" if model == "analytic" else str(mp)}
    res.update(cf.evaluate(_predict(P, X, bias), W))
    res["law_alone"] = cf.evaluate(_predict(P, X), W)
    res["recording_torque_bias_Nm"] = [float(x) for x in bias[3:]]
    if meta.get("data_sha256") is not None and meta.get("data_sha256") == _sha256(data) and meta.get("n") == len(X):
        _, te = cf.holdout_split(len(X), meta["holdout"], meta["seed"])
        res["held_out"] = cf.evaluate(_predict(P, X[te], bias), W[te])
    res["law"] = law_summary(P)
    res["real_sample_ranges"] = real_sample_ranges(P, X, W, bias)
    if json:
        print(_json.dumps(res, indent=1))
        return 0
    rows = [("all pairs", res)]
    if "held_out" in res:
        rows.append(("held out", res["held_out"]))
    print(f"plant cup {res['model']} on {data}")
    print(_table(rows))
    return 0


def main(
    command: Annotated[Literal["fit", "eval"], tyro.conf.Positional, tyro.conf.arg(help="fit: fit the law and save it; eval: evaluate a plant cup on a file")],
    dataset: Annotated[Path, O.arg("dataset", "here: the (X, W) pairs the plant's cup law is fitted to or evaluated on, e.g. the paper's calibration/cup_calibration.json")],
    out: Annotated[Path | None, tyro.conf.arg(help="fit: the parameter checkpoint directory to write (default data/plant_cup); refused if it exists unless --overwrite")] = None,
    model: Annotated[str | None, tyro.conf.arg(help="eval: a fitted checkpoint directory (default data/plant_cup) or 'analytic' (the cup_truth law)")] = None,
    seed: Annotated[int, O.arg("seed", "fit: of the held-out split and the initialisation")] = 0,
    holdout: Annotated[float, tyro.conf.arg(help="fit: fraction of the pairs held out (–)")] = 0.2,
    steps: Annotated[int, tyro.conf.arg(help="fit: optimiser steps (count)")] = 3000,
    hidden: Annotated[int, tyro.conf.arg(help="fit: units per layer of the law's input-convex network (count)")] = 64,
    lr: Annotated[float, tyro.conf.arg(help="fit: peak learning rate of AdamW's warm-up cosine schedule (–)")] = 1e-2,
    overwrite: Annotated[bool, tyro.conf.arg(help="fit: replace an existing --out")] = False,
    json_out: O.JsonFlag = False,
) -> int:
    """Fit or evaluate the plant's cup law on real calibration pairs.  rel_rms per axis is
    RMS(law − real)/std(real) (–), corr the Pearson correlation (–); forces N, torques N·m."""
    from cupjax.sim import cup_fitted as cf

    O.check_path("--dataset", dataset, "a calibration file in the paper's JSON format (mm, N·mm) or a CupDataset")
    if command == "fit":
        return do_fit(Path(dataset), cf.default_path() if out is None else Path(out), seed, holdout, steps, overwrite,
                      json_out, hidden=hidden, lr=lr)
    if out is not None or overwrite:
        raise BadInput("--out/--overwrite belong to 'fit'")
    return do_eval(Path(dataset), model, json_out)
