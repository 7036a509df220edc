"""scripts/law_vs_knn_split.py: its split helpers on synthetic data, and its bad-input exits (no hardware)."""

from __future__ import annotations

import json

import numpy as np
import pytest


@pytest.fixture(scope="module")
def mod(load_script):
    return load_script("law_vs_knn_split")


def _runs(idx: np.ndarray) -> list[tuple[int, int]]:
    """Maximal runs of consecutive integers in sorted idx, as (first, last)."""
    cut = np.where(np.diff(idx) != 1)[0]
    starts, ends = np.r_[idx[0], idx[cut + 1]], np.r_[idx[cut], idx[-1]]
    return list(zip(starts.tolist(), ends.tolist()))


@pytest.mark.parametrize("n, folds", [(1357, 5), (100, 3), (11, 2), (7, 7)])
def test_whole_blocks_are_contiguous_disjoint_and_cover(mod, n, folds):
    sp = mod.blocked_folds(n, folds)
    assert len(sp) == folds
    tests = [te for _, te in sp]
    for tr, te in sp:
        assert len(_runs(te)) == 1  # one contiguous block
        assert np.intersect1d(tr, te).size == 0
        np.testing.assert_array_equal(np.sort(np.r_[tr, te]), np.arange(n))
    allte = np.concatenate(tests)
    np.testing.assert_array_equal(np.sort(allte), np.arange(n))  # every pair held out exactly once
    sizes = [len(t) for t in tests]
    assert max(sizes) - min(sizes) <= 1
    firsts = [int(t[0]) for t in tests]
    assert firsts == sorted(firsts) and firsts[0] == 0 and int(tests[-1][-1]) == n - 1  # in file order


@pytest.mark.parametrize("n, folds, block", [(1357, 5, 68), (100, 4, 7), (50, 5, 10), (23, 2, 5)])
def test_interleaved_blocks_are_contiguous_disjoint_and_cover(mod, n, folds, block):
    sp = mod.blocked_folds(n, folds, block)
    allte = np.concatenate([te for _, te in sp])
    np.testing.assert_array_equal(np.sort(allte), np.arange(n))
    for f, (tr, te) in enumerate(sp):
        assert np.intersect1d(tr, te).size == 0 and len(tr) + len(te) == n
        for a, b in _runs(te):  # each held-out run is one whole block (or the file's short last block)
            assert a % block == 0 and (a // block) % folds == f
            assert b - a + 1 == block or (b == n - 1 and b - a + 1 == n - a < block + 1)


def test_blocked_folds_bad_arguments(mod):
    with pytest.raises(ValueError, match="--folds 1"):
        mod.blocked_folds(10, 1)
    with pytest.raises(ValueError, match="--block 6"):
        mod.blocked_folds(10, 2, 6)


def test_random_folds_is_the_fits_split(mod):
    from cupjax.sim.cup_fitted import holdout_split

    (tr, te), = mod.random_folds(200, 0.2, 3)
    tr2, te2 = holdout_split(200, 0.2, 3)
    np.testing.assert_array_equal(tr, tr2)
    np.testing.assert_array_equal(te, te2)
    assert len(te) == 40 and np.intersect1d(tr, te).size == 0


def test_degenerate_axes_and_lag1(mod):
    rng = np.random.default_rng(0)
    X = rng.normal(size=(500, 6))
    X[:, 5] = 1e-17 * rng.normal(size=500)  # round-off on an axis held at zero
    assert mod.degenerate_axes(X) == [5]
    # AR(1) with coefficient 0.9: lag-1 autocorrelation ≈ 0.9; white noise ≈ 0
    e = rng.normal(size=20000)
    a = np.empty_like(e)
    a[0] = e[0]
    for i in range(1, len(e)):
        a[i] = 0.9 * a[i - 1] + e[i]
    r = mod.lag1_autocorr(np.c_[a, e])
    assert abs(r[0] - 0.9) < 0.02 and abs(r[1]) < 0.03


def _paper_json(path, n=600, seed=0):
    """An ordered synthetic calibration file: X a slow random walk, W linear in X plus a slow
    drift in time that X does not explain (what a drifting sensor bias does)."""
    rng = np.random.default_rng(seed)
    steps = rng.normal(0, 0.4, (n, 3))
    p = np.cumsum(steps, 0)
    p = (p - p.mean(0)) / p.std(0) * np.r_[3.0, 3.0, 3.0] + np.r_[0, 0, -14.0]  # mm
    rv = np.cumsum(rng.normal(0, 0.01, (n, 3)), 0)
    rv = (rv - rv.mean(0)) / rv.std(0) * np.r_[0.1, 0.1, 0.02]  # rad
    ang = np.linalg.norm(rv, axis=1, keepdims=True)
    q = np.c_[np.cos(ang / 2), np.sin(ang / 2) * rv / np.maximum(ang, 1e-12)]
    drift = np.cumsum(rng.normal(0, 1, n))
    drift = (drift - drift.mean()) / drift.std()
    f = p @ rng.normal(size=(3, 3)) * 0.3 + drift[:, None] * 0.5
    t = (rv @ rng.normal(size=(3, 3)) * 100 + drift[:, None] * 10)  # N·mm
    w = np.c_[f, t]
    path.write_text(json.dumps({"ref_cartesians": np.c_[p, q].T.tolist(), "ref_wrenches": w.T.tolist(),
                                "ref_contact_wrenches": w.T.tolist()}))
    return path


def test_blocked_split_exposes_temporal_neighbours(mod, tmp_path, capsys):
    """On an ordered file with a drift X does not explain, the kNN reference looks better on
    the random split than on a blocked one (the effect the script is for)."""
    path = _paper_json(tmp_path / "cal.json")
    assert mod.main(["--data", str(path), "--law-steps", "0", "--models", "--blocks", "0", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rnd = np.asarray(out["splits"]["random"]["knn_k20"]["rel_rms"])
    for name in ("blocked_whole", "blocked_30"):
        blk = np.asarray(out["splits"][name]["knn_k20"]["rel_rms"])
        assert out["splits"][name]["knn_k20"]["n"] == 600
        assert np.all(blk > rnd), (name, blk, rnd)
    assert out["lag1_autocorr_X"][2] > 0.9


def test_missing_file_exits_2_one_line(mod, tmp_path, capsys):
    missing = tmp_path / "nope.json"
    assert mod.main(["--data", str(missing)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--data" in err and str(missing) in err and "no such file" in err


def test_default_absent_skips(mod, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(mod, "DEFAULT", tmp_path / "absent.json")
    assert mod.main([]) == 0
    out = capsys.readouterr().out.strip()
    assert len(out.splitlines()) == 1 and "skipped" in out


@pytest.mark.parametrize("args, needle", [(["--law-steps", "50"], "--law-steps 50"), (["--k", "3"], "--k 3"),
                                          (["--holdout", "1.5"], "--holdout 1.5"), (["--folds", "1"], "--folds 1")])
def test_bad_options_exit_2_one_line(mod, tmp_path, capsys, args, needle):
    path = _paper_json(tmp_path / "cal.json", n=60)
    assert mod.main(["--data", str(path), "--models", "--law-steps", "0", *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and needle in err
