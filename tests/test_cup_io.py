"""CupDataset validation, orbax checkpoints, the paper's JSON and the calibration bags."""

from __future__ import annotations

import json
import os

import numpy as np
import pytest

from cupjax import CupDataset, LocalLinearCup
from cupjax.core.cup import GlobalLinearCup
from cupjax.io.checkpoint import save_arrays
from cupjax.io.datasets import (
    load_dataset,
    read_calibration_bags,
    read_paper_json,
    save_dataset,
)


def good_arrays(n=40, seed=0):
    rng = np.random.default_rng(seed)
    X = np.c_[rng.normal(size=(n, 3)) * 0.003, rng.normal(size=(n, 3)) * 0.1]
    W = np.c_[rng.normal(size=(n, 3)) * 3.0, rng.normal(size=(n, 3)) * 0.03]
    return X, W


# --- validation ---------------------------------------------------------------------------
def test_valid_dataset_constructs_and_is_immutable():
    X, W = good_arrays()
    ds = CupDataset(X, W, {"source": "unit test"})
    assert ds.n == 40 and ds.meta["source"] == "unit test"
    with pytest.raises(AttributeError):
        ds.X = X


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda X, W: (X[:, :5], W), r"X must have shape \(N, 6\), got shape \(40, 5\)"),
        (lambda X, W: (X, W[None]), r"W must have shape \(N, 6\), got shape \(1, 40, 6\)"),
        (lambda X, W: (X[:30], W), r"different numbers of samples \(30 vs 40\)"),
        (lambda X, W: (X[:0], W[:0]), r"empty"),
        (lambda X, W: (np.where(np.arange(40)[:, None] == 7, np.nan, X), W), r"X has NaN/Inf in row\(s\) 7$"),
        (lambda X, W: (X, np.where(np.isin(np.arange(40), [3, 11])[:, None], np.inf, W)), r"W has NaN/Inf in row\(s\) 3, 11$"),
        (lambda X, W: (X * np.r_[1e3, 1e3, 1e3, 1, 1, 1], W), r"looks like millimetres"),
        (lambda X, W: (X * np.r_[1, 1, 1, 57.3, 57.3, 57.3], W), r"looks like degrees"),
        (lambda X, W: (X, W * np.r_[1, 1, 1, 1e3, 1e3, 1e3]), r"torques up to .* looks like N·mm"),
        # small torques in N·mm: caught by the lever-arm test (|τ| ≫ 1 m × |f|)
        (lambda X, W: (X, W * np.r_[1, 1, 1, 150, 150, 150]), r"more than 1.0 m × the forces .* looks like N·mm"),
        (lambda X, W: (X, W * 1e4), r"forces up to .* implausible"),
    ],
)
def test_malformed_arrays_are_rejected_with_a_precise_message(mutate, message):
    X, W = mutate(*good_arrays())
    with pytest.raises(ValueError, match=message):
        CupDataset(X, W)


# --- checkpoints --------------------------------------------------------------------------
def test_orbax_round_trip_is_exact(tmp_path):
    X, W = good_arrays()
    ds = CupDataset(X, W, {"source": "unit test", "seed": 3})
    p = save_dataset(ds, tmp_path / "ds")
    back = load_dataset(p)
    np.testing.assert_array_equal(back.X, X)
    np.testing.assert_array_equal(back.W, W)
    assert back.meta["source"] == "unit test" and back.meta["seed"] == 3
    # overwrite in place, nothing left behind
    save_dataset(CupDataset(X[:10], W[:10]), p)
    assert load_dataset(p).n == 10
    assert sorted(os.listdir(tmp_path)) == ["ds"]
    with pytest.raises(FileExistsError):
        save_dataset(ds, p, overwrite=False)


