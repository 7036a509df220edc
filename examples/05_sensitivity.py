"""05 — A sensitivity by autodiff through the closed loop.

What: how much does the block's final tilt change per millimetre of table-height error, or per
percent of cup stiffness?  The whole closed loop (controller QPs + MJX plant, one ``lax.scan``)
is differentiable in forward mode, so ``jax.jvp`` (the building block of ``jax.jacfwd``) gives
each derivative exactly, one tangent per parameter, in the same pass as the value.  They are checked here against central finite
differences of the same function.

Why: sensitivities say which plant errors the controller is robust to (a derivative near 0:
the feedback absorbs the error) and are what gradient-based calibration (example 06) and
design use.  ``cupjax sensitivity`` computes the full 3 × 5 Jacobian (final tilt, peak cup
force, peak table force × table offset, pad, mass, stiffness, friction).

What to look at: d(final tilt)/d(table offset) in deg/mm and d(final tilt)/d(stiffness scale)
in deg per unit scale, jacfwd beside the finite difference; they agree to a few percent.  The
plant here has the analytic cup law (``plant_cup="analytic"``, its controller learning from that
plant's collection), on which the 2 ms physics of this example keeps the MJX episode smooth;
``cupjax sensitivity`` takes ``--plant-cup`` for the default (fitted) plant.

Run: ``python examples/05_sensitivity.py``.
"""

import jax
import jax.numpy as jnp
import numpy as np

import cupjax
from cupjax.experiments.rollout import default_cup_model, episode_jit
from cupjax.experiments.sensitivity import outcomes

cupjax.configure()

base = cupjax.main_job_scenario("wood", physics_dt=0.002, sensor_dt=0.002, robot_dt=0.004, plant_cup="analytic")
plan = cupjax.TiltPlan.make(goal_deg=5.0, rate_deg=1.0)
cup = default_cup_model(plant_cup="analytic", stiffness_from="wrench")
params = cupjax.ControllerParams.make(cupjax.make_task(base), cup, plan, backend="interior")
# compiled for a short life (cupjax.config.QUICKEST_COMPILE_CPU: XLA's classic CPU emitters, no LLVM
# optimisation): about a third of XLA's default compile time; the programs run slower, which costs little here
episode = cupjax.make_episode(base, params=params, settle_steps=2,
                              compiler_options=cupjax.config.QUICKEST_COMPILE_CPU)

# scenario vector (SI): table offset (m), pad (m), mass scale, stiffness scale, friction
x0 = jnp.array([0.0, 0.0, 1.0, 1.0, 1.0])


def final_tilt(z):
    """Final tilt (rad) of one noise-free closed-loop episode at table offset z[0] (m), stiffness scale z[1]."""
    x = x0.at[0].set(z[0]).at[3].set(z[1])
    return outcomes(params, episode, x)[0]


z0 = jnp.array([0.0, 1.0])
# one compiled function serves both: jax.jvp returns the value and one directional derivative
value_and_tangent = episode_jit(episode, lambda z, t: jax.jvp(final_tilt, (z,), (t,)))  # jax.jit, episode's options
E = np.eye(2)
f0, _ = value_and_tangent(z0, E[0])
J = np.array([float(value_and_tangent(z0, e)[1]) for e in E])  # forward mode: rad/m, rad/unit
steps = np.array([1e-5, 1e-3])  # central differences at 10 µm and 0.1 %
fd = np.array([(float(value_and_tangent(z0 + h * e, e)[0]) - float(value_and_tangent(z0 - h * e, e)[0])) / (2 * h)
               for h, e in zip(steps, E)])

deg = np.degrees
print(f"final tilt at the nominal scenario: {deg(float(f0)):.3f} deg (goal {deg(float(plan.goal)):.0f} deg)")
print(f"d final tilt / d table offset:   jacfwd {deg(J[0]) * 1e-3:+.4f} deg/mm,  FD {deg(fd[0]) * 1e-3:+.4f} deg/mm")
print(f"d final tilt / d stiffness scale: jacfwd {deg(J[1]):+.4f} deg,  FD {deg(fd[1]):+.4f} deg")
rel = np.abs(J - fd) / np.maximum(np.abs(fd), 1e-12)
print(f"relative difference jacfwd vs FD: {np.array2string(rel, precision=3)}")
