"""scripts/metal_fitted_diagnosis.py: its LP row analysis and its tipping test against closed forms."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("scipy")


def test_analyse_finds_the_conflicting_groups_and_the_least_relaxations(load_script):
    m = load_script("metal_fitted_diagnosis")
    # x0 + x1 = 1 (the goal), "seal" x0 ≤ 0.2, "v_bound" |x1| ≤ 0.5: inconsistent; x1 ≥ 0.8 needs a
    # v_bound factor of 1.6, x0 ≥ 0.5 a seal relaxation of 0.3; "other" x0 ≥ −5 is slack
    A, b = np.array([[1.0, 1.0]]), np.array([1.0])
    C = np.array([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    lo, hi = np.array([-5.0, -np.inf, -0.5]), np.array([np.inf, 0.2, 0.5])
    rows = {"other": np.array([0]), "seal": np.array([1]), "v_bound": np.array([2])}
    assert not m._lp_feasible(A, b, C, lo, hi)
    without, no_goal, v_fac, s_rel = m.analyse(A, b, C, lo, hi, rows, 1)
    assert without == ["seal", "v_bound"] and no_goal
    assert v_fac == pytest.approx(1.6, rel=1e-3) and s_rel == pytest.approx(0.3, abs=1e-3)


def test_tip_test_gravity_moment_and_linearity(load_script):
    import jax.numpy as jnp

    from cupjax.experiments.config import TiltConfig, make_scenario, make_task

    m = load_script("metal_fitted_diagnosis")
    sc = make_scenario(TiltConfig(block="metal"))
    task = make_task(sc, "paper")
    test = m.tip_test(task, 0.05)
    mom0 = float(test(jnp.zeros((1, 6)))[0][0])
    assert mom0 == pytest.approx(-sc.mass * 9.81 * sc.half_size[0], rel=2e-3)  # m g l_x about the pivot edge
    lam = jnp.array([[0.0, 0.0, 0.0, 0.0, 0.01, 0.0], [0.0, 0.0, 0.0, 0.0, 0.02, 0.0]])
    d = np.asarray(test(lam)[0]) - mom0  # a pure couple adds its component along the pivot axis, linearly
    assert abs(d[0]) == pytest.approx(0.01, rel=1e-6) and d[1] == pytest.approx(2 * d[0], rel=1e-9)


def test_the_real_cups_coupling_about_x_is_the_laws_once_the_recordings_offset_is_gone(hardware_dir):
    """docs/plant.md §3c: among the real calibration's samples of large shear in y, the bending
    that 'tips together' with the shear (f_y τ_x > 0) is the recording's constant τ_x offset
    (fitted with the plant law, ``recording_torque_bias_Nm``); without it the real cup, like the
    fitted law at the same X, bends against its shear."""
    import jax
    import jax.numpy as jnp

    from cupjax.core.seal_id import contact_wrenches
    from cupjax.io.datasets import read_paper_json
    from cupjax.sim import cup_fitted, cup_law

    ds = read_paper_json(hardware_dir / "calibration" / "cup_calibration.json")
    _, meta = cup_fitted.load(with_meta=True)
    bias = np.concatenate([np.zeros(3), meta["recording_torque_bias_Nm"]])
    assert -0.02 < bias[3] < -0.01  # a sensor offset as large as a 2 mm shear's coupled torque
    W = np.asarray(ds.W)

    def tipping_share(lam):
        sy = np.abs(lam[:, 1]) >= 1.5
        return float(np.mean(lam[sy, 1] * lam[sy, 3] > 0))

    raw = tipping_share(np.asarray(contact_wrenches(ds.X, ds.W)))
    real = tipping_share(np.asarray(contact_wrenches(ds.X, jnp.asarray(W - bias))))
    law_params = cup_law.plant_cup_params("fitted")
    law = tipping_share(np.asarray(jax.vmap(lambda x: cup_law.object_wrench(law_params, x))(jnp.asarray(ds.X))))
    assert raw > 0.3 and real < 0.05 and law < 0.05, (raw, real, law)
