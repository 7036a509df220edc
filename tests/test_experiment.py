"""The main job end to end: a short closed-loop tilt on the MuJoCo plant through the host loop."""

import json

import numpy as np
import pytest

from cupjax.experiments.config import TiltConfig, make_scenario, make_task
from cupjax.experiments.tilt import plot_tilt, run_tilt


@pytest.fixture(scope="module")
def short_tilt():
    return run_tilt(TiltConfig(goal_deg=4.0, rate_deg=1.0, settle_steps=2))


def test_short_tilt_moves_the_block_without_faults(short_tilt):
    s = short_tilt.summary()
    for key in ("final_angle_deg", "estimated_final_angle_deg", "max_abs_estimation_error_deg", "seal_lost",
                "steps", "step_ms_median", "step_ms_p99", "peak_env_normal_force_N", "peak_cup_force_N",
                "qp_failures"):
        assert key in s
    assert not s["seal_lost"] and s["qp_failures"] == 0
    assert s["final_mode"] == "RUNNING" and s["mujoco_warnings"] == 0
    # the block really tilts (plant truth), in the planned direction, and the estimate follows it
    # (measured at 74a47d9: 4.07° true, 3.99° estimated, 0.26° max estimation error)
    assert abs(s["final_angle_deg"] - 4.0) < 1.0
    assert abs(s["estimated_final_angle_deg"] - 4.0) < 0.5
    assert s["max_abs_estimation_error_deg"] < 1.0
    assert np.all(short_tilt.modes == 0)
    assert short_tilt.true_tilt.shape == short_tilt.est_tilt.shape == (s["steps"],)
    json.dumps(s)  # the CLI's --json output


def test_controller_task_is_nominal_only():
    """The controller is built from the nominal scenario: plant errors never reach it."""
    a = make_task(make_scenario(TiltConfig()))
    b = make_task(make_scenario(TiltConfig(table_offset_mm=2.0, pad_mm=8.0, mass_scale=1.2, stiffness_scale=0.7)))
    for x, y in zip(a.__dict__.values(), b.__dict__.values()):
        if isinstance(x, (np.ndarray,)) or hasattr(x, "shape"):
            np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_plot_is_written(short_tilt, tmp_path):
    p = plot_tilt(short_tilt, tmp_path / "tilt.png")
    assert p.stat().st_size > 10_000


def test_bad_block_is_refused():
    with pytest.raises(ValueError, match="block"):
        make_scenario(TiltConfig(block="steel"))
    with pytest.raises(ValueError, match="contact"):
        make_scenario(TiltConfig(block="metal", contact=2))


def test_metal_preload_target_is_a_recorded_sample_that_tips_the_block():
    """On the analytic plant the metal block's preload target (controller.preload_target) is a
    sample of that plant's shipped collection whose wrench tips the block about its pivot inside
    the controller's seal; the paper's box admits no such sample (see docs/results.md,
    experiment 2).  The fitted plant's collection holds no such sample (docs/plant.md §3c)."""

    from cupjax.core import controller as C
    from cupjax.core import seal as SE
    from cupjax.core import system as S
    from cupjax.core.control import ControlWeights
    from cupjax.experiments.config import controller_dataset, controller_seal, load_cup_model

    cfg = TiltConfig(block="metal", plant_cup="analytic")
    assert controller_seal(cfg) == "ring" and controller_seal(TiltConfig()) == "box"
    assert controller_seal(TiltConfig(seal="paper")) == "paper"
    with pytest.raises(ValueError, match="seal"):
        controller_seal(TiltConfig(seal="square"))
    sc = make_scenario(cfg)
    task = make_task(sc, "ring", dataset=controller_dataset(cfg))
    assert isinstance(task.seal, SE.RingSeal)
    cup = load_cup_model(controller_dataset(cfg))
    lam, X = C.preload_target(task, cup, ControlWeights())
    i = int(np.argmin(np.linalg.norm(np.asarray(cup.X) - np.asarray(X), axis=1)))
    np.testing.assert_array_equal(np.asarray(cup.X)[i], np.asarray(X))  # a recorded deformation
    lam_c = S.cup_wrench_map(X) @ cup.W[i]
    np.testing.assert_allclose(lam[6:], lam_c, atol=1e-12)
    assert float(SE.margin(task.seal, lam_c)) > 0
    # its moment about the pivot edge beats gravity's (0.978 kg × g × 27.25 mm)
    g_o = task.initial_object_pose()
    r = np.asarray(S.contact_frame(task, g_o).p - (g_o.p + task.env_points[0]))
    f = np.asarray(task.oc_R) @ np.asarray(lam_c[:3])
    t = np.asarray(task.oc_R) @ np.asarray(lam_c[3:])
    assert np.cross(r, f)[1] + t[1] >= 0.978 * 9.81 * 0.02725 - 1e-9
    # with the paper's box no sample qualifies: the fallback is the static QP equilibrium
    lam_b, X_b = C.preload_target(make_task(sc, "paper"), cup, ControlWeights())
    assert np.min(np.linalg.norm(np.asarray(cup.X) - np.asarray(X_b), axis=1)) > 0
    assert np.all(np.isfinite(np.asarray(lam_b)))


@pytest.mark.slow
def test_metal_block_tips_inside_the_seal_and_reaches_a_short_goal():
    """On the analytic plant the heavy block (0.978 kg) needs the cup near its limits: a preload
    of several steps, then a tip-off.  With the default (conjugate) cup fit it reaches an 8°
    goal sealed; with the physical fit the same run lost the seal at step 11 (docs/results.md,
    experiment 2).  On the fitted plant it is not tilted (docs/plant.md §3c)."""
    r = run_tilt(TiltConfig(block="metal", goal_deg=8.0, settle_steps=12, plant_cup="analytic", stiffness_from="wrench"))
    assert r.config.cup_coords == "conjugate"
    s = r.summary()
    assert not s["seal_lost"] and bool(r.sealed.all()) and s["final_mode"] == "RUNNING"
    assert abs(s["final_angle_deg"] - 8.0) < 1.0
    assert s["max_abs_estimation_error_deg"] < 2.0


