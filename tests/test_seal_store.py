"""Stored seal identifications (cupjax.io.seals): round trip, keyed by data and settings."""

import numpy as np
import pytest

from cupjax.core import seal_id
from cupjax.core.cup import CupDataset
from cupjax.core.seal import BoxSeal, RingSeal
from cupjax.io import seals
from cupjax.io.datasets import load_dataset
from cupjax.paths import shipped_analytic_seal_dataset, shipped_dataset


def _dataset(shift=0.0):
    rng = np.random.default_rng(0)
    X = rng.normal(scale=1e-3, size=(30, 6)) + np.r_[0, 0, -0.015, 0, 0, 0]
    W = rng.normal(size=(30, 6)) * np.r_[1, 1, 1, 0.01, 0.01, 0.01] + shift
    return CupDataset(X, W, {}, X[:3] * 1.5, W[:3] * 1.5)


def test_round_trip_and_key(tmp_path):
    ring = RingSeal(mu=0.7, vacuum_force=11.5, radius=0.01245, kappa=3.0, length_scale=0.01245)
    box = BoxSeal(lb=-np.arange(1.0, 7.0), ub=np.arange(2.0, 8.0), length_scale=0.01245)
    ds = _dataset()
    for model, s in (("ring", ring), ("box", box)):
        r = seal_id.IdentifiedSeal(seal=s, fit=s, sigma=0.2, delta=(0.1,) * 11, report={"model": model, "kept": 30})
        key = seals.identification_key(ds, model)
        seals.save_identified(tmp_path, key, r)
        back = seals.load_identified(tmp_path, key)
        assert back is not None and back.sigma == 0.2 and back.delta == r.delta and back.report["kept"] == 30
        if model == "ring":
            assert back.seal == ring
        else:
            np.testing.assert_array_equal(back.seal.lb, box.lb)
            np.testing.assert_array_equal(back.seal.ub, box.ub)
    assert not list(tmp_path.glob(".*tmp"))  # nothing left behind
    # another dataset, model or setting is another key; an unknown key reads as None
    k = seals.identification_key(ds, "ring")
    assert seals.identification_key(_dataset(shift=1e-9), "ring") != k
    assert seals.identification_key(ds, "box") != k
    assert seals.identification_key(ds, "ring", margin_se=3.0) != k
    assert seals.load_identified(tmp_path, "0" * 64) is None


def test_unreadable_store_is_ignored(tmp_path):
    (tmp_path / seals.FILENAME).write_text("{not json")
    assert seals.load_identified(tmp_path, "x") is None


@pytest.mark.parametrize("which", ["seal", "fitted"])
@pytest.mark.parametrize("model", ["ring", "box"])
def test_shipped_analytic_seal_dataset_carries_current_identifications(model, which):
    """The shipped collections the controller identifies its seal from (``data/analytic_seal_dataset`` for
    the analytic plant, ``data/cup_dataset`` for the fitted one) store identifications
    that match their arrays and today's procedure (else `python scripts/identify_seal.py --data
    DIR --write` must be re-run)."""
    path = shipped_analytic_seal_dataset() if which == "seal" else shipped_dataset()
    ds = load_dataset(path)
    assert seals.load_identified(path, seals.identification_key(ds, model)) is not None
