"""Self-supervised collection: stored pairs, slip detection, interruption safety, CLI, shipped dataset."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from cupjax.core.cup import CupDataset
from cupjax.core.seal import RingSeal
from cupjax.io.datasets import load_dataset, save_dataset
from cupjax.paths import shipped_analytic_dataset, shipped_dataset
from cupjax.sim import cup_law as cl
from cupjax.sim import cup_truth as ct
from cupjax.sim.collect import (
    SLIP_THRESHOLDS,
    CollectConfig,
    collect_dataset,
    sample_deformations,
)
from cupjax.sim.scene import Scenario
from cupjax.sim.sensor import NOISE_STD


def test_collected_pairs_match_the_true_cup_within_sensor_noise():
    cfg = CollectConfig(samples=6, seed=3)
    ds, rep = collect_dataset(cfg, progress=False)
    assert ds.n == 6 and rep["accepted"] == 6 and rep["missed"] == 0
    X = np.asarray(ds.X)
    assert np.all(X[:, 2] <= cfg.z_range[1] + 1e-12) and np.all(X[:, 2] >= cfg.z_range[0] - 1e-12)
    assert np.all(np.linalg.norm(X[:, 3:5], axis=1) <= cfg.bend + 1e-12)
    # evaluation: the stored (commanded X, sensed W in C) agree with the plant's true law,
    # up to averaged sensor noise (20 samples) and hand-tracking residue
    P = cfg.scenario.true_cup()
    W_true = np.asarray(jax.vmap(lambda x: cl.tip_wrench(P, x))(jnp.asarray(X)))
    err = np.abs(np.asarray(ds.W) - W_true)
    L = cfg.scenario.gripper_length
    tol = np.concatenate([4 * NOISE_STD[:3], 4 * (NOISE_STD[3:] + L * NOISE_STD[[1, 0, 2]])]) / np.sqrt(20) + 5e-3
    assert np.all(err <= tol + 2e-2 * np.abs(W_true)), err.max(0)
    assert ds.meta["report"]["accepted"] == 6 and ds.meta["seed"] == 3


@pytest.mark.slow
def test_slips_are_detected_and_discarded():
    weak = Scenario.wood(cup=ct.CupTruthParams(),  # the analytic law under a seal weaker than its own
                         seal=RingSeal(mu=0.4, vacuum_force=12.0, radius=0.01245, kappa=2.5, length_scale=0.01245))
    cfg = CollectConfig(samples=4, seed=1, scenario=weak)
    ds, rep = collect_dataset(cfg, progress=False)
    assert rep["slipped"] > 0  # the weak seal lets go often …
    assert rep["missed"] == 0 and rep["false_alarms"] == 0  # … and every break is caught
    assert rep["attempts"] == rep["accepted"] + rep["slipped"]
    # what was kept was measured with the seal intact: W agrees with the sealed law
    P = weak.true_cup()
    W_true = np.asarray(jax.vmap(lambda x: ct.tip_wrench(P, x))(jnp.asarray(ds.X)))
    assert np.max(np.abs(np.asarray(ds.W)[:, 2] - W_true[:, 2])) < 0.1


@pytest.mark.slow
def test_slipped_attempts_are_recorded_just_inside_the_true_seal(tmp_path):
    """Each slipped attempt keeps the wrench last read 5 ms before the vacuum dropped: one the
    true seal still held (margin ≥ −noise) close to its boundary; saved and loaded with the pairs."""
    from cupjax.core.seal import margin
    from cupjax.core.seal_id import contact_wrenches

    weak = Scenario.wood(cup=ct.CupTruthParams(),  # the analytic law under a seal weaker than its own
                         seal=RingSeal(mu=0.4, vacuum_force=12.0, radius=0.01245, kappa=2.5, length_scale=0.01245))
    ds, rep = collect_dataset(CollectConfig(samples=3, seed=1, scenario=weak), progress=False)
    assert rep["slipped"] > 0 and ds.slipped_X.shape == ds.slipped_W.shape == (rep["slipped"], 6)
    assert rep["slipped_seen_by_vacuum"] == rep["slipped"]
    m = np.asarray(margin(weak.seal, jnp.asarray(contact_wrenches(ds.slipped_X, ds.slipped_W))))
    assert np.all(m > -0.3) and np.all(m < 1.5), m  # held (single-reading noise ≈ 0.1 N), near the face
    save_dataset(ds, tmp_path / "ds")
    back = load_dataset(tmp_path / "ds")
    np.testing.assert_array_equal(back.slipped_W, ds.slipped_W)


def test_interrupted_collection_writes_nothing(tmp_path):
    out = tmp_path / "ds"
    old = CupDataset(np.array([[0.0, 0, -0.01, 0, 0, 0]] * 3), np.array([[0.0, 0, -1.0, 0, 0, 0]] * 3))
    save_dataset(old, out)

    def boom(i, X, W):
        if i == 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        ds, _ = collect_dataset(CollectConfig(samples=50, seed=0), progress=False, on_sample=boom)
        save_dataset(ds, out)  # never reached
    again = load_dataset(out)  # the previous checkpoint is untouched
    np.testing.assert_array_equal(np.asarray(again.X), np.asarray(old.X))


def test_cli_collect_json(tmp_path, capsys):
    from cupjax.cli.collect import main

    out = tmp_path / "cli_ds"
    assert main(samples=4, out=str(out), seed=2, json=True) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["accepted"] == 4 and rep["out"] == str(out)
    assert load_dataset(out).n == 4
    assert main(samples=4, out=str(out), seed=2, json=True) == 2  # exists, no --overwrite
    assert main(samples=4, out=str(tmp_path / "x"), block="plastic", json=True) == 2


def test_config_validation_and_sampling():
    with pytest.raises(ValueError, match="z_range"):
        CollectConfig(z_range=(-0.01, 0.005))
    with pytest.raises(ValueError, match="bend"):
        CollectConfig(bend=2.0)
    with pytest.raises(ValueError, match="neutral_z"):
        CollectConfig(neutral_z=-0.03)
    cfg = CollectConfig()
    X = sample_deformations(cfg, 5000, np.random.default_rng(0))
    phi = np.linalg.norm(X[:, 3:5], axis=1)
    assert phi.max() > np.radians(40) and phi.max() <= cfg.bend  # bending beyond 40°
    assert np.abs(X[:, 5]).max() <= cfg.torsion and np.abs(X[:, :2]).max() <= cfg.shear
    assert SLIP_THRESHOLDS.shape == (6,)
    with pytest.raises(ValueError, match="core_fraction"):
        CollectConfig(core_fraction=1.5)
    # the core mixture: about core_fraction of the samples inside the core box, the rest still wide
    cfg = CollectConfig(core_fraction=0.6, core_shear=0.001, core_bend=np.radians(10.0))
    X = sample_deformations(cfg, 20000, np.random.default_rng(1))
    inside = (np.abs(X[:, :2]).max(1) <= cfg.core_shear) & (np.linalg.norm(X[:, 3:5], axis=1) <= cfg.core_bend)
    # wide samples land in the core box with probability (1/3)² · (10/45) ≈ 0.025
    assert abs(inside.mean() - (0.6 + 0.4 * (1 / 9) * (10 / 45))) < 0.015
    assert np.abs(X[:, :2]).max() > 0.0029 and np.linalg.norm(X[:, 3:5], axis=1).max() > np.radians(44)
    assert X[:, 2].min() >= cfg.z_range[0] and X[:, 2].max() <= cfg.z_range[1]
    # outer_fraction = 0 draws exactly the two-box mixture; the three-box one has the outer share
    X0 = sample_deformations(dataclasses.replace(cfg, outer_fraction=0.0), 20000, np.random.default_rng(1))
    np.testing.assert_array_equal(X0, X)
    with pytest.raises(ValueError, match="outer_fraction"):
        CollectConfig(core_fraction=0.6, outer_fraction=0.5)
    cfg3 = CollectConfig(core_fraction=0.5, outer_fraction=0.2, outer_shear=0.009, outer_bend=np.radians(30.0))
    X3 = sample_deformations(cfg3, 20000, np.random.default_rng(2))
    beyond = np.abs(X3[:, :2]).max(1) > cfg3.shear  # only outer samples shear beyond the wide box
    # an outer sample shears beyond 3 mm in x or y with probability 1 − (3/9)² = 8/9
    assert abs(beyond.mean() - 0.2 * 8 / 9) < 0.015
    assert np.abs(X3[:, :2]).max() > 0.0089 and np.abs(X3[:, :2]).max() <= cfg3.outer_shear
    assert np.linalg.norm(X3[beyond, 3:5], axis=1).max() <= cfg3.outer_bend
    # an outer box of its own depth: the outer samples' z in it, the same draws otherwise
    cfg4 = dataclasses.replace(cfg3, outer_z_range=(-0.024, -0.016))
    X4 = sample_deformations(cfg4, 20000, np.random.default_rng(2))
    np.testing.assert_array_equal(X4[:, [0, 1, 3, 4, 5]], X3[:, [0, 1, 3, 4, 5]])
    moved = X4[:, 2] != X3[:, 2]
    assert abs(moved.mean() - 0.2) < 0.015 and X4[moved, 2].min() >= -0.024 and X4[moved, 2].max() <= -0.016
    with pytest.raises(ValueError, match="outer_z_range"):
        CollectConfig(outer_z_range=(-0.01, -0.02))


@pytest.mark.slow
def test_parallel_collection_is_the_serial_runs_concatenated():
    from cupjax.sim.collect import collect_dataset, collect_parallel, worker_seeds

    seeds = worker_seeds(3, 2)
    assert seeds == worker_seeds(3, 2) and len(set(seeds)) == 2 and worker_seeds(3, 1) == [3]
    with pytest.raises(ValueError, match="workers"):
        worker_seeds(3, 0)
    cfg = CollectConfig(samples=3, seed=3, core_fraction=0.5)
    ds, rep = collect_parallel(cfg, 2, progress=False)
    assert ds.X.shape == (3, 6) and rep["accepted"] == 3 and rep["workers"] == 2
    assert ds.meta["worker_seeds"] == seeds and ds.meta["worker_samples"] == [2, 1]
    import dataclasses

    first, _ = collect_dataset(dataclasses.replace(cfg, samples=2, seed=seeds[0]), progress=False)
    np.testing.assert_array_equal(np.asarray(ds.X)[:2], np.asarray(first.X))
    np.testing.assert_array_equal(np.asarray(ds.W)[:2], np.asarray(first.W))


@pytest.mark.parametrize("which", ["default", "analytic"])
def test_shipped_dataset(which):
    path = shipped_dataset() if which == "default" else shipped_analytic_dataset()
    if not path.exists():
        pytest.skip(f"{path} not collected yet")
    ds = load_dataset(path)
    assert 2000 <= ds.n <= 10000
    X = np.asarray(ds.X)
    assert np.linalg.norm(X[:, 3:5], axis=1).max() > np.radians(40)
    meta = ds.meta
    assert meta["report"]["accepted"] == ds.n and "scenario" in meta
    # evaluation against the plant's truth: the dataset really comes from the cup law it names
    P = Scenario.wood(cup=cl.plant_cup_params(meta["scenario"]["cup"].get("law", "analytic"))).true_cup()
    idx = np.arange(0, ds.n, max(1, ds.n // 200))
    W_true = np.asarray(jax.vmap(lambda x: cl.tip_wrench(P, x))(jnp.asarray(X[idx])))
    assert np.median(np.abs(np.asarray(ds.W)[idx, 2] - W_true[:, 2])) < 0.05


def test_each_plant_cup_brings_its_own_seal():
    """The fitted (real-cup) law gets the ring holding every real calibration sample
    (``PAPER_CUP_SEAL``), the analytic law its own; a new cup without a seal brings its own,
    an explicit seal stays (``cupjax.sim.scene.plant_seal``, the one place that pairs them)."""
    from cupjax.experiments.config import TiltConfig, make_scenario
    from cupjax.sim.cup_law import plant_cup_params
    from cupjax.sim.scene import ANALYTIC_CUP_SEAL, PAPER_CUP_SEAL

    fitted = plant_cup_params("fitted")
    assert Scenario.wood(cup=fitted).seal == PAPER_CUP_SEAL and Scenario.metal(cup=fitted).seal == PAPER_CUP_SEAL
    assert Scenario.wood(cup=plant_cup_params("analytic")).seal == ANALYTIC_CUP_SEAL
    assert Scenario.wood().replace(cup=fitted).seal == PAPER_CUP_SEAL
    assert Scenario.wood(cup=fitted).replace(cup=plant_cup_params("analytic")).seal == ANALYTIC_CUP_SEAL
    own = RingSeal(mu=0.5, vacuum_force=20.0, radius=0.01245, kappa=3.0, length_scale=0.01245)
    assert Scenario.wood(cup=fitted, seal=own).seal == own
    assert Scenario.wood(cup=fitted, seal=own).replace(mass=0.2).seal == own
    assert make_scenario(TiltConfig(plant_cup="fitted")).seal == PAPER_CUP_SEAL
    assert make_scenario(TiltConfig(plant_cup="analytic", block="metal")).seal == ANALYTIC_CUP_SEAL
    # the seals differ where it matters: the real cup pulls more than 12 N and bends less
    assert PAPER_CUP_SEAL.vacuum_force > ANALYTIC_CUP_SEAL.vacuum_force and PAPER_CUP_SEAL.kappa < ANALYTIC_CUP_SEAL.kappa


def test_cli_collect_on_the_fitted_plant(tmp_path, capsys):
    """``cupjax collect --plant-cup fitted``: the pairs come from the fitted law (the plant's
    truth, evaluated apart by ``cup_law.tip_wrench``) within the sensor noise, the checkpoint
    names the law and the real-cup seal; a bad law name exits 2."""
    from cupjax.cli import main
    from cupjax.sim.scene import PAPER_CUP_SEAL

    out = tmp_path / "fitted_ds"
    args = ["collect", "--plant-cup", "fitted", "--samples", "3", "--seed", "1", "--bend-deg", "15",
            "--shear-mm", "1.5", "--out", str(out), "--json"]
    assert main(args) == 0
    rep = json.loads(capsys.readouterr().out)
    assert rep["plant_cup"] == "fitted" and rep["accepted"] == 3
    ds = load_dataset(out)
    sc = ds.meta["scenario"]
    assert sc["cup"]["law"] == "fitted" and len(sc["cup"]["arrays_sha256"]) == 64
    assert sc["seal"]["vacuum_force"] == PAPER_CUP_SEAL.vacuum_force and sc["seal"]["kappa"] == PAPER_CUP_SEAL.kappa
    P = Scenario.wood(cup=cl.plant_cup_params("fitted")).true_cup()
    X = np.asarray(ds.X)
    W_true = np.asarray(jax.vmap(lambda x: cl.tip_wrench(P, x))(jnp.asarray(X)))
    W_analytic = np.asarray(jax.vmap(lambda x: cl.tip_wrench(ct.CupTruthParams(), x))(jnp.asarray(X)))
    err = np.abs(np.asarray(ds.W) - W_true)
    L = Scenario().gripper_length
    tol = np.concatenate([4 * NOISE_STD[:3], 4 * (NOISE_STD[3:] + L * NOISE_STD[[1, 0, 2]])]) / np.sqrt(20) + 5e-3
    assert np.all(err <= tol + 2e-2 * np.abs(W_true)), err.max(0)
    assert np.abs(np.asarray(ds.W)[:, 2] - W_analytic[:, 2]).max() > 1.0  # and not from the analytic law
    assert main(["collect", "--plant-cup", "rubber", "--out", str(tmp_path / "x")]) == 2
    assert not (tmp_path / "x").exists()
