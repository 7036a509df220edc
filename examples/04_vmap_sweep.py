"""04 — A small robustness sweep with ``vmap`` on the MJX plant.

What: the closed loop — controller step and simulated plant together — is one pure JAX
function of the scenario (``cupjax.make_episode``: the MJX plant, the jitted controller, a
``lax.scan`` over control periods), so a batch of scenarios runs as one ``vmap``-ed,
compiled call (:func:`cupjax.run_sweep`; on several devices it is sharded over them).  Here six
scenarios the controller is not told about — the table −2, 0 or +2 mm from nominal, with or
without a 5 mm foam pad on the block — each tilt the wooden cube 5°.

Why: the robustness claims (``docs/results.md``) are sweeps like this one over thousands of
scenarios (``cupjax sweep``); this one is small enough for a laptop CPU.  Physics runs at 2 ms
here (the main job: 1 ms) to keep it short.

What to look at: the final tilt and its error per scenario, the success fraction (final angle
within 1° of the goal, seal kept), and the compile vs run time: compiling dominates a batch
this small.

Run: ``python examples/04_vmap_sweep.py`` (the first run compiles for a while; later runs read
the persistent compilation cache).
"""

import numpy as np

import cupjax
from cupjax.experiments.rollout import default_cup_model
from cupjax.experiments.sweep import grid_table

cupjax.configure()

GOAL_DEG = 5.0
base = cupjax.main_job_scenario("wood", physics_dt=0.002, sensor_dt=0.002, robot_dt=0.004)
plan = cupjax.TiltPlan.make(goal_deg=GOAL_DEG, rate_deg=1.0)
params = cupjax.ControllerParams.make(cupjax.make_task(base), default_cup_model(), plan, backend="interior")
# compiled for a short life (cupjax.config.QUICKEST_COMPILE_CPU: XLA's classic CPU emitters, no LLVM
# optimisation): about a third of XLA's default compile time; the programs run slower, which costs little here
episode = cupjax.make_episode(base, params=params, settle_steps=2,
                              compiler_options=cupjax.config.QUICKEST_COMPILE_CPU)

# 3 table offsets × 2 pads (SI: m), everything else nominal, one sensor-noise seed
table = grid_table(dict(table_offset=(-2e-3, 2e-3, 3), pad=(0.0, 5e-3, 2)))
res = cupjax.run_sweep(params, episode, table, batch=6, progress=False)

print(f"{res['scenarios']} scenarios, one vmapped batch: compile {res['compile_seconds']:.1f} s, "
      f"run {res['run_seconds']:.1f} s")
print(f"{'table (mm)':>10s} {'pad (mm)':>9s} {'final (deg)':>12s} {'error (deg)':>12s} {'sealed':>7s}")
for i in range(res["scenarios"]):
    print(f"{1e3 * res['table_offset'][i]:10.1f} {1e3 * res['pad'][i]:9.1f} {np.degrees(res['final_tilt'][i]):12.2f} "
          f"{np.degrees(res['error'][i]):12.2f} {str(not res['seal_lost'][i]):>7s}")
print(f"success fraction: {res['success_fraction']:.2f} (|final − goal| ≤ 1°, seal kept)")
