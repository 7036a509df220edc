"""The plant's cup fitted to the real cup (``cupjax.sim.cup_fitted``), the law switch
(``cupjax.sim.cup_law``), the reusable cup element, and ``cupjax plant-cup``."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import spatial
from cupjax.core.seal import RingSeal
from cupjax.sim import cup_fitted as cf
from cupjax.sim import cup_law as cl
from cupjax.sim import cup_truth as ct

SHIPPED = cf.default_path()


@pytest.fixture(scope="module")
def fitted():
    P, meta = cf.load(SHIPPED, with_meta=True)
    return P, meta


def _E(P):
    return jax.jit(lambda X, s=1.0: cl.energy(P, X, s))


# ----------------------------------------------------------------------------- the law
def test_object_and_tip_wrench_are_energy_gradients(fitted):
    """λ_c and W against central differences of E under body perturbations of C' and of C."""
    P, _ = fitted
    E = _E(P)
    h = 1e-6

    def fd(X, moved):
        g = spatial.deformation_pose(X)
        out = []
        for i in range(6):
            e = np.zeros(6)
            e[i] = h
            out.append(-(E(moved(g.R, g.p, e)) - E(moved(g.R, g.p, -e))) / (2 * h))
        return np.array(out)

    def X_of(R, p):
        return jnp.concatenate([p, spatial.so3_log(R)])

    def lip_moved(R, p, e):  # g_rel ← g_rel · exp(e)
        return X_of(R @ spatial.so3_exp(e[3:]), p + R @ e[:3])

    def base_moved(R, p, e):  # C ← C · exp(e): g_rel ← exp(−e) g_rel
        Re = spatial.so3_exp(e[3:])
        return X_of(Re.T @ R, Re.T @ (p - e[:3]))

    for X in (jnp.array([0.002, -0.003, -0.015, 0.3, -0.5, 0.02]), jnp.array([-0.001, 0.002, -0.009, -0.1, 0.2, -0.01])):
        lam = np.asarray(cl.object_wrench(P, X))
        np.testing.assert_allclose(lam, fd(X, lip_moved), rtol=1e-5, atol=1e-7 * np.abs(lam).max())
        W = np.asarray(cl.tip_wrench(P, X))
        np.testing.assert_allclose(W, fd(X, base_moved), rtol=1e-5, atol=1e-7 * np.abs(W).max())


def test_suction_and_rest(fitted):
    """W = (0, 0, V, 0, 0, 0) at X = 0 (the suction term); zero wrench at the rest deformation,
    which is compressed; compressing beyond rest pushes the object."""
    P, _ = fitted
    np.testing.assert_allclose(cl.tip_wrench(P, jnp.zeros(6)), [0, 0, cf.VACUUM_FORCE, 0, 0, 0], atol=1e-9)
    X0 = cl.rest_deformation(P)
    np.testing.assert_allclose(cl.tip_wrench(P, X0), 0.0, atol=1e-8)
    assert -0.02 < float(X0[2]) < -0.003
    deeper = X0.at[2].add(-0.004)
    assert float(cl.tip_wrench(P, deeper)[2]) < -1.0  # the object pushes the cup back: f_z < 0


def _box_samples(meta, margin, n, seed):
    lo, hi = np.array(meta["working_box_lo"]), np.array(meta["working_box_hi"])
    span = hi - lo
    lo2, hi2 = lo - margin * span, hi + margin * span
    return lo2 + (hi2 - lo2) * np.random.default_rng(seed).uniform(size=(n, 6))


def test_hessian_positive_definite_over_the_working_range(fitted):
    P, meta = fitted
    X = jnp.asarray(_box_samples(meta, 0.0, 2000, 11))
    lam = np.asarray(jax.jit(jax.vmap(lambda x: jnp.linalg.eigvalsh(cf.normalised_hessian(P, x))))(X))
    assert lam.min() > 0.0, f"{np.mean(lam[:, 0] <= 0):.3%} of the working box has a non-PD Hessian"


