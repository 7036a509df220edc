"""Closed-loop episodes on the MJX plant (the main job's sticky contact and F/T filter):
vmap = loop (the batch compiled with ``config.QUICK_COMPILE_CPU``, the loop with XLA's
defaults), forward derivatives = finite differences, sharded = unsharded (2 host devices
in a subprocess), the sensor filter's closed form = the C plant's recursion.

Compile budget: one batched function (``rollout_batch``) and one single-episode function
(the ``jax.jvp`` of ``rollout``, whose primal is the episode) serve every closed-loop test
here; the fitted plant cup's tests compile its plant arrays, its cup wrench and one open-loop
replay (``config.QUICKEST_COMPILE_CPU``) per pad setting."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.config import QUICK_COMPILE_CPU
from cupjax.core import system as S
from cupjax.core.controller import ControllerParams
from cupjax.core.plan import TiltPlan
from cupjax.experiments import rollout as R
from cupjax.experiments.config import make_task
from cupjax.io.datasets import load_dataset, save_dataset

# short, fast episodes on the main job's plant (sticky contact): 2 ms physics, 20 ms control
# period, a 4° plan; the F/T low-pass scaled with the period (50 Hz: τ = 3.2 ms of 20 ms, as
# the main job's 10 Hz is 16 ms of 100 ms — at 10 Hz this loop lags and the tilt falls back)
# the analytic cup law, which the controller's linear cup model below (LinearCup.default) tilts;
# the fitted law's episodes: test_fitted_episode_plant_equals_the_c_engine and tests/test_sweep.py
SC = R.main_job_scenario(physics_dt=0.002, control_dt=0.02, sensor_dt=0.002, robot_dt=0.002, ft_lowpass_hz=50.0,
                         plant_cup="analytic")


def _same(a, b, name):
    """vmap = loop = sharded (and the quick CPU compiler options = XLA's defaults): two
    compilations of one episode agree up to MJX's solver
    tolerance (elliptic cones, Newton to 1e-10: measured ≤ 6e-7 N on readings of ~9 N),
    so each field is compared to 1e-5 relative, 1e-6 of its largest value absolute; a
    mixed-up batch would be off by the scenarios' differences (> 1e-3 rad of tilt)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6 * max(float(np.max(np.abs(b))), 1e-3), err_msg=name)


def _setup(backend="interior", goal=4.0, settle_steps=2):
    params = ControllerParams.make(make_task(SC), S.LinearCup.default(), TiltPlan.make(goal_deg=goal, rate_deg=1.0,
                                                                                       ramp_steps=1),
                                   backend=backend)
    return params, R.make_episode(SC, params=params, settle_steps=settle_steps, settle=0.04)


def _batch(n):
    rng = np.random.default_rng(1)
    return [R.episode_scenario(rng.uniform(-2e-3, 2e-3), rng.uniform(0, 6e-3), rng.uniform(0.8, 1.2),
                               rng.uniform(0.8, 1.2), 1.0, int(i)) for i in range(n)]


def _x(es):
    return jnp.stack([getattr(es, k) for k in R.SWEPT])


@pytest.fixture(scope="module")
def setup():
    params, ep = _setup()
    # the jvp of one episode w.r.t. the swept vector x (5,), noise on (a fixed key: the
    # noise does not depend on x); its primal output is the episode itself
    jvp = jax.jit(lambda x, key, v: jax.jvp(
        lambda y: R.rollout(params, ep, R.EpisodeScenario(*(y[i] for i in range(5)), key)), (x,), (v,)))
    items = _batch(3)
    # item 3: item 0's scenario with another noise seed
    items.append(dataclasses.replace(items[0], key=jax.random.key_data(jax.random.PRNGKey(99))))
    # the batch is compiled with cupjax.config.QUICK_COMPILE_CPU, the jvp with XLA's defaults
    ep_quick = ep._replace(compiler_options=tuple(QUICK_COMPILE_CPU.items()))
    tb = R.rollout_batch(params, ep_quick, R.stack_scenarios(items), shard=False)
    return params, ep, jvp, items, tb


def test_sensor_filter_closed_form_equals_the_recursion():
    base = R.main_job_scenario(physics_dt=0.001, control_dt=0.1, sensor_dt=0.002, robot_dt=0.004)
    b_n, w = R._lowpass_weights(base, base.substeps)
    a = 1.0 - np.exp(-2 * np.pi * base.ft_lowpass_hz * base.sensor_dt)
    rng = np.random.default_rng(0)
    x, y0 = rng.standard_normal((base.substeps, 6)), rng.standard_normal(6)
    y = y0.copy()
    for i in range(base.substeps):  # the C plant: one update per sensor sample (every 2nd step)
        if (i + 1) % 2 == 0:
            y = y + a * (x[i] - y)
    np.testing.assert_allclose(b_n * y0 + w @ x, y, rtol=1e-12, atol=1e-14)
    assert R._lowpass_weights(base.replace(ft_lowpass_hz=0.0), base.substeps) is None
    # the std of one filtered reading: simulate the MA(1) noise through the filter
    from cupjax.sim.sensor import FTSensorModel

    m = FTSensorModel(seed=1, bias=np.zeros(6))
    lp, out = np.zeros(6), []
    a1 = 1.0 - np.exp(-2 * np.pi * base.ft_lowpass_hz * 0.001)
    for k in range(60000):
        lp = lp + a1 * (m.raw(np.zeros(6))[0] - lp)
        if k > 200 and k % 50 == 0:
            out.append(lp.copy())
    sd = R.reading_noise_std(base.replace(sensor_dt=0.001))
    np.testing.assert_allclose(np.std(out, axis=0), sd, rtol=0.08)
    assert np.all(sd < 0.5 * R.reading_noise_std(base.replace(ft_lowpass_hz=0.0)))


@pytest.mark.slow
def test_vmap_equals_python_loop(setup):
    params, ep, jvp, items, tb = setup
    zero = jnp.zeros(5)
    for i, e in enumerate(items[:3]):
        ti, _ = jvp(_x(e), e.key, zero)
        for name, a, b in zip(ti._fields, ti, tb):
            _same(b[i], a, name)
    # the episodes differ (the scenarios do), the block tilted, the seal held
    tilt = np.degrees(np.asarray(tb.tilt[:, -1]))
    assert np.ptp(tilt[:3]) > 1e-3 and np.all(tilt > 1.0)
    assert np.all(np.asarray(tb.sealed) == 1.0)
    assert np.all(np.asarray(tb.table_normal) > 0.1)  # the block stands on the table (elliptic rows read)
    # the controller read noisy wrenches: same scenario, another seed → another reading
    assert not np.allclose(np.asarray(tb.wrench[3]), np.asarray(tb.wrench[0]))


@pytest.mark.slow
def test_forward_derivatives_match_finite_differences(setup):
    params, ep, jvp, items, _ = setup
    es = R.episode_scenario(0.0, 3e-3, 1.0, 1.0, 1.0, 0)
    x0 = _x(es)

    def final(x):
        return float(jvp(x, es.key, jnp.zeros(5))[0].tilt[-1])

    # directional derivatives (one jvp each) along the table offset and the stiffness scale;
    # the closed loop is only piecewise smooth (QP active sets): 5 % / 10 %
    for i, h, rel in ((0, 1e-4, 0.05), (3, 1e-2, 0.10)):
        e = jnp.zeros(5).at[i].set(1.0)
        tr, dtr = jvp(x0, es.key, e)
        d = float(dtr.tilt[-1])
        fd = (final(x0 + h * e) - final(x0 - h * e)) / (2 * h)
        assert np.isfinite(d) and abs(fd) > 1e-4
        assert d == pytest.approx(fd, rel=rel, abs=1e-5)
        assert all(bool(jnp.all(jnp.isfinite(t))) for t in dtr)


def test_bad_episode_inputs():
    with pytest.raises(ValueError, match="nominal"):
        R.make_episode(SC.replace(pad_thickness=1e-3), n_steps=3)
    with pytest.raises(ValueError, match="n_steps"):
        R.make_episode(SC)
    with pytest.raises(ValueError, match="sensor_dt"):
        R.make_episode(SC.replace(control_dt=0.006, sensor_dt=0.004), n_steps=3)


_SHARD = textwrap.dedent("""
    import os, sys
    os.environ["XLA_FLAGS"] = "--xla_force_host_platform_device_count=2"
    import jax, numpy as np
    import cupjax
    cupjax.configure()
    from tests import test_rollout as T
    assert len(jax.devices()) == 2, jax.devices()
    params, ep = T._setup()
    es = T.R.stack_scenarios(T._batch(3))   # odd: padded to 4 over 2 devices
    a = T.R.rollout_batch(params, ep, es, shard=True)
    np.savez(sys.argv[1], devices=len(jax.devices()), **{k: np.asarray(v, float) for k, v in a._asdict().items()})
""")


@pytest.mark.slow
def test_sharded_equals_unsharded_on_two_host_devices(setup, tmp_path):
    _, _, _, _, tb = setup
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    env = dict(os.environ, XLA_FLAGS="--xla_force_host_platform_device_count=2", PYTHONPATH=root)
    path = tmp_path / "sharded.npz"
    out = subprocess.run([sys.executable, "-c", _SHARD, str(path)], cwd=root, env=env, capture_output=True,
                         text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]
    z = np.load(path)
    assert int(z["devices"]) == 2 and z["tilt"].shape[0] == 3
    # the sharded batch (2 devices, another process) equals the unsharded one (1 device, here)
    for k, v in tb._asdict().items():
        _same(z[k], np.asarray(v)[:3], k)


def test_early_exit_line_search_equals_mjx_scan():
    """``mjx_plant._while_loop_early`` (the line search's loop as a while_loop, so a vmapped
    batch stops once every member is done) returns exactly what MJX's scan-based loop
    returns, batched or not, with the cap binding or not, and forward-differentiates."""
    from cupjax.sim import mjx_plant as M

    def scan(cond_fun, body_fun, init_val, max_iter):  # mujoco-mjx 3.17's solver._while_loop_scan
        def _iter(val):
            nxt = body_fun(val)
            return nxt, cond_fun(nxt)

        def _fun(tup, it):
            val, c = tup
            return jax.lax.cond(c, _iter, lambda v: (v, False), val), it

        return jax.lax.scan(_fun, (init_val, cond_fun(init_val)), None, length=max_iter)[0][0]

    def cond(v):
        return v[0] < v[1]

    def body(v):
        return (v[0] * 1.7 + 0.3, v[1])

    x = jnp.array([0.1, 1.0, 5.0, 40.0, 1e4])  # 0 … many iterations; the cap (6) binds for the small ones
    lim = jnp.full_like(x, 900.0)
    a = jax.vmap(lambda s, t: M._while_loop_early(cond, body, (s, t), 6))(x, lim)
    b = jax.vmap(lambda s, t: scan(cond, body, (s, t), 6))(x, lim)
    np.testing.assert_array_equal(np.asarray(a[0]), np.asarray(b[0]))
    for xi, ai in zip(np.asarray(x), np.asarray(a[0])):  # the plain loop
        v, n = float(xi), 0
        while v < 900.0 and n < 6:
            v, n = v * 1.7 + 0.3, n + 1
        assert ai == pytest.approx(v, rel=1e-15)
    one = M._while_loop_early(cond, body, (jnp.asarray(2.0), jnp.asarray(900.0)), 6)
    assert float(one[0]) == float(scan(cond, body, (jnp.asarray(2.0), jnp.asarray(900.0)), 6)[0])
    # forward mode through the early-exit loop: d/dx0 of 6 affine steps = 1.7^n
    f = lambda s: M._while_loop_early(cond, body, (s, jnp.asarray(900.0)), 6)[0]  # noqa: E731
    y, dy = jax.jvp(f, (jnp.asarray(2.0),), (jnp.asarray(1.0),))
    n = 0
    v = 2.0
    while v < 900.0 and n < 6:
        v, n = v * 1.7 + 0.3, n + 1
    assert float(y) == pytest.approx(v) and float(dy) == pytest.approx(1.7**n)


def test_mjx_solver_settings():
    from cupjax.sim import mjx_plant as M
    from cupjax.sim.scene import build_model

    mm = build_model(SC)
    M.MjxSolver(ls_iterations=14, tolerance=1e-8).apply(mm)
    assert (mm.opt.iterations, mm.opt.ls_iterations, mm.opt.tolerance) == (50, 14, 1e-8)  # iterations: the scene's
    for bad in (dict(iterations=0), dict(ls_iterations=-1), dict(tolerance=0.0)):
        with pytest.raises(ValueError, match="MjxSolver"):
            M.MjxSolver(**bad).apply(mm)


def test_default_cup_model_follows_the_main_jobs_coordinates(tmp_path):
    from cupjax.experiments.config import TiltConfig

    ds = R.synthetic_cup_dataset(n=200, seed=1)
    path = tmp_path / "ds"
    save_dataset(ds, path)
    assert R.default_cup_model(path).coords == TiltConfig().cup_coords == "conjugate"
    m = R.default_cup_model(path, coords="physical")
    assert m.coords == "physical" and m.Wfit is None
    assert load_dataset(path).n == 200
    with pytest.raises(ValueError, match="coords"):
        R.default_cup_model(path, coords="body")


# ----------------------------------------------------------------------------- the fitted plant cup
# the main job's plant with the cup law fitted to the paper's real cup (and that law's own seal)
SC_FIT = R.main_job_scenario(plant_cup="fitted", physics_dt=0.002, control_dt=0.02, sensor_dt=0.002,
                             robot_dt=0.002, ft_lowpass_hz=50.0)


def _leaves(tree):
    return {jax.tree_util.keystr(k): np.asarray(v) for k, v in jax.tree_util.tree_flatten_with_path(tree)[0]}


@pytest.mark.parametrize("errors", [{}, dict(stiffness_scale=1.2), dict(pad=8e-3), dict(pad=1.5e-3),
                                    dict(pad=8e-3, stiffness_scale=0.8, table_offset=1e-3, friction=0.7)],
                         ids=["none", "stiffness-1.2", "pad-8mm", "pad-1.5mm", "all"])
def test_plant_arrays_of_the_fitted_cup_equal_the_c_scenarios(errors):
    """``plant_arrays`` (jnp, traced) of the fitted plant equals ``mjx_plant.scenario_arrays`` of the
    C engine's Scenario with the same errors (``Scenario.true_cup``: stiffness, pad in series),
    field by field, with the plant cup's own seal; an episode that may carry a pad traces the
    pad's Newton steps with zero compliance where there is none."""
    from cupjax.sim import mjx_plant as M
    from cupjax.sim.cup_fitted import PAD_ITERS, FittedCupParams
    from cupjax.sim.scene import PAPER_CUP_SEAL

    es = R.episode_scenario(**errors)
    sc = SC_FIT.replace(table_offset=float(es.table_offset), pad_thickness=float(es.pad),
                        cup_stiffness_scale=float(es.stiffness_scale), friction=float(es.friction))
    ref = M.scenario_arrays(sc)
    assert isinstance(ref.kernel.cup, FittedCupParams) and sc.seal is PAPER_CUP_SEAL
    for pad in (True, False):
        if not pad and es.pad > 0:
            continue
        ep = R.make_episode(SC_FIT, n_steps=1, settle=0.04, pad=pad)
        got = jax.jit(lambda e, ep=ep: R.plant_arrays(ep, e))(es)  # traced, as in an episode
        assert got.kernel.cup.pad_iters == (PAD_ITERS if pad else 0)
        a, b = _leaves(got), _leaves(ref)
        assert a.keys() == b.keys()
        for k in b:
            np.testing.assert_allclose(a[k], b[k], rtol=1e-14, atol=0, err_msg=k)
        np.testing.assert_array_equal(np.asarray(got.kernel.seal.vacuum_force), PAPER_CUP_SEAL.vacuum_force)
        if es.pad > 0:
            assert got.kernel.cup.pad_iters == ref.kernel.cup.pad_iters
        else:
            assert np.all(np.asarray(got.kernel.cup.pad_compliance) == 0.0)


@pytest.mark.parametrize("pad", [0.0, 1.5e-3, 8e-3], ids=["no-pad", "pad-1.5mm", "pad-8mm"])
def test_plant_arrays_of_the_analytic_cup_equal_the_c_scenarios(pad):
    """The analytic plant's traced pad (``plant_arrays``: the series factors 1 / (1 + k c_p) of
    the foam layer's compliance) equals the C engine's ``Scenario.true_cup`` field by field."""
    from cupjax.sim import mjx_plant as M

    es = R.episode_scenario(pad=pad, stiffness_scale=0.9)
    ref = M.scenario_arrays(SC.replace(pad_thickness=pad, cup_stiffness_scale=0.9))
    ep = R.make_episode(SC, n_steps=1, settle=0.04)
    got = jax.jit(lambda e: R.plant_arrays(ep, e))(es)
    a, b = _leaves(got), _leaves(ref)
    assert a.keys() == b.keys()
    for k in b:
        np.testing.assert_allclose(a[k], b[k], rtol=1e-13, atol=0, err_msg=k)
    if pad > 0:  # the foam is in series: softer than the cup alone
        assert float(got.kernel.cup.k_axial) < float(SC.cup.k_axial)


@pytest.mark.slow  # two episode compiles (≈ 80 s); the pads' arrays stay in the default tier (test_plant_arrays_*)
def test_the_fitted_cups_pad_switches_off_exactly_and_differentiably():
    """``pad_iters`` > 0 with zero compliance (a pad-free scenario of a batch that has pads)
    gives the pad-free wrench (to rounding), and finite derivatives w.r.t. the pad (m) and the
    stiffness scale at pad = 0, equal to central differences (the pad's compliance switches on
    for pad > 0; its thickness moves the contact frame)."""
    from cupjax.sim import cup_law as CL

    ep = R.make_episode(SC_FIT, n_steps=1, settle=0.04, pad=True)
    ep0 = R.make_episode(SC_FIT, n_steps=1, settle=0.04, pad=False)
    X = jnp.array([1e-3, -5e-4, -0.012, 0.05, 0.1, 0.01])

    def lam(episode, pad, s):
        cup = R.plant_arrays(episode, R.episode_scenario(pad=pad, stiffness_scale=s)).kernel.cup
        return CL.object_wrench(cup, X)

    f = jax.jit(lambda pad, s: lam(ep, pad, s))
    # the same law, to rounding: two programs, fused differently (measured 1.2e-15 relative)
    np.testing.assert_allclose(np.asarray(f(0.0, 1.1)), np.asarray(jax.jit(lambda s: lam(ep0, 0.0, s))(1.1)),
                               rtol=1e-13, atol=0)
    for t in ((1.0, 0.0), (0.0, 1.0)):
        _, d = jax.jvp(lambda pad, s: lam(ep, pad, s), (0.0, 1.1), t)
        assert np.all(np.isfinite(np.asarray(d)))
    _, ds = jax.jvp(lambda s: lam(ep, 0.0, s), (1.1,), (1.0,))
    fd = (np.asarray(f(0.0, 1.1 + 1e-6)) - np.asarray(f(0.0, 1.1 - 1e-6))) / 2e-6
    np.testing.assert_allclose(np.asarray(ds), fd, rtol=1e-6, atol=1e-8)
    assert np.max(np.abs(fd)) > 1.0  # N per unit scale: the stiffness does act
    # the pad-free episode refuses a pad it does not carry (and NaNs a traced one)
    with pytest.raises(ValueError, match="pad=False"):
        R.plant_arrays(ep0, R.episode_scenario(pad=1e-3))
    assert np.isnan(float(jax.jit(lambda p: R.plant_arrays(ep0, R.episode_scenario(pad=p)).kernel.cup.stiffness_scale)(1e-3)))


@pytest.mark.parametrize("pad", [0.0, pytest.param(8e-3, marks=pytest.mark.slow)], ids=["no-pad", "pad-8mm"])
def test_fitted_episode_plant_equals_the_c_engine(pad):
    """The episode's plant on the fitted cup — stiffness × 1.2, table + 1 mm, and a pad of 8 mm or
    none — under a scripted open-loop tilt (``replay_open_loop``: the episode's plant arrays,
    model and periods) equals the C-engine ``MujocoPlant`` of the same Scenario: the tilt and
    the noise-free wrist readings through the sensor's low-pass (``calibrate.simulate_log_c``).
    MuJoCo's pyramidal cones (plant_contact "soft") at 1 ms physics, where both engines agree
    to rounding (measured: 6e-16 rad without the pad, 1.4e-10 rad with it, whose inner
    minimisation picks a line-search step by comparing energies).  At 2 ms physics the fitted
    law's engines drift apart by 3e-4 rad over this tilt (rounding amplified; the analytic
    law's stay at 4e-16 rad)."""
    from cupjax.config import QUICKEST_COMPILE_CPU
    from cupjax.core import spatial
    from cupjax.experiments import calibrate as CAL
    from cupjax.sim.plant import MujocoPlant
    from cupjax.sim.scene import pivot_tilt_commands

    base = R.main_job_scenario(plant_cup="fitted", plant_contact="soft", physics_dt=0.001, control_dt=0.02,
                               sensor_dt=0.001, robot_dt=0.001, ft_lowpass_hz=50.0)
    truth = dict(table_offset=1e-3, stiffness_scale=1.2)
    settle = 0.04
    p, q = pivot_tilt_commands(base, np.radians(10.0), 6)
    ep = R.make_episode(base, n_steps=len(p), settle=settle, compiler_options=QUICKEST_COMPILE_CPU, pad=pad > 0)
    es = R.episode_scenario(pad=pad, **truth)
    W, tilt = R.episode_jit(ep, lambda e, P, Rm: R.replay_open_loop(ep, e, P, Rm))(
        es, jnp.asarray(p), spatial.quat_to_matrix(jnp.asarray(q)))
    sc = base.replace(pad_thickness=pad)
    plant = MujocoPlant(sc.replace(table_offset=truth["table_offset"], cup_stiffness_scale=truth["stiffness_scale"]),
                        settle=settle)
    tilt_c = []
    for pk, qk in zip(p, q):
        assert plant.robot.command(pk, qk)
        plant.advance(base.control_dt)
        tilt_c.append(plant.truth().tilt)
    Wc = np.asarray(CAL.simulate_log_c(sc, p, q, noise=False, settle=settle, **truth).W)
    tilt_c = np.asarray(tilt_c)
    assert np.degrees(tilt_c[-1]) > 3.0  # the block does tilt
    np.testing.assert_allclose(np.asarray(tilt), tilt_c, rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(W), Wc, rtol=0, atol=1e-8 * np.max(np.abs(Wc)))


@pytest.mark.slow
def test_the_episodes_probe_finds_the_cup_scale_as_the_c_plant_does():
    """The MJX episode's scale probe (``make_episode(probe_mm=…)``, between the settle and the
    first control step, as ``experiments.probe`` on the C plant): on the main job's plant with a
    cup ×1.2, noise off, ŝ is within 2 % of the truth (the C plant's probe: 1.198,
    docs/plant.md §3c) and the controller keeps it for the episode; without a probe it is 1."""
    from cupjax.core import cup_scale as CS
    from cupjax.experiments.config import TiltConfig, make_controller

    base = R.main_job_scenario()
    params = make_controller(TiltConfig(), base)
    ep = R.make_episode(base, n_steps=2, pad=False, probe_mm=1.5)
    assert ep.probe == tuple(float(x) for x in np.asarray(CS.probe_offsets(1.5e-3)))
    assert R.make_episode(base, n_steps=2, pad=False).probe == ()
    tr = jax.jit(lambda e: R.rollout(params, ep, e, noise=False))(R.episode_scenario(stiffness_scale=1.2))
    s = np.asarray(tr.cup_scale)
    assert abs(s[-1] / 1.2 - 1.0) < 0.02 and np.all(s == s[0])
    assert np.all(np.asarray(tr.mode) == 0)  # RUN: the probe left the controller a good start
