"""06 — Calibration through the differentiable plant (optax).

What: a robot scripted to tilt the block 6° about its nominal pivot edge logs the commanded
flange poses and the wrist wrenches.  The true table is 1.2 mm higher than nominal and the cup
10 % stiffer — neither is known.  :func:`cupjax.calibrate_scenario` replays the logged poses on
the MJX plant and fits (table offset, stiffness scale) by least squares on the wrench misfit,
in units of the sensor's noise: forward-mode Jacobians through the plant (``jax.jacfwd``) give
the Gauss–Newton direction, and the step is applied by optax (``optax.sgd`` on that direction,
with a backtracking line search).

Why: the controller's nominal task is only as good as its scene.  A short logged motion plus a
differentiable simulator recovers the scene parameters, with standard errors; ``cupjax
calibrate`` is the same from the command line, on a log file or a simulated one.
(:func:`cupjax.fit_cup_model` is the other calibration: the cup model's scales by optax Adam.)

What to look at: the recovered values beside the truth, their standard errors, and the final
RMS residual, which sits at the sensor's noise level.

Run: ``python examples/06_calibrate.py``.
"""

import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.experiments.calibrate import simulate_log
from cupjax.sim.scene import pivot_tilt_commands

cupjax.configure()

# the main job's plant at 2 ms physics and a 20 ms control period (short)
base = cupjax.main_job_scenario(physics_dt=0.002, control_dt=0.02, sensor_dt=0.002, robot_dt=0.002)
p, q = pivot_tilt_commands(base, np.radians(6.0), 8)  # 8 flange targets (m, w-first)
# compiled for a short life (cupjax.config.QUICKEST_COMPILE_CPU: XLA's classic CPU emitters, no LLVM
# optimisation): about a third of XLA's default compile time; the programs run slower, which costs little here
episode = cupjax.make_episode(base, n_steps=len(p), settle=0.04,
                              compiler_options=cupjax.config.QUICKEST_COMPILE_CPU)

truth = dict(table_offset=1.2e-3, stiffness_scale=1.1)
R = cupjax.spatial.quat_to_matrix(jnp.asarray(q))
log = simulate_log(episode, cupjax.episode_scenario(**truth), jnp.asarray(p), R, noise=True, seed=0)

res = cupjax.calibrate_scenario(episode, log, iters=8, progress=False)
v, se = res.values, res.stderr
print(f"table offset:    recovered {1e3 * v['table_offset']:+.3f} ± {1e3 * se['table_offset']:.3f} mm "
      f"(truth {1e3 * truth['table_offset']:+.3f} mm)")
print(f"stiffness scale: recovered {v['stiffness_scale']:.4f} ± {se['stiffness_scale']:.4f} "
      f"(truth {truth['stiffness_scale']:.4f})")
print(f"{res.iterations} iterations; RMS residual per axis (N, N·m): {np.round(res.rms, 4).tolist()}")
err_mm = 1e3 * abs(v["table_offset"] - truth["table_offset"])
print(f"table offset error: {err_mm:.3f} mm")
