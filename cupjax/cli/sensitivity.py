"""``cupjax sensitivity``: forward-mode derivatives of a closed-loop tilt w.r.t. the scenario, vs finite differences."""

from __future__ import annotations

import json
from typing import Annotated, Literal

import numpy as np
import tyro

from cupjax.core.controller import ControllerParams
from cupjax.core.plan import TiltPlan
from cupjax.experiments.config import make_task
from cupjax.experiments.rollout import (
    SWEPT,
    default_cup_model,
    main_job_scenario,
    make_episode,
)
from cupjax.experiments.sensitivity import OUTCOMES, sensitivities

SUMMARY = "d(final tilt, peak forces)/d(table offset, pad, mass, stiffness, friction) by jacfwd through the closed loop, vs finite differences"


def main(
    table_offset_mm: Annotated[float, tyro.conf.arg(help="table offset at which to differentiate (mm)")] = 0.0,
    pad_mm: Annotated[float, tyro.conf.arg(help="pad thickness (mm; > 0 for a two-sided difference)")] = 4.0,
    mass_scale: Annotated[float, tyro.conf.arg(help="true/nominal block mass (–)")] = 1.0,
    stiffness_scale: Annotated[float, tyro.conf.arg(help="true/nominal cup stiffness (–)")] = 1.0,
    friction: Annotated[float, tyro.conf.arg(help="block–table friction coefficient (–)")] = 1.0,
    block: Literal["wood", "metal"] = "wood",
    goal_deg: Annotated[float, tyro.conf.arg(help="final tilt angle (deg)")] = 20.0,
    rate_deg: Annotated[float, tyro.conf.arg(help="planned tilt per control step (deg/step)")] = 1.0,
    settle_steps: Annotated[int, tyro.conf.arg(help="extra control steps after the plan (count)")] = 3,
    plant_contact: Annotated[Literal["sticky", "soft"], tyro.conf.arg(
        help="plant's block–table contact: sticky = the main job's (elliptic cones, impratio 10), soft = MuJoCo's pyramidal default")] = "sticky",
    ft_lowpass_hz: Annotated[float, tyro.conf.arg(help="wrist sensor's on-board low-pass cut-off (Hz; 0 = raw samples)")] = 10.0,
    cup_coords: Annotated[Literal["conjugate", "physical"] | None, tyro.conf.arg(
        help="wrench coordinates of the cup model's SPD fit (docs/cup_model.md); default: the main job's "
             "(experiments.config.TiltConfig: conjugate)")] = None,
    rtol: Annotated[float, tyro.conf.arg(help="relative agreement tolerance vs finite differences (–)")] = 0.05,
    json_out: Annotated[bool, tyro.conf.arg(name="json", help="print the result as JSON")] = False,
) -> int:
    """Jacobian of the final tilt (rad) and peak cup / table forces (N) w.r.t. the scenario (SI units), vs
    central differences at local steps (10 µm, 5 µm, 0.1 %, 0.1 %, 0.2 %: the derivative's check) and at
    coarse ones (0.1 mm, 0.5 mm, 1 %, 1 %, 2 %: is the closed loop smooth at the scale of the errors)."""

    base = main_job_scenario(block, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz)
    params = ControllerParams.make(make_task(base), default_cup_model(coords=cup_coords), TiltPlan.make(goal_deg=goal_deg, rate_deg=rate_deg),
                                   backend="interior")
    ep = make_episode(base, params=params, settle_steps=settle_steps)
    x0 = [table_offset_mm * 1e-3, pad_mm * 1e-3, mass_scale, stiffness_scale, friction]
    r = sensitivities(params, ep, x0, rtol=rtol)
    units = dict(table_offset="m", pad="m", mass_scale="1", stiffness_scale="1", friction="1")
    out = dict(parameters=list(SWEPT), parameter_units=units, outcomes=list(OUTCOMES),
               outcome_units=dict(final_tilt="rad", peak_cup_force="N", peak_table_normal="N"),
               x0=r["x0"].tolist(), values=r["values"].tolist(),
               jacobian=r["jacobian"].tolist(), finite_difference=r["finite_difference"].tolist(),
               rel_diff=r["rel_diff"].tolist(), agree=r["agree"].tolist(), steps=r["steps"],
               finite_difference_coarse=r["finite_difference_coarse"].tolist(),
               rel_diff_coarse=r["rel_diff_coarse"].tolist(), agree_coarse=r["agree_coarse"].tolist(),
               coarse_steps=r["coarse_steps"],
               seconds_jacobian=r["seconds_jacobian"], seconds_fd=r["seconds_fd"])
    if json_out:
        print(json.dumps(out, indent=2))
        return 0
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
    return 0
