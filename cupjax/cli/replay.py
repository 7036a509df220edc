"""``cupjax replay``: the paper's hardware logs (or our run logs) through the library's estimator."""

from __future__ import annotations

import json as _json
import sys
from pathlib import Path
from typing import Annotated, Literal

import tyro

from cupjax.core.task import load_task_file
from cupjax.experiments.config import CUP_COORDS_HARDWARE, load_cup_model
from cupjax.experiments.replay import (
    load_bag_run,
    load_log_run,
    plot_replay,
    replay_run,
)
from cupjax.paths import paper_hardware

SUMMARY = "replay a recorded run (paper hardware bag or cupjax run log) through the estimator; tilt (deg) vs the paper's"

PAPER_CALIBRATION = paper_hardware("calibration", "cup_calibration.json")


def load_cup(calibration: Path | None, k: int = 20):
    """LocalLinearCup fitted on the paper's calibration JSON (mm, N·mm) or an orbax CupDataset (SI),
    in the hardware's wrench coordinates (:data:`~cupjax.experiments.config.CUP_COORDS_HARDWARE`)."""
    path = PAPER_CALIBRATION if calibration is None else Path(calibration)
    if not path.exists():
        raise FileNotFoundError(f"cup calibration {path} not found; pass --calibration")
    return load_cup_model(path, k=int(k), coords=CUP_COORDS_HARDWARE)


def main(
    task: Annotated[Path, tyro.conf.arg(help="paper task JSON (mm, kg): object, cup contact, pivot, task origin")],
    bag: Annotated[Path | None, tyro.conf.arg(help="a paper hardware run (ROS 1 bag: mm, N·mm)")] = None,
    log: Annotated[Path | None, tyro.conf.arg(help="a cupjax run log (.npz, schema cupjax.runlog/1, SI) instead of --bag")] = None,
    calibration: Annotated[Path | None, tyro.conf.arg(help="cup data for the local model: the paper's cup_calibration.json (mm, N·mm) or a CupDataset checkpoint (SI); default ../shared/data/paper-hardware/calibration/cup_calibration.json")] = None,
    estimator: Annotated[Literal["energy", "paper", "fit"], tyro.conf.arg(help="estimation QP formulation (no unit)")] = "energy",
    k: Annotated[int, tyro.conf.arg(help="neighbours of the local cup model (count)")] = 20,
    align_start: Annotated[bool, tyro.conf.arg(help="shift the tool point (mm, tool frame) so the first step's geometric deformation equals the cup model's at the first wrench")] = True,
    per_step: Annotated[bool, tyro.conf.arg(help="include per-step arrays (angles deg, wrench N and N·m, deformation mm and deg)")] = False,
    plot: Annotated[Path | None, tyro.conf.arg(help="write a PNG: estimated vs paper tilt (deg) per step and the wrench per axis (N, N·mm)")] = None,
    json: Annotated[bool, tyro.conf.arg(help="print the summary as JSON")] = False,
) -> int:
    """Feed the recorded flange poses and wrenches through one estimation QP per step (from the
    object at rest on the table) and compare the estimated tilt with the paper's recorded one."""

    if (bag is None) == (log is None):
        print("cupjax replay: pass exactly one of --bag PATH or --log PATH", file=sys.stderr)
        return 2
    try:
        tf = load_task_file(task)
        run = load_bag_run(bag, tf) if bag is not None else load_log_run(log)
        cup = load_cup(calibration, k) if run.has_pose else None
        if not json and run.has_pose:
            print(f"replaying {run.steps} steps of {run.name} (first call compiles the scan, ~20 s)…", file=sys.stderr)
        s = replay_run(tf, cup, run, estimator=estimator, align_start=align_start,
                       per_step=per_step or plot is not None)
    except (ValueError, FileNotFoundError) as e:
        print(f"cupjax replay: {e}", file=sys.stderr)
        return 2
    if plot is not None:
        s["plot"] = str(plot_replay(s, plot))
        if not per_step:
            s.pop("per_step", None)
    if json:
        print(_json.dumps(s, indent=1))
        return 0
    print(f"{s['run']} ({s['kind']}, {s['steps']} steps, {s['wrench_summary']['duration_s']:.1f} s), estimator {estimator}")
    if not s["pose_available"]:
        print(f"  {s['note']}")
        ws = s["wrench_summary"]
        print(f"  peak |f| {ws['peak_force_N']:.2f} N, mean f_z {ws['mean_fz_N']:.2f} N, "
              f"peak |τ| {1e3 * ws['peak_abs_torque_Nm']:.1f} N·mm")
    else:
        print(f"  estimated final tilt   {s['estimated_final_angle_deg']:8.2f}°")
        if s["paper_final_angle_deg"] is not None:
            print(f"  paper's final tilt     {s['paper_final_angle_deg']:8.2f}°")
            print(f"  max |difference|       {s['max_abs_difference_deg']:8.2f}°")
        print(f"  hand rotation          {s['hand_rotation_final_deg']:8.2f}°")
        print(f"  start offset (mm)      {s['start_offset_mm']}")
        print(f"  QP failures            {s['qp_failures']}")
    if plot is not None:
        print(f"  plot: {s['plot']}")
    return 0
