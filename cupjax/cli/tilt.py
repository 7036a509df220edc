"""``cupjax tilt``: the paper's block tilt on the simulated MuJoCo plant (the main job)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Literal

import tyro

from cupjax.benchmarks.controller import pin_process
from cupjax.cli._scenario import Scenario, ScenarioArgs
from cupjax.experiments.tilt import plot_tilt, run_tilt

SUMMARY = "closed-loop block tilt on the simulated plant (paper §7); prints final angle (deg), errors, forces"


def main(
    scenario: Scenario = ScenarioArgs(),  # noqa: B008  (tyro reads the frozen default's fields)
    estimator: Annotated[Literal["energy", "paper", "fit"], tyro.conf.arg(help="state-estimation QP formulation")] = "energy",
    backend: Annotated[Literal["boxosqp", "interior"], tyro.conf.arg(help="QP backend (jaxopt BoxOSQP or the dense interior point)")] = "boxosqp",
    finger: Annotated[Literal["cup", "point"], tyro.conf.arg(help="finger model in the control QP")] = "cup",
    cup_coords: Annotated[Literal["physical", "conjugate"], tyro.conf.arg(help="wrench coordinates of the cup model's SPD fit: conjugate (strain-energy Hessian; default, more accurate on simulated data) or physical (the paper's fit on the measured wrench; docs/cup_model.md)")] = "conjugate",
    plot: Annotated[Path | None, tyro.conf.arg(help="write a PNG: tilt true/estimated/planned per step and the cup wrench per axis")] = None,
    json_out: Annotated[bool, tyro.conf.arg(name="json", help="print the summary as JSON")] = False,
    pin_core: Annotated[int, tyro.conf.arg(help="pin the process (every thread) to this CPU core, as `cupjax bench` does, so step_ms_median is the bench's measure (default 0; -1: no pinning)")] = 0,
) -> int:
    """Tilt a block about its bottom edge with the suction cup, in closed loop, on the MuJoCo plant."""

    if pin_core >= 0:
        pin_process(pin_core)
    cfg = scenario.config(estimator=estimator, backend=backend, finger=finger, cup_coords=cup_coords)
    res = run_tilt(cfg, progress=not json_out)
    s = res.summary()
    if plot is not None:
        s["plot"] = str(plot_tilt(res, plot))
    if json_out:
        print(json.dumps(s, indent=2))
        return 0
    ok = abs(s["final_angle_deg"] - cfg.goal_deg) <= 1.0 and not s["seal_lost"]
    print(f"{cfg.block} block, goal {cfg.goal_deg:.1f}°, table offset {cfg.table_offset_mm:+.1f} mm, pad {cfg.pad_mm:.1f} mm")
    print(f"  final angle (plant truth)   {s['final_angle_deg']:7.2f}°   ({'within' if ok else 'NOT within'} 1° of the goal)")
    print(f"  estimated final angle       {s['estimated_final_angle_deg']:7.2f}°")
    print(f"  max |estimation error|      {s['max_abs_estimation_error_deg']:7.2f}°")
    print(f"  seal lost                   {s['seal_lost']}")
    print(f"  peak table normal force     {s['peak_env_normal_force_N']:7.2f} N")
    print(f"  peak cup force              {s['peak_cup_force_N']:7.2f} N")
    print(f"  QP failures                 {s['qp_failures']}   final mode {s['final_mode']}")
    if s.get("height_estimate_mm") is not None and cfg.init_height == "observe":
        h = s["height_estimate_mm"]
        more = (f", across the edge {h[2]:+.2f} mm" if len(h) > 2 else "") + (f", compliance {h[3]:+.3f} mm/N" if len(h) > 3 else "")
        print(f"  height observer             table {h[0]:+.2f} mm, contact offset {h[1]:+.2f} mm{more} (estimated)")
    print(f"  step time median / p99      {s['step_ms_median']:.3f} / {s['step_ms_p99']:.3f} ms   (compile {s['compile_s']:.1f} s)")
    print(f"  host loop overhead          policy {s['host_ms_median']:.3f} ms, cycle compute {s['loop_ms_median']:.3f} ms (medians)")
    if plot is not None:
        print(f"  plot: {s['plot']}")
    return 0
