"""``cupjax sensitivity``: forward-mode derivatives of a closed-loop tilt w.r.t. the scenario, vs finite differences."""

from __future__ import annotations

import json
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.cli import options as O
from cupjax.experiments.config import TiltConfig, make_controller
from cupjax.experiments.rollout import (
    SWEPT,
    default_cup_model,
    main_job_scenario,
    make_episode,
)
from cupjax.experiments.sensitivity import OUTCOMES, sensitivities
from cupjax.sim.cup_law import plant_cup_name

_MAIN_JOB = TiltConfig()

SUMMARY = "d(final tilt, peak forces)/d(table offset, pad, mass, stiffness, friction) by jacfwd through the closed loop, vs finite differences"


def main(
    table_offset_mm: Annotated[float, O.arg("table-offset-mm", "the point at which to differentiate")] = 0.0,
    pad_mm: Annotated[float, O.arg("pad-mm", "> 0 for a two-sided difference")] = 4.0,
    mass_scale: Annotated[float, O.arg("mass-scale")] = 1.0,
    stiffness_scale: Annotated[float, O.arg("stiffness-scale")] = 1.0,
    friction: Annotated[float, O.arg("friction")] = 1.0,
    block: O.Block = "wood",
    goal_deg: O.GoalDeg = 20.0,
    rate_deg: O.RateDeg = 1.0,
    settle_steps: O.SettleSteps = 3,
    plant_contact: O.PlantContact = "sticky",
    plant_cup: Annotated[Literal["analytic", "fitted"] | None, O.arg("plant-cup", "the controller learns from that law's shipped collection, data/analytic_cup_dataset (analytic) or data/cup_dataset (fitted), as cupjax tilt")] = None,
    ft_lowpass_hz: O.FtLowpassHz = 10.0,
    cup_coords: O.CupCoords = _MAIN_JOB.cup_coords,
    stiffness_from: O.StiffnessFrom = _MAIN_JOB.stiffness_from,
    init_height: O.InitHeight = _MAIN_JOB.init_height,
    rtol: Annotated[float, tyro.conf.arg(help="relative agreement tolerance vs finite differences (ratio)")] = 0.05,
    out: O.Out = None,
    json_out: O.JsonFlag = False,
) -> int:
    """Jacobian of the final tilt (rad) and peak cup / table forces (N) w.r.t. the scenario (SI units), vs
    central differences at local steps (10 µm, 5 µm, 0.1 %, 0.1 %, 0.2 %: the derivative's check) and at
    coarse ones (0.1 mm, 0.5 mm, 1 %, 1 %, 2 %: is the closed loop smooth at the scale of the errors)."""

    results = O.Results.of(out, "sensitivity")
    for concept, v in (("table-offset-mm", table_offset_mm), ("pad-mm", pad_mm), ("mass-scale", mass_scale),
                       ("stiffness-scale", stiffness_scale), ("friction", friction), ("goal-deg", goal_deg),
                       ("rate-deg", rate_deg), ("settle-steps", settle_steps), ("ft-lowpass-hz", ft_lowpass_hz)):
        O.check(concept, v)  # before the closed loop is compiled
    O.check_range("--rtol", rtol, 0.0, 1.0, "(ratio)", lo_open=True)
    base = main_job_scenario(block, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz, plant_cup=plant_cup)
    cup = default_cup_model(coords=cup_coords, plant_cup=plant_cup, stiffness_from=stiffness_from)
    # the controller of `cupjax tilt` for these settings (identified seal, σ̂ margin), on the
    # interior point: its derivatives are the closed loop's
    cfg = TiltConfig(block=block, goal_deg=goal_deg, rate_deg=rate_deg, backend="interior", cup_coords=cup.coords,
                     stiffness_from=stiffness_from, plant_cup=plant_cup, init_height=init_height)
    params = make_controller(cfg, base, cup=cup)
    ep = make_episode(base, params=params, settle_steps=settle_steps)
    x0 = [table_offset_mm * 1e-3, pad_mm * 1e-3, mass_scale, stiffness_scale, friction]
    r = sensitivities(params, ep, x0, rtol=rtol)
    units = dict(table_offset="m", pad="m", mass_scale="1", stiffness_scale="1", friction="1")
    summary = dict(plant_cup=plant_cup_name(base.cup), stiffness_from=stiffness_from, parameters=list(SWEPT), parameter_units=units, outcomes=list(OUTCOMES),
               outcome_units=dict(final_tilt="rad", peak_cup_force="N", peak_table_normal="N"),
               x0=r["x0"].tolist(), values=r["values"].tolist(),
               jacobian=r["jacobian"].tolist(), finite_difference=r["finite_difference"].tolist(),
               rel_diff=r["rel_diff"].tolist(), agree=r["agree"].tolist(), steps=r["steps"],
               finite_difference_coarse=r["finite_difference_coarse"].tolist(),
               rel_diff_coarse=r["rel_diff_coarse"].tolist(), agree_coarse=r["agree_coarse"].tolist(),
               coarse_steps=r["coarse_steps"],
               seconds_jacobian=r["seconds_jacobian"], seconds_fd=r["seconds_fd"])
    code = O.EXIT_OK if bool(np.all(r["agree"])) else O.EXIT_FAILED
    if results is not None:
        results.write_json(summary)
    if json_out:
        print(json.dumps(summary, indent=2))
        return code
    print(f"at {dict(zip(SWEPT, x0))} (SI): final tilt {np.degrees(r['values'][0]):.3f}°, "
          f"peak |f_c| {r['values'][1]:.3f} N, peak table normal {r['values'][2]:.3f} N")
    for i, o in enumerate(OUTCOMES):
        print(f"  d {o}:")
        for j, p in enumerate(SWEPT):
            print(f"    /d {p:16s} jacfwd {r['jacobian'][i, j]: .5g}  FD {r['finite_difference'][i, j]: .5g}  "
                  f"{'agree' if r['agree'][i, j] else 'DIFFER'} (rel {r['rel_diff'][i, j]:.2g})  "
                  f"coarse FD {r['finite_difference_coarse'][i, j]: .5g} "
                  f"{'smooth' if r['agree_coarse'][i, j] else 'NOT SMOOTH at this scale'}")
    print(f"  jacfwd {r['seconds_jacobian']:.1f} s (incl. compile), FD {r['seconds_fd']:.1f} s")
    if results is not None:
        print(f"  results: {summary['out']}")
    return code