def test_growth_and_no_wells_outside_the_data(fitted):
    """Far outside the data: a PD Hessian on the far box, energy growing along rays from
    the rest pose out to 10 spans, and gradient descent from far starts ends at the rest pose."""
    P, meta = fitted
    Xf = jnp.asarray(_box_samples(meta, 1.4, 1000, 12))
    lam = np.asarray(jax.jit(jax.vmap(lambda x: jnp.linalg.eigvalsh(cf.normalised_hessian(P, x))[0]))(Xf))
    assert lam.min() > 0.0
    X0 = cl.rest_deformation(P)
    span = np.array(meta["working_box_hi"]) - np.array(meta["working_box_lo"])
    d = np.random.default_rng(13).normal(size=(200, 6)) * span
    t = jnp.linspace(0.0, 10.0, 101)
    E = jax.jit(jax.vmap(jax.vmap(lambda x: cf.sealed_energy(P, x))))
    e = np.asarray(E(X0[None, None, :] + t[None, :, None] * jnp.asarray(d)[:, None, :]))
    assert np.all(np.diff(e, axis=1) > 0), "energy not increasing along a ray from the rest pose"
    assert np.all(e[:, -1] > e[:, 10] * 10)  # grows (at least quadratically) far out
    # no spurious wells: damped Newton from far starts reaches the rest deformation
    starts = X0 + jnp.asarray(np.random.default_rng(14).normal(size=(20, 6)) * span * 3)

    def descend(X):
        return cf.rest_deformation(P, iters=200, X0=X)

    ends = np.asarray(jax.jit(jax.vmap(descend))(starts))
    np.testing.assert_allclose(ends, np.broadcast_to(np.asarray(X0), ends.shape), atol=1e-8)
    g = np.asarray(jax.vmap(lambda x: jax.grad(cf.sealed_energy, argnums=1)(P, x))(jnp.asarray(ends)))
    assert np.max(np.abs(g)) < 1e-7  # N, N·m: zero wrench


def test_unsealed_fitted_cup_only_pushes(fitted):
    P, _ = fitted
    pulled = cl.object_wrench(P, jnp.array([0.0, 0, 0.01, 0, 0, 0]), 0.0)
    assert 0.0 <= float(pulled[2]) < 1e-2
    np.testing.assert_allclose(np.asarray(pulled)[[0, 1, 3, 4, 5]], 0.0, atol=1e-9)
    pushed = cl.object_wrench(P, jnp.array([0.0, 0, -0.012, 0, 0, 0]), 0.0)
    assert float(pushed[2]) > 1.0  # pushes the object (λ_z > 0: into the object)


@pytest.mark.slow
def test_pad_in_series_is_an_equilibrium(fitted):
    """With a pad, the cup and the pad carry the same axial force and bending torque."""
    from cupjax.sim.scene import Scenario

    sc = Scenario.wood(cup=fitted[0], pad_thickness=0.008)
    P = sc.true_cup()
    assert P.pad_iters > 0
    X = jnp.array([0.0005, -0.0003, -0.016, 0.05, -0.08, 0.001])
    c = np.asarray(P.pad_compliance)
    g_total = np.asarray(jax.grad(cf.sealed_energy, argnums=1)(P, X))
    # pad deformation s = c ⊙ (generalised force on the pad's coordinates): the cup at X − B s
    s = c * g_total[[2, 3, 4]]
    Xc = np.asarray(X).copy()
    Xc[[2, 3, 4]] -= s
    Pc = P.replace(pad_iters=0, pad_compliance=jnp.zeros(3))
    np.testing.assert_allclose(np.asarray(jax.grad(cf.sealed_energy, argnums=1)(Pc, jnp.asarray(Xc))), g_total,
                               rtol=1e-8, atol=1e-10)
    assert float(cl.rest_deformation(P)[2]) < float(cl.rest_deformation(Pc)[2])  # softer: rests deeper


def test_law_switch_and_analytic_dispatch():
    Pa = cl.plant_cup_params("analytic")
    assert isinstance(Pa, ct.CupTruthParams) and cl.plant_cup_name(Pa) == "analytic"
    X = jnp.array([0.001, -0.002, -0.014, 0.2, -0.1, 0.01])
    np.testing.assert_array_equal(cl.tip_wrench(Pa, X), ct.tip_wrench(Pa, X))
    np.testing.assert_array_equal(cl.object_wrench(Pa, X, 0.0), ct.object_wrench(Pa, X, 0.0))
    assert cl.plant_cup_name(cl.plant_cup_params("fitted")) == "fitted"
    with pytest.raises(ValueError, match="plant cup must be one of"):
        cl.plant_cup_params("rubber")


# ----------------------------------------------------------------------------- the real data
@pytest.mark.xfail(strict=True, reason="issue 16's target, not met: the convex fitted law is 1.5-1.7x the kNN "
                   "reference's held-out rel. RMS on the forces, 1.1-1.6x on the torques (docs/plant.md 3b)")
