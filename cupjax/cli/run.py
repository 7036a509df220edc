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
    circle_policy,
    make_hold_policy,
    run_loop,
)
from cupjax.hw.netft import NetFT
from cupjax.hw.safety import SafetyLimits
from cupjax.hw.testing import FakeEGMController, FakeNetFT, FakeProcess, LinkFaults, LoopbackRig
from cupjax.sim.plant import MujocoPlant
from cupjax.sim.scene import Scenario

SUMMARY = "run the real-time loop (EGM robot + Net F/T sensor, the MuJoCo plant, or loopback fakes); timing, faults, run log"


def _arg(help: str):
    return tyro.conf.arg(help=help)


def main(
    robot: Annotated[Literal["egm", "sim", "fake-egm"], _arg("robot link: 'egm' = ABB controller over EGM/UDP, 'sim' = the MuJoCo plant (cupjax.sim.plant), 'fake-egm' = a loopback fake EGM controller on 127.0.0.1 (no unit)")] = "fake-egm",
    robot_port: Annotated[int, _arg("local UDP port the robot controller sends EGM feedback to (UDP port number; the ABB UDPUC remote port)")] = 6510,
    sensor: Annotated[Literal["netft", "sim", "fake-netft", "none"], _arg("wrench sensor: 'netft' = ATI Net F/T over RDT/UDP, 'sim' = the plant's wrist sensor, 'fake-netft' = a loopback fake on 127.0.0.1, 'none' (no unit)")] = "fake-netft",
    sensor_host: Annotated[str, _arg("Net F/T address (IPv4 address or host name)")] = "192.168.1.1",
    sensor_port: Annotated[int, _arg("Net F/T RDT port (UDP port number)")] = 49152,
    counts_per_force: Annotated[float, _arg("Net F/T calibration: counts per newton (counts/N)")] = 1_000_000.0,
    counts_per_torque: Annotated[float, _arg("Net F/T calibration: counts per newton-metre (counts/(N·m))")] = 1_000_000.0,
    tare: Annotated[bool, _arg("tare the wrench sensor before starting, refusing if the reading is larger than --tare-max-force-n (flag); never with --policy tilt, where the cup starts pressed on the block: bias the sensor in free space before the approach")] = True,
    tare_max_force_n: Annotated[float, _arg("largest |f| accepted as free space when taring (N)")] = 5.0,
    rate_hz: Annotated[float, _arg("loop rate (Hz); 250 matches EGM, 500 is supported")] = 250.0,
    rt_priority: Annotated[int, _arg("run the loop thread under SCHED_FIFO at this priority (1..99, Linux, needs CAP_SYS_NICE); 0 = normal scheduler")] = 0,
    cycles: Annotated[int, _arg("scheduled cycles to run (count; duration = cycles / rate_hz s)")] = 2500,
    policy: Annotated[Literal["hold", "circle", "tilt"], _arg("what to command: 'hold' the start pose, a horizontal 'circle', or 'tilt' = the jitted estimation-control step of `cupjax tilt` (no unit)")] = "hold",
    circle_radius_mm: Annotated[float, _arg("radius of the 'circle' policy (mm)")] = 2.0,
    circle_period_s: Annotated[float, _arg("period of the 'circle' policy (s)")] = 2.0,
    goal_deg: Annotated[float, _arg("tilt policy: final tilt angle of the block (deg); after the plan the goal is held")] = 60.0,
    tilt_rate_deg_s: Annotated[float, _arg("tilt policy: planned tilt rate (deg/s; the plan advances one step per cycle, rate_deg = this / rate_hz deg/step)")] = 5.0,
    block: Annotated[Literal["wood", "metal"], _arg("tilt policy: the block of the controller's nominal task (and of the simulated plant): 'wood' 76.8 mm 108 g cube, 'metal' 54.5×62×50 mm 0.978 kg (no unit)")] = "wood",
    contact: Annotated[int, _arg("tilt policy: cup position preset on the wooden cube (0 = task_normal, 1..6 = task_normal_contact1..6; index)")] = 0,
    estimator: Annotated[Literal["energy", "paper", "fit"], _arg("tilt policy: state-estimation QP formulation (no unit)")] = "energy",
    backend: Annotated[Literal["boxosqp", "interior", "interior-fast"], _arg("tilt policy: QP backend (no unit)")] = "boxosqp",
    dataset: Annotated[Path | None, _arg("tilt policy: cup dataset checkpoint for the local cup model (directory; default: the shipped data/cup_dataset)")] = None,
    k: Annotated[int, _arg("tilt policy: neighbours of the local cup model (count)")] = 20,
    task_file: Annotated[Path | None, _arg("paper task JSON (mm, kg); its 'origin' (the task origin = block position in the robot base frame, mm) is the default of --task-origin-mm (the controller's geometry is --block/--contact)")] = None,
    task_origin_mm: Annotated[str | None, _arg("task origin in the robot base frame 'X,Y,Z' (mm; frames axis-aligned, p_base = origin + p_task; see docs/hardware.md); default: --task-file's origin, else 0,0,0. Required with --robot egm --policy tilt; with fake-egm it is also the fakes' base offset; not allowed with --robot sim (the plant's world is the task frame)")] = None,
    fake_clock: Annotated[Literal["real", "sim"], _arg("fakes only: 'real' = the fakes run in real time (threads; with --policy tilt a child process running the MuJoCo plant behind them), 'sim' = lock-step with a simulated clock, deterministic and faster than real time, no tare (no unit)")] = "real",
    max_force_n: Annotated[float, _arg("safety: STOP above this force magnitude (N)")] = 60.0,
    max_torque_nm: Annotated[float, _arg("safety: STOP above this torque magnitude (N·m)")] = 5.0,
    max_speed_mm_s: Annotated[float, _arg("safety: largest commanded translational speed (mm/s)")] = 250.0,
    max_rot_speed_deg_s: Annotated[float, _arg("safety: largest commanded rotational speed (deg/s)")] = 90.0,
    hold_max_cycles: Annotated[int, _arg("safety: longest HOLD before STOP (cycles)")] = 25,
    fake_drop: Annotated[float, _arg("fakes only: probability of dropping each datagram (0..1)")] = 0.0,
    fake_duplicate: Annotated[float, _arg("fakes only: probability of duplicating each datagram (0..1)")] = 0.0,
    fake_reorder: Annotated[float, _arg("fakes only: probability of reordering each datagram with the next (0..1)")] = 0.0,
    fake_corrupt: Annotated[float, _arg("fakes only: probability of corrupting each datagram (0..1)")] = 0.0,
    fake_delay_ms: Annotated[float, _arg("fakes only: extra latency of every datagram (ms)")] = 0.0,
    log: Annotated[Path | None, _arg("write the per-cycle run log here (.npz, schema cupjax.runlog/1, task frame; `cupjax replay TASK --log PATH` reads it; see docs/hardware.md)")] = None,
    json: Annotated[bool, _arg("print the summary as JSON (flag)")] = False,
) -> int:
    """Run the fixed-rate host loop with its safety state machine and report timing
    (p50/p99/max compute and lateness in ms, deadline misses), packet counters, the
    faults raised and the final state (RUNNING, HOLD, BACKOFF or STOP)."""

    closers, rig = [], None
    clock, plant, vacuum, counter, tilt_policy, truth_of = RealClock(rt_priority=rt_priority or None), None, None, None, None, None
    try:
        for name, v in (("--fake-drop", fake_drop), ("--fake-duplicate", fake_duplicate),
                        ("--fake-reorder", fake_reorder), ("--fake-corrupt", fake_corrupt)):
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} is a probability in [0, 1], got {v}")
        if not (fake_delay_ms >= 0.0):
            raise ValueError(f"--fake-delay-ms must be ≥ 0 (ms), got {fake_delay_ms}")
        limits = SafetyLimits(max_force_n=max_force_n, max_torque_nm=max_torque_nm, max_speed_m_s=max_speed_mm_s / 1e3,
                              max_rot_speed_rad_s=np.radians(max_rot_speed_deg_s), hold_max_cycles=hold_max_cycles)
        cfg = LoopConfig(rate_hz=rate_hz, cycles=cycles, limits=limits, slew_limit=policy == "tilt")
        if (robot == "sim") != (sensor == "sim") and sensor != "none":
            raise ValueError("--robot sim and --sensor sim go together (the plant provides both)")
        origin, origin_src = np.zeros(3), "default"
        if task_file is not None:
            origin, origin_src = np.asarray(load_task_file(task_file).origin, float), f"task file {task_file}"
        if task_origin_mm is not None:
            origin, origin_src = parse_origin_mm(task_origin_mm), "--task-origin-mm"
        if robot == "sim" and origin_src != "default":
            raise ValueError("--task-origin-mm / --task-file do not apply to --robot sim: the plant's world is the task frame")
        tcfg = None
        if policy == "tilt":
            pairs = {("sim", "sim"), ("egm", "netft"), ("fake-egm", "fake-netft")}
            if (robot, sensor) not in pairs:
                raise ValueError(f"--policy tilt runs on --robot sim --sensor sim, --robot egm --sensor netft or "
                                 f"--robot fake-egm --sensor fake-netft, not --robot {robot} --sensor {sensor}")
            if robot == "egm" and origin_src == "default":
                raise ValueError("--robot egm --policy tilt needs the task origin in the robot base frame: "
                                 "pass --task-origin-mm X,Y,Z (mm) or --task-file PATH")
            tcfg = tilt_config(rate_hz=rate_hz, goal_deg=goal_deg, tilt_rate_deg_s=tilt_rate_deg_s, block=block,
                               contact=contact, estimator=estimator, backend=backend,
                               dataset=None if dataset is None else str(dataset), k=k)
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
                       "tare_max_force_n": tare_max_force_n}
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
                rob = EGMRobot(port=robot_port)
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
                                tare_max_force_n=tare_max_force_n)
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
                return 3
            p0, q0 = first
            pol = (make_hold_policy(p0, q0) if policy == "hold"
                   else circle_policy(p0, q0, circle_radius_mm / 1e3, circle_period_s))
        if not clock.simulated and tcfg is not None:  # drop what queued up while the controller compiled

            flush_links(rob, sen)

        with tqdm(total=cycles, desc="cycles", disable=json, file=sys.stderr) as bar:
            res = run_loop(rob, sen, pol, vacuum=vacuum, config=cfg, clock=clock, plant=plant,
                           compile_count=counter, progress=bar.update)
        true_tilt = float(np.degrees(truth_of().tilt)) if truth_of is not None else None
    except (ValueError, OSError, RuntimeError, FileNotFoundError) as e:
        print(f"cupjax run: {e}", file=sys.stderr)
        return 2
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
        print(f"final state {out['final_state']}" + (f" (stop: {res.stop_reason})" if res.stop_reason else ""))
        print(f"{res.cycles_run} cycles at {rate_hz:g} Hz: compute p50 {t['compute']['p50_ms']:.3f} ms, "
              f"p99 {t['compute']['p99_ms']:.3f} ms, max {t['compute']['max_ms']:.3f} ms; "
              f"lateness p99 {t['lateness']['p99_ms']:.3f} ms; deadline misses {t['deadline_misses']}, "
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
            print(f"tilt: goal {tt['goal_deg']:g}°, estimated final {tt['estimated_final_deg']:.2f}°{true_s}; "
                  f"controller modes {tt['controller_modes']}; step p50 {tt['step_ms_p50']:.3f} ms, "
                  f"p99 {tt['step_ms_p99']:.3f} ms")
        if log is not None:
            print(f"run log: {out['log']}")
    return 0 if res.final_state.name != "STOP" else 1


def _tilt_summary(tcfg, pol, true_tilt_deg) -> dict:
    """The controller's side of a tilt run (angles deg, times ms / s)."""
    modes: dict[str, int] = {}

    for rec in pol.infos:
        name = MODE_NAMES.get(int(rec["mode"]), str(int(rec["mode"])))
        modes[name] = modes.get(name, 0) + 1
    est = float(np.degrees(pol.infos[-1]["tilt"])) if pol.infos else None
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
