"""Benchmark of the real-time host loop through the loopback fakes (real time, real sockets).

1. Cycle timing at 250 Hz and 500 Hz over ``--cycles`` cycles (≥ 10⁴ by default):
   compute time p50 / p99 / max, start lateness, deadline misses, skipped cycles,
   packet counters of both links.  The fake EGM controller runs at 250 Hz (the
   real EGM rate), the fake Net F/T at 1 kHz, both in a child process (under
   SCHED_FIFO too when the loop is, like real devices); the policy is a trivial circle.
2. Fault injection: one short run per DESIGN §6 fault at 250 Hz; the fault is
   injected at cycle ``K0`` and the detection latency (cycles and ms of loop time
   from injection to the first raised fault) and the final state are reported.

    python scripts/bench_loop.py                    # full run, markdown tables
    python scripts/bench_loop.py --cycles 2000 --json out.json

With ``--policy tilt`` the timing runs use the **real jitted tilt controller**
(``cupjax run --policy tilt``: the nominal wooden-cube task, the shipped collection of the
plant's cup law (``--plant-cup``, default the library's), BoxOSQP) instead of the circle, and the fakes are driven by the MuJoCo plant in their
child process (``FakeProcess(scenario=...)``: the plant's hand is the fake arm, its wrist
wrench what the fake Net F/T streams), with the task origin offset by ``--task-origin-mm``
in the fake robot's base frame so the frame mapping is on the path.  The plan tilts to
``--goal-deg`` at ``--tilt-rate-deg-s`` and then holds the goal (the controller keeps
commanding the last plan angle in its RUN mode) until ``--cycles`` are done.

    python scripts/bench_loop.py --policy tilt --skip-faults --rt-priority 10 --json /tmp/bench_tilt.json

Numbers depend on the machine and its load; docs/hardware.md lists a measured run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time

import numpy as np

from cupjax.config import configure
from cupjax.hw.loop import LoopConfig, PolicyOutput, RealClock, circle_policy, run_loop
from cupjax.hw.safety import FAULTS, SafetyLimits
from cupjax.hw.testing import FakeProcess, LinkFaults, LoopbackRig

K0 = 100  # injection cycle of the fault runs


def timing_run(rate_hz: float, cycles: int, faults: LinkFaults | None = None, threads: bool = False,
               rt_priority: int | None = None) -> dict:
    kw = dict(robot_rate_hz=250.0, sensor_rate_hz=1000.0, robot_faults=faults,
              sensor_faults=dataclasses.replace(faults) if faults else None)
    rig = LoopbackRig(rate_hz=rate_hz, lockstep=False, **kw) if threads else FakeProcess(rt_priority=rt_priority, **kw)
    try:
        time.sleep(0.05)
        p0, q0 = np.array([0.4, 0.0, 0.3]), np.array([0.0, 1.0, 0.0, 0.0])
        res = run_loop(rig.robot, rig.sensor, circle_policy(p0, q0, 0.002, 2.0), vacuum=rig.vacuum,
                       config=LoopConfig(rate_hz=rate_hz, cycles=cycles), clock=RealClock(rt_priority=rt_priority))
    finally:
        rig.close()
    return {"rate_hz": rate_hz, "rt_priority": rt_priority, "final_state": res.final_state.name, "stop_reason": res.stop_reason,
            "fault_counts": res.fault_counts, "timing": res.timing, "counters": res.counters,
            "injected": faults is not None, "fakes": "threads" if threads else "process"}


def timing_run_tilt(rate_hz: float, cycles: int, *, goal_deg: float = 60.0, tilt_rate_deg_s: float = 4.0,
                    origin_m=(0.3, 0.2, 0.1), rt_priority: int | None = None, cup=None,
                    all_threads: bool = True, limits: SafetyLimits | None = None, plant_cup: str | None = None,
                    stiffness_from: str | None = None) -> dict:
    """One real-time run of the jitted tilt controller through the plant-driven fakes."""
    from cupjax.experiments.config import make_scenario
    from cupjax.experiments.live import flush_links, make_tilt_policy, tilt_config
    from cupjax.hw.frames import TaskFrameRobot
    from cupjax.hw.loop import JaxCompileCounter

    cfg = tilt_config(rate_hz=rate_hz, goal_deg=goal_deg, tilt_rate_deg_s=tilt_rate_deg_s, plant_cup=plant_cup,
                      stiffness_from=stiffness_from)
    rig = FakeProcess(robot_rate_hz=250.0, sensor_rate_hz=1000.0, scenario=make_scenario(cfg), base_origin=origin_m,
                      rt_priority=rt_priority)
    counter = JaxCompileCounter()
    load0 = os.getloadavg()
    try:
        robot = TaskFrameRobot(rig.robot, origin_m)
        pol = make_tilt_policy(cfg, robot, rig.sensor, rig.vacuum, cup=cup)
        flush_links(robot, rig.sensor)  # drop what queued up while the step compiled
        res = run_loop(robot, rig.sensor, pol, vacuum=rig.vacuum, compile_count=counter,
                       config=LoopConfig(rate_hz=rate_hz, cycles=cycles, slew_limit=True, limits=limits or SafetyLimits()),
                       clock=RealClock(rt_priority=rt_priority, all_threads=all_threads))
    finally:
        counter.close()
        rig.close()
    load1 = os.getloadavg()
    from cupjax.cli.run import _tilt_summary

    tilt = _tilt_summary(cfg, pol, (rig.final_truth or {}).get("tilt_deg"))
    tilt["plant"] = rig.final_truth
    return {"rate_hz": rate_hz, "rt_priority": rt_priority, "final_state": res.final_state.name,
            "stop_reason": res.stop_reason, "fault_counts": res.fault_counts, "timing": res.timing,
            "counters": res.counters_run, "injected": False, "fakes": "process + MuJoCo plant", "policy": "tilt",
            "tilt": tilt, "loadavg_1min": [load0[0], load1[0]], "first_fault": res.first_fault,
            "cycles_scheduled": cycles, "limits": dataclasses.asdict(limits or SafetyLimits())}


class _NaNSensor:
    def __init__(self, inner):
        self.inner, self.on = inner, False

    def read(self):
        s = self.inner.read()
        if s is not None and self.on:
            s = dataclasses.replace(s, wrench=np.full(6, np.nan))
        return s

    def tare(self):
        self.inner.tare()


def fault_runs(cycles: int = 300) -> list[dict]:
    rows = []

    def scenario(name, expect, inject, *, policy_hook=None, limits=None, sensor_wrap=None, rig_kw=None,
                 slide=False):
        rig = LoopbackRig(rate_hz=250.0, sensor_rate_hz=1000.0, lockstep=False, **(rig_kw or {}))
        try:
            time.sleep(0.05)
            p0, q0 = rig.fake_robot.pose
            base = (lambda r, w, v, now: PolicyOutput(p0 + np.array([0.02 * now, 0, 0]), q0)) if slide \
                else circle_policy(p0, q0, 0.002, 2.0)
            sensor = sensor_wrap(rig.sensor) if sensor_wrap else rig.sensor
            ctx = {"rig": rig, "sensor": sensor, "k": 0}

            def policy(robot, w, v, now):
                out = base(robot, w, v, now)
                out = dataclasses.replace(out, info={"compiles": 1})  # a constant compile counter
                if policy_hook is None or ctx["k"] < K0:
                    return out
                ctx.setdefault("k_inj", ctx["k"])
                return policy_hook(ctx["k"] - ctx["k_inj"], out)

            def on_cycle(k):
                ctx["k"] = k
                inject(k, ctx)

            res = run_loop(rig.robot, sensor, policy, vacuum=rig.vacuum,
                           config=LoopConfig(rate_hz=250.0, cycles=cycles, limits=limits or SafetyLimits()),
                           clock=RealClock(), on_cycle=on_cycle)
        finally:
            rig.close()
        a = res.log.arrays()
        k_inj = ctx.get("k_inj", K0)
        # detection: the first cycle at or after the injection that raised any fault
        after = np.flatnonzero((a["cycle"] >= k_inj) & (a["fault"] > 0))
        det = int(a["cycle"][after[0]]) if after.size else None
        det_name = list(FAULTS)[int(a["fault"][after[0]]) - 1] if after.size else None
        skipped_after = int(a["skipped"][a["cycle"] > k_inj].sum())
        t_of = dict(zip(a["cycle"].tolist(), a["t"].tolist()))
        rows.append({
            "fault": name, "expected": expect, "detected_as": det_name,
            "latency_cycles": None if det is None else det - k_inj,
            "latency_ms": None if det is None or k_inj not in t_of else 1e3 * (t_of[det] - t_of[k_inj]),
            "final_state": res.final_state.name, "stop_reason": res.stop_reason,
            "cycles_run": res.cycles_run,
            "lost": res.counters["sensor"].get("lost", 0) + res.counters["robot"].get("lost", 0),
            "skipped_before": int(a["skipped"].sum()) - skipped_after, "skipped_after": skipped_after,
        })

    def at(k0, fn, until=None, undo=None):
        def inject(k, ctx):
            if k >= k0 and "k_inj" not in ctx:
                ctx["k_inj"] = k
                fn(ctx)
            if until is not None and k >= until and not ctx.get("undone"):
                ctx["undone"] = True
                undo(ctx)
        return inject

    def mute(on):
        return lambda c: setattr(c["rig"].fake_sensor, "mute", on)

    scenario("NaN wrench (persistent)", "wrench_nonfinite → HOLD → STOP",
             at(K0, lambda c: setattr(c["sensor"], "on", True)), sensor_wrap=_NaNSensor)
    scenario("saturated wrench", "wrench_saturated → STOP",
             at(K0, lambda c: setattr(c["rig"].fake_sensor, "saturate", True)),
             rig_kw={"netft_kwargs": {"rated_force_n": 40.0}})
    for n in (1, 5, 50):
        scenario(f"sensor dropout {n} cycles", "none" if n == 1 else ("wrench_dropout → HOLD → RUNNING" if n == 5
                 else "wrench_dropout → HOLD → STOP"), at(K0, mute(True), K0 + n, mute(False)))
    scenario("stale / out-of-order / duplicate packets (5 % each)", "counted, RUNNING",
             at(K0, lambda c: [setattr(c["rig"].fake_sensor.faults, "reorder", 0.05),
                               setattr(c["rig"].fake_sensor.faults, "duplicate", 0.05),
                               setattr(c["rig"].fake_robot.faults, "reorder", 0.05),
                               setattr(c["rig"].fake_robot.faults, "duplicate", 0.05)]))
    scenario("stale robot feedback (seqno frozen)", "robot_stale → HOLD → STOP",
             at(K0, lambda c: setattr(c["rig"].fake_robot, "freeze_seq", True)))
    scenario("robot ignores references", "tracking_error → STOP",
             at(K0, lambda c: setattr(c["rig"].fake_robot, "ignore_references", True)),
             limits=SafetyLimits(max_tracking_error_m=0.002), slide=True)
    scenario("robot leaves running state (RAPID stopped)", "robot_not_running → STOP",
             at(K0, lambda c: setattr(c["rig"].fake_robot, "rapid_running", False)))
    scenario("infeasible / unconverged QP (ok=False)", "policy_not_ok → HOLD → STOP", lambda k, c: None,
             policy_hook=lambda n, o: dataclasses.replace(o, ok=False))
    scenario("solved but NaN command", "invalid_command → HOLD → STOP", lambda k, c: None,
             policy_hook=lambda n, o: dataclasses.replace(o, pose_p=o.pose_p * np.nan))
    scenario("seal loss", "seal_lost → BACKOFF (20 mm) → STOP",
             at(K0, lambda c: setattr(c["rig"].vacuum, "sealed", False)))
    scenario("force above the limit (100 N)", "overforce → STOP",
             at(K0, lambda c: setattr(c["rig"].fake_sensor, "wrench", np.array([0, 0, 100.0, 0, 0, 0]))))

    def sleeper(seconds):
        def hook(n, o):
            if n == 0:
                time.sleep(seconds)
            return o
        return hook

    scenario("deadline miss (one 10 ms cycle)", "1 cycle skipped (no burst), RUNNING", lambda k, c: None,
             policy_hook=sleeper(0.010))
    scenario("clock jump (one 40 ms stall)", "9 cycles skipped, clock_jump → HOLD → RUNNING", lambda k, c: None,
             policy_hook=sleeper(0.040))
    scenario("recompilation after warm-up", "recompiled → STOP", lambda k, c: None,
             policy_hook=lambda n, o: dataclasses.replace(o, info={"compiles": 2}))
    return rows


def main(argv=None) -> int:
    configure()  # float64 and the compile cache (importing cupjax changes no JAX setting)
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=10_000, help="cycles per timing run (count)")
    ap.add_argument("--fault-cycles", type=int, default=300, help="cycles per fault run (count)")
    ap.add_argument("--rt-priority", type=int, default=None,
                    help="also time the loop under SCHED_FIFO at this priority (1..99; Linux, needs CAP_SYS_NICE)")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file (path)")
    ap.add_argument("--policy", choices=("circle", "tilt"), default="circle",
                    help="timing-run policy: a trivial circle, or the real jitted tilt controller on plant-driven fakes")
    ap.add_argument("--rates", type=float, nargs="+", default=[250.0, 500.0], help="loop rates to time (Hz)")
    ap.add_argument("--goal-deg", type=float, default=60.0, help="tilt policy: goal angle (deg)")
    ap.add_argument("--tilt-rate-deg-s", type=float, default=4.0, help="tilt policy: planned tilt rate (deg/s)")
    ap.add_argument("--task-origin-mm", default="300,200,100",
                    help="tilt policy: task origin in the fake robot's base frame 'X,Y,Z' (mm)")
    ap.add_argument("--plant-cup", choices=("analytic", "fitted"), default=None,
                    help="tilt policy: the plant's cup law (and the collection the controller learns from); default the library's")
    ap.add_argument("--stiffness-from", choices=("wrench", "deformation"), default=None,
                    help="tilt policy: where the controller's local stiffness K comes from; default cupjax tilt's")
    ap.add_argument("--skip-faults", action="store_true", help="skip the fault-injection runs (and the lossy-link run)")
    ap.add_argument("--hold-max-cycles", type=int, default=None,
                    help="tilt timing runs: SafetyLimits.hold_max_cycles (cycles; default 25), larger to keep a run "
                         "going through a loaded machine's stalls")
    ap.add_argument("--robot-gap-cycles", type=int, default=None,
                    help="tilt timing runs: SafetyLimits.robot_gap_cycles (cycles; default 3)")
    args = ap.parse_args(argv)
    if args.policy == "tilt":
        from cupjax.config import low_latency_cpu

        low_latency_cpu()
    out = {"machine": {"python": platform.python_version(), "cpu_count": __import__("os").cpu_count(),
                       "platform": platform.platform()},
           "timing": [], "faults": []}
    cup = None
    if args.policy == "tilt":
        from cupjax.experiments.config import controller_cup
        from cupjax.experiments.live import tilt_config
        from cupjax.hw.frames import parse_origin_mm

        origin = parse_origin_mm(args.task_origin_mm)
        c0 = tilt_config(rate_hz=250.0, plant_cup=args.plant_cup, stiffness_from=args.stiffness_from)
        cup = controller_cup(c0)
    for prio in (None, args.rt_priority) if args.rt_priority else (None,):
        for rate in args.rates:
            print(f"timing run at {rate:g} Hz, {args.cycles} cycles, SCHED_FIFO {prio}, policy {args.policy} ...",
                  file=sys.stderr)
            if args.policy == "tilt":
                lim = SafetyLimits(**{k: v for k, v in (("hold_max_cycles", args.hold_max_cycles),
                                                         ("robot_gap_cycles", args.robot_gap_cycles)) if v is not None})
                r = timing_run_tilt(rate, args.cycles, goal_deg=args.goal_deg, tilt_rate_deg_s=args.tilt_rate_deg_s,
                                    origin_m=origin, rt_priority=prio, cup=cup, limits=lim, plant_cup=args.plant_cup,
                                    stiffness_from=args.stiffness_from)
                print(json.dumps({k: r[k] for k in ("final_state", "stop_reason", "fault_counts")} | {
                    "tilt": {k: r["tilt"][k] for k in ("estimated_final_deg", "true_final_deg", "controller_modes")}},
                    default=str), file=sys.stderr)
            else:
                r = timing_run(rate, args.cycles, rt_priority=prio)
            out["timing"].append(r)
    if not args.skip_faults:
        print("timing run at 250 Hz with 1 % drop/duplicate/reorder/corrupt on both links ...", file=sys.stderr)
        out["timing"].append(timing_run(250.0, args.cycles // 2, LinkFaults(0.01, 0.01, 0.01, 0.01)))
        print("fault runs ...", file=sys.stderr)
        out["faults"] = fault_runs(args.fault_cycles)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1, default=str)
    print("| rate (Hz) | scheduler | link faults | cycles | compute p50 / p99 / max (ms) | lateness p99 (ms) | deadline misses | skipped | robot lost/dup/ooo/corrupt | sensor lost/dup/ooo/corrupt | final |")
    print("|---|---|---|---|---|---|---|---|---|---|---|")
    for r in out["timing"]:
        t, c = r["timing"], r["counters"]

        def cc(d):
            return f"{d['lost']}/{d['duplicate']}/{d['out_of_order']}/{d['corrupt']}"
        sched = "normal" if r["rt_priority"] is None else f"SCHED_FIFO {r['rt_priority']}"
        print(f"| {r['rate_hz']:g} | {sched} | {'1 % each' if r['injected'] else 'none'} | {t['cycles']} | "
              f"{t['compute']['p50_ms']:.3f} / {t['compute']['p99_ms']:.3f} / {t['compute']['max_ms']:.3f} | "
              f"{t['lateness']['p99_ms']:.3f} | {t['deadline_misses']} | {t['skipped_cycles']} | "
              f"{cc(c['robot'])} | {cc(c['sensor'])} | {r['final_state']} |")
    tilt_rows = [r for r in out["timing"] if r.get("policy") == "tilt"]
    if tilt_rows:
        print()
        print("| rate (Hz) | scheduler | cycles run | controller step p50 / p99 / max (ms) | controller modes | tilt estimated / plant (deg) | plant time / dropped (s) | load avg (1 min, start → end) |")
        print("|---|---|---|---|---|---|---|---|")
        for r in tilt_rows:
            t, pl = r["tilt"], r["tilt"].get("plant") or {}
            sched = "normal" if r["rt_priority"] is None else f"SCHED_FIFO {r['rt_priority']}"
            tr = "–" if t["true_final_deg"] is None else f"{t['true_final_deg']:.2f}"
            print(f"| {r['rate_hz']:g} | {sched} | {r['timing']['cycles']} | {t['step_ms_p50']:.3f} / "
                  f"{t['step_ms_p99']:.3f} / {t['step_ms_max']:.3f} | {t['controller_modes']} | "
                  f"{t['estimated_final_deg']:.2f} / {tr} | {pl.get('plant_time_s', float('nan')):.1f} / "
                  f"{pl.get('dropped_s', float('nan')):.1f} | {r['loadavg_1min'][0]:.1f} → {r['loadavg_1min'][1]:.1f} |")
    print()
    print("| injected fault | expected | detected as | latency (cycles) | latency (ms) | skipped after injection (cycles) | final state (stop reason) |")
    print("|---|---|---|---|---|---|---|")
    for r in out["faults"]:
        lat = "–" if r["latency_cycles"] is None else str(r["latency_cycles"])
        ms = "–" if r["latency_ms"] is None else f"{r['latency_ms']:.1f}"
        fin = r["final_state"] + (f" ({r['stop_reason']})" if r["stop_reason"] else "")
        print(f"| {r['fault']} | {r['expected']} | {r['detected_as'] or '–'} | {lat} | {ms} | {r['skipped_after']} | {fin} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
