"""Sweep tables (grid / random), the sweep runner and the `cupjax sweep` verb."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cupjax.experiments import sweep as SW


def test_parse_range():
    assert SW.parse_range("-3:3:7", 1e-3) == pytest.approx((-3e-3, 3e-3, 7))
    assert SW.parse_range("2.5") == (2.5, 2.5, 1)
    for bad in ("1:2", "a:b:3", "3:1:4", "0:1:0"):
        with pytest.raises(ValueError, match="^pad: "):
            SW.parse_range(bad, name="pad")


def test_grid_and_random_tables():
    g = SW.grid_table(dict(table_offset=(-1e-3, 1e-3, 3), pad=(0.0, 4e-3, 2)), seeds=2)
    assert len(g["seed"]) == 3 * 2 * 2
    # every combination exactly once
    combos = {(round(a * 1e6), round(b * 1e6), s) for a, b, s in zip(g["table_offset"], g["pad"], g["seed"])}
    assert len(combos) == 12
    assert np.all(g["mass_scale"] == 1.0) and np.all(g["friction"] == 1.0)
    r = SW.random_table(SW.PAPER_RANGES, 500, seed=1)
    for k, (lo, hi) in SW.PAPER_RANGES.items():
        assert r[k].min() >= lo and r[k].max() <= hi and np.ptp(r[k]) > 0.8 * (hi - lo)
    with pytest.raises(ValueError, match="unknown swept"):
        SW.grid_table(dict(gravity=(1, 2, 2)))
    with pytest.raises(ValueError, match="implausible"):
        SW.random_table(dict(table_offset=(0.0, 3.0)), 4)


@pytest.mark.slow
def test_sweep_verb_json_npz_png(tmp_path, capsys):
    from cupjax.cli.sweep import main

    rc = main(table_offset_mm="-1:1:2", pad_mm="0:4:2", batch=3, goal_deg=2.0, settle_steps=1, physics_dt_ms=2.0,
              backend="interior", out=tmp_path / "r", json_out=True)
    out = tmp_path / "r" / "sweep.npz"
    assert rc == 0
    s = json.loads(capsys.readouterr().out)
    for k in ("success_fraction", "scenarios", "seconds", "scenarios_per_s", "compile_seconds", "run_seconds"):
        assert k in s
    # compilation is timed apart: the rate is the runs' (2 batches of 3) after compiling
    assert s["seconds"] >= s["compile_seconds"] + s["run_seconds"] - 1e-6
    assert s["scenarios_per_s"] == pytest.approx(4 / s["run_seconds"])
    assert s["mjx_solver"] == dict(iterations=50, ls_iterations=20, tolerance=1e-10)  # the C plant's, by default
    assert s["scenarios"] == 4 and 0.0 <= s["success_fraction"] <= 1.0
    assert s["height_prior_mm"] == [2.0, 4.0, 0.5, 0.5]  # the main job's observer (δ, ε, ξ, κ)
    z = np.load(out)
    assert z["error"].shape == (4,) and z["final_tilt"].shape == (4,)
    # success is exactly |final − goal| ≤ 1° and no seal loss
    ok = (np.abs(np.degrees(z["final_tilt"]) - 2.0) <= 1.0) & ~z["seal_lost"]
    np.testing.assert_array_equal(z["success"], ok)
    assert s["success_fraction"] == pytest.approx(ok.mean())
    # the last batch (1 of 3) was padded and trimmed: 4 distinct scenarios
    assert len({(a, b) for a, b in zip(z["table_offset"], z["pad"])}) == 4
    assert (tmp_path / "r" / "sweep.png").stat().st_size > 1000
    assert json.loads((tmp_path / "r" / "sweep.json").read_text())["scenarios"] == 4


def test_sweep_verb_rejects_a_bad_height_prior(tmp_path):
    from cupjax.cli.sweep import main

    for bad in ((1.0,), (2.0, -4.0), (1.0, 2.0, 3.0, 4.0, 5.0)):
        with pytest.raises(ValueError, match="height-prior-mm"):
            main(random=2, batch=2, height_prior_mm=bad, out=tmp_path / "x", json_out=True)


@pytest.mark.parametrize("plant_cup", [None, "analytic", "fitted"])
def test_sweep_verb_plant_cup(plant_cup, monkeypatch, capsys):
    """``cupjax sweep --plant-cup``: the episode's plant runs that cup law with its own seal
    (``scene.plant_seal``), the controller learns from that law's shipped collection (as
    ``cupjax tilt``, ``config.controller_dataset``), the fitted law's pad is traced only when a
    scenario has a pad, and the summary names the law; default (None): unchanged, the library's
    ``DEFAULT_PLANT_CUP``.  The sweep itself is replaced by a stub (its episodes: the slow tier)."""
    from cupjax import cli
    from cupjax.cli import sweep as CS
    from cupjax.experiments.config import TiltConfig, controller_dataset
    from cupjax.io.datasets import read_dataset
    from cupjax.sim.cup_law import DEFAULT_PLANT_CUP, plant_cup_name
    from cupjax.sim.scene import plant_seal

    seen = []

    def stub(params, episode, table, **kw):
        seen.append((params, episode, table))
        n = len(table["seed"])
        z = np.zeros(n)
        return dict(success_fraction=1.0, scenarios=n, seconds=0.0, scenarios_per_s=1.0, compile_seconds=0.0,
                    run_seconds=0.0, batch=n, devices=1, backend="cpu", seal_lost=z > 0, error=z, est_error=z)

    monkeypatch.setattr(CS.SW, "run_sweep", stub)
    law = plant_cup or DEFAULT_PLANT_CUP
    for pad in ("0", "0:4:2"):
        argv = ["sweep", "--pad-mm", pad, "--json"] + ([] if plant_cup is None else ["--plant-cup", plant_cup])
        assert cli.main(argv) == 0
        s = json.loads(capsys.readouterr().out)
        params, ep, table = seen[-1]
        assert s["plant_cup"] == law == plant_cup_name(ep.base.cup)
        assert ep.base.seal is plant_seal(ep.base.cup)
        np.testing.assert_array_equal(np.asarray(ep.arrays.kernel.seal.mu), plant_seal(ep.base.cup).mu)
        assert ep.pad == (pad != "0")
    data = controller_dataset(TiltConfig(plant_cup=law))
    np.testing.assert_array_equal(np.asarray(params.cup.X), np.asarray(read_dataset(data).X))
    # a law that is not one: one line naming the option and the value, exit 2
    assert cli.main(["sweep", "--plant-cup", "glued"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("cupjax sweep: ") and "--plant-cup 'glued'" in err[0], err


@pytest.mark.parametrize("verb", ["sweep", "sensitivity"])
def test_sweep_and_sensitivity_take_the_stiffness_source(verb, monkeypatch):
    """``--stiffness-from deformation`` reaches the controller's cup model of ``cupjax sweep`` and
    ``cupjax sensitivity`` (as ``cupjax tilt``'s); the default is the main job's."""
    from cupjax import cli
    from cupjax.cli import sensitivity as CSe
    from cupjax.cli import sweep as CS
    from cupjax.experiments.config import TiltConfig

    seen = []

    class Stop(Exception):
        pass

    def stub(params, episode, *a, **kw):
        seen.append(params.cup.stiffness_from)
        raise Stop

    monkeypatch.setattr(CS.SW, "run_sweep", stub)
    monkeypatch.setattr(CSe, "sensitivities", stub)
    for flag, want in (([], TiltConfig().stiffness_from), (["--stiffness-from", "deformation"], "deformation")):
        with pytest.raises(Stop):
            cli.main([verb, "--json", *flag])
        assert seen[-1] == want


@pytest.mark.parametrize("verb", ["sweep", "sensitivity"])
def test_sweep_and_sensitivity_run_the_tilts_controller(verb, monkeypatch, capsys):
    """``cupjax sweep`` and ``cupjax sensitivity`` give the episode the controller of
    ``cupjax tilt`` (``config.make_controller``): the seal identified from the collection (not
    the paper's published box, not the plant's) and its σ̂ control margin.  Their batched
    runs are replaced by stubs (the episodes: the slow tier)."""
    import jax

    from cupjax import cli
    from cupjax.cli import sensitivity as CSe
    from cupjax.cli import sweep as CS
    from cupjax.core.control import ControlWeights
    from cupjax.core.seal import PAPER_BOX
    from cupjax.experiments.config import TiltConfig, make_controller
    from cupjax.sim.cup_law import DEFAULT_PLANT_CUP

    seen = []

    class Stop(Exception):
        pass

    def stub(params, episode, *a, **kw):
        seen.append((params, episode))
        raise Stop

    monkeypatch.setattr(CS.SW, "run_sweep", stub)
    monkeypatch.setattr(CSe, "sensitivities", stub)
    with pytest.raises(Stop):
        cli.main([verb, "--json"])
    params, ep = seen[-1]
    ref = make_controller(TiltConfig(plant_cup=DEFAULT_PLANT_CUP), ep.base)
    assert type(params.task.seal) is type(ref.task.seal)
    for a, b in zip(jax.tree.leaves(params.task.seal), jax.tree.leaves(ref.task.seal)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    np.testing.assert_array_equal(np.asarray(params.ctl_weights.seal_margin), np.asarray(ref.ctl_weights.seal_margin))
    # σ̂ of the identified seal, not ControlWeights' 1 N of the paper's box
    assert float(params.ctl_weights.seal_margin) != float(ControlWeights().seal_margin)
    paper = [np.asarray(x) for x in jax.tree.leaves(PAPER_BOX)]
    mine = [np.asarray(x) for x in jax.tree.leaves(params.task.seal)]
    assert len(paper) != len(mine) or not all(np.array_equal(p, m) for p, m in zip(paper, mine))