def test_height_prior_mm_is_checked_in_mm():
    """The tilt's height-observer prior (mm, mm/N) is refused, naming the option, unless it holds
    two to four positive std devs; four is the default (δ, ε, ξ, κ)."""
    from cupjax.experiments.config import TiltConfig, make_controller, make_scenario

    for bad in ((2.0,), (2.0, -1.0, 0.5), (1.0, 2.0, 3.0, 4.0, 5.0), (2.0, 0.0), (2.0, 4.0, 0.5, float("nan"))):
        cfg = TiltConfig(height_prior_mm=bad)
        with pytest.raises(ValueError, match="height_prior_mm"):
            make_controller(cfg, make_scenario(cfg), cup=object())
    assert TiltConfig().height_prior_mm == (2.0, 4.0, 0.5, 0.5)


def test_the_seal_margin_follows_the_identified_seals_spread():
    """The control QP's seal margin is SEAL_MARGIN_SIGMAS × σ̂ of the seal the controller
    identified (the boundary spread the collection's kept and slipped records show), N; the
    paper's published box has no measured spread and keeps ControlWeights' 1 N."""
    from cupjax.core.control import ControlWeights
    from cupjax.experiments.config import SEAL_MARGIN_SIGMAS, controller_weights, identified_seal

    for block, model in (("wood", "box"), ("metal", "ring")):
        sigma = identified_seal(model).sigma
        assert 0.1 <= sigma < 5.0  # N: at least the σ floor
        m = float(controller_weights(TiltConfig(block=block)).seal_margin)
        assert m == pytest.approx(SEAL_MARGIN_SIGMAS * sigma, rel=1e-12)
    assert float(controller_weights(TiltConfig(seal="paper")).seal_margin) == float(ControlWeights().seal_margin)
    assert float(controller_weights(TiltConfig(finger="point")).seal_margin) == float(ControlWeights().seal_margin)


def test_the_controllers_collection_follows_the_plant_cup():
    """Without --dataset the controller learns from the collection of the plant's own cup law."""
    from cupjax.experiments.config import controller_dataset
    from cupjax.paths import shipped_analytic_dataset, shipped_dataset
    from cupjax.sim.cup_law import DEFAULT_PLANT_CUP

    assert DEFAULT_PLANT_CUP == "fitted" and controller_dataset(TiltConfig()) == shipped_dataset()
    assert controller_dataset(TiltConfig(plant_cup="fitted")) == shipped_dataset()
    assert controller_dataset(TiltConfig(plant_cup="analytic")) == shipped_analytic_dataset()
    for path in (shipped_dataset(), shipped_analytic_dataset()):
        assert (path / "cupjax.json").is_file()
    assert str(controller_dataset(TiltConfig(plant_cup="fitted", dataset="x/y"))) == "x/y"


def test_stiffness_from_reaches_the_controllers_cup_model():
    """`--stiffness-from` (ScenarioArgs) → TiltConfig → the LocalLinearCup the controller and
    the baseline fit (load_cup_model)."""
    from cupjax.cli._scenario import ScenarioArgs
    from cupjax.experiments.config import load_cup_model

    assert TiltConfig().stiffness_from == ScenarioArgs().config().stiffness_from == "deformation"
    cfg = ScenarioArgs(stiffness_from="wrench").config()
    assert cfg.stiffness_from == "wrench"
    assert load_cup_model(None, 20, coords="physical", stiffness_from=cfg.stiffness_from).stiffness_from == "wrench"


@pytest.mark.slow
def test_fitted_plant_tilt_with_its_own_collection_and_identified_seal():
    """The plant fitted to the paper's real cup, the controller knowing only its own collection
    from that plant (cup model, identified seal and its σ̂ margin), the height observer off
    (with it the tilt overshoots to 64°: docs/plant.md §3c): 60° within 1°, the estimate within
    1° of the truth at every step, the seal held."""
    s = run_tilt(TiltConfig(plant_cup="fitted", init_height="off")).summary()
    assert abs(s["final_angle_deg"] - 60.0) <= 1.0, s
    assert s["max_abs_estimation_error_deg"] <= 1.0 and not s["seal_lost"], s


@pytest.mark.slow
@pytest.mark.parametrize("backend,seed", [("interior", 0), ("boxosqp", 4)])
def test_fitted_plant_tilt_with_the_observer_and_the_tangent_stiffness(backend, seed):
    """The same plant and collection with the default height observer on: with K from the
    deformation-space neighbours (the tangent at X', docs/cup_model.md "Where K comes from"),
    60° within 1° (seeds 0–4 all within 0.43° on the 2-core VM with either backend; the
    wrench-space K ends seed 0 at 64.2°, docs/plant.md §3c), the estimate within 1.5°, no
    QP failure, the seal held.  Seed 4 with BoxOSQP: ADMM alone leaves 11 of its control QPs
    unsolved and the run stops near 29°; polished, every one is solved."""
    s = run_tilt(TiltConfig(plant_cup="fitted", stiffness_from="deformation", backend=backend, seed=seed)).summary()
    assert abs(s["final_angle_deg"] - 60.0) <= 1.0, s
    assert s["max_abs_estimation_error_deg"] <= 1.5 and not s["seal_lost"] and s["qp_failures"] == 0, s
