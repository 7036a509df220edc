"""The simulated plant: ground-truth cup law, both engines, seal, sensor, scenario validation."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import spatial
from cupjax.experiments.rollout import main_job_scenario
from cupjax.sim import cup_truth as ct
from cupjax.sim import mjx_plant as M
from cupjax.sim import sensor as S
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.scene import Scenario, pivot_tilt_commands
from cupjax.types import Robot, VacuumSensor, WrenchSensor

P = ct.CupTruthParams()
_E = jax.jit(ct.energy)


def _pose_of(X):
    g = spatial.deformation_pose(X)
    return g.R, g.p


def _X_of(R, p):
    return jnp.concatenate([p, spatial.so3_log(R)])


# ----------------------------------------------------------------------------- cup law
def _fd_generalized_force(X, moved, h=1e-6):
    """−dE/dε along the 6 unit perturbations: ``moved(R, p, e)`` → perturbed X."""
    R, p = _pose_of(X)
    out = []
    for i in range(6):
        e = np.zeros(6)
        e[i] = h
        out.append(-(_E(P, moved(R, p, e)) - _E(P, moved(R, p, -e))) / (2 * h))
    return np.array(out)


def test_object_wrench_is_minus_energy_gradient_under_body_perturbation():
    X = jnp.array([0.002, -0.003, -0.015, 0.3, -0.5, 0.02])

    def moved(R, p, e):  # g_rel ← g_rel · exp(e), e a pure translation or pure rotation
        return _X_of(R @ spatial.so3_exp(e[3:]), p + R @ e[:3])

    np.testing.assert_allclose(ct.object_wrench(P, X), _fd_generalized_force(X, moved), rtol=1e-5, atol=1e-8)


def test_tip_wrench_is_minus_energy_gradient_under_hand_perturbation():
    X = jnp.array([-0.001, 0.002, -0.012, -0.4, 0.2, -0.01])

    def moved(R, p, e):  # C ← C · exp(e): g_rel ← exp(−e) g_rel
        Re = spatial.so3_exp(e[3:])
        return _X_of(Re.T @ R, Re.T @ (p - e[:3]))

    np.testing.assert_allclose(ct.tip_wrench(P, X), _fd_generalized_force(X, moved), rtol=1e-5, atol=1e-8)


def _work_along(path):
    """Σ λ(mid)·ξ along a path of deformations (body increments of C', midpoint rule)."""
    path = jnp.asarray(path)
    a, b = path[:-1], path[1:]
    Ra, Rb = spatial.so3_exp(a[:, 3:]), spatial.so3_exp(b[:, 3:])
    w = spatial.so3_log(jnp.swapaxes(Ra, -1, -2) @ Rb)
    Rm = Ra @ spatial.so3_exp(0.5 * w)
    v = jnp.einsum("nji,nj->ni", Rm, b[:, :3] - a[:, :3])
    mid = jnp.concatenate([0.5 * (a[:, :3] + b[:, :3]), spatial.so3_log(Rm)], -1)
    lam = jax.jit(jax.vmap(lambda x: ct.object_wrench(P, x)))(mid)
    return float(jnp.sum(lam * jnp.concatenate([v, w], -1)))


def test_conservative_closed_loop_work_vanishes():
    s = np.linspace(0, 2 * np.pi, 801)
    loop = np.stack([0.003 * np.cos(s), 0.002 * np.sin(2 * s), -0.014 + 0.004 * np.sin(s),
                     0.5 * np.sin(s), 0.4 * np.cos(s) - 0.4, 0.02 * np.sin(3 * s)], -1)
    w_loop = _work_along(loop)
    half = loop[:401]
    w_half = _work_along(half)
    dE = float(ct.energy(P, half[0]) - ct.energy(P, half[-1]))
    assert abs(w_half) > 1e-3  # the path does real work …
    assert w_half == pytest.approx(dE, rel=1e-4)  # … equal to the energy drop
    assert abs(w_loop) < 1e-4 * abs(w_half)  # and none around the closed loop


def test_signs_rest_and_suction():
    X0 = ct.rest_deformation(P)
    assert -0.02 < float(X0[2]) < -0.007  # compressed at rest like the real cup
    np.testing.assert_allclose(ct.tip_wrench(P, X0), np.zeros(6), atol=1e-9)
    W_free = ct.tip_wrench(P, jnp.zeros(6))
    assert float(W_free[2]) == pytest.approx(12.0, rel=1e-2)  # vacuum: f_z ≈ +V at zero deformation
    more = X0.at[2].add(-0.004)
    assert float(ct.object_wrench(P, more)[2]) > 0  # compressed beyond rest: object pushed away (+z of C')
    assert float(ct.tip_wrench(P, more)[2]) < 0  # conventions: f_z < 0 when compressed


def test_nonlinear_stiffening_coupling_torsion():
    X0 = ct.rest_deformation(P)
    H = jax.jit(jax.hessian(ct.sealed_energy, 1))
    k_soft = float(H(P, X0.at[2].set(-0.008))[2, 2])
    k_hard = float(H(P, X0.at[2].set(-0.022))[2, 2])
    assert k_hard > 1.3 * k_soft  # stiffens in compression (closed form: ×1.37)
    Hr = np.asarray(H(P, X0))
    assert 300 < Hr[0, 0] < 3000 and 300 < Hr[2, 2] < 3000  # 10³ N/m
    assert 0.03 < Hr[3, 3] < 0.3  # 0.1 N·m/rad bending
    assert Hr[5, 5] > 5 * Hr[3, 3]  # near-rigid torsion
    assert abs(Hr[0, 4]) > 0  # shear–bending coupling
    assert np.all(np.linalg.eigvalsh(Hr) > 0)
    # bending beyond 40° stays well defined and monotone
    t = [float(w[4]) for w in jax.vmap(lambda a: ct.tip_wrench(P, X0.at[4].set(a)))(jnp.radians(jnp.array([20.0, 40, 60])))]
    assert t[0] < t[1] < t[2] and np.all(np.isfinite(t))
    # not a linear law
    W1 = ct.tip_wrench(P, X0 + jnp.array([0.002, 0, -0.004, 0, 0.3, 0]))
    W2 = ct.tip_wrench(P, X0 + 2 * jnp.array([0.002, 0, -0.004, 0, 0.3, 0]))
    assert float(jnp.linalg.norm(W2 - 2 * W1)) > 0.05 * float(jnp.linalg.norm(W1))


def test_unsealed_cup_only_pushes():
    X0 = ct.rest_deformation(P)
    pushed = ct.object_wrench(P, X0, 0.0)
    assert float(pushed[2]) > 0  # still compressed → pushes
    pulled = ct.object_wrench(P, jnp.array([0.0, 0, 0.01, 0, 0, 0]), 0.0)
    assert 0.0 <= float(pulled[2]) < 1e-3  # cannot pull once the seal is gone (smooth-max residue only)
    np.testing.assert_allclose(np.asarray(pulled)[[0, 1, 3, 4, 5]], 0.0, atol=1e-9)


# ----------------------------------------------------------------------------- engines
@pytest.fixture(scope="module")
def tilt_runs():
    """A scripted open-loop 60° tilt on the main job's plant (sticky contact: elliptic cones,
    impratio 10) in both engines.  One compiled MJX function serves every MJX test here: the
    ``jax.jvp`` of the whole rollout w.r.t. the table offset (its primal is the rollout)."""
    sc = main_job_scenario()
    assert sc.contact_cone == "elliptic" and sc.contact_impratio == 10.0
    Pc, Qc = pivot_tilt_commands(sc, np.radians(60), 60)
    plant = MujocoPlant(sc)
    c_tilt, speeds, margins = [], [], []
    for p, q in zip(Pc, Qc):
        assert plant.robot.command(p, q)
        plant.advance(sc.control_dt)
        tr = plant.truth()
        c_tilt.append(tr.tilt)
        speeds.append(tr.block_speed)
        margins.append(tr.seal_margin)
    model = M.make_mjx_model(sc)
    sa = M.scenario_arrays(sc)
    cmd = M.commands_from_poses(Pc, Qc)

    def traj_of(offset):
        return M.mjx_rollout(model, dataclasses.replace(sa, table_offset=offset), cmd)

    jvp = jax.jit(lambda o: jax.jvp(traj_of, (o,), (jnp.ones(()),)))
    traj, dtraj = jvp(jnp.asarray(0.0))
    return dict(sc=sc, plant=plant, c_tilt=np.array(c_tilt), speeds=np.array(speeds), traj=traj, dtraj=dtraj,
                jvp=jvp)


@pytest.mark.slow
def test_engines_agree_over_60_degree_tilt(tilt_runs):
    c = np.degrees(tilt_runs["c_tilt"])
    m = np.degrees(np.asarray(tilt_runs["traj"].tilt))
    # elliptic cones: the two engines' Newton solvers differ in detail (3.7e-4° measured;
    # the pyramidal default agreed to 1e-13°, docs/plant.md)
    assert np.max(np.abs(c - m)) < 0.01
    assert 55 < c[-1] < 65  # the scripted open-loop tilt does tilt the block
    assert np.all(np.diff(c) > 0)
    assert bool(np.all(np.asarray(tilt_runs["traj"].sealed) == 1.0))


@pytest.mark.slow
def test_quasi_static_and_no_warnings(tilt_runs):
    plant = tilt_runs["plant"]
    assert all(v == 0 for v in plant.warnings().values()), plant.warnings()
    assert plant.truth().sealed and plant.seal_break_time is None
    # speed of the block at the end of each control period: settled (the sticky pivot
    # creeps 0.2 mm over the whole tilt, against ≈ 4 mm/period of commanded motion)
    assert np.max(tilt_runs["speeds"]) < 3e-3
    # holding the last command for another period: the block only follows what is left of
    # the hand's first-order lag, e^(−T/τ) of the last step (40 ms lag, 0.1 s period: 8 %),
    # to within 0.03° — it does not run on by itself
    sc = tilt_runs["sc"]
    before = plant.truth().tilt
    last_step = np.degrees(tilt_runs["c_tilt"][-1] - tilt_runs["c_tilt"][-2])
    plant.advance(sc.control_dt)
    residual = np.exp(-sc.control_dt / sc.hand_tau) * abs(last_step)
    assert abs(np.degrees(plant.truth().tilt - before)) < residual + 0.03


@pytest.mark.slow
def test_mjx_forward_derivative_matches_finite_differences(tilt_runs):
    jvp = tilt_runs["jvp"]
    d = float(tilt_runs["dtraj"].tilt[-1])
    h = 2e-4
    fd = (float(jvp(jnp.asarray(h))[0].tilt[-1]) - float(jvp(jnp.asarray(-h))[0].tilt[-1])) / (2 * h)
    assert np.isfinite(d) and abs(d) > 1e-3
    assert d == pytest.approx(fd, rel=0.05)
    # every tangent is finite (MJX's elliptic-cone solver takes sqrt(0) on idle contacts;
    # cupjax.sim.mjx_plant makes its derivative 0 there)
    assert all(bool(jnp.all(jnp.isfinite(x))) for x in tilt_runs["dtraj"])


# ----------------------------------------------------------------------------- seal
def test_seal_breaks_when_pulled_beyond_ring_limits():
    sc = Scenario.wood(cup=P)  # the analytic law and its seal (V = 12 N)
    plant = MujocoPlant(sc, fixture=True, settle=0.05)
    assert plant.truth().sealed and plant.vacuum.read().sealed
    s0 = plant.robot.read()
    p0, q0 = s0.pose_p, s0.pose_q
    # pull straight up by 20 mm: f_pull grows past V = 12 N
    margins = []
    for dz in np.linspace(0, 0.02, 21)[1:]:
        plant.robot.command(p0 + np.array([0, 0, dz]), q0)
        plant.advance(0.05)
        margins.append(plant.truth().seal_margin)
        if not plant.truth().sealed:
            break
    tr = plant.truth()
    assert not tr.sealed and plant.seal_break_time is not None
    assert margins[0] > 0  # it held at first
    plant.advance(0.2)
    vac = plant.vacuum.read()
    assert not vac.sealed and vac.pressure_pa < 0.2 * plant.nominal_pressure
    # unsealed: the cup can only push — no pull on the fixture any more
    assert plant.truth().cup_wrench[2] > -1e-3


def test_seal_breaks_in_shear():
    sc = Scenario.wood()
    plant = MujocoPlant(sc, fixture=True, settle=0.05)
    s = plant.robot.read()
    for dx in np.linspace(0, 0.008, 17)[1:]:
        plant.robot.command(s.pose_p + np.array([dx, 0, 0]), s.pose_q)
        plant.advance(0.05)
    assert not plant.truth().sealed
    # 4.5 N-ish shear limit at ~1.2e3 N/m: a break between 2 and 8 mm of shear
    assert 0.0 < plant.seal_break_time


# ----------------------------------------------------------------------------- protocols, sensor
def test_protocols_and_commands():
    sc = Scenario.wood()
    plant = MujocoPlant(sc, settle=0.02)
    assert isinstance(plant.robot, Robot) and isinstance(plant.ft, WrenchSensor)
    assert isinstance(plant.vacuum, VacuumSensor)
    s = plant.robot.read()
    assert s is not None and plant.robot.read() is None  # nothing new without time passing
    plant.advance(sc.robot_dt)
    assert plant.robot.read().seq == s.seq + 1
    assert not plant.robot.command(np.array([np.nan, 0, 0]), s.pose_q)
    assert not plant.robot.command(s.pose_p, np.array([2.0, 0, 0, 0]))
    assert plant.robot.command(s.pose_p + np.array([0.0, 0.0, 0.001]), s.pose_q)
    plant.robot.stop()
    assert not plant.robot.command(s.pose_p, s.pose_q)
    w = plant.ft.read()
    assert w.wrench.shape == (6,) and not w.saturated


def test_sensor_noise_statistics_and_tare():
    sc = Scenario.wood(sensor_seed=3)
    plant = MujocoPlant(sc, fixture=True, settle=0.05)
    true = plant._last[36:42].copy()  # noise-free flange wrench (constant: fixture, hand still)
    samples = []
    for _ in range(3000):
        plant.advance(sc.sensor_dt)
        samples.append(plant.ft.read().wrench)
    Wm = np.array(samples)
    np.testing.assert_allclose(Wm.std(0), S.NOISE_STD, rtol=0.1)
    rho = np.array([np.corrcoef(Wm[:-1, i], Wm[1:, i])[0, 1] for i in range(6)])
    np.testing.assert_allclose(rho, S.NOISE_RHO1, atol=0.06)
    # tared before contact: the mean reading is the true flange wrench (bias removed)
    # (plus the tare's own error: the mean of 200 noisy samples)
    assert np.all(np.abs(Wm.mean(0) - true) < 5 * S.NOISE_STD / np.sqrt(200)), Wm.mean(0) - true
    plant.ft.tare()
    plant.advance(sc.sensor_dt)
    assert np.all(np.abs(plant.ft.read().wrench) < 6 * S.NOISE_STD)


def test_sensor_saturates():
    m = S.FTSensorModel(seed=0)
    r, sat = m.raw(np.array([0, 0, 500.0, 0, 0, 0]))
    assert sat and r[2] == S.SATURATION[2]


@pytest.mark.hardware_data
def test_noise_constants_match_the_real_bag(hardware_dir):
    st = S.noise_stats_from_bag(hardware_dir / "calibration" / "sensorNoise.bag")
    np.testing.assert_allclose(st["std"], S.NOISE_STD, rtol=0.02)
    np.testing.assert_allclose(st["rho1"], S.NOISE_RHO1, atol=0.01)
    np.testing.assert_allclose(st["mean"], S.BAG_MEAN, atol=1e-4)
    assert 900 < st["rate_hz"] < 1100


# ----------------------------------------------------------------------------- scenario validation
@pytest.mark.parametrize(
    "kw, name",
    [
        (dict(mass=-0.1), "mass"),
        (dict(pad_thickness=0.09), "pad_thickness"),
        (dict(table_offset=float("nan")), "table_offset"),
        (dict(table_offset=2.0), "table_offset"),
        (dict(friction=-1.0), "friction"),
        (dict(size_scale=0.0), "size_scale"),
        (dict(cup_stiffness_scale=float("inf")), "cup_stiffness_scale"),
        (dict(control_dt=0.0005), "control_dt"),
        (dict(sensor_dt=0.0015), "sensor_dt"),
        (dict(contact_position=(0.05, 0.0, 0.0384)), "contact_position"),
        (dict(cup=ct.CupTruthParams(k_axial=-1.0)), "k_axial"),
        (dict(cup=ct.CupTruthParams(k_couple=10.0)), "k_couple"),
        (dict(ft_lowpass_hz=-1.0), "ft_lowpass_hz"),
        (dict(ft_lowpass_hz=800.0), "ft_lowpass_hz"),
        (dict(contact_cone="square"), "contact_cone"),
        (dict(contact_impratio=0.5), "contact_impratio"),
        (dict(contact_solimp=(0.99, 0.9, 0.001)), "contact_solimp"),
    ],
)
def test_bad_scenario_rejected_naming_the_parameter(kw, name):
    with pytest.raises(ValueError, match=name):
        Scenario(**kw)  # the defaults are the wooden cube


def test_presets_and_derived_geometry():
    sc = Scenario.metal(table_offset=0.001, pad_thickness=0.008, cup=P)
    assert sc.true_mass == pytest.approx(0.978)
    R, p = sc.true_contact_in_object()
    assert p[2] == pytest.approx(0.025 + 0.008)  # C' on the pad
    assert sc.true_block_start()[2] == pytest.approx(0.001 + 0.025)
    assert sc.true_cup().k_axial < sc.cup.k_axial  # the foam is in series
    with pytest.raises(ValueError, match="contact"):
        Scenario.wood(contact=7)


@pytest.mark.parametrize("t", [0.5e-3, 2e-3, 8e-3, 10e-3])
def test_the_pad_is_a_foam_layer_whose_stiffness_falls_with_its_thickness(t):
    """The pad's compliance is a foam layer's, t / (E π r²) axially and 4 t / (E π r⁴) in
    bending (closed form): linear in the thickness, so a thin pad is stiff and no pad has no
    compliance; the default modulus puts the paper's 8 mm pad at 3000 N/m.  The analytic law
    is the cup in series with it, k_z k_p / (k_z + k_p)."""
    from cupjax.sim.scene import PAD_MODULUS, pad_compliance

    r = 0.01245
    ax, b = pad_compliance(t, PAD_MODULUS, r)
    assert ax == pytest.approx(t / (PAD_MODULUS * np.pi * r**2), rel=1e-14)
    assert b == pytest.approx(t / (PAD_MODULUS * np.pi * r**4 / 4), rel=1e-14)
    assert ax == pytest.approx((t / 8e-3) / 3000.0, rel=1e-12)  # 8 mm: 3000 N/m
    assert pad_compliance(0.0, PAD_MODULUS, r) == (0.0, 0.0)
    sc = Scenario.wood(pad_thickness=t, cup=P)
    kz = float(P.k_axial) * float(P.stiffness_scale)
    kp = 1.0 / ax
    assert float(sc.true_cup().k_axial) * float(P.stiffness_scale) == pytest.approx(kz * kp / (kz + kp), rel=1e-12)
    soft = Scenario.wood(pad_thickness=t, pad_modulus=PAD_MODULUS / 2, cup=P)
    assert float(soft.true_cup().k_axial) < float(sc.true_cup().k_axial)
    from cupjax.cli.options import CONCEPTS

    assert f"{PAD_MODULUS / 1e3:.1f} kPa" in CONCEPTS["pad-mm"]  # the CLI's help states the same foam


def test_sensor_lowpass_cuts_noise_and_follows_a_static_load():
    """The F/T's on-board low-pass: a cup at rest reads the same mean wrench with less noise."""
    def readings(fc):
        plant = MujocoPlant(Scenario.wood(ft_lowpass_hz=fc, sensor_seed=3), settle=0.1, fixture=True)
        out = []
        for _ in range(300):
            plant.advance(0.002)
            out.append(plant.ft.read().wrench)
        return np.asarray(out[50:])

    raw, filt = readings(0.0), readings(10.0)
    assert np.all(filt.std(0) < 0.5 * raw.std(0))
    assert np.all(np.abs(filt.mean(0) - raw.mean(0)) < np.r_[[0.01] * 3, [5e-4] * 3])  # N, N·m


def test_sticky_contact_keeps_the_pivot_edge_in_place():
    """μ = 1 and forces inside the cone: the pivot edge must stick.  MuJoCo's default soft
    pyramidal contact lets it creep by millimetres over a tilt; the elliptic, impratio-10
    contact the tilt experiment uses holds it (docs/plant.md)."""
    def drift(**kw):
        sc = Scenario.wood(**kw)
        plant = MujocoPlant(sc)
        h = np.asarray(sc.half_size)

        def corner():
            t = plant.truth()
            return t.block_pos + t.block_R @ np.array([h[0], 0.0, -h[2]])

        c0, worst = corner(), 0.0
        for p, q in zip(*pivot_tilt_commands(sc, np.radians(20), 20)):
            plant.robot.command(p, q)
            plant.advance(sc.control_dt)
            worst = max(worst, float(np.linalg.norm(corner() - c0)))
        return worst

    soft = drift()
    sticky = drift(contact_cone="elliptic", contact_impratio=10.0, contact_solimp=(0.99, 0.9999, 0.001))
    assert sticky < 0.5e-3 < soft
