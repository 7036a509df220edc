"""``cupjax tilt``: the paper's block tilt on the simulated MuJoCo plant (the main job)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from cupjax.benchmarks.controller import pin_process
from cupjax.cli import options as O
from cupjax.cli._scenario import Scenario, ScenarioArgs
from cupjax.experiments.tilt import TiltVideo, plot_tilt, run_tilt
from cupjax.sim.render import VideoUnavailable, check_video_support

SUMMARY = "closed-loop block tilt on the simulated plant (paper §7); prints final angle (deg), errors, forces"


def main(
    scenario: Scenario = ScenarioArgs(),  # noqa: B008  (tyro reads the frozen default's fields)
    estimator: O.Estimator = "energy",
    backend: O.Backend = "boxosqp",
    finger: Annotated[Literal["cup", "point"], tyro.conf.arg(help="finger model in the control QP: cup = the suction cup (compliant, sealed), point = a rigid point finger (push only, friction μ = 0.5)")] = "cup",
    cup_coords: O.CupCoords = "conjugate",
    probe_mm: Annotated[float, O.arg("probe-mm")] = 0.0,
    out: O.Out = None,
    plot: O.Plot = None,
    video: Annotated[Path | None, tyro.conf.arg(help="write an MP4 of the plant during the tilt (offscreen MuJoCo rendering, 640 × 480 pixels, one frame per control period: real time) and a poster PNG of its first, middle and last frames beside it (FILE_poster.png); headless machines render with EGL")] = None,
    json_out: O.JsonFlag = False,
    pin_core: Annotated[int, tyro.conf.arg(help="pin the process (every thread) to this CPU core, as `cupjax bench` does, so step_ms_median is the bench's measure (default 0; -1: no pinning)")] = 0,
) -> int:
    """Tilt a block about its bottom edge with the suction cup, in closed loop, on the MuJoCo plant.
    Exit code 0 when the true final angle is within 1° of the goal with the seal held, else 1
    (also when the run stopped before its first step); 2 for a bad option value."""
    try:
        scenario.validate()
        O.check_pin_core(pin_core)
        O.check("probe-mm", probe_mm)
        cfg = scenario.config(estimator=estimator, backend=backend, finger=finger, cup_coords=cup_coords,
                              probe_mm=probe_mm)
    except ValueError as e:
        print(f"cupjax tilt: {e}", file=sys.stderr)
        return 2
    if pin_core >= 0:
        pin_process(pin_core)
    results = O.Results.of(out, "tilt")
    film = None
    if video is not None:  # checked before the run: nothing is computed for a video that cannot be written
        if video.suffix.lower() != ".mp4":
            raise O.UsageError(f"--video {str(video)!r}: expected an .mp4 file path")
        try:
            check_video_support()
        except VideoUnavailable as e:
            raise O.UsageError(f"--video {str(video)!r}: {e}") from None
        film = TiltVideo(video)
    try:
        res = run_tilt(cfg, progress=not json_out, on_cycle=film)
    except (ValueError, FileNotFoundError) as e:  # a bad option (e.g. --dataset, --seal-data): one line, exit 2
        print(f"cupjax tilt: {e}", file=sys.stderr)
        return 2
    finally:
        made = film.close() if film is not None else None
    s = res.summary()
    if made is not None:
        s["video"], s["video_frames"], s["poster"] = str(made["video"]), made["frames"], str(made["poster"])
    if O.stopped_before_first_step(s, cfg, json_out):
        return O.EXIT_FAILED
    code = O.tilt_exit_code(s, cfg.goal_deg)
    ok = s["goal_met"]
    O.save_results(s, results, plot, lambda png: plot_tilt(res, png))
    if json_out:
        print(json.dumps(s, indent=2))
        return code
    print(f"{cfg.block} block, goal {cfg.goal_deg:.1f}°, table offset {cfg.table_offset_mm:+.1f} mm, pad {cfg.pad_mm:.1f} mm")
    print(f"  final angle (plant truth)   {s['final_angle_deg']:7.2f}°   ({'within' if ok else 'NOT within'} 1° of the goal)")
    print(f"  estimated final angle       {s['estimated_final_angle_deg']:7.2f}°")
    print(f"  max |estimation error|      {s['max_abs_estimation_error_deg']:7.2f}°")
    print(f"  seal lost                   {s['seal_lost']}")
    print(f"  peak table normal force     {s['peak_env_normal_force_N']:7.2f} N")
    print(f"  peak cup force              {s['peak_cup_force_N']:7.2f} N")
    print(f"  QP failures                 {s['qp_failures']}   final mode {s['final_mode']}")
    if s.get("cup_scale_estimate") is not None:
        print(f"  cup scale (probe)           {s['cup_scale_estimate']:7.3f}")
    if s.get("height_estimate_mm") is not None and cfg.init_height == "observe":
        h = s["height_estimate_mm"]
        more = (f", across the edge {h[2]:+.2f} mm" if len(h) > 2 else "") + (f", compliance {h[3]:+.3f} mm/N" if len(h) > 3 else "")
        print(f"  height observer             table {h[0]:+.2f} mm, contact offset {h[1]:+.2f} mm{more} (estimated)")
    print(f"  step time median / p99      {s['step_ms_median']:.3f} / {s['step_ms_p99']:.3f} ms   (compile {s['compile_s']:.1f} s)")
    if "host_ms_median" in s and "loop_ms_median" in s:
        print(f"  host loop overhead          policy {s['host_ms_median']:.3f} ms, cycle compute {s['loop_ms_median']:.3f} ms (medians)")
    if s.get("stop_reason"):
        print(f"  stopped: {s['stop_reason']}")
    O.print_written(s, results)
    if film is not None:
        print(f"  video: {s['video']} ({s['video_frames']} frames), poster {s['poster']}")
    return code
