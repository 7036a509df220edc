"""Evidence for the frame convention of the paper's ``cup_calibration.json``.

Prints the numbers quoted in ``docs/cup_model.md``:

1. the exact rigid transform between ``ref_wrenches`` and ``ref_contact_wrenches``
   (which pose, which direction, with or without the 124 mm gripper length);
2. f_z against p_z (sign of the wrench, where the vacuum shows);
3. held-out accuracy of the local SPD model and of the global linear fit under
   candidate conventions (pairings of X and W, wrench sign, torque-axis orders);
4. rotation–torque correlations in the adopted convention;
5. the pivot of the raw rotation-calibration bags (``p_i + R_i r = c`` least squares:
   the point r of the recorded tool frame that stays fixed in the world);
6. how much bending the JSON holds beside the raw rotation bags: samples per band of
   |bending| (the rotation vector's x, y part, deg; the bags' relative to each bag's first pose).

    python scripts/cup_convention.py [--json] [--folds 5] [--k 20]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from cupjax import CupDataset, LocalLinearCup
from cupjax.config import configure
from cupjax.core import spatial
from cupjax.core.cup import GlobalLinearCup
from cupjax.io.datasets import read_paper_json

PAPER = Path(__file__).resolve().parents[1].parent / "shared/data/paper-hardware/calibration/cup_calibration.json"
U = np.r_[1e3, 1e3, 1e3, 180 / np.pi, 180 / np.pi, 180 / np.pi]


def raw(path: Path):
    d = json.loads(path.read_text())
    C = np.asarray(d["ref_cartesians"], float).T
    Wc = np.asarray(d["ref_contact_wrenches"], float).T
    Wr = np.asarray(d["ref_wrenches"], float).T
    return C, Wc, Wr


def rms(a):
    return float(np.sqrt(np.mean(np.square(a))))


def transform_evidence(C, Wc, Wr) -> dict:
    """Residuals (N, N·mm) of W_c ≈ [[R, 0], [r×R, R]] W_r for candidate R and r."""
    R = np.asarray(spatial.quat_to_matrix(C[:, 3:]))
    Rt = np.swapaxes(R, -1, -2)
    p = C[:, :3]
    fr, tr = Wr[:, :3], Wr[:, 3:]
    out = {}
    for rname, RR in (("R", R), ("R^T", Rt)):
        fc = np.einsum("nij,nj->ni", RR, fr)
        out[f"f_c = {rname} f_r"] = rms(fc - Wc[:, :3])
    ez = np.array([0.0, 0.0, 1.0])
    fc = np.einsum("nij,nj->ni", R, fr)
    tc0 = np.einsum("nij,nj->ni", R, tr)
    for name, r in (("0", 0 * p), ("p", p), ("-p", -p), ("p + 124 mm z", p + 124 * ez), ("p - 124 mm z", p - 124 * ez),
                    ("R p", np.einsum("nij,nj->ni", R, p))):
        out[f"tau_c = R tau_r + ({name}) x (R f_r)"] = rms(tc0 + np.cross(r, fc) - Wc[:, 3:])
    out["rms tau_c"] = rms(Wc[:, 3:])
    return out


def fz_table(ds: CupDataset) -> list[dict]:
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    rows = []
    for lo in range(-22, -6, 2):
        m = (X[:, 2] * 1e3 >= lo) & (X[:, 2] * 1e3 < lo + 2)
        if m.any():
            rows.append({"p_z_mm": [lo, lo + 2], "n": int(m.sum()), "f_z_mean_N": float(W[m, 2].mean()),
                         "f_z_min_N": float(W[m, 2].min()), "f_z_max_N": float(W[m, 2].max())})
    return rows


def candidates(C, Wc, Wr) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    si = np.r_[1, 1, 1, 1e-3, 1e-3, 1e-3]
    Wc, Wr = Wc * si, Wr * si
    R = np.asarray(spatial.quat_to_matrix(C[:, 3:]))
    p = C[:, :3] * 1e-3
    th = np.asarray(spatial.so3_log(R))
    X_direct = np.c_[p, th]
    X_inverse = np.c_[-np.einsum("nji,nj->ni", R, p), -th]
    out = {
        "X = (p, log R), W = +ref_contact_wrenches": (X_direct, Wc),
        "X = (p, log R), W = +ref_wrenches": (X_direct, Wr),
        "X = inverse pose, W = -ref_wrenches (adopted)": (X_inverse, -Wr),
        "X = inverse pose, W = +ref_wrenches": (X_inverse, Wr),
    }
    for perm in itertools.permutations((3, 4, 5)):
        if perm != (3, 4, 5):
            out[f"adopted, torques reordered {tuple(a - 3 for a in perm)}"] = (X_inverse, -Wr[:, [0, 1, 2, *perm]])
    return out


def cv(X, W, folds, k, seed=0) -> tuple[list[float], list[float]]:
    ds = CupDataset(X, W)
    el, eg = [], []
    for tr, te in ds.folds(folds, seed):
        a, b = ds.subset(tr), ds.subset(te)
        el.append(np.asarray(LocalLinearCup.fit(a, k=k).predict(b.W)) - b.X)
        eg.append(np.asarray(GlobalLinearCup.fit(a).predict(b.W)) - b.X)
    rl = np.sqrt(np.mean(np.concatenate(el) ** 2, 0)) * U
    rg = np.sqrt(np.mean(np.concatenate(eg) ** 2, 0)) * U
    return [float(v) for v in rl], [float(v) for v in rg]


def bag_pivots(calibration: Path) -> list[dict]:
    from cupjax.io.bags import read_bag

    rows = []
    for bag in sorted(calibration.glob("suctioncup_cal_rotation*.bag")):
        P = read_bag(bag, ["position"])["position"]
        R = np.asarray(spatial.quat_to_matrix(P.quat))
        A = np.concatenate([R, -np.broadcast_to(np.eye(3), R.shape)], -1).reshape(-1, 6)
        b = -P.position.reshape(-1)
        sol, *_ = np.linalg.lstsq(A, b, rcond=None)
        ang = np.linalg.norm(np.asarray(spatial.so3_log(np.swapaxes(R[:1], 1, 2) @ R)), axis=-1).max()
        rows.append({"bag": bag.name, "n": len(R), "max_rotation_deg": float(np.degrees(ang)),
                     "pivot_in_tool_mm": sol[:3].round(2).tolist(), "pivot_world_mm": sol[3:].round(2).tolist(),
                     "rms_mm": rms(A @ sol - b)})
    return rows


BENDING_BANDS_DEG = (0, 5, 10, 15, 20, 25, 30, 35, 45)


def bending_coverage(ds: CupDataset, calibration: Path) -> dict:
    from cupjax.io.datasets import read_calibration_bags

    def hist(X):
        b = np.degrees(np.linalg.norm(np.asarray(X)[:, 3:5], axis=1))
        return np.histogram(b, bins=BENDING_BANDS_DEG)[0].tolist(), float(b.max())

    bags = sorted(calibration.glob("suctioncup_cal_rotation*.bag"))
    json_h, json_max = hist(ds.X)
    bag_h, bag_max = hist(read_calibration_bags(bags).X) if bags else ([0] * (len(BENDING_BANDS_DEG) - 1), 0.0)
    return {"bands_deg": list(BENDING_BANDS_DEG), "json": json_h, "json_max_deg": json_max,
            "rotation_bags": bag_h, "rotation_bags_max_deg": bag_max, "bags": len(bags)}


def main(argv=None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=PAPER, help="cup_calibration.json (mm, N·mm)")
    ap.add_argument("--folds", type=int, default=5, help="cross-validation folds (count)")
    ap.add_argument("--k", type=int, default=20, help="neighbours (count)")
    ap.add_argument("--json", action="store_true", help="print JSON")
    a = ap.parse_args(argv)
    if not a.data.exists():
        print(f"{a.data} is absent", file=sys.stderr)
        return 2
    C, Wc, Wr = raw(a.data)
    ds = read_paper_json(a.data)
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    res = {"transform": transform_evidence(C, Wc, Wr), "fz_vs_pz": fz_table(ds), "cv": {}}
    for name, (Xc, Wcand) in candidates(C, Wc, Wr).items():
        res["cv"][name] = dict(zip(("local", "global_linear"), cv(Xc, Wcand, a.folds, a.k)))
    Xs, Ws = (X - X.mean(0)) / X.std(0), (W - W.mean(0)) / W.std(0)
    res["corr_rotation_torque"] = (Xs[:, 3:].T @ Ws[:, 3:] / len(X)).round(3).tolist()
    res["corr_translation_force"] = (Xs[:, :3].T @ Ws[:, :3] / len(X)).round(3).tolist()
    res["bag_pivots"] = bag_pivots(a.data.parent)
    res["bending_coverage"] = bending_coverage(ds, a.data.parent)
    if a.json:
        print(json.dumps(res, indent=1))
        return 0
    print("1. rigid transform ref_wrenches -> ref_contact_wrenches, RMS residual (N for f, N·mm for tau):")
    for k_, v in res["transform"].items():
        print(f"   {k_:45s} {v:10.3g}")
    print("2. f_z against p_z (adopted convention):")
    for r in res["fz_vs_pz"]:
        print(f"   p_z in [{r['p_z_mm'][0]}, {r['p_z_mm'][1]}) mm: n = {r['n']:4d}, f_z mean {r['f_z_mean_N']:6.2f} N "
              f"(min {r['f_z_min_N']:6.2f}, max {r['f_z_max_N']:6.2f})")
    print(f"3. held-out RMSE ({a.folds}-fold, k = {a.k}); x y z mm, rx ry rz deg:")
    for name, r in res["cv"].items():
        print(f"   {name:48s} local  " + " ".join(f"{v:6.3f}" for v in r["local"]))
        print(f"   {'':48s} global " + " ".join(f"{v:6.3f}" for v in r["global_linear"]))
    print("4. correlation, rotation-vector components (rows) vs torques (columns), adopted convention:")
    for row in res["corr_rotation_torque"]:
        print("   " + " ".join(f"{v:7.3f}" for v in row))
    print("   translations (rows) vs forces (columns):")
    for row in res["corr_translation_force"]:
        print("   " + " ".join(f"{v:7.3f}" for v in row))
    print("5. pivot of the rotation-calibration bags (point fixed in the world, in the recorded tool frame):")
    for r in res["bag_pivots"]:
        print(f"   {r['bag'][:58]:58s} n = {r['n']:3d}, max rot {r['max_rotation_deg']:5.1f} deg, "
              f"r = {r['pivot_in_tool_mm']} mm, rms {r['rms_mm']:.2f} mm")
    bc = res["bending_coverage"]
    b = bc["bands_deg"]
    print(f"6. samples per band of |bending| (deg), the JSON vs the {bc['bags']} raw rotation bags:")
    print("   " + " ".join(f"{b[i]:>2d}-{b[i + 1]:<2d}" for i in range(len(b) - 1)))
    print("   " + " ".join(f"{v:5d}" for v in bc["json"]) + f"   JSON (max {bc['json_max_deg']:.1f})")
    print("   " + " ".join(f"{v:5d}" for v in bc["rotation_bags"]) + f"   bags (max {bc['rotation_bags_max_deg']:.1f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
