"""``cupjax sweep``: a robustness sweep of closed-loop tilts on the MJX plant (vmapped, sharded)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.cli import options as O
from cupjax.experiments import sweep as SW
from cupjax.experiments.config import TiltConfig, make_controller
from cupjax.experiments.rollout import (
    default_cup_model,
    main_job_scenario,
    make_episode,
)
from cupjax.sim.cup_law import plant_cup_name
from cupjax.sim.mjx_plant import MjxSolver

GRID = "a grid LO:HI:N or one value"
_MAIN_JOB = TiltConfig()

SUMMARY = "robustness sweep of closed-loop tilts on the MJX plant (vmap over scenarios); success fraction, scenarios/s"


def main(
    table_offset_mm: Annotated[str | None, O.arg("table-offset-mm", GRID)] = None,
    pad_mm: Annotated[str | None, O.arg("pad-mm", GRID)] = None,
    mass_scale: Annotated[str | None, O.arg("mass-scale", GRID)] = None,
    stiffness_scale: Annotated[str | None, O.arg("stiffness-scale", GRID)] = None,
    friction: Annotated[str | None, O.arg("friction", GRID)] = None,
    seeds: Annotated[int, tyro.conf.arg(help="sensor-noise seeds per grid point (count)")] = 1,
    random: Annotated[int, tyro.conf.arg(help="instead of a grid: this many scenarios uniform in the given ranges "
                                              "(LO:HI:N, N ignored; unset parameters at the brief's ranges: "
                                              "±3 mm, 0–10 mm pad, mass 0.8–1.2, stiffness 0.7–1.3) (count)")] = 0,
    batch: Annotated[int, tyro.conf.arg(help="episodes per vmapped batch (count)")] = 256,
    block: O.Block = "wood",
    goal_deg: O.GoalDeg = 60.0,
    rate_deg: O.RateDeg = 1.0,
    settle_steps: O.SettleSteps = 10,
    physics_dt_ms: Annotated[float, tyro.conf.arg(help="physics step (ms; ≤ 2; the control period stays 100 ms)")] = 1.0,
    estimator: O.Estimator = "energy",
    backend: O.Backend = "boxosqp",
    init_height: O.InitHeight = _MAIN_JOB.init_height,
    height_prior_mm: O.HeightPriorMm = _MAIN_JOB.height_prior_mm,
    dataset: Annotated[Path | None, O.arg("dataset", "default: the shipped collection of the plant's cup law, "
                                                     "data/analytic_cup_dataset (analytic; else a synthetic one from the nominal "
                                                     "analytic law) or data/cup_dataset (fitted)")] = None,
    cup_coords: O.CupCoords = _MAIN_JOB.cup_coords,
    stiffness_from: O.StiffnessFrom = _MAIN_JOB.stiffness_from,
    plant_contact: O.PlantContact = "sticky",
    plant_cup: Annotated[Literal["analytic", "fitted"] | None, O.arg("plant-cup", "the controller learns from that law's shipped collection, data/analytic_cup_dataset (analytic) or data/cup_dataset (fitted), as cupjax tilt, unless --dataset")] = None,
    ft_lowpass_hz: O.FtLowpassHz = 10.0,
    probe_mm: Annotated[float, O.arg("probe-mm")] = 0.0,
    mjx_iterations: Annotated[int | None, tyro.conf.arg(help="MJX Newton iterations cap (count; default: the scene's 50, as the C plant)")] = None,
    mjx_ls_iterations: Annotated[int | None, tyro.conf.arg(help="MJX line-search iterations cap (count; default: the scene's 20; 8 diverges on this contact)")] = None,
    mjx_tolerance: Annotated[float | None, tyro.conf.arg(help="MJX solver tolerance (dimensionless; default: the scene's 1e-10)")] = None,
    noise: O.Noise = True,
    seed: Annotated[int, O.arg("seed", "of the random scenario draw")] = 0,
    out: Annotated[Path | None, O.arg("out", "sweep.npz holds every scenario and outcome (SI)")] = None,
    json_out: O.JsonFlag = False,
) -> int:
    """Run closed-loop tilts over a grid (or a random set) of plant errors the controller is not told."""

    results = O.Results.of(out, "sweep")
    given = dict(table_offset=(table_offset_mm, 1e-3), pad=(pad_mm, 1e-3), mass_scale=(mass_scale, 1.0),
                 stiffness_scale=(stiffness_scale, 1.0), friction=(friction, 1.0))
    # every option checked before any compile: grid ends against the shared physical ranges
    for key, (text, _) in given.items():
        if text is not None:
            concept = key.replace("_", "-") + ("-mm" if key in ("table_offset", "pad") else "")
            lo, hi, _n = SW.parse_range(text, 1.0, f"--{concept}")
            O.check(concept, lo), O.check(concept, hi)
    O.check_count("--seeds", seeds)
    O.check_count("--random", random, lo=0, unit="(count; 0 = grid)")
    O.check_count("--batch", batch)
    for concept, v in (("goal-deg", goal_deg), ("rate-deg", rate_deg), ("settle-steps", settle_steps),
                       ("ft-lowpass-hz", ft_lowpass_hz), ("probe-mm", probe_mm)):
        O.check(concept, v)
    O.check_range("--physics-dt-ms", physics_dt_ms, 0.0, 2.0, "ms", lo_open=True)
    O.check_height_prior(height_prior_mm)
    for name, v in (("--mjx-iterations", mjx_iterations), ("--mjx-ls-iterations", mjx_ls_iterations)):
        if v is not None:
            O.check_count(name, v)
    if mjx_tolerance is not None:
        O.check_range("--mjx-tolerance", mjx_tolerance, 0.0, 1.0, "(dimensionless)", lo_open=True)
    if dataset is not None:
        O.check_path("--dataset", dataset, "a CupDataset checkpoint directory or cup_calibration.json")

    ranges = {k: SW.parse_range(v, s, k) for k, (v, s) in given.items() if v is not None}
    if random > 0:
        rr = {k: SW.PAPER_RANGES[k] for k in SW.PAPER_RANGES if k not in ranges}
        rr.update({k: v[:2] for k, v in ranges.items()})
        table = SW.random_table(rr, random, seed)
    else:
        table = SW.grid_table(ranges, seeds)
    dt = physics_dt_ms * 1e-3
    # the episode reads sensor and robot once per control period; keep their rates multiples of dt
    base = main_job_scenario(block, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz, plant_cup=plant_cup,
                             physics_dt=dt, sensor_dt=dt, robot_dt=dt * max(1, round(0.004 / dt)))
    cup = default_cup_model(dataset, coords=cup_coords, plant_cup=plant_cup, stiffness_from=stiffness_from)
    hp = tuple(float(x) for x in height_prior_mm)
    # the controller of `cupjax tilt` for these settings: the task's nominal values, the seal
    # identified from the collection with its σ̂ margin (make_controller), never the plant's
    cfg = TiltConfig(block=block, goal_deg=goal_deg, rate_deg=rate_deg, estimator=estimator, backend=backend,
                     dataset=None if dataset is None else str(dataset), cup_coords=cup.coords, stiffness_from=stiffness_from, plant_cup=plant_cup,
                     init_height=init_height, height_prior_mm=hp, probe_mm=probe_mm)
    params = make_controller(cfg, base, cup=cup)

    solver = MjxSolver(mjx_iterations, mjx_ls_iterations, mjx_tolerance)
    # the fitted law's pad minimisation is traced only when some scenario has a pad
    episode = make_episode(base, params=params, settle_steps=settle_steps, solver=solver,
                           pad=bool(np.any(table["pad"] > 0)), probe_mm=probe_mm)
    res = SW.run_sweep(params, episode, table, batch=batch, progress=not json_out, noise=noise)
    path = SW.save_sweep(res, results.path(".npz")) if results is not None else None
    png = SW.plot_sweep(res, results.path(".png")) if results is not None else None
    err = np.degrees(np.abs(res["error"]))
    summary = dict(success_fraction=res["success_fraction"], scenarios=res["scenarios"], seconds=res["seconds"],
                   scenarios_per_s=res["scenarios_per_s"], compile_seconds=res["compile_seconds"],
                   run_seconds=res["run_seconds"],
                   batch=res["batch"], devices=res["devices"], backend=res["backend"],
                   seal_loss_fraction=float(np.mean(res["seal_lost"])),
                   median_abs_error_deg=float(np.median(err)), max_abs_error_deg=float(np.max(err)),
                   median_abs_est_error_deg=float(np.median(np.degrees(np.abs(res["est_error"])))),
                   probe_mm=probe_mm,
                   median_abs_scale_error=(float(np.median(np.abs(res["cup_scale_estimate"] / res["stiffness_scale"] - 1.0)))
                                           if probe_mm else None),
                   goal_deg=goal_deg, init_height=init_height, height_prior_mm=list(hp), cup_coords=cup.coords, stiffness_from=stiffness_from, plant_contact=plant_contact, plant_cup=plant_cup_name(base.cup), ft_lowpass_hz=ft_lowpass_hz,
                   mjx_solver=dict(iterations=int(episode.model.m.opt.iterations),
                                   ls_iterations=int(episode.model.m.opt.ls_iterations),
                                   tolerance=float(episode.model.m.opt.tolerance)),
                   noise=noise, npz=None if path is None else str(path), plot=None if png is None else str(png))
    if results is not None:
        results.write_json(summary)
    if json_out:
        print(json.dumps(summary, indent=2))
        return O.EXIT_OK
    else:
        print(f"{summary['scenarios']} scenarios in {summary['seconds']:.1f} s "
              f"(compile {summary['compile_seconds']:.1f} s, then {summary['run_seconds']:.1f} s: "
              f"{summary['scenarios_per_s']:.2f} scenarios/s)")
        print(f"  success (|final − goal| ≤ 1°, sealed)  {100 * summary['success_fraction']:.1f}%")
        print(f"  seal lost                             {100 * summary['seal_loss_fraction']:.1f}%")
        print(f"  |final − goal| median / max          {summary['median_abs_error_deg']:.2f}° / {summary['max_abs_error_deg']:.2f}°")
        if results is not None:
            print(f"  results {summary['out']}, {path}, plot {png}")
    return O.EXIT_OK
