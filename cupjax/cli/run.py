"""``cupjax run``: the real-time host loop on hardware, on the simulated plant, or on loopback fakes."""

from __future__ import annotations

import dataclasses
import json as _json
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import tyro
from tqdm import tqdm

from cupjax.cli import options as O
from cupjax.cli.options import OptionError, check_int_range, check_range
from cupjax.core.controller import MODE_NAMES
from cupjax.core.task import load_task_file
from cupjax.experiments.config import make_scenario
from cupjax.experiments.live import flush_links, make_tilt_policy, tilt_config
from cupjax.hw.egm import EGMRobot
from cupjax.hw.frames import TaskFrameRobot, parse_origin_mm
from cupjax.hw.loop import (
    JaxCompileCounter,
    LoopConfig,
    RealClock,
    SimClock,
    StopRequest,
    circle_policy,
    make_hold_policy,
    run_loop,
)
from cupjax.hw.netft import MINI40_SI_40_2_FORCE_N, MINI40_SI_40_2_TORQUE_NM, NetFT
from cupjax.hw.safety import SafetyLimits, workspace_for_task
from cupjax.hw.seal_watch import SealWatchConfig
from cupjax.hw.testing import FakeEGMController, FakeNetFT, FakeProcess, LinkFaults, LoopbackRig
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.scene import Scenario

SUMMARY = "run the real-time loop (EGM robot + Net F/T sensor, the MuJoCo plant, or loopback fakes); timing, faults, run log"


def _arg(help: str):
    return tyro.conf.arg(help=help)


