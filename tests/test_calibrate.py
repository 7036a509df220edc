"""Calibration through the MJX plant (known truth), and the cup-model fit (held-out error)."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import spatial
from cupjax.experiments import calibrate as CAL
from cupjax.experiments import rollout as R
from cupjax.sim.scene import pivot_tilt_commands
from cupjax.sim.sensor import NOISE_STD

# the main job's plant (sticky contact, 10 Hz F/T filter), short: 2 ms physics, 20 ms control
# the analytic cup law: at 2 ms physics its MJX and C engines agree to rounding, the fitted law's
# drift apart by 3e-4 rad over a tilt (tests/test_rollout.py::test_fitted_episode_plant_equals_the_c_engine)
SC = R.main_job_scenario(physics_dt=0.002, control_dt=0.02, sensor_dt=0.002, robot_dt=0.002, plant_cup="analytic")
SETTLE = 0.05  # s


@pytest.fixture(scope="module")
def log_and_episode():
    p, q = pivot_tilt_commands(SC, np.radians(6.0), 8)
    # a 50 ms settle: 25 physics steps, not a whole number of 20 ms periods (the replay's
    # first settle period skips 5 substeps; the C plant below just steps 25 times)
    ep = R.make_episode(SC, n_steps=len(p), settle=SETTLE)
    truth = dict(table_offset=1.2e-3, stiffness_scale=1.1)
    P, Rm = jnp.asarray(p), spatial.quat_to_matrix(jnp.asarray(q))
    clean = CAL.simulate_log(ep, R.episode_scenario(**truth), P, Rm, noise=False)
    noisy = CAL.simulate_log(ep, R.episode_scenario(**truth), P, Rm, noise=True, seed=0)
    # one compiled replay serves both logs: the noisy one is the clean one plus the
    # noise of one (filtered) reading
    sd = R.reading_noise_std(SC)
    assert np.all(sd < 0.5 * np.asarray(NOISE_STD))
    r = np.asarray(noisy.W - clean.W) / sd
    assert 0.8 < float(np.std(r)) < 1.2 and abs(float(np.mean(r))) < 0.3
    return ep, clean, noisy, truth


@pytest.mark.slow
def test_calibration_recovers_offset_and_stiffness(log_and_episode, tmp_path):
    ep, clean, noisy, truth = log_and_episode
    # noise-free log: the least squares recovers the truth (from the nominal start)
    res = CAL.calibrate_scenario(ep, clean, iters=8)
    assert abs(res.values["table_offset"] - truth["table_offset"]) < 0.02e-3
    assert abs(res.values["stiffness_scale"] / truth["stiffness_scale"] - 1) < 0.005
    assert res.history[-1] < 1e-4 * res.history[0]
    # noisy log (8 short steps): the truth lies within 3 standard errors of the estimate,
    # and the residual is at the sensor-noise level (cost ≈ ½ · number of residuals)
    rn = CAL.calibrate_scenario(ep, noisy, iters=8)
    for k in truth:
        assert abs(rn.values[k] - truth[k]) < 3 * rn.stderr[k] + 1e-12, (k, rn.values, rn.stderr)
    assert rn.cost < 1.0 * noisy.W.size
    path = CAL.save_calibration(tmp_path / "cal", rn, truth)
    vals, meta = CAL.load_calibration(path)
    assert vals["table_offset"] == pytest.approx(rn.values["table_offset"])
    assert meta["truth"]["stiffness_scale"] == pytest.approx(1.1)


def test_calibration_rejects_bad_input():
    # the checks come before any compile: an episode (built outside jit) and a log of zeros
    ep = R.make_episode(SC, n_steps=3, settle=0.04)
    log = CAL.CalibrationLog(p=jnp.zeros((3, 3)), R=jnp.broadcast_to(jnp.eye(3), (3, 3, 3)), W=jnp.zeros((3, 6)))
    with pytest.raises(ValueError, match="unknown parameters"):
        CAL.calibrate_scenario(ep, log, names=("gravity",))
    with pytest.raises(ValueError, match="log shapes"):
        CAL.calibrate_scenario(ep, log._replace(W=log.W[:-1]))


def test_fit_cup_model_lowers_held_out_error():
    ds = R.synthetic_cup_dataset(900, seed=3)
    r = CAL.fit_cup_model(ds, k=20, steps=60, lr=0.05, seed=0)
    norm = r.default_val
    before = np.sum((r.default_test / norm) ** 2)
    after = np.sum((r.fitted_test / norm) ** 2)
    assert after < before  # held-out (never used in the fit) normalised error decreases
    assert np.all(np.isfinite(r.correction)) and r.history[-1] <= r.history[0]


@pytest.mark.slow
def test_replay_reads_what_the_c_plant_sensor_reads(log_and_episode):
    """The MJX replay's noise-free readings — sticky contact, the sensor's 10 Hz low-pass —
    equal the C-engine plant's sensor (its noise switched off) under the same targets
    (``calibrate.simulate_log_c``, the C-engine log)."""
    ep, clean, _, truth = log_and_episode
    q = np.asarray(spatial.matrix_to_quat(clean.R))
    W = np.asarray(CAL.simulate_log_c(SC, np.asarray(clean.p), q, noise=False, settle=SETTLE, **truth).W)
    err = np.abs(W - np.asarray(clean.W))
    assert np.ptp(W[:, 4]) > 0.01  # the readings change along the tilt (N·m) …
    # … identically in both engines (measured with the 40 ms hand lag of f58385e: ≤ 1.1 mN, 0.11 mN·m
    # on readings of ~0.25 N·m; the engines' elliptic solvers differ in detail)
    assert np.all(err <= np.r_[[2e-3] * 3, [2e-4] * 3]), err.max(0)
    # with its sensor model on, the C log differs from the clean one by about one reading's noise
    Wn = np.asarray(CAL.simulate_log_c(SC, np.asarray(clean.p), q, seed=3, settle=SETTLE, **truth).W)
    r = (Wn - W) / R.reading_noise_std(SC)
    assert 0.3 < float(np.std(r[1:])) < 3.0
    with pytest.raises(ValueError, match="simulate_log_c"):
        CAL.simulate_log_c(SC, np.asarray(clean.p)[:, :2], q)
