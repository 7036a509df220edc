"""``cupjax sweep``: a robustness sweep of closed-loop tilts on the MJX plant (vmapped, sharded)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.core.controller import ControllerParams
from cupjax.core.plan import TiltPlan
from cupjax.experiments import sweep as SW
from cupjax.experiments.config import TiltConfig, height_prior_si, make_task
from cupjax.experiments.rollout import (
    default_cup_model,
    main_job_scenario,
    make_episode,
)
from cupjax.sim.mjx_plant import MjxSolver

SUMMARY = "robustness sweep of closed-loop tilts on the MJX plant (vmap over scenarios); success fraction, scenarios/s"


def main(
    table_offset_mm: Annotated[str | None, tyro.conf.arg(help="table offset grid LO:HI:N or a value (mm)")] = None,
    pad_mm: Annotated[str | None, tyro.conf.arg(help="pad thickness grid LO:HI:N or a value (mm)")] = None,
    mass_scale: Annotated[str | None, tyro.conf.arg(help="true/nominal mass grid LO:HI:N or a value (–)")] = None,
    stiffness_scale: Annotated[str | None, tyro.conf.arg(help="true/nominal cup stiffness grid LO:HI:N or a value (–)")] = None,
    friction: Annotated[str | None, tyro.conf.arg(help="block–table friction grid LO:HI:N or a value (–)")] = None,
    seeds: Annotated[int, tyro.conf.arg(help="sensor-noise seeds per grid point (count)")] = 1,
    random: Annotated[int, tyro.conf.arg(help="instead of a grid: this many scenarios uniform in the given ranges "
                                              "(LO:HI:N, N ignored; unset parameters at the brief's ranges: "
                                              "±3 mm, 0–10 mm pad, mass 0.8–1.2, stiffness 0.7–1.3)")] = 0,
    batch: Annotated[int, tyro.conf.arg(help="episodes per vmapped batch (count)")] = 256,
    block: Literal["wood", "metal"] = "wood",
    goal_deg: Annotated[float, tyro.conf.arg(help="final tilt angle (deg)")] = 60.0,
    rate_deg: Annotated[float, tyro.conf.arg(help="planned tilt per control step (deg/step)")] = 1.0,
    settle_steps: Annotated[int, tyro.conf.arg(help="extra control steps after the plan (count)")] = 10,
    physics_dt_ms: Annotated[float, tyro.conf.arg(help="physics step (ms; ≤ 2; the control period stays 100 ms)")] = 1.0,
    estimator: Annotated[Literal["energy", "paper", "fit"], tyro.conf.arg(help="state-estimation QP formulation")] = "energy",
    backend: Annotated[Literal["boxosqp", "interior"], tyro.conf.arg(help="QP backend")] = "boxosqp",
    init_height: Annotated[Literal["off", "table", "pad", "observe"] | None, tyro.conf.arg(
        help="controller's height correction (controller.ControllerParams.init_height; heights in m): off (the "
             "paper's method), table / pad (the first wrench's height error), observe (table height and contact "
             "offset estimated online); default: the main job's (experiments.config.TiltConfig)")] = None,
    height_prior_mm: Annotated[tuple[float, ...] | None, tyro.conf.arg(
        help="height observer's prior std devs: table height (mm), contact offset (mm), block offset across the "
             "pivot edge (mm), contact compliance (mm/N); fewer values drop the last unknowns (two = the "
             "two-unknown observer); default: the main job's (experiments.config.TiltConfig)")] = None,
    dataset: Annotated[Path | None, tyro.conf.arg(help="cup dataset checkpoint; default: shipped data/cup_dataset, "
                                                       "else a synthetic one from the nominal cup law")] = None,
    cup_coords: Annotated[Literal["conjugate", "physical"] | None, tyro.conf.arg(
        help="wrench coordinates of the cup model's SPD fit (docs/cup_model.md); default: the main job's "
             "(experiments.config.TiltConfig: conjugate)")] = None,
    plant_contact: Annotated[Literal["sticky", "soft"], tyro.conf.arg(
        help="plant's block–table contact: sticky = the main job's (elliptic cones, impratio 10, "
             "solimp 0.99/0.9999/1 mm; pivot creep 0.2 mm over 60°), soft = MuJoCo's pyramidal default (4.7 mm)")] = "sticky",
    ft_lowpass_hz: Annotated[float, tyro.conf.arg(help="wrist sensor's on-board low-pass cut-off (Hz; 0 = raw samples)")] = 10.0,
    mjx_iterations: Annotated[int | None, tyro.conf.arg(help="MJX Newton iterations cap (count; default: the scene's 50, as the C plant)")] = None,
    mjx_ls_iterations: Annotated[int | None, tyro.conf.arg(help="MJX line-search iterations cap (count; default: the scene's 20; 8 diverges on this contact)")] = None,
    mjx_tolerance: Annotated[float | None, tyro.conf.arg(help="MJX solver tolerance (–; default: the scene's 1e-10)")] = None,
    no_noise: Annotated[bool, tyro.conf.arg(help="no sensor noise")] = False,
    seed: Annotated[int, tyro.conf.arg(help="seed of the random scenario draw")] = 0,
    out: Annotated[Path, tyro.conf.arg(help="results file (.npz); the PNG is written beside it")] = Path("sweep.npz"),
    json_out: Annotated[bool, tyro.conf.arg(name="json", help="print the summary as JSON")] = False,
) -> int:
    """Run closed-loop tilts over a grid (or a random set) of plant errors the controller is not told."""

    given = dict(table_offset=(table_offset_mm, 1e-3), pad=(pad_mm, 1e-3), mass_scale=(mass_scale, 1.0),
                 stiffness_scale=(stiffness_scale, 1.0), friction=(friction, 1.0))
    ranges = {k: SW.parse_range(v, s, k) for k, (v, s) in given.items() if v is not None}
    if random > 0:
        rr = {k: SW.PAPER_RANGES[k] for k in SW.PAPER_RANGES if k not in ranges}
        rr.update({k: v[:2] for k, v in ranges.items()})
        table = SW.random_table(rr, random, seed)
    else:
        table = SW.grid_table(ranges, seeds)
    dt = physics_dt_ms * 1e-3
    # the episode reads sensor and robot once per control period; keep their rates multiples of dt
    base = main_job_scenario(block, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz,
                             physics_dt=dt, sensor_dt=dt, robot_dt=dt * max(1, round(0.004 / dt)))
    cup = default_cup_model(dataset, coords=cup_coords)
    init_height = TiltConfig().init_height if init_height is None else init_height
    plan = TiltPlan.make(goal_deg=goal_deg, rate_deg=rate_deg)
    hp = TiltConfig().height_prior_mm if height_prior_mm is None else tuple(height_prior_mm)
    params = ControllerParams.make(make_task(base), cup, plan, estimator=estimator, backend=backend,
                                    init_height=init_height, height_prior=height_prior_si(hp))

    solver = MjxSolver(mjx_iterations, mjx_ls_iterations, mjx_tolerance)
    episode = make_episode(base, params=params, settle_steps=settle_steps, solver=solver)
    res = SW.run_sweep(params, episode, table, batch=batch, progress=not json_out, noise=not no_noise)
    path = SW.save_sweep(res, out)
    png = SW.plot_sweep(res, path.with_suffix(".png"))
    err = np.degrees(np.abs(res["error"]))
    summary = dict(success_fraction=res["success_fraction"], scenarios=res["scenarios"], seconds=res["seconds"],
                   scenarios_per_s=res["scenarios_per_s"], compile_seconds=res["compile_seconds"],
                   run_seconds=res["run_seconds"],
                   batch=res["batch"], devices=res["devices"], backend=res["backend"],
                   seal_loss_fraction=float(np.mean(res["seal_lost"])),
                   median_abs_error_deg=float(np.median(err)), max_abs_error_deg=float(np.max(err)),
                   median_abs_est_error_deg=float(np.median(np.degrees(np.abs(res["est_error"])))),
                   goal_deg=goal_deg, init_height=init_height, height_prior_mm=list(hp), cup_coords=cup.coords, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz,
                   mjx_solver=dict(iterations=int(episode.model.m.opt.iterations),
                                   ls_iterations=int(episode.model.m.opt.ls_iterations),
                                   tolerance=float(episode.model.m.opt.tolerance)),
                   out=str(path), plot=str(png))
    if json_out:
        print(json.dumps(summary, indent=2))
    else:
        print(f"{summary['scenarios']} scenarios in {summary['seconds']:.1f} s "
              f"(compile {summary['compile_seconds']:.1f} s, then {summary['run_seconds']:.1f} s: "
              f"{summary['scenarios_per_s']:.2f} scenarios/s)")
        print(f"  success (|final − goal| ≤ 1°, sealed)  {100 * summary['success_fraction']:.1f}%")
        print(f"  seal lost                             {100 * summary['seal_loss_fraction']:.1f}%")
        print(f"  |final − goal| median / max          {summary['median_abs_error_deg']:.2f}° / {summary['max_abs_error_deg']:.2f}°")
        print(f"  results {path}, plot {png}")
    return 0