def test_interrupted_save_leaves_the_old_checkpoint(tmp_path, monkeypatch):
    import orbax.checkpoint as ocp

    X, W = good_arrays()
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")

    def boom(self, *a, **k):
        raise KeyboardInterrupt("interrupted")

    monkeypatch.setattr(ocp.StandardCheckpointer, "save", boom)
    with pytest.raises(KeyboardInterrupt):
        save_dataset(CupDataset(X[:5], W[:5]), p)
    assert sorted(os.listdir(tmp_path)) == ["ds"]  # no temporary directory left either
    assert load_dataset(p).n == 40


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p, X, W: os.makedirs(p), r"not a cupjax checkpoint: missing cupjax.json"),
        (lambda p, X, W: save_arrays(p, {"X": X}, kind="CupDataset"), r"missing key\(s\) \['W'\]"),
        (lambda p, X, W: save_arrays(p, {"X": X, "W": W}, kind="CupModel"), r"holds a 'CupModel', expected a 'CupDataset'"),
        (lambda p, X, W: save_arrays(p, {"X": X[:, :4], "W": W}, kind="CupDataset"), r"X must have shape \(N, 6\)"),
        (lambda p, X, W: save_arrays(p, {"X": np.where(np.arange(40)[:, None] == 5, np.nan, X), "W": W}, kind="CupDataset"),
         r"X has NaN/Inf in row\(s\) 5"),
        (lambda p, X, W: save_arrays(p, {"X": X * np.r_[1e3, 1e3, 1e3, 1, 1, 1], "W": W}, kind="CupDataset"),
         r"looks like millimetres"),
        (lambda p, X, W: save_arrays(p, {"X": X, "W": W * np.r_[1, 1, 1, 1e3, 1e3, 1e3]}, kind="CupDataset"),
         r"looks like N·mm"),
    ],
)
def test_malformed_checkpoints_are_rejected_at_load(tmp_path, make, message):
    X, W = good_arrays()
    p = tmp_path / "bad"
    make(p, X, W)
    with pytest.raises(ValueError, match=message):
        load_dataset(p)


def test_garbled_header_and_missing_path(tmp_path):
    X, W = good_arrays()
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    (p / "cupjax.json").write_text("{not json")
    with pytest.raises(ValueError, match="unreadable cupjax.json"):
        load_dataset(p)
    with pytest.raises(FileNotFoundError):
        load_dataset(tmp_path / "nowhere")


# --- the paper's calibration JSON -------------------------------------------------------------
def test_malformed_paper_json(tmp_path):
    p = tmp_path / "cal.json"
    p.write_text(json.dumps({"ref_cartesians": [[0.0]] * 7, "ref_wrenches": [[0.0]] * 6}))
    with pytest.raises(ValueError, match=r"missing key\(s\) \['ref_contact_wrenches'\]"):
        read_paper_json(p)
    p.write_text(json.dumps({"ref_cartesians": [[0.0]] * 6, "ref_wrenches": [[0.0]] * 6, "ref_contact_wrenches": [[0.0]] * 6}))
    with pytest.raises(ValueError, match=r"'ref_cartesians' must have 7 rows"):
        read_paper_json(p)


@pytest.mark.hardware_data
def test_paper_json_convention(hardware_dir):
    path = hardware_dir / "calibration" / "cup_calibration.json"
    ds = read_paper_json(path)
    assert ds.n == 1357
    X, W = np.asarray(ds.X), np.asarray(ds.W)
    # compression p_z < 0 everywhere (7 … 22 mm), torsion within 2°, bending up to ~30°
    assert X[:, 2].max() < -0.006 and X[:, 2].min() > -0.023
    assert np.abs(np.degrees(X[:, 5])).max() < 2.0 and np.abs(np.degrees(X[:, 3:5])).max() > 25
    # object-on-cup sign: more compression → more negative f_z; the vacuum pulls (+f_z)
    # at the lightest compression
    assert np.corrcoef(X[:, 2], W[:, 2])[0, 1] > 0.7
    light = X[:, 2] > -0.0085
    assert W[light, 2].mean() > 3.0 and W[X[:, 2] < -0.018, 2].mean() < -5.0
    # the contact-frame wrench maps back onto the same W (the exact rigid transform)
    alt = read_paper_json(path, wrench="contact")
    np.testing.assert_allclose(alt.W, W, atol=1e-7)


@pytest.mark.hardware_data
def test_local_model_beats_global_linear_on_held_out_paper_data(hardware_dir):
    ds = read_paper_json(hardware_dir / "calibration" / "cup_calibration.json")
    el, eg = [], []
    for tr, te in ds.folds(3, seed=1):
        train, test = ds.subset(tr), ds.subset(te)
        el.append(np.asarray(LocalLinearCup.fit(train, k=20).predict(test.W)) - test.X)
        eg.append(np.asarray(GlobalLinearCup.fit(train).predict(test.W)) - test.X)
    rl = np.sqrt(np.mean(np.concatenate(el) ** 2, 0))
    rg = np.sqrt(np.mean(np.concatenate(eg) ** 2, 0))
    assert np.all(rl[:3] < 0.8 * rg[:3]), (rl * 1e3, rg * 1e3)


