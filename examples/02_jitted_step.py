"""02 — One jitted controller step on a recorded observation.

What: the controller is one pure function, ``cupjax.controller.step(params, state, obs) ->
(state, command, info)``: the state-estimation QP (where is the block, given the cup's
deformation and the wrist wrench?) followed by the robust control QP (which hand pose moves it
along the plan while the cup stays sealed and the block sticks to the table?).  Here the
observation is recorded from the simulated plant at the start of the main job — the cup
pressed on the wooden cube, the wrist sensor reading the preload — deterministically (sensor
seed 0).

Why: this is the call a real-time loop makes every cycle.  ``jax.jit`` compiles it once
(tens of seconds the first time, then read from the persistent cache); each later call takes
about a millisecond on a CPU core.

What to look at: the estimated tilt (≈ 0° at the start), the QP statuses (1 = solved), the
commanded flange pose and the step time after compilation.

Run: ``python examples/02_jitted_step.py``.
"""

import time

import jax
import numpy as np

import cupjax
from cupjax import controller as C

cupjax.configure()

cfg = cupjax.TiltConfig()  # the main job: wooden cube, goal 60°, 1°/step, the shipped cup data
scenario = cupjax.make_scenario(cfg)  # the plant's scene (SI)
params = cupjax.make_controller(cfg, scenario)  # nominal task + cup model + plan

# record one observation from the simulated plant (through the same protocols as hardware)
plant = cupjax.MujocoPlant(scenario)
robot, wrench, vacuum = plant.robot.read(), plant.ft.read(), plant.vacuum.read()
obs = cupjax.Observation.make(robot.pose_p, robot.pose_q, wrench.wrench, wrench_valid=True, sealed=vacuum.sealed)
print(f"observation: flange at {np.round(np.asarray(obs.p) * 1e3, 2)} mm, "
      f"wrench {np.round(np.asarray(obs.wrench), 3)} (N, N·m)")

state = C.init(params, obs)
step = jax.jit(C.step)
t0 = time.perf_counter()
state, command, info = jax.block_until_ready(step(params, state, obs))  # compiles once
print(f"compiled and ran in {time.perf_counter() - t0:.1f} s")

times = []
for _ in range(20):  # the same observation again: a pure function gives the same answer
    t0 = time.perf_counter()
    out = jax.block_until_ready(step(params, state, obs))
    times.append(time.perf_counter() - t0)
print(f"step time after compilation: median {1e3 * np.median(times):.2f} ms over {len(times)} calls")
print(f"estimation QP status {int(info.est_status)}, control QP status {int(info.ctl_status)} (1 = solved); "
      f"mode {C.MODE_NAMES[int(command.mode)]}")
print(f"command: flange to {np.round(np.asarray(command.p) * 1e3, 2)} mm, q = {np.round(np.asarray(command.q), 4)}")
print(f"estimated tilt: {np.degrees(float(info.tilt)):.3f} deg (planned next {np.degrees(float(info.tilt_plan)):.1f} deg)")
