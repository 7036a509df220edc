"""07 — The hardware loop against loopback fakes.

What: the real-time host loop (``cupjax.run_loop``: fixed rate, safety state machine, run log)
driving the real drivers — the ABB EGM client (:class:`cupjax.EGMRobot`, protobuf over UDP) and
the ATI Net F/T client (:class:`cupjax.NetFT`, RDT over UDP) — whose peers are loopback fakes on
127.0.0.1 (:class:`cupjax.LoopbackRig`).  Behind the fakes runs the simulated plant: the fake
robot's arm is the plant's hand, the fake sensor streams the plant's wrist wrench.  The policy
is the tilt controller (``cupjax.make_tilt_policy``) at 250 Hz, the EGM rate, tilting the block
10° at 5°/s.  The link drops 2 % of the robot's datagrams at random.

Why: everything between the controller and the wire is exercised exactly as on hardware —
encoding, sequence numbers, lost packets, the slew limits, the HOLD/STOP logic — but in lock
step with a simulated clock, so the run is deterministic and needs no robot.  ``cupjax run
--policy tilt --fake-clock sim`` is the same run from the command line.

What to look at: the final state (RUNNING: no STOP), the packets lost and how the loop rode
through them, the controller's estimate beside the plant's truth, and the loop's compute time.

Run: ``python examples/07_hardware_loop.py``.
"""

import numpy as np

import cupjax
from cupjax.hw.loop import SimClock
from cupjax.hw.testing import LinkFaults

cupjax.configure()

RATE = 250.0  # Hz, EGM
cfg = cupjax.experiments.live.tilt_config(rate_hz=RATE, goal_deg=10.0, tilt_rate_deg_s=5.0)
plant = cupjax.MujocoPlant(cupjax.make_scenario(cfg))
rig = cupjax.LoopbackRig(rate_hz=RATE, robot_rate_hz=250.0, sensor_rate_hz=1000.0, plant=plant,
                         robot_faults=LinkFaults(drop=0.02))
try:
    policy = cupjax.make_tilt_policy(cfg, rig.robot, rig.sensor, rig.vacuum, plant=rig, period=1.0 / RATE)
    loop = cupjax.LoopConfig(rate_hz=RATE, cycles=int(2.5 * RATE), slew_limit=True)  # 2 s of tilt + 0.5 s hold
    res = cupjax.run_loop(rig.robot, rig.sensor, policy, vacuum=rig.vacuum, config=loop, clock=SimClock(), plant=rig)
    true_deg = float(np.degrees(rig.arm.truth().tilt))
finally:
    rig.close()

c = res.counters_run["robot"]
t = res.timing["compute"]
print(f"final state {res.final_state.name} after {res.cycles_run} cycles at {RATE:g} Hz"
      + (f" (stop: {res.stop_reason})" if res.stop_reason else ""))
print(f"robot link: received {c['received']}, lost {c['lost']} (2 % dropped on purpose)")
print(f"faults raised: {res.fault_counts or 'none'}")
print(f"compute per cycle: p50 {t['p50_ms']:.2f} ms, p99 {t['p99_ms']:.2f} ms")
est_deg = float(np.degrees(policy.infos[-1]["tilt"]))
print(f"tilt: goal {cfg.goal_deg:.0f} deg, estimated {est_deg:.2f} deg, plant truth {true_deg:.2f} deg")
