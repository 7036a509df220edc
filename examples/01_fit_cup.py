"""01 — Fit the cup model and read its held-out accuracy.

What: the suction cup is modelled *locally linearly*: for a wrench query W (N, N·m) the
k nearest samples of a dataset of (deformation X, wrench W) pairs give an SPD stiffness K
(Chen–McInroy fit) and the deformation X (m, rad) the cup takes under W.  Here the model is
fitted on 80 % of the analytic plant's shipped collection (10 000 samples collected on the
simulated plant with the analytic cup law, ``data/analytic_cup_dataset``) and asked for the other
20 %, which it has never seen.  (The default plant's collection, ``data/cup_dataset``, from the
cup fitted to the real one, is harder: ``docs/results.md`` §Cup model.)

Why: the state estimator and the controller rest on this model; how well it predicts held-out
deformations is the first number to know.  Two wrench coordinates are compared: "physical"
(the paper's fit on the measured W) and "conjugate" (W mapped to the force conjugate to X,
whose Jacobian is the symmetric strain-energy Hessian, so the SPD fit carries no symmetry
bias; ``docs/cup_model.md``) — the simulated tilt (``cupjax tilt``) uses "conjugate".  A global
linear fit is the baseline.

What to look at: the held-out RMSE per axis in mm and degrees.  On this simulated cup the
conjugate local fit beats the global line on every axis (about 2× in shear and bending, 6× in
compression), while the paper's physical fit does not (its SPD constraint is a bias here:
``docs/cup_model.md`` §Known limitation); on the paper's real-cup data it is the other way round
(``docs/results.md`` §Cup model).  ``cupjax fit`` is the same measurement, cross-validated over folds.

Run: ``python examples/01_fit_cup.py`` (about 10 s on a laptop CPU).
"""

import numpy as np

import cupjax

cupjax.configure()  # float64 and the compile cache: before the first computation

ds = cupjax.load_dataset(cupjax.paths.shipped_analytic_dataset())  # SI: ds.X (N, 6) m|rad, ds.W (N, 6) N|N·m
rng = np.random.default_rng(0)
idx = rng.permutation(ds.n)
n_train = int(0.8 * ds.n)
train, test = ds.subset(idx[:n_train]), ds.subset(idx[n_train:])
print(f"dataset: {ds.n} samples; fitting on {train.n}, testing on {test.n}")

to_user = np.array([1e3, 1e3, 1e3, *(3 * [np.degrees(1.0)])])  # m -> mm, rad -> deg
axes = ("x mm", "y mm", "z mm", "rx deg", "ry deg", "rz deg")


def rmse(X_pred) -> np.ndarray:
    return np.sqrt(np.mean((np.asarray(X_pred) - np.asarray(test.X)) ** 2, axis=0)) * to_user


models = {
    "local, conjugate": cupjax.LocalLinearCup.fit(train, k=20, coords="conjugate"),
    "local, physical": cupjax.LocalLinearCup.fit(train, k=20, coords="physical"),
    "global linear": cupjax.GlobalLinearCup.fit(train),
}
print(f"{'held-out RMSE':18s}" + "".join(f"{a:>9s}" for a in axes))
results = {}
for name, model in models.items():
    results[name] = rmse(model.predict(test.W))  # (n_test, 6) -> per-axis RMSE in mm / deg
    print(f"{name:18s}" + "".join(f"{v:9.3f}" for v in results[name]))

ratio = results["global linear"] / results["local, conjugate"]
print("global / local-conjugate RMSE per axis: " + " ".join(f"{r:.2f}" for r in ratio))
z_local, z_global = results["local, conjugate"][2], results["global linear"][2]
print(f"held-out compression error (z): {z_local:.3f} mm local (conjugate) vs {z_global:.3f} mm global linear")