def main(
    robot: Annotated[Literal["egm", "sim", "fake-egm"], _arg("robot link: 'egm' = ABB controller over EGM/UDP, 'sim' = the MuJoCo plant (cupjax.sim.plant), 'fake-egm' = a loopback fake EGM controller on 127.0.0.1 (no unit)")] = "fake-egm",
    robot_port: Annotated[int, _arg("local UDP port the robot controller sends EGM feedback to (UDP port number; the ABB UDPUC remote port)")] = 6510,
    robot_host: Annotated[str | None, _arg("--robot egm: the robot controller's address (IPv4 address or host name); only its datagrams are read and the socket binds to the interface towards it. Default: the first sender is taken as the robot (trusted network only)")] = None,
    sensor: Annotated[Literal["netft", "sim", "fake-netft", "none"], _arg("wrench sensor: 'netft' = ATI Net F/T over RDT/UDP, 'sim' = the plant's wrist sensor, 'fake-netft' = a loopback fake on 127.0.0.1, 'none' (no unit)")] = "fake-netft",
    sensor_host: Annotated[str, _arg("Net F/T address (IPv4 address or host name)")] = "192.168.1.1",
    sensor_port: Annotated[int, _arg("Net F/T RDT port (UDP port number)")] = 49152,
    counts_per_force: Annotated[float, _arg("Net F/T calibration: counts per newton (counts/N)")] = 1_000_000.0,
    counts_per_torque: Annotated[float, _arg("Net F/T calibration: counts per newton-metre (counts/(N·m))")] = 1_000_000.0,
    rated_force_n: Annotated[str, _arg("Net F/T calibration's rated range 'Fx,Fy,Fz' (N); a reading beyond it is saturated (immediate STOP). Default: ATI Mini40 calibration SI-40-2 (the paper names no calibration: set the installed one's, docs/hardware.md)")] = ",".join(f"{x:g}" for x in MINI40_SI_40_2_FORCE_N),
    rated_torque_nm: Annotated[str, _arg("Net F/T calibration's rated range 'Tx,Ty,Tz' (N·m). Default: ATI Mini40 calibration SI-40-2")] = ",".join(f"{x:g}" for x in MINI40_SI_40_2_TORQUE_NM),
    tare: Annotated[bool, _arg("tare the wrench sensor before starting, refusing if the reading is larger than --tare-max-force-n (flag); never with --policy tilt, where the cup starts pressed on the block: bias the sensor in free space before the approach")] = True,
    tare_max_force_n: Annotated[float, _arg("largest |f| accepted as free space when taring (N)")] = 5.0,
    rate_hz: Annotated[float, _arg("loop rate (Hz); 250 matches EGM, 500 is supported")] = 250.0,
    rt_priority: Annotated[int, _arg("run the loop thread under SCHED_FIFO at this priority (1..99, Linux, needs CAP_SYS_NICE); 0 = normal scheduler")] = 0,
    cycles: Annotated[int, _arg("scheduled cycles to run (count; duration = cycles / rate_hz s)")] = 2500,
    policy: Annotated[Literal["hold", "circle", "tilt"], _arg("what to command: 'hold' the start pose, a horizontal 'circle', or 'tilt' = the jitted estimation-control step of `cupjax tilt` (no unit)")] = "hold",
    circle_radius_mm: Annotated[float, _arg("radius of the 'circle' policy (mm)")] = 2.0,
    circle_period_s: Annotated[float, _arg("period of the 'circle' policy (s)")] = 2.0,
    goal_deg: Annotated[float, O.arg("goal-deg", "tilt policy; after the plan the goal is held")] = 60.0,
    tilt_rate_deg_s: Annotated[float, _arg("tilt policy: planned tilt rate (deg/s; the plan advances one step per cycle, rate_deg = this / rate_hz deg/step)")] = 5.0,
    block: Annotated[Literal["wood", "metal"], O.arg("block", "tilt policy: the controller's nominal task (and the simulated plant's)")] = "wood",
    contact: Annotated[int, O.arg("contact", "tilt policy")] = 0,
    estimator: O.Estimator = "energy",
    backend: O.Backend = "boxosqp",
    dataset: O.Dataset = None,
    k: O.K = 20,
    plant_cup: Annotated[Literal["analytic", "fitted"] | None, O.arg("plant-cup", "tilt policy with --robot sim or fake-egm: the simulated plant's cup law; the controller learns from that law's shipped collection unless --dataset; default: the library's (fitted)")] = None,
    stiffness_from: Annotated[Literal["wrench", "deformation"] | None, O.arg("stiffness-from", "tilt policy: where the controller's local stiffness K comes from (the wrench- or the deformation-space neighbours); default: cupjax tilt's")] = None,
    task: Annotated[Path | None, O.arg("task", "its 'origin' (the block's position in the robot base frame, mm) is the default of --task-origin-mm; the controller's geometry is --block / --contact")] = None,
    task_origin_mm: Annotated[str | None, _arg("task origin in the robot base frame 'X,Y,Z' (mm; frames axis-aligned, p_base = origin + p_task; see docs/hardware.md); default: --task's origin, else 0,0,0. Required with --robot egm --policy tilt; with fake-egm it is also the fakes' base offset; not allowed with --robot sim (the plant's world is the task frame)")] = None,
    fake_clock: Annotated[Literal["real", "sim"], _arg("fakes only: 'real' = the fakes run in real time (threads; with --policy tilt a child process running the MuJoCo plant behind them), 'sim' = lock-step with a simulated clock, deterministic and faster than real time, no tare (no unit)")] = "real",
    max_force_n: Annotated[float, _arg("safety: STOP above this force magnitude (N)")] = 60.0,
    max_torque_nm: Annotated[float, _arg("safety: STOP above this torque magnitude (N·m)")] = 5.0,
    max_speed_mm_s: Annotated[float, _arg("safety: largest commanded translational speed (mm/s)")] = 250.0,
    max_rot_speed_deg_s: Annotated[float, _arg("safety: largest commanded rotational speed (deg/s)")] = 90.0,
    hold_max_cycles: Annotated[int, _arg("safety: longest HOLD before STOP (cycles)")] = 25,
    max_accel_mm_s2: Annotated[float, _arg("safety: largest commanded translational acceleration (mm/s²); commands are shaped to it")] = 10000.0,
    max_jerk_mm_s3: Annotated[float, _arg("safety: largest commanded translational jerk (mm/s³; 0 = off); commands are shaped to it")] = 0.0,
    table_margin_mm: Annotated[float, _arg("safety: the flange is never commanded below the task's table top (z = 0 of the task frame) minus this (mm)")] = 5.0,
    workspace_lo_mm: Annotated[str, _arg("safety: lower x,y corner of the workspace box, task frame 'X,Y' (mm); its z is -(--table-margin-mm)")] = "-1000,-1000",
    workspace_hi_mm: Annotated[str, _arg("safety: upper corner of the workspace box, task frame 'X,Y,Z' (mm)")] = "1000,1000,1500",
    wrench_seal_check: Annotated[Literal["auto", "on", "off"], _arg("safety: seal loss from the wrench alone (cupjax.hw.seal_watch): 'auto' = on when there is no vacuum sensor (--robot egm) (no unit)")] = "auto",
    seal_drop_n: Annotated[float, _arg("safety: axial-force drop that means seal loss (N; default half the paper cup's 12 N suction)")] = 6.0,
    stop_file: Annotated[Path | None, _arg("end the run safely (hold, robot stop, log written) as soon as this file exists (path); SIGINT / SIGTERM do the same")] = None,
    fake_drop: Annotated[float, _arg("fakes only: probability of dropping each datagram (0..1)")] = 0.0,
    fake_duplicate: Annotated[float, _arg("fakes only: probability of duplicating each datagram (0..1)")] = 0.0,
    fake_reorder: Annotated[float, _arg("fakes only: probability of reordering each datagram with the next (0..1)")] = 0.0,
    fake_corrupt: Annotated[float, _arg("fakes only: probability of corrupting each datagram (0..1)")] = 0.0,
    fake_delay_ms: Annotated[float, _arg("fakes only: extra latency of every datagram (ms)")] = 0.0,
    log: Annotated[Path | None, _arg("write the per-cycle run log here (.npz, schema cupjax.runlog/1, task frame; `cupjax replay TASK --log PATH` reads it; see docs/hardware.md)")] = None,
    json: O.JsonFlag = False,
) -> int:
    """Run the fixed-rate host loop with its safety state machine and report timing
    (p50/p99/max compute and lateness in ms, deadline misses), packet counters, the
    faults raised and the final state (RUNNING, HOLD, BACKOFF or STOP)."""

    closers, rig = [], None
    clock, plant, vacuum, counter, tilt_policy, truth_of = None, None, None, None, None, None
    res = None
    try:  # every option is checked before anything is opened or compiled
        for name, v in (("--fake-drop", fake_drop), ("--fake-duplicate", fake_duplicate),
                        ("--fake-reorder", fake_reorder), ("--fake-corrupt", fake_corrupt)):
            O.check_fraction(name, v, "(probability)")
        check_range("--fake-delay-ms", fake_delay_ms, 0.0, 10_000.0, "ms")
        check_range("--rate-hz", rate_hz, 0.0, 2000.0, "Hz", lo_open=True)
        check_int_range("--cycles", cycles, 1, None, "(cycles)")
        check_int_range("--rt-priority", rt_priority, 0, 99, "(SCHED_FIFO priority; 0 = normal)")
        check_int_range("--robot-port", robot_port, 1, 65535, "(UDP port)")
        check_int_range("--sensor-port", sensor_port, 1, 65535, "(UDP port)")
        check_range("--counts-per-force", counts_per_force, 0.0, 1e12, "counts/N", lo_open=True)
        check_range("--counts-per-torque", counts_per_torque, 0.0, 1e12, "counts/(N·m)", lo_open=True)
        check_range("--tare-max-force-n", tare_max_force_n, 0.0, 1000.0, "N", lo_open=True)
        check_range("--circle-radius-mm", circle_radius_mm, 0.0, 100.0, "mm")
        check_range("--circle-period-s", circle_period_s, 0.0, 3600.0, "s", lo_open=True)
        O.check("goal-deg", goal_deg)
        check_range("--tilt-rate-deg-s", tilt_rate_deg_s, 0.0, 90.0, "deg/s", lo_open=True)
        O.check("contact", contact)
        O.check("k", k)
        check_range("--max-force-n", max_force_n, 0.0, 1000.0, "N", lo_open=True)
        check_range("--max-torque-nm", max_torque_nm, 0.0, 100.0, "N·m", lo_open=True)
        check_range("--max-speed-mm-s", max_speed_mm_s, 0.0, 2000.0, "mm/s", lo_open=True)
        check_range("--max-rot-speed-deg-s", max_rot_speed_deg_s, 0.0, 720.0, "deg/s", lo_open=True)
        check_range("--max-accel-mm-s2", max_accel_mm_s2, 0.0, 50_000.0, "mm/s²", lo_open=True)
        check_range("--max-jerk-mm-s3", max_jerk_mm_s3, 0.0, 1e9, "mm/s³ (0 = off)")
        check_int_range("--hold-max-cycles", hold_max_cycles, 0, 100_000, "(cycles)")
        check_range("--table-margin-mm", table_margin_mm, 0.0, 100.0, "mm")
        check_range("--seal-drop-n", seal_drop_n, 0.0, 100.0, "N", lo_open=True)
        rated_f = _triple("--rated-force-n", rated_force_n, 3, "N")
        rated_t = _triple("--rated-torque-nm", rated_torque_nm, 3, "N·m")
        for name, v, unit in (("--rated-force-n", rated_f, "N"), ("--rated-torque-nm", rated_t, "N·m")):
            if np.any(v <= 0):
                raise OptionError(f"{name} = {','.join(f'{x:g}' for x in v)}: each rated range must be > 0 {unit}")
        ws_lo = _triple("--workspace-lo-mm", workspace_lo_mm, 2, "mm")
        ws_hi = _triple("--workspace-hi-mm", workspace_hi_mm, 3, "mm")
        try:
            box = workspace_for_task(0.0, table_margin_mm / 1e3, ws_lo / 1e3, ws_hi / 1e3)
        except ValueError as e:
            raise OptionError(f"--workspace-lo-mm / --workspace-hi-mm / --table-margin-mm: {e}") from None
        if task is not None:
            O.check_path("--task", task, "a paper task JSON file", "file")
        if dataset is not None:
            O.check_path("--dataset", dataset, "a CupDataset checkpoint directory or cup_calibration.json")
        if log is not None:
            O.check_parent("--log", log, "a run log path (.npz)")
        if stop_file is not None:
            O.check_parent("--stop-file", stop_file, "a path whose appearance ends the run")
        if robot_host is not None and robot != "egm":
            raise OptionError("--robot-host applies to --robot egm only")
        clock = RealClock(rt_priority=rt_priority or None)
        limits = SafetyLimits(max_force_n=max_force_n, max_torque_nm=max_torque_nm, max_speed_m_s=max_speed_mm_s / 1e3,
                              max_rot_speed_rad_s=np.radians(max_rot_speed_deg_s), hold_max_cycles=hold_max_cycles,
                              max_accel_m_s2=max_accel_mm_s2 / 1e3,
                              max_jerk_m_s3=(max_jerk_mm_s3 / 1e3) or None, workspace_lo=box[0], workspace_hi=box[1],
                              wrench_seal_check=wrench_seal_check, seal_watch=SealWatchConfig(drop_n=seal_drop_n))
        cfg = LoopConfig(rate_hz=rate_hz, cycles=cycles, limits=limits, slew_limit=policy == "tilt")
        if (robot == "sim") != (sensor == "sim") and sensor != "none":
            raise ValueError("--robot sim and --sensor sim go together (the plant provides both)")
        origin, origin_src = np.zeros(3), "default"
        if task is not None:
            origin, origin_src = np.asarray(load_task_file(task).origin, float), f"task file {task}"
        if task_origin_mm is not None:
            origin, origin_src = parse_origin_mm(task_origin_mm), "--task-origin-mm"
        if robot == "sim" and origin_src != "default":
            raise ValueError("--task-origin-mm / --task do not apply to --robot sim: the plant's world is the task frame")
        tcfg = None
        if policy == "tilt":
            pairs = {("sim", "sim"), ("egm", "netft"), ("fake-egm", "fake-netft")}
            if (robot, sensor) not in pairs:
                raise ValueError(f"--policy tilt runs on --robot sim --sensor sim, --robot egm --sensor netft or "
                                 f"--robot fake-egm --sensor fake-netft, not --robot {robot} --sensor {sensor}")
            if robot == "egm" and origin_src == "default":
                raise ValueError("--robot egm --policy tilt needs the task origin in the robot base frame: "
                                 "pass --task-origin-mm X,Y,Z (mm) or --task PATH")
            tcfg = tilt_config(rate_hz=rate_hz, goal_deg=goal_deg, tilt_rate_deg_s=tilt_rate_deg_s, block=block,
                               contact=contact, estimator=estimator, backend=backend,
                               dataset=None if dataset is None else str(dataset), k=k, plant_cup=plant_cup,
                               stiffness_from=stiffness_from)
        scenario = None
        if tcfg is not None and robot != "egm":
            scenario = make_scenario(tcfg)
        if robot == "sim":
            plant = MujocoPlant(scenario if scenario is not None else Scenario.wood())
            rob, sen, vacuum, clock = plant.robot, (plant.ft if sensor == "sim" else None), plant.vacuum, SimClock()
            truth_of = plant.truth
        else:
            faults = LinkFaults(fake_drop, fake_duplicate, fake_reorder, fake_corrupt, fake_delay_ms / 1e3)

            if robot == "fake-egm" and (fake_clock == "sim" or scenario is not None):
                sen_faults = dataclasses.replace(faults)
                nkw = {"counts_per_force": counts_per_force, "counts_per_torque": counts_per_torque,
                       "tare_max_force_n": tare_max_force_n, "rated_force_n": rated_f, "rated_torque_nm": rated_t}
                if fake_clock == "sim":  # lock-step rig in this process, simulated clock

                    pl = MujocoPlant(scenario) if scenario is not None else None
                    rig = LoopbackRig(rate_hz=rate_hz, robot_rate_hz=250.0, sensor_rate_hz=1000.0, plant=pl,
                                      base_origin=origin, robot_faults=faults, sensor_faults=sen_faults,
                                      netft_kwargs=nkw)
                    plant, clock = rig, SimClock()
                    if rig.arm is not None:
                        truth_of = rig.arm.truth
                else:  # real time: the plant and the fakes in a child process
                    rig = FakeProcess(robot_rate_hz=250.0, sensor_rate_hz=1000.0, scenario=scenario,
                                      base_origin=origin, robot_faults=faults, sensor_faults=sen_faults,
                                      netft_kwargs=nkw)
                closers.append(rig.close)
                rob, vacuum = rig.robot, rig.vacuum
                sen = rig.sensor if sensor == "fake-netft" else None
            elif robot == "fake-egm":
                rob = EGMRobot(port=0, bind_host="127.0.0.1")
                fake_r = FakeEGMController(rob.local_port, faults=faults)
                fake_r.start_thread()
                closers.append(fake_r.close)
                closers.append(rob.close)
            else:
                rob = EGMRobot(port=robot_port, robot_host=robot_host)
                closers.append(rob.close)
            if rig is None:
                sen = None
                if sensor in ("netft", "fake-netft"):
                    host, port = sensor_host, sensor_port
                    if sensor == "fake-netft":
                        fake_s = FakeNetFT(rate_hz=max(1000.0, rate_hz), counts_per_force=counts_per_force,
                                           counts_per_torque=counts_per_torque, faults=LinkFaults(**vars(faults)), seed=1)
                        fake_s.start_thread()
                        closers.append(fake_s.close)
                        host, port = fake_s.address
                    sen = NetFT(host, port, counts_per_force=counts_per_force, counts_per_torque=counts_per_torque,
                                tare_max_force_n=tare_max_force_n, rated_force_n=rated_f, rated_torque_nm=rated_t)
                    sen.start()
                    closers.insert(0, sen.close)
            # no tare with --policy tilt (the cup is already on the block) nor on the lock-step
            # fakes (they stream the exact wrench, and only while the loop advances them)
            if tare and sen is not None and policy != "tilt" and not clock.simulated:
                sen.tare()
            rob = TaskFrameRobot(rob, origin)
        if tcfg is not None:
            if not json:
                print("compiling the controller step (tens of seconds the first time) ...", file=sys.stderr)
            counter = JaxCompileCounter()
            tilt_policy = make_tilt_policy(tcfg, rob, sen, vacuum, plant=plant if clock.simulated else None,
                                           period=cfg.period, timeout_s=max(5.0, cfg.start_timeout_s))
            pol = tilt_policy
        else:
            first = _first_pose(rob, plant, cfg)
            if first is None:
                print("cupjax run: no robot feedback within the start timeout (is EGM running and sending to "
                      f"port {robot_port}?)", file=sys.stderr)
                return O.EXIT_FAILED
            p0, q0 = first
            pol = (make_hold_policy(p0, q0) if policy == "hold"
                   else circle_policy(p0, q0, circle_radius_mm / 1e3, circle_period_s))
        if not clock.simulated and tcfg is not None:  # drop what queued up while the controller compiled

            flush_links(rob, sen)

        stop = StopRequest(stop_file=stop_file)
        with tqdm(total=cycles, desc="cycles", disable=json, file=sys.stderr) as bar, stop.signals():
            res = run_loop(rob, sen, pol, vacuum=vacuum, config=cfg, clock=clock, plant=plant,
                           compile_count=counter, progress=bar.update, stop=stop)
        true_tilt = float(np.degrees(truth_of().tilt)) if truth_of is not None else None
    except (ValueError, OSError, RuntimeError, FileNotFoundError) as e:
        print(f"cupjax run: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before or after the loop (inside it SIGINT is a stop request)
        print("cupjax run: interrupted " + ("before the loop started: nothing was commanded" if res is None
                                             else "after the loop"), file=sys.stderr)
        return 130
    finally:
        if counter is not None:
            counter.close()
        for c in closers:
            c()
    out = res.summary()
    out["config"] = {"robot": robot, "sensor": sensor, "rate_hz": rate_hz, "cycles": cycles, "policy": policy,
                     "task_origin_m": origin.tolist(), "task_origin_from": origin_src, "frame": "task",
                     "fake_clock": fake_clock if robot == "fake-egm" else None}
    if tilt_policy is not None:
        out["tilt"] = _tilt_summary(tcfg, tilt_policy, true_tilt)
        if true_tilt is None and getattr(rig, "final_truth", None):
            out["tilt"]["true_final_deg"] = rig.final_truth["tilt_deg"]
    if log is not None:
        out["log"] = str(res.save(log, rate_hz, limits, extra_meta={"config": out["config"], "tilt": out.get("tilt")}))
    if json:
        print(_json.dumps(out, indent=1, default=str))
    else:
        t = res.timing
        ms = lambda v: "–" if v is None else f"{v:.3f}"  # noqa: E731 - no cycle ran: no timing
        print(f"final state {out['final_state']}" + (f" (stop: {res.stop_reason})" if res.stop_reason else ""))
        print(f"{res.cycles_run} cycles at {rate_hz:g} Hz: compute p50 {ms(t['compute']['p50_ms'])} ms, "
              f"p99 {ms(t['compute']['p99_ms'])} ms, max {ms(t['compute']['max_ms'])} ms; "
              f"lateness p99 {ms(t['lateness']['p99_ms'])} ms; deadline misses {t['deadline_misses']}, "
              f"skipped cycles {t['skipped_cycles']}")
        for link, c in out["counters_run"].items():  # during the loop
            if c:
                print(f"{link}: received {c['received']}, lost {c['lost']}, duplicate {c['duplicate']}, "
                      f"out of order {c['out_of_order']}, corrupt {c['corrupt']}")
        if res.fault_counts:
            print("faults (first cycle, count): " + ", ".join(
                f"{k} ({res.first_fault[k]}, {v})" for k, v in res.fault_counts.items()))
        if "tilt" in out:
            tt = out["tilt"]
            true_s = "" if tt.get("true_final_deg") is None else f", plant truth {tt['true_final_deg']:.2f}°"
            est_s = "–" if tt["estimated_final_deg"] is None else f"{tt['estimated_final_deg']:.2f}°"
            print(f"tilt: goal {tt['goal_deg']:g}°, estimated final {est_s}{true_s}; "
                  f"controller modes {tt['controller_modes']}; step p50 {ms(tt['step_ms_p50'])} ms, "
                  f"p99 {ms(tt['step_ms_p99'])} ms")
        if log is not None:
            print(f"run log: {out['log']}")
    return O.EXIT_OK if res.final_state.name != "STOP" else O.EXIT_FAILED


def _triple(option: str, text: str, n: int, unit: str) -> np.ndarray:
    """``"a,b[,c]"`` → (n,) floats, finite; OptionError naming the option otherwise."""
    try:
        v = np.array([float(t) for t in str(text).replace(" ", "").split(",")])
    except ValueError:
        raise OptionError(f"{option} must be {n} comma-separated numbers in {unit}, got {text!r}") from None
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise OptionError(f"{option} must be {n} comma-separated finite numbers in {unit}, got {text!r}")
    return v


def _tilt_summary(tcfg, pol, true_tilt_deg) -> dict:
    """The controller's side of a tilt run (angles deg, times ms / s)."""
    modes: dict[str, int] = {}

    for rec in pol.infos:
        name = MODE_NAMES.get(int(rec["mode"]), str(int(rec["mode"])))
        modes[name] = modes.get(name, 0) + 1
    est = float(np.degrees(pol.infos[-1]["tilt"])) if pol.infos else None  # None: STOP before the first step
    step = np.asarray(pol.step_ms, float)
    return {
        "goal_deg": float(tcfg.goal_deg), "rate_deg_per_step": float(tcfg.rate_deg),
        "plan_steps": int(pol.params.plan.n_steps), "estimated_final_deg": est, "true_final_deg": true_tilt_deg,
        "controller_modes": modes, "controller_steps": len(pol.infos),
        "step_ms_p50": float(np.percentile(step, 50)) if step.size else None,
        "step_ms_p99": float(np.percentile(step, 99)) if step.size else None,
        "step_ms_max": float(step.max()) if step.size else None, "compile_s": float(pol.compile_s),
        "block": tcfg.block, "contact": tcfg.contact, "estimator": tcfg.estimator, "backend": tcfg.backend,
    }


def _first_pose(rob, plant, cfg):
    """The first robot pose (m, w-first), to anchor the policy (the loop then waits for the next one)."""

    t_end = time.monotonic() + cfg.start_timeout_s
    while time.monotonic() < t_end:
        s = rob.read()
        if s is not None:
            return np.asarray(s.pose_p, float), np.asarray(s.pose_q, float)
        if plant is not None:
            plant.advance(cfg.period)
        else:
            time.sleep(0.001)
    return None


if __name__ == "__main__":
    raise SystemExit(tyro.cli(main))
