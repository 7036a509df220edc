"""``cupjax replay``: the paper's hardware logs (or our run logs) through the library's estimator."""

from __future__ import annotations

import json as _json
import sys
from pathlib import Path
from typing import Annotated

import tyro

from cupjax.cli import options as O
from cupjax.core.task import load_task_file
from cupjax.experiments.config import CUP_COORDS_HARDWARE, load_cup_model
from cupjax.experiments.replay import (
    load_bag_run,
    load_log_run,
    plot_replay,
    replay_run,
)
from cupjax.io.bags import BagError, list_topics
from cupjax.paths import shipped_dataset

SUMMARY = "replay a recorded run (paper hardware bag or cupjax run log) through the estimator; tilt (deg) vs the paper's"


def default_calibration(bag: Path | None) -> Path:
    """The cup data a replay uses when ``--dataset`` is not given: for a paper bag, the
    ``calibration/cup_calibration.json`` of the recordings it comes from (``runs/X.bag`` →
    ``calibration/cup_calibration.json`` beside ``runs/``); for a cupjax run log, the shipped dataset."""
    if bag is None:
        return shipped_dataset()
    return Path(bag).resolve().parent.parent / "calibration" / "cup_calibration.json"


def load_cup(calibration: Path, k: int = 20, stiffness_from: str = "wrench"):
    """LocalLinearCup fitted on the paper's calibration JSON (mm, N·mm) or an orbax CupDataset (SI),
    in the hardware's wrench coordinates (:data:`~cupjax.experiments.config.CUP_COORDS_HARDWARE`),
    its stiffness from ``stiffness_from`` (``LocalLinearCup.fit``)."""
    path = Path(calibration)
    if not path.exists():
        raise O.UsageError(f"--dataset {str(path)!r}: not found (the paper's calibration/cup_calibration.json, "
                           "mm, N·mm, or a CupDataset checkpoint)")
    return load_cup_model(path, k=int(k), coords=CUP_COORDS_HARDWARE, stiffness_from=stiffness_from)


def main(
    task: Annotated[Path, O.arg("task", "the recorded run's task (geometry and task origin)")],
    bag: Annotated[Path | None, tyro.conf.arg(help="a paper hardware run (ROS 1 bag: mm, N·mm; runs/*.bag of the paper's recordings)")] = None,
    log: Annotated[Path | None, tyro.conf.arg(help="a cupjax run log (.npz, schema cupjax.runlog/1, SI) instead of --bag")] = None,
    dataset: Annotated[Path | None, O.arg("dataset", "default: with --bag, calibration/cup_calibration.json of the recordings the bag comes from; with --log, the shipped data/cup_dataset")] = None,
    estimator: O.Estimator = "energy",
    k: O.K = 20,
    stiffness_from: O.StiffnessFrom = "wrench",
    observer: Annotated[bool, tyro.conf.arg(help="run the controller's online estimator: the estimation QP with the height observer (table height, contact offset, offset across the edge, contact compliance; prior 2 mm, 4 mm, 0.5 mm, 0.5 mm/N as `cupjax tilt`)")] = False,
    align_start: Annotated[bool, tyro.conf.arg(help="shift the tool point (mm, tool frame) so the first step's geometric deformation equals the cup model's at the first wrench")] = True,
    per_step: Annotated[bool, tyro.conf.arg(help="include per-step arrays (angles deg, wrench N and N·m, deformation mm and deg)")] = False,
    out: O.Out = None,
    plot: O.Plot = None,
    json_out: O.JsonFlag = False,
) -> int:
    """Feed the recorded flange poses and wrenches through one estimation QP per step (from the
    object at rest on the table) and compare the estimated tilt with the paper's recorded one."""

    if (bag is None) == (log is None):
        raise O.UsageError("--bag / --log: pass exactly one of --bag PATH (a paper hardware run) or --log PATH "
                           "(a cupjax run log)")
    results = O.Results.of(out, "replay")
    O.check_path("--task", task, "a paper task JSON file", "file")
    if bag is not None:
        O.check_path("--bag", bag, "a paper hardware run, ROS 1 .bag", "file")
        try:
            list_topics(bag)  # the bag's index: a truncated or foreign file is refused here, before any work
        except BagError as e:
            raise O.UsageError(f"--bag: {e}") from None
    if log is not None:
        O.check_path("--log", log, "a cupjax run log .npz", "file")
    if dataset is not None:
        O.check_path("--dataset", dataset, "the paper's cup_calibration.json or a CupDataset checkpoint")
    O.check("k", k)
    tf = load_task_file(task)
    try:
        run = load_bag_run(bag, tf) if bag is not None else load_log_run(log)
    except BagError as e:  # names the file; the line names the option too
        raise O.UsageError(f"--bag: {e}") from None
    cup = load_cup(dataset if dataset is not None else default_calibration(bag), k, stiffness_from) if run.has_pose else None
    if not json_out and run.has_pose:
        print(f"replaying {run.steps} steps of {run.name} (first call compiles the scan, ~20 s)…", file=sys.stderr)
    png = plot if plot is not None else results.path(".png") if results is not None and run.has_pose else None
    s = replay_run(tf, cup, run, estimator=estimator, align_start=align_start, observe=observer,
                   per_step=per_step or png is not None)
    if png is not None:
        s["plot"] = str(plot_replay(s, png))
        if not per_step:
            s.pop("per_step", None)
    O.save_results(s, results)
    if json_out:
        print(_json.dumps(s, indent=1))
        return O.EXIT_OK
    print(f"{s['run']} ({s['kind']}, {s['steps']} steps, {s['wrench_summary']['duration_s']:.1f} s), estimator {estimator}"
          + (" + height observer" if observer else ""))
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
            print(f"  max |diff|, paper lag  {s['max_abs_difference_lagged_deg']:8.2f}°  (ours at t−1 vs the paper's log at t)")
        print(f"  largest step           {s['max_step_jump_deg']:8.2f}°")
        if s.get("height_estimate_mm") is not None:
            print(f"  height observer (mm)   {s['height_estimate_mm']}  (δ, ε, ξ mm, κ mm/N)")
        print(f"  hand rotation          {s['hand_rotation_final_deg']:8.2f}°")
        print(f"  start offset (mm)      {s['start_offset_mm']}")
        print(f"  QP failures            {s['qp_failures']}")
    O.print_written(s, results)
    return O.EXIT_OK