# --- bags ---------------------------------------------------------------------------------
@pytest.mark.hardware_data
def test_read_sensor_noise_bag(hardware_dir):
    from cupjax.io.bags import list_topics, read_bag

    bag = hardware_dir / "calibration" / "sensorNoise.bag"
    assert list_topics(bag) == {"/netft/data": ("geometry_msgs/msg/WrenchStamped", 9751)}
    tr = read_bag(bag, ["/netft/data"])["/netft/data"]
    assert tr.wrench.shape == (9751, 6) and np.all(np.diff(tr.t_bag) >= 0)
    assert tr.frame_id == "end_effector"
    # a sensor at rest: force noise of some 10 mN, torque noise of some mN·m
    assert 0.005 < tr.force.std(0).max() < 0.2 and tr.torque.std(0).max() < 0.01
    with pytest.raises(ValueError, match=r"has no topic\(s\) \['wrench'\]; it has: '/netft/data'"):
        read_bag(bag, ["wrench"])


@pytest.mark.hardware_data
def test_read_calibration_bag_and_pair(hardware_dir):
    from cupjax.io.bags import read_bag

    bag = hardware_dir / "calibration" / "suctioncup_cal_translation_seed0.bag"
    tr = read_bag(bag)
    P, Wt = tr["position"], tr["wrench"]
    assert P.position.shape == (61, 3) and P.quat.shape == (61, 4) and Wt.wrench.shape == (61, 6)
    # ROS (x, y, z, w) = (0, ±1, 0, 0) → w-first (0, 0, ±1, 0): flange turned 180° about y
    np.testing.assert_allclose(np.abs(P.quat), np.tile([0.0, 0.0, 1.0, 0.0], (61, 1)), atol=1e-9)
    ds = read_calibration_bags([bag])
    assert ds.n == 61
    np.testing.assert_allclose(ds.X[0], 0.0, atol=1e-12)  # relative to the first pose
    # pressing down (the flange moves down, +z of the flange) compresses the cup: p_z < 0,
    # and the object pushes back: f_z decreases
    assert np.corrcoef(ds.X[:, 2], ds.W[:, 2])[0, 1] > 0.5


def test_pair_by_time():
    from cupjax.io.bags import pair_by_time

    ia, ib = pair_by_time(np.array([0.0, 1.0, 2.0, 3.0]), np.array([0.01, 1.5, 2.02, 9.0]), max_dt=0.05)
    np.testing.assert_array_equal(ia, [0, 2])
    np.testing.assert_array_equal(ib, [0, 2])


# --- the command line ---------------------------------------------------------------------
def test_cli_fit_on_a_checkpoint_json_and_table(tmp_path, capsys):
    from cupjax.cli.fit import main

    rng = np.random.default_rng(5)
    X = np.c_[rng.normal(size=(120, 3)) * 0.003, rng.normal(size=(120, 3)) * 0.1]
    A = np.diag([800.0, 800, 600, 0.3, 0.3, 0.5])
    W = X @ A + 0.3 * np.sin(X @ rng.normal(size=(6, 6)) * 50) * np.r_[1, 1, 1, 0.01, 0.01, 0.01]
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    assert main(dataset=(p,), folds=3, k=10, cup_coords="physical", json_out=True) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["n"] == 120 and set(out["rmse_local"]) == {"x", "y", "z", "rx", "ry", "rz"}
    assert out["units"]["x"] == "mm" and out["units"]["rx"] == "deg" and out["queries_per_s"] > 0
    assert all(v >= 0 for v in out["rmse_global_linear"].values())
    assert main(dataset=(p,), folds=3, k=10, cup_coords="physical") == 0
    table = capsys.readouterr().out
    assert "local (kNN + SPD)" in table and "global linear" in table and "x (mm)" in table


def test_cli_fit_rejects_bad_input(tmp_path, capsys):
    from cupjax.cli import main

    X, W = good_arrays(10)
    p = save_dataset(CupDataset(X, W), tmp_path / "ds")
    assert main(["fit", "--dataset", str(p), "--folds", "2", "--k", "30", "--json"]) == 2
    assert "k = 30 neighbours but the dataset has only N = 5 samples" in capsys.readouterr().err
    (tmp_path / "nothing.txt").write_text("x")
    assert main(["fit", "--dataset", str(tmp_path / "nothing.txt")]) == 2
    assert "not a .json file" in capsys.readouterr().err