def test_fit_meets_the_knn_reference_on_held_out_real_pairs(fitted, hardware_dir):
    """The shipped law on its held-out real pairs against a kNN local-linear forward
    regression X → W trained on the same training pairs (computed here)."""
    from cupjax.io.datasets import read_paper_json

    P, meta = fitted
    path = hardware_dir / "calibration" / "cup_calibration.json"
    ds = read_paper_json(path)
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    tr, te = cf.holdout_split(len(X), meta["holdout"], meta["seed"])
    bias = np.r_[0.0, 0.0, 0.0, meta["recording_torque_bias_Nm"]]
    law = cf.evaluate(np.asarray(jax.vmap(lambda x: cl.tip_wrench(P, x))(jnp.asarray(X[te]))) + bias, W[te])
    knn = cf.evaluate(cf.knn_forward(X[tr], W[tr], X[te], k=20), W[te])
    print("law", np.round(law["rel_rms"], 3), "knn", np.round(knn["rel_rms"], 3))
    assert np.all(np.array(law["rel_rms"]) <= np.array(knn["rel_rms"]) * KNN_TOLERANCE), (law, knn)
    assert np.all(np.array(law["corr"]) >= np.array(knn["corr"]) - CORR_TOLERANCE), (law, knn)


#: the law must be at least as good as kNN on every axis (issue 16)
KNN_TOLERANCE = 1.0
CORR_TOLERANCE = 0.0


def test_fit_is_far_better_than_the_analytic_law_on_held_out_real_pairs(fitted, hardware_dir):
    """What the fit does reach: on the held-out real pairs, every axis's error is below the
    analytic law's (which was not fitted) and below a global affine regression X → W
    fitted on the same training pairs."""
    from cupjax.io.datasets import read_paper_json

    P, meta = fitted
    ds = read_paper_json(hardware_dir / "calibration" / "cup_calibration.json")
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    tr, te = cf.holdout_split(len(X), meta["holdout"], meta["seed"])
    bias = np.r_[0.0, 0.0, 0.0, meta["recording_torque_bias_Nm"]]
    pred = lambda Q: np.asarray(jax.vmap(lambda x: cl.tip_wrench(Q, x))(jnp.asarray(X[te])))  # noqa: E731
    law = np.array(cf.evaluate(pred(P) + bias, W[te])["rel_rms"])
    analytic = np.array(cf.evaluate(pred(ct.CupTruthParams()), W[te])["rel_rms"])
    A = np.c_[X, np.ones(len(X))]
    B = np.linalg.lstsq(A[tr], W[tr], rcond=None)[0]
    affine = np.array(cf.evaluate(A[te] @ B, W[te])["rel_rms"])
    assert np.all(law < 0.6 * analytic), (law, analytic)
    assert np.all(law < affine), (law, affine)


def test_shipped_parameters_reproduce_eval(fitted, hardware_dir, capsys):
    """``cupjax plant-cup eval --json`` on the real file gives the held-out numbers the fit recorded."""
    from cupjax.cli import main

    _, meta = fitted
    path = hardware_dir / "calibration" / "cup_calibration.json"
    assert main(["plant-cup", "eval", "--dataset", str(path), "--json"]) == 0
    res = json.loads(capsys.readouterr().out)
    assert res["n"] == meta["n"] == 1357
    rec = meta["held_out"]["law_plus_recording_bias"]
    np.testing.assert_allclose(res["held_out"]["rel_rms"], rec["rel_rms"], rtol=1e-9)
    np.testing.assert_allclose(res["held_out"]["corr"], rec["corr"], rtol=1e-9)
    assert len(res["rel_rms"]) == 6 and len(res["corr"]) == 6


# ----------------------------------------------------------------------------- CLI bad input
def _paper_json(path, n=120, mm=True, nmm=True, seed=0):
    rng = np.random.default_rng(seed)
    p = np.c_[rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-20, -8, n)] * (1 if mm else 1e-3)
    q = np.c_[np.ones(n), rng.uniform(-0.1, 0.1, (n, 3))]
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    w = np.c_[rng.normal(0, 1, (n, 3)), rng.normal(0, 10, (n, 3)) * (1 if nmm else 1e-3)]
    path.write_text(json.dumps({"ref_cartesians": np.c_[p, q].T.tolist(), "ref_wrenches": w.T.tolist(),
                                "ref_contact_wrenches": w.T.tolist()}))
    return path


