"""Seal identification (cupjax.seal_id): recovery of a known seal, the shrink, the tightest ring,
the slip record of a dataset, and the real calibration samples against the plant's seal."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core import seal_id as S
from cupjax.core.cup import CupDataset
from cupjax.core.seal import BoxSeal, RingSeal, face_margins, margin
from cupjax.io.datasets import load_dataset, read_paper_json, save_dataset

R = S.CUP_RADIUS
TRUE = RingSeal(mu=0.7, vacuum_force=10.0, radius=R, kappa=4.0, length_scale=R)


HI = np.array([8, 8, 14, 0.15, 0.15, 0.06])
LO = np.array([-8, -8, -6, -0.15, -0.15, -0.06])


def _labelled(seal, n=20000, seed=0, band=0.3, lo=LO, hi=HI):
    """Wrenches held by ``seal`` (kept) and wrenches just beyond it (slipped, within ``band`` N)."""
    rng = np.random.default_rng(seed)
    lam = rng.uniform(lo, hi, (n, 6))
    m = np.asarray(margin(seal, jnp.asarray(lam)))
    return lam[m > 0][:1500], lam[(m < 0) & (m > -band)][:300]


def test_ring_fit_recovers_the_seal_that_labelled_the_data():
    kept, slipped = _labelled(TRUE)
    fit, sigma, _ = S.fit_ring(kept, slipped)
    assert abs(float(fit.mu) - 0.7) < 0.02
    assert abs(float(fit.vacuum_force) - 10.0) < 0.3
    assert abs(float(fit.kappa) - 4.0) < 0.05
    assert float(fit.radius) == R and float(fit.length_scale) == R
    assert sigma >= S.SIGMA_FLOOR


def test_box_fit_holds_inside_the_kept_range_and_excludes_slips_it_can():
    box = BoxSeal.symmetric((3.0, 3.0, 6.0), (0.05, 0.05, 0.02), length_scale=R)
    kept, slipped = _labelled(box, n=100000, lo=1.1 * np.asarray(box.lb), hi=1.1 * np.asarray(box.ub))
    fit, _, _ = S.fit_box(kept, slipped)
    np.testing.assert_allclose(np.asarray(fit.ub), np.asarray(box.ub), rtol=0.03)
    np.testing.assert_allclose(np.asarray(fit.lb), np.asarray(box.lb), rtol=0.03)
    assert np.all(np.asarray(fit.ub) <= kept.max(0) + 1e-12) and np.all(np.asarray(fit.lb) >= kept.min(0) - 1e-12)


@pytest.mark.parametrize("seal", [TRUE, BoxSeal.symmetric((3.0, 3.0, 6.0), (0.05, 0.05, 0.02), length_scale=R)])
def test_shrink_moves_every_face_in_by_at_least_delta(seal):
    d = 0.4
    small = S.shrink(seal, d)
    rng = np.random.default_rng(1)
    lam = rng.uniform([-8, -8, -6, -0.15, -0.15, -0.06], [8, 8, 14, 0.15, 0.15, 0.06], (5000, 6))
    m0 = np.asarray(margin(seal, jnp.asarray(lam)))
    m1 = np.asarray(margin(small, jnp.asarray(lam)))
    assert np.all(m1 <= m0 - d + 1e-9)
    # exactly δ on the friction, torsion, bending (ring) / every (box) face
    f0 = np.asarray(face_margins(seal, jnp.asarray(lam)))
    f1 = np.asarray(face_margins(small, jnp.asarray(lam)))
    exact = slice(0, 10) if isinstance(seal, RingSeal) else slice(None)
    np.testing.assert_allclose(f0[:, exact] - f1[:, exact], d, atol=1e-9)
    with pytest.raises(ValueError, match="margin"):
        S.shrink(seal, 1e3)


def test_tightest_ring_touches_the_samples():
    kept, _ = _labelled(TRUE)
    seal, info = S.tightest_ring(kept, vacuum_force=10.0)
    m = np.asarray(margin(seal, jnp.asarray(kept)))
    assert info["outside"] == 0 and abs(m.min()) < 1e-9  # contains all, one on a face
    assert float(seal.mu) <= 0.7 + 1e-9 and float(seal.kappa) <= 4.0 + 1e-9  # inside the labeller
    # a V below the largest pull cannot contain the samples that pull harder
    pull = float(np.max(-kept[:, 2]))
    _, info2 = S.tightest_ring(kept, vacuum_force=0.5 * pull)
    assert info2["cannot_contain"] == int(np.sum(-kept[:, 2] >= 0.5 * pull)) > 0
    free, info3 = S.tightest_ring(kept)
    assert info3["outside"] == 0 and float(free.vacuum_force) > pull


@pytest.mark.slow
def test_dataset_slip_record_round_trip_and_old_datasets(tmp_path):
    X = np.array([[0.0, 0, -0.012, 0, 0, 0], [0.001, 0, -0.015, 0, 0.1, 0]])
    W = np.array([[0.0, 0, 0.5, 0, 0, 0], [-1.0, 0, -2.0, 0, 0.01, 0]])
    old = CupDataset(X, W)
    assert not old.slips_recorded
    save_dataset(old, tmp_path / "old")
    assert load_dataset(tmp_path / "old").slipped_X is None
    with pytest.raises(ValueError, match="no slipped samples"):
        S.seal_samples(old)
    new = CupDataset(X, W, slipped_X=X[1:] * 2, slipped_W=W[1:] * 3)
    save_dataset(new, tmp_path / "new")
    back = load_dataset(tmp_path / "new")
    np.testing.assert_array_equal(back.slipped_X, X[1:] * 2)
    np.testing.assert_array_equal(back.slipped_W, W[1:] * 3)
    none = CupDataset(X, W, slipped_X=np.zeros((0, 6)), slipped_W=np.zeros((0, 6)))
    save_dataset(none, tmp_path / "none")
    assert load_dataset(tmp_path / "none").slipped_X.shape == (0, 6)
    with pytest.raises(ValueError, match="together"):
        CupDataset(X, W, slipped_X=X)
    # λ_c of the kept pairs: T_c(X) W, the action–reaction of W carried to C'
    lam = S.seal_samples(back)[0]
    np.testing.assert_allclose(lam[0], -W[0], atol=1e-15)  # X = pure compression: same axes, sign flipped


@pytest.mark.slow
def test_identify_on_a_synthetic_collection():
    """identify() = fit, then shrink the faces the slips locate by MARGIN_SE bootstrap errors."""
    kept, slipped = _labelled(TRUE, band=0.5)
    # a dataset whose W maps to these λ at X = 0: T_c = −I, λ = −W
    ds = CupDataset(np.zeros((len(kept), 6)), -kept, slipped_X=np.zeros((len(slipped), 6)), slipped_W=-slipped)
    out = S.identify(ds, "ring")
    d = np.asarray(out.delta)
    on = out.report["shrunk_faces"]
    assert d.shape == (11,) and np.all(d >= 0) and np.all(np.delete(d, on) == 0)
    np.testing.assert_allclose(d[on], S.MARGIN_SE * np.asarray(out.report["face_se_N"])[on], atol=2e-5)  # report rounds
    assert 0 < np.max(d) < 0.5  # 1500 kept, 300 slipped: the faces are located to a fraction of a newton
    assert float(out.seal.vacuum_force) < float(out.fit.vacuum_force)
    assert out.report["kept"] == len(kept) and out.report["slipped"] == len(slipped)
    assert out.report["shrunk"]["slipped_inside"] <= out.report["fit"]["slipped_inside"]


@pytest.mark.hardware_data
def test_real_samples_against_the_seals(hardware_dir):
    """Every kept real calibration sample lies inside the chosen plant seal for the real-cup law
    (scene.PAPER_CUP_SEAL); the current analytic plant seal (V = 12 N) misses those that pull
    more than 12 N."""
    from cupjax.sim.scene import ANALYTIC_CUP_SEAL, PAPER_CUP_SEAL, Scenario

    ds = read_paper_json(hardware_dir / "calibration" / "cup_calibration.json")
    lam = S.contact_wrenches(ds.X, ds.W)
    assert float(np.min(np.asarray(margin(PAPER_CUP_SEAL, jnp.asarray(lam))))) > 0
    assert Scenario().seal == PAPER_CUP_SEAL  # the default plant's cup is the fitted one
    m = np.asarray(margin(ANALYTIC_CUP_SEAL, jnp.asarray(lam)))
    assert np.sum(m < 0) >= np.sum(-lam[:, 2] > 12.0) > 0
    _, info = S.tightest_ring(lam, vacuum_force=12.0)
    assert info["cannot_contain"] == int(np.sum(-lam[:, 2] >= 12.0))


@pytest.mark.hardware_data
def test_real_metal_block_runs_lie_inside_the_seals(hardware_dir):
    """The real seal held through all 11 metal-block runs (runs/heavy_*.bag, paper §7.4): every
    recorded wrench, carried to the lip with the cup model's reading of its deformation
    (``LocalLinearCup`` on the real calibration), lies inside both plant seals and inside the
    controller's seals identified from either shipped collection (box and ring, margins
    included) — a second real data set, independent of the calibration, that the seals were not
    chosen on."""
    from cupjax.core.cup import LocalLinearCup
    from cupjax.core.task import load_task_file
    from cupjax.experiments.config import identified_seal
    from cupjax.experiments.replay import cup_wrench, load_bag_run
    from cupjax.paths import shipped_analytic_dataset, shipped_dataset
    from cupjax.sim.scene import ANALYTIC_CUP_SEAL, PAPER_CUP_SEAL

    tf = load_task_file(hardware_dir / "tasks" / "task_heavy.json")
    cup = LocalLinearCup.fit(read_paper_json(hardware_dir / "calibration" / "cup_calibration.json"), k=20)
    lam = []
    for i in range(1, 12):
        W = cup_wrench(tf.task, load_bag_run(hardware_dir / "runs" / f"heavy_{i}.bag", tf))
        lam.append(S.contact_wrenches(np.asarray(cup.local_fit(jnp.asarray(W))[1]), W))
    lam = jnp.asarray(np.concatenate(lam))
    assert lam.shape == (660, 6) and float(jnp.max(lam[:, 0])) > 3.0  # the runs shear the lip by > 3 N
    seals = {"plant, fitted law": PAPER_CUP_SEAL, "plant, analytic law": ANALYTIC_CUP_SEAL}
    for name, ds in (("fitted", shipped_dataset()), ("analytic", shipped_analytic_dataset())):
        for model in ("box", "ring"):
            seals[f"controller, {name} collection, {model}"] = identified_seal(model, dataset=ds).seal
    low = {k: float(jnp.min(margin(s, lam))) for k, s in seals.items()}
    assert min(low.values()) > 0.1, low  # N


def test_tilt_refuses_a_missing_seal_dataset(tmp_path, capsys):
    from cupjax.cli._scenario import ScenarioArgs
    from cupjax.cli.tilt import main

    assert main(ScenarioArgs(seal_data=tmp_path / "none", goal_deg=2.0), json_out=True) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "seal dataset" in err[0] and "none" in err[0]
