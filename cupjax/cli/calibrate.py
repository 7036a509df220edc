"""``cupjax calibrate``: recover table offset and cup stiffness from a logged run by least squares through the MJX plant."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Annotated, Literal

import jax.numpy as jnp
import numpy as np
import tyro

from cupjax.cli import options as O
from cupjax.core import spatial
from cupjax.experiments.calibrate import (
    CalibrationLog,
    calibrate_scenario,
    save_calibration,
    simulate_log,
    simulate_log_c,
)
from cupjax.experiments.rollout import episode_scenario, main_job_scenario, make_episode
from cupjax.sim.cup_law import plant_cup_name
from cupjax.sim.scene import pivot_tilt_commands

SUMMARY = "recover table offset (mm) and cup stiffness scale from logged poses + wrenches (Gauss-Newton/optax through the MJX plant)"


def main(
    log: Annotated[Path | None, tyro.conf.arg(help="logged run (.npz with p (T,3) m, q (T,4) w-first commanded flange "
                                                  "targets and W (T,6) N, N·m tared flange wrenches); default: simulate one")] = None,
    true_table_offset_mm: Annotated[float, tyro.conf.arg(help="truth of the simulated log (mm)")] = 1.5,
    true_stiffness_scale: Annotated[float, tyro.conf.arg(help="truth of the simulated log (ratio)")] = 1.15,
    tilt_deg: Annotated[float, tyro.conf.arg(help="simulated log: scripted tilt about the nominal pivot (deg)")] = 20.0,
    steps: Annotated[int, tyro.conf.arg(help="simulated log: control steps (count)")] = 20,
    log_engine: Annotated[Literal["mjx", "c"], tyro.conf.arg(
        help="simulated log from: mjx = the MJX plant the fit replays (noise of one reading added), c = the C-engine "
             "plant with its own sensor model (noise, filter, tare; independent of the fit's engine)")] = "mjx",
    block: O.Block = "wood",
    plant_contact: O.PlantContact = "sticky",
    plant_cup: Annotated[Literal["analytic", "fitted"] | None, O.arg("plant-cup", "the plant the simulated log comes from and the fit replays")] = None,
    ft_lowpass_hz: Annotated[float, O.arg("ft-lowpass-hz", "the one the log was read through")] = 10.0,
    iters: Annotated[int, tyro.conf.arg(help="Gauss–Newton iterations (count)")] = 8,
    seed: Annotated[int, O.arg("seed", "of the simulated log's sensor noise")] = 0,
    out: Annotated[Path | None, O.arg("out", "calibrate.ckpt is the calibrated parameters (SI) as an orbax checkpoint")] = None,
    json_out: O.JsonFlag = False,
) -> int:
    """Fit the unknown table offset (m) and cup stiffness scale (–) to a log's wrenches."""

    results = O.Results.of(out, "calibrate")
    O.check("table-offset-mm", true_table_offset_mm, "--true-table-offset-mm")  # before the MJX plant compiles
    O.check("stiffness-scale", true_stiffness_scale, "--true-stiffness-scale")
    O.check("goal-deg", tilt_deg, "--tilt-deg")
    O.check_count("--steps", steps)
    O.check_count("--iters", iters)
    O.check("ft-lowpass-hz", ft_lowpass_hz)
    if log is not None:
        O.check_path("--log", log, "a .npz with p (T,3) m, q (T,4), W (T,6) N, N·m", "file")
        try:
            z = np.load(log, allow_pickle=False)
        except (OSError, ValueError, EOFError) as e:
            raise O.UsageError(f"--log {str(log)!r}: not a readable .npz ({' '.join(str(e).split())})") from None
        names = set(getattr(z, "files", ()))
        for key in ("p", "q", "W"):
            if key not in names:
                raise O.UsageError(f"--log {str(log)!r}: missing array {key!r} (need p (T,3) m, q (T,4), W (T,6) N, N·m)")
        with z:  # read once, here, before the MJX plant compiles
            p, q, W = (np.asarray(z[k], float) for k in ("p", "q", "W"))
    base = main_job_scenario(block, plant_contact=plant_contact, ft_lowpass_hz=ft_lowpass_hz, plant_cup=plant_cup)
    truth = None
    if log is None:
        p, q = pivot_tilt_commands(base, np.radians(tilt_deg), steps)
        ep = make_episode(base, n_steps=len(p), pad=False)  # fits the offset and stiffness; no pad
        truth = dict(table_offset=true_table_offset_mm * 1e-3, stiffness_scale=true_stiffness_scale)
        if log_engine == "c":
            data = simulate_log_c(base, p, q, seed=seed, **truth)
        else:
            data = simulate_log(ep, episode_scenario(**truth), jnp.asarray(p), spatial.quat_to_matrix(jnp.asarray(q)),
                                seed=seed)
    else:
        ep = make_episode(base, n_steps=len(p), pad=False)
        data = CalibrationLog(jnp.asarray(p), spatial.quat_to_matrix(jnp.asarray(q)), jnp.asarray(W))
    t0 = time.perf_counter()
    res = calibrate_scenario(ep, data, iters=iters, progress=not json_out)
    s = dict(recovered=dict(table_offset_mm=res.values["table_offset"] * 1e3, stiffness_scale=res.values["stiffness_scale"]),
             stderr=dict(table_offset_mm=res.stderr["table_offset"] * 1e3, stiffness_scale=res.stderr["stiffness_scale"]),
             cost=res.cost, iterations=res.iterations, rms_residual=res.rms.tolist(),
             seconds=time.perf_counter() - t0, steps=int(len(p)), plant_cup=plant_cup_name(base.cup))
    if truth is not None:
        s["truth"] = dict(table_offset_mm=true_table_offset_mm, stiffness_scale=true_stiffness_scale)
        s["log_engine"] = log_engine
        s["error"] = dict(table_offset_mm=s["recovered"]["table_offset_mm"] - true_table_offset_mm,
                          stiffness_scale_rel=s["recovered"]["stiffness_scale"] / true_stiffness_scale - 1.0)
    if results is not None:
        s["checkpoint"] = str(save_calibration(results.path(".ckpt"), res, truth))
        results.write_json(s)
    if json_out:
        print(json.dumps(s, indent=2))
        return O.EXIT_OK
    print(f"recovered table offset {s['recovered']['table_offset_mm']:+.3f} ± {s['stderr']['table_offset_mm']:.3f} mm, "
          f"stiffness scale {s['recovered']['stiffness_scale']:.4f} ± {s['stderr']['stiffness_scale']:.4f}")
    if truth is not None:
        print(f"  truth {true_table_offset_mm:+.3f} mm, {true_stiffness_scale:.4f}: error "
              f"{s['error']['table_offset_mm']:+.3f} mm, {100 * s['error']['stiffness_scale_rel']:+.2f} %")
    print(f"  {res.iterations} iterations, {s['seconds']:.1f} s, RMS residual (N, N·m) {np.round(res.rms, 4).tolist()}")
    if results is not None:
        print(f"  results: {s['out']}, checkpoint {s['checkpoint']}")
    return O.EXIT_OK