@pytest.mark.parametrize("case, verb, needle", [
    ("missing", "eval", "no such file"),
    ("garbled", "eval", "cannot read"),
    ("nokey", "fit", "missing key"),
    ("metres", "eval", "look like metres"),
    ("Nm", "fit", "look like N·m"),
    ("few", "fit", "at least 100 needed"),
    ("few5", "eval", "at least 10 needed"),
])
def test_cli_bad_input_one_line_exit_2(tmp_path, capsys, case, verb, needle):
    from cupjax.cli import main

    f = tmp_path / "cal.json"
    if case == "garbled":
        f.write_text("{ not json")
    elif case == "nokey":
        f.write_text(json.dumps({"ref_cartesians": [[0.0]]}))
    elif case == "metres":
        _paper_json(f, mm=False)
    elif case == "Nm":
        _paper_json(f, nmm=False)
    elif case == "few":
        _paper_json(f, n=40)
    elif case == "few5":
        _paper_json(f, n=5)
    out = tmp_path / "model"
    args = ["plant-cup", verb, "--dataset", str(f)] + (["--out", str(out)] if verb == "fit" else [])
    assert main(args) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err and str(f) in err, err
    assert not out.exists()


@pytest.mark.parametrize("opt, value", [("--hidden", "0"), ("--lr", "0"), ("--lr", "2")])
def test_cli_fit_bad_network_options_exit_2(tmp_path, capsys, opt, value):
    from cupjax.cli import main

    f = _paper_json(tmp_path / "cal.json")
    out = tmp_path / "model"
    assert main(["plant-cup", "fit", "--dataset", str(f), "--out", str(out), opt, value]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and opt in err and value in err, err
    assert not out.exists()


def test_cli_fit_refuses_to_overwrite_and_eval_rejects_a_bad_model(tmp_path, capsys):
    from cupjax.cli import main

    f = _paper_json(tmp_path / "cal.json")
    out = tmp_path / "model"
    out.mkdir()
    (out / "keep").write_text("x")
    assert main(["plant-cup", "fit", "--dataset", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "exists" in err and "--overwrite" in err
    assert (out / "keep").read_text() == "x"
    assert main(["plant-cup", "eval", "--dataset", str(f), "--model", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "not a cupjax checkpoint" in err


# ----------------------------------------------------------------------------- the element on another scene
def _hanging_scene(mass, radius, half_h, z_base):
    return f"""<mujoco model="hanging_cylinder">
  <option timestep="0.001" gravity="0 0 -9.81" integrator="Euler"/>
  <worldbody>
    <body name="arm" pos="0 0 {z_base}"><geom type="box" size="0.01 0.01 0.01" contype="0" conaffinity="0"/></body>
    <body name="can" pos="0 0 {z_base - half_h}">
      <freejoint/>
      <geom type="cylinder" size="{radius} {half_h}" mass="{mass}" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
</mujoco>"""


@pytest.mark.slow
@pytest.mark.parametrize("law", ["analytic", "fitted"])
def test_cup_element_holds_a_hanging_cylinder_in_another_scene(law):
    """The element between a fixed arm's cup base (pointing down) and the top face of a free
    50 g cylinder in a MuJoCo scene of its own: the simulated cylinder settles where the
    static equilibrium (cup wrench + weight = 0, solved by Newton) puts it, sealed."""
    import mujoco

    m_c, r, hh, zb = 0.05, 0.02, 0.015, 0.3
    model = mujoco.MjModel.from_xml_string(_hanging_scene(m_c, r, hh, zb))
    data = mujoco.MjData(model)
    el = cl.CupElement(cl.plant_cup_params(law), RingSeal(mu=0.8, vacuum_force=12.0, radius=0.0125, kappa=5.5))
    R_down = jnp.diag(jnp.array([1.0, -1.0, -1.0]))  # C and C': z pointing down (out of the cup / into the can)
    base = spatial.Pose(R_down, jnp.array([0.0, 0.0, zb]))
    p_lip_body = jnp.array([0.0, 0.0, hh])  # top face centre, body frame

    def lip_pose(p, R):
        return spatial.Pose(R @ R_down, p + R @ p_lip_body)

    @jax.jit
    def step(p, R, v, w, sealed):
        lp = lip_pose(p, R)
        out = el.wrenches(base, lp, v_lip=v + jnp.cross(w, lp.p - p), w_lip=w, sealed=sealed)
        return cl.shift_wrench(out.on_lip, lp.p, p), out.sealed, out.X

    # static equilibrium: unknown body pose; residual = cup wrench at the COM + weight
    weight = jnp.array([0.0, 0.0, -m_c * 9.81, 0.0, 0.0, 0.0])

    def residual(q):
        p, R = q[:3], spatial.so3_exp(q[3:])
        lp = lip_pose(p, R)
        return cl.shift_wrench(el.wrenches(base, lp).on_lip, lp.p, p) + weight

    X0 = cl.rest_deformation(el.cup)
    # start the solve at the rest deformation: C' lies −p_z above C's origin (C's z points down)
    q = jnp.array([0.0, 0.0, zb - float(X0[2]) - hh, 0.0, 0.0, 0.0])
    for _ in range(30):
        q = q - jnp.linalg.solve(jax.jacfwd(residual)(q), residual(q))
    assert float(jnp.max(jnp.abs(residual(q)))) < 1e-10
    # simulate from the cup's rest deformation, weight applied, until settled
    data.qpos[:3] = np.asarray(q[:3]) + np.array([0.0005, -0.0003, 0.001])
    sealed = 1.0
    for _ in range(3000):
        p, quat = data.qpos[:3], data.qpos[3:7]
        R = spatial.quat_to_matrix(jnp.asarray(quat))
        w_world = R @ jnp.asarray(data.qvel[3:6])
        xf, sealed, X = step(jnp.asarray(p), R, jnp.asarray(data.qvel[:3]), w_world, sealed)
        data.xfrc_applied[model.body("can").id] = np.asarray(xf)
        mujoco.mj_step(model, data)
    assert float(sealed) == 1.0
    np.testing.assert_allclose(data.qpos[:3], np.asarray(q[:3]), atol=2e-6)
    R_sim = np.asarray(spatial.quat_to_matrix(jnp.asarray(data.qpos[3:7])))
    np.testing.assert_allclose(R_sim, np.asarray(spatial.so3_exp(q[3:])), atol=1e-4)
    assert float(X[2]) > float(X0[2])  # the weight pulls the lip out of its rest compression


# ----------------------------------------------------------------------------- both engines
@pytest.mark.slow
def test_engines_agree_with_the_fitted_cup():
    """A scripted open-loop tilt of the wooden cube with the fitted cup on the C engine and
    on MJX (the scene's default pyramidal cones): one kernel, so they agree to 1e-10°."""
    from cupjax.sim import mjx_plant as M
    from cupjax.sim.plant import MujocoPlant
    from cupjax.sim.scene import Scenario, pivot_tilt_commands

    sc = Scenario.wood(cup=cl.plant_cup_params("fitted"))
    Pc, Qc = pivot_tilt_commands(sc, np.radians(30), 30)
    plant = MujocoPlant(sc)
    c = []
    for p, qq in zip(Pc, Qc):
        plant.robot.command(p, qq)
        plant.advance(sc.control_dt)
        c.append(plant.truth().tilt)
    traj = jax.jit(M.mjx_rollout)(M.make_mjx_model(sc), M.scenario_arrays(sc), M.commands_from_poses(Pc, Qc))
    c, m = np.degrees(np.array(c)), np.degrees(np.asarray(traj.tilt))
    assert np.max(np.abs(c - m)) < 1e-10
    assert c[-1] > 20.0  # the block does tilt


def test_knn_forward_reference_with_an_axis_constant_in_training():
    """A training part with one X axis at round-off (no torsion): the kNN reference stays finite
    and predicts, for queries at that constant, what it predicts with the axis dropped."""
    rng = np.random.default_rng(0)
    X = rng.normal(size=(200, 6)) * np.r_[1e-3, 1e-3, 1e-3, 0.1, 0.1, 1e-17]  # torsion: round-off only
    W = X @ rng.normal(size=(6, 6)) + 0.01 * rng.normal(size=(200, 6))
    Q = rng.normal(size=(20, 6)) * np.r_[1e-3, 1e-3, 1e-3, 0.1, 0.1, 0.0]
    got = cf.knn_forward(X, W, Q, k=20)
    assert np.all(np.isfinite(got))
    np.testing.assert_allclose(got, cf.knn_forward(X[:, :5], W, Q[:, :5], k=20), rtol=1e-9, atol=1e-12)
