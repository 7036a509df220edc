"""``cupjax baseline``: the open-loop trajectory-optimisation baseline (paper §7.4) on the MuJoCo plant."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import jax.numpy as jnp
import tyro

from cupjax.cli._scenario import Scenario, ScenarioArgs
from cupjax.experiments.baseline import BaselineWeights, plot_open_loop, run_open_loop

SUMMARY = "open-loop baseline: max-margin wrench plan + cup inversion offline, executed without feedback; angle (deg), forces (N), offline (s)"


def main(
    scenario: Scenario = ScenarioArgs(),  # noqa: B008  (tyro reads the frozen default's fields)
    settle_steps: Annotated[int, tyro.conf.arg(help="control periods (0.1 s each) the last pose is held after the plan")] = 10,
    s_cap: Annotated[float, tyro.conf.arg(help="robustness margin asked of the plan (N); beyond it the plan minimises the cup's elastic energy")] = 0.25,
    plot: Annotated[Path | None, tyro.conf.arg(help="write a PNG: tilt true/planned per step and the cup wrench per axis (true vs planned)")] = None,
    json_out: Annotated[bool, tyro.conf.arg(name="json", help="print the summary as JSON")] = False,
) -> int:
    """Plan the whole tilt offline (max-margin wrenches + cup inversion), then execute it on the
    MuJoCo plant with no feedback (the paper's §7.4 open-loop baseline)."""


    cfg = scenario.config(settle_steps=settle_steps)
    res = run_open_loop(cfg, progress=not json_out, weights=BaselineWeights(s_cap=jnp.asarray(float(s_cap))))
    s = res.summary()
    if plot is not None:
        s["plot"] = str(plot_open_loop(res, plot))
    if json_out:
        print(json.dumps(s, indent=2))
    else:
        ok = abs(s["final_angle_deg"] - cfg.goal_deg) <= 1.0 and not s["seal_lost"]
        print(f"{cfg.block} block, goal {cfg.goal_deg:.1f}°, table offset {cfg.table_offset_mm:+.1f} mm, pad {cfg.pad_mm:.1f} mm")
        print(f"  final angle (plant truth)   {s['final_angle_deg']:7.2f}°   ({'within' if ok else 'NOT within'} 1° of the goal)")
        print(f"  max |plan − truth|          {s['max_abs_estimation_error_deg']:7.2f}°")
        print(f"  plan: {s['plan_ok_steps']} of {s['plan_steps']} plan steps ok, min margin {s['plan_min_margin_N']:.3f} N")
        print(f"  seal lost                   {s['seal_lost']}")
        print(f"  peak table normal force     {s['peak_env_normal_force_N']:7.2f} N")
        print(f"  peak cup force              {s['peak_cup_force_N']:7.2f} N")
        print(f"  offline plan                {s['offline_s'] * 1e3:.1f} ms   (compile {s['compile_s']:.1f} s)")
        if plot is not None:
            print(f"  plot: {s['plot']}")
    return 0
