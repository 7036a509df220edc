"""The cup's elastic scale: the scaled cup model and its identification by an axial probe
(``cupjax.core.cup_scale``, ``cupjax.experiments.probe``; docs/plant.md §3c)."""

from __future__ import annotations

from types import SimpleNamespace

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import cup_scale as CS
from cupjax.core import spatial as sp
from cupjax.core import system as S

PULL = 12.0


def _linear_cup():
    return S.LinearCup.default(vacuum_force=PULL)


def _scaled_wrench(cup, s, X):
    """The true wrench of a cup ``s`` times as stiff as ``cup`` (the pull unscaled)."""
    return cup.W0 + s * (cup.wrench(X) - cup.W0)


def test_a_scaled_cup_reads_the_wrench_of_a_stiffer_cup_as_the_nominal_cups_deformation():
    """Closed form on the linear cup: on a cup ``s`` times as stiff, W = V e_z + s K X, so the
    scaled model returns X and s K; at scale 1 it is the nominal model."""
    cup = _linear_cup()
    X = jnp.array([1e-3, -2e-3, -0.015, 0.05, -0.02, 0.01])
    for s in (0.7, 1.0, 1.3):
        K, Xs = CS.ScaledCup(cup, jnp.asarray(s), jnp.asarray(PULL)).local_fit(_scaled_wrench(cup, s, X))
        np.testing.assert_allclose(Xs, X, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(K, s * cup.K, rtol=1e-12)
    W = cup.wrench(X)
    np.testing.assert_allclose(CS.ScaledCup(cup, jnp.asarray(1.0), jnp.asarray(PULL)).predict(W), cup.local_fit(W)[1],
                               rtol=1e-12, atol=1e-15)


def test_the_scaled_cups_deformation_is_differentiable_in_the_scale():
    """d X / d s by autodiff against central differences (the calibration studies' gradient)."""
    cup = _linear_cup()
    W = _scaled_wrench(cup, 1.2, jnp.array([1e-3, -2e-3, -0.015, 0.05, -0.02, 0.01]))
    f = lambda s: CS.ScaledCup(cup, s, jnp.asarray(PULL)).predict(W)  # noqa: E731
    g = jax.jacfwd(f)(jnp.asarray(1.1))
    h = 1e-6
    np.testing.assert_allclose(g, (f(1.1 + h) - f(1.1 - h)) / (2 * h), rtol=1e-6, atol=1e-9)
    assert float(jnp.abs(g[2])) > 1e-3  # the scale moves the axial deformation


def test_the_probe_identifies_the_scale_of_a_linear_cup_whatever_the_table_height():
    """identify_scale against the truth it was generated with: the probe's deformations are
    known only up to a constant (the unknown table height), which the centring removes; jit
    and vmap over probes."""
    cup = _linear_cup()
    offsets = np.asarray(CS.probe_offsets(1.5e-3))
    X = np.zeros((len(offsets), 6))
    X[:, 2] = -0.016 - offsets  # towards the object: more compression
    shift = np.array([0.0, 0.0, 2.7e-3, 0.0, 0.0, 0.0])  # the geometry's error: table 2.7 mm off
    scales = np.array([0.73, 1.0, 1.17, 1.29])
    W = np.stack([np.asarray(_scaled_wrench(cup, s, jnp.asarray(X))) for s in scales])
    got, rms = jax.jit(jax.vmap(CS.identify_scale, in_axes=(None, None, 0)))(cup, X + shift, W)
    np.testing.assert_allclose(got, scales, atol=2e-3)
    assert np.all(np.asarray(rms) < 1e-6)
    # for a linear cup the pull cancels from the centred deformations: every assumed pull gives s
    # (only the law's curvature makes V matter: scripts/scale_probe_study.py)
    for pull in (0.0, 30.0):
        np.testing.assert_allclose(CS.identify_scale(cup, X + shift, W[2], pull)[0], scales[2], atol=2e-3)
    # a probe that moves nothing identifies nothing: the grid's flat cost gives its first point
    flat = jnp.broadcast_to(W[1][0], W[1].shape)
    assert float(CS.identify_scale(cup, np.zeros_like(X), flat)[0]) == pytest.approx(CS.SCALE_GRID[0] + 0.01, abs=0.011)


def test_probe_offsets_refuses_a_depth_that_is_not_positive():
    with pytest.raises(ValueError, match="probe depth must be > 0 m, got 0"):
        CS.probe_offsets(0.0)
    np.testing.assert_allclose(CS.probe_offsets(1e-3), 1e-3 * np.asarray(CS.PROBE_PROFILE))


class _LinearRig:
    """Drivers of a rig whose cup is a linear cup ``s`` times as stiff, on a block at rest
    (the hand's motion along the cup axis is the deformation's change)."""

    def __init__(self, task, cup, s, p0, q0):
        self.task, self.cup, self.s = task, cup, s
        self.p, self.q = np.asarray(p0, float), np.asarray(q0, float)
        self.g_o = task.initial_object_pose()
        self.reads = 0

    def command(self, p, q):
        self.p, self.q = np.asarray(p, float), np.asarray(q, float)
        return True

    def read(self):
        self.reads += 1
        return SimpleNamespace(pose_p=self.p, pose_q=self.q)

    def wrench(self):
        g_h = sp.pose_from_quat(jnp.asarray(self.p), jnp.asarray(self.q))
        W_c = _scaled_wrench(self.cup, self.s, S.deformation(self.task, self.g_o, g_h))
        # the flange wrench whose cup wrench is W_c (flange_to_cup_wrench is linear: solve it)
        A = jax.jacfwd(lambda w: S.flange_to_cup_wrench(self.task, w))(jnp.zeros(6))
        return SimpleNamespace(wrench=np.linalg.solve(np.asarray(A), np.asarray(W_c)))


def test_the_probe_through_drivers_identifies_the_rigs_scale_and_ends_where_it_started():
    """``probe_cup_scale`` reads only the drivers (pose, wrench) and returns the scale of the
    rig's cup and a scaled model that reads the rig's wrench as its deformation."""
    from cupjax.experiments.config import TiltConfig, make_scenario, make_task
    from cupjax.experiments.probe import probe_cup_scale

    task = make_task(make_scenario(TiltConfig()))  # the wooden cube's nominal task, the paper's seal box
    cup = _linear_cup()
    g_o = task.initial_object_pose()
    # a hand pose, cup axis down, that compresses the cup 16 mm on the block at rest
    q0 = np.asarray(sp.matrix_to_quat(jnp.diag(jnp.array([1.0, -1.0, -1.0]))))
    axis = np.array([0.0, 0.0, -1.0])
    c = np.asarray(g_o.p) + np.asarray(g_o.R) @ np.asarray(task.oc_p)
    x_z = lambda d: float(S.deformation(task, g_o, sp.pose_from_quat(jnp.asarray(c + d * axis), jnp.asarray(q0)))[2])  # noqa: E731
    slope = x_z(1e-3) - x_z(0.0)
    p0 = c + axis * 1e-3 * (-0.016 - x_z(0.0)) / slope
    assert x_z(float(np.dot(p0 - c, axis))) == pytest.approx(-0.016, abs=1e-9)
    rig = _LinearRig(task, cup, 1.21, p0, q0)
    ft = SimpleNamespace(read=rig.wrench)
    res = probe_cup_scale(rig, ft, task, cup, 1.5e-3, wait=lambda: None)
    assert res.scale == pytest.approx(1.21, abs=2e-3)
    np.testing.assert_allclose(rig.p, p0, atol=1e-12)  # the hand is back at its start
    np.testing.assert_allclose(res.cup.predict(res.W), res.X, atol=1e-4)
    assert isinstance(res.cup, CS.ScaledCup) and float(res.cup.pull) == CS.NOMINAL_PULL
    dead = SimpleNamespace(read=lambda: None)
    with pytest.raises(RuntimeError, match="probe: a driver gave no reading"):
        probe_cup_scale(rig, dead, task, cup, 1.5e-3, wait=lambda: None)


@pytest.mark.slow
def test_the_probe_tilts_a_cup_20_percent_stiffer_than_the_collections():
    """On the default plant a cup ×1.2 stiffer than the one the controller learned on stops the
    tilt without the probe (docs/plant.md §3c); with the 1.5 mm probe the controller finds its
    scale within 2 % and tilts the block within 1° of the goal, the seal held."""
    from cupjax.experiments.config import TiltConfig
    from cupjax.experiments.tilt import run_tilt

    r = run_tilt(TiltConfig(stiffness_scale=1.2, probe_mm=1.5))
    s = r.summary()
    assert s["cup_scale_estimate"] == pytest.approx(1.2, rel=0.02)
    assert abs(s["final_angle_deg"] - 60.0) < 1.0 and not s["seal_lost"]
